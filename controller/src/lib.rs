//! navheads-controller: everything that runs on the robot between two VLA answers.
//!
//! - [`costmap`]: the ego-centric 128×128 LiDAR map with ego-motion warp, decay and inflation.
//! - [`geometry`]: planar poses and motion deltas on nalgebra.
//! - [`policy`]: the CNN+MLP actor and critic, goal encoding and action scaling.
//! - [`init`]: seeded, reproducible weight initialisation.
//! - [`kinematics`]: velocity commands and skid-steer wheel speeds.
pub mod config;
pub mod costmap;
pub mod geometry;
pub mod init;
pub mod kinematics;
pub mod policy;

pub use config::ConfigError;
pub use costmap::{Costmap, CostmapConfig};
pub use kinematics::Twist;
pub use policy::{Actor, Critic, Policy, PolicyConfig, PolicyError};
