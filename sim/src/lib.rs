//! The 2-D counterpart of the paper's IsaacLab setup (`docs/conventions.md#the-simulator-and-training`): procedural obstacle
//! tiles, the robot's footprint and unicycle motion, a 32-channel LiDAR, a first-person camera
//! and `N` environments stepped in parallel.
//!
//! The world, from the ground up:
//! - [`shapes`]: convex polygons (obstacle footprints, the robot's rectangle), ray entry and overlap;
//! - [`terrain`]: the procedural 60 m obstacle tiles ([`Terrain`], [`TerrainConfig`]);
//! - [`grid`]: the spatial index that lets a ray or a footprint test only the obstacles on its way.
//!
//! - [`landmarks`]: walled arenas with coloured landmarks for instruction following
//!   ([`LandmarkWorld`], [`LandmarkConfig`]).
//!
//! The sensors:
//! - [`lidar`]: the 32-channel LiDAR against the ground and the obstacle prisms ([`Lidar`]);
//! - [`camera`]: the first-person RGB camera that gives the VLA loop its frames ([`Camera`]).
//!
//! Training:
//! - [`env`]: one environment, the paper code's MDP step ([`NavEnv`], [`EnvConfig`], [`Outcome`]);
//! - [`reward`]: its 12-term dense reward;
//! - [`curriculum`]: the goal-distance curriculum;
//! - [`vec_env`]: `N` environments stepped in parallel, reproducible for a seed ([`VecEnv`]).
//!
//! The robot: [`sim_robot`] puts the simulator behind the robot runtime's `Robot` trait
//! ([`SimRobot`]), so the control loop that drives the real robot drives a simulated one.

pub mod grid;
pub mod landmarks;
pub mod shapes;
pub mod terrain;

pub mod camera;
pub mod lidar;

pub mod curriculum;
pub mod env;
pub mod reward;
pub mod vec_env;

pub mod sim_robot;

pub use camera::{Camera, CameraConfig};
pub use env::{EnvConfig, NavEnv, Outcome, StepResult};
pub use landmarks::{Colour, Landmark, LandmarkConfig, LandmarkWorld, Shape};
pub use lidar::{Lidar, LidarConfig, ScanMode};
pub use shapes::Polygon;
pub use sim_robot::SimRobot;
pub use terrain::{Obstacle, ObstacleKind, Terrain, TerrainConfig};
pub use vec_env::{Observations, VecEnv};
