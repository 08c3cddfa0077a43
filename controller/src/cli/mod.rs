//! The subcommands of `navheads-robot`.

pub mod costmap_replay;
#[cfg(feature = "ros2")]
pub mod drive;
pub mod policy_eval;
