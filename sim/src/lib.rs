//! The 2-D counterpart of the paper's IsaacLab setup (`docs/conventions.md#the-simulator-and-training`): procedural obstacle
//! tiles, the robot's footprint and unicycle motion, a 32-channel LiDAR, a first-person camera
//! and `N` environments stepped in parallel.

pub mod camera;
pub mod curriculum;
pub mod env;
pub mod grid;
pub mod lidar;
pub mod reward;
pub mod shapes;
pub mod sim_robot;
pub mod terrain;
pub mod vec_env;

pub use camera::{Camera, CameraConfig};
pub use env::{EnvConfig, NavEnv, Outcome, StepResult};
pub use lidar::{Lidar, LidarConfig, ScanMode};
pub use shapes::Polygon;
pub use sim_robot::SimRobot;
pub use terrain::{Obstacle, ObstacleKind, Terrain, TerrainConfig};
pub use vec_env::{Observations, VecEnv};
