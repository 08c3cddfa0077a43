//! The subcommands of `navheads-robot`.

pub mod costmap_replay;
pub mod policy_eval;
