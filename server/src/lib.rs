//! navheads-server: the HTTP action API a robot talks to (`navheads serve`), per the contract in
//! `shared/DESIGN.md`.
//!
//! - [`api`]: the wire types of the contract (what clients depend on).

pub mod api;
