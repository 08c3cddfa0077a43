//! navheads-controller: everything that runs on the robot between two VLA answers.
//!
//! Perception and control, one concept per module:
//! - [`costmap`]: the ego-centric 128×128 LiDAR map with ego-motion warp, decay and inflation.
//! - [`policy`]: the CNN+MLP actor and critic, goal encoding and action scaling.
//! - [`smoother`]: saturation, sign-aware acceleration limits, dead-zone, command timeout.
//! - [`kinematics`]: velocity commands and skid-steer wheel speeds.
//! - [`motion`]: VLA actions as subgoals and closed-loop rotations.
//! - [`recorder`]: the driven path, for retracing.
//! - [`rollback`]: the Navigating → Recovering → Aligning → Restoring state machine.
//!
//! Support: [`geometry`] (planar poses on nalgebra), [`init`] (seeded weights), [`config`]
//! (the validation error every config returns).
pub mod config;
pub mod costmap;
pub mod geometry;
pub mod init;
pub mod kinematics;
pub mod motion;
pub mod policy;
pub mod recorder;
pub mod rollback;
pub mod smoother;

pub use config::ConfigError;
pub use costmap::{Costmap, CostmapConfig};
pub use kinematics::Twist;
pub use motion::{MotionCommand, MotionConfig};
pub use policy::{Actor, Critic, Policy, PolicyConfig, PolicyError};
pub use recorder::{RecorderConfig, TrajectoryRecorder};
pub use rollback::{Rollback, RollbackConfig, RollbackPath, RollbackPhase};
pub use smoother::{LimitMode, Smoother, SmootherConfig};
