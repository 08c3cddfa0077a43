//! navheads-controller: the robot runtime, everything that runs on the robot between two VLA answers.
//! Its dependency tree holds no model, server or plotting code (`docs/architecture.md`); the
//! simulator is `navheads-sim`, training, planners and evaluation are `navheads-lab`.
//!
//! Perception and control, one concept per module:
//! - [`costmap`]: the ego-centric 128×128 LiDAR map with ego-motion warp, decay and inflation.
//! - [`policy`]: the CNN+MLP actor and critic, goal encoding and action scaling.
//! - [`smoother`]: saturation, sign-aware acceleration limits, dead-zone, command timeout.
//! - [`kinematics`]: velocity commands and skid-steer wheel speeds.
//! - [`motion`]: VLA actions as subgoals and closed-loop rotations.
//! - [`recorder`]: the driven path, for retracing.
//! - [`rollback`]: the Navigating → Recovering → Aligning → Restoring state machine.
//! - [`robot`]: the `Robot` trait a simulator or a real driver implements.
//! - [`pilot`]: one control tick: sense, decide, smooth, apply.
//!
//! Talking to the planner:
//! - [`client`]: the blocking HTTP client on `navheads_api` types.
//! - [`watchdog`]: the worker-thread link with timeouts, backoff and stale-answer rejection.
//! - [`heartbeat`]: the server's `/healthz` pulse on its own thread.
//! - [`navigator`]: one episode's tick, tying planner answers, motion and rollback together; the
//!   one place a navigator is built.
//! - [`recording`]: the episode as an MCAP file (`--record`), from a wrapper around the robot.
//!
//! One episode, start to end, for every robot:
//! - [`runner`]: wait for the server, open the episode, the tick loop with its holds, finish,
//!   the last zeros; `drive --ros2`, the demo and the end-to-end tests call it.
//! - [`station`]: what a robot's surroundings add to the loop (stale inputs, the wait for the
//!   next tick, status and costmap output); [`station::Simulated`] for a simulator.
//!
//! On a real robot: `ros2` (feature `ros2`, on by default), the `Robot` trait over ROS 2 topics
//! as a station of the episode loop, which is `navheads-robot drive --ros2`.
//!
//! Support: [`clock`] (the injectable time of timeouts), [`geometry`] (planar poses on nalgebra), [`init`] (seeded weights), [`tensors`]
//! (safetensors files without an ML framework), [`config`]
//! (the validation error every config returns).
pub mod client;
pub mod clock;
pub mod config;
pub mod costmap;
pub mod geometry;
pub mod heartbeat;
pub mod init;
pub mod kinematics;
pub mod motion;
pub mod navigator;
pub mod pilot;
pub mod policy;
pub mod recorder;
pub mod recording;
pub mod robot;
pub mod rollback;
#[cfg(feature = "ros2")]
pub mod ros2;
pub mod runner;
pub mod smoother;
pub mod station;
pub mod tensors;
pub mod watchdog;

pub use client::{ClientConfig, PlannerClient};
pub use config::ConfigError;
pub use costmap::{Costmap, CostmapConfig};
pub use kinematics::Twist;
pub use motion::{MotionCommand, MotionConfig};
pub use navigator::{Navigator, NavigatorConfig, TickOutcome};
pub use pilot::{Pilot, PilotConfig};
#[cfg(feature = "candle")]
pub use policy::{Actor, Critic};
pub use policy::{CpuActor, NetworkWeights, PURSUIT_GAIN, Policy, PolicyConfig, PolicyError};
pub use recorder::{RecorderConfig, TrajectoryRecorder};
pub use robot::{CameraFrame, Robot};
pub use rollback::{Rollback, RollbackConfig, RollbackPath, RollbackPhase};
pub use runner::{End, Runner};
pub use smoother::{LimitMode, Smoother, SmootherConfig};
pub use station::{IdlePace, Simulated, Station};
pub use watchdog::{PlannerLink, WatchdogConfig};
