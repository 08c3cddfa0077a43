//! The subcommands of `navheads-robot`.

pub mod costmap_replay;
#[cfg(feature = "ros2")]
pub mod drive;
#[cfg(feature = "ros2")]
pub mod node;
pub mod policy_eval;
