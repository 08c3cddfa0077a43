//! navheads-controller: everything that runs on the robot between two VLA answers.
//!
//! - [`costmap`]: the ego-centric 128×128 LiDAR map with ego-motion warp, decay and inflation.
//! - [`geometry`]: planar poses and motion deltas on nalgebra.
pub mod config;
pub mod costmap;
pub mod geometry;

pub use config::ConfigError;
pub use costmap::{Costmap, CostmapConfig};
