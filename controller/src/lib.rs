//! navheads-controller
