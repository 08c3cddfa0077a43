//! navheads-lab: everything that makes and measures the robot's policy, off the robot.
//!
//! - [`train`]: PPO (skrl's algorithm, the paper's Table 7), behaviour cloning / DAgger from an A*
//!   expert, checkpoints and the learning-curve log, on `navheads-sim`.
//! - [`planners`]: APF, DWA, MPPI and TEB on the same costmap and goal as the policy.
//! - [`eval`]: the Table 9 protocol for the policy and every planner.
//! - [`vla`]: a small NaVILA-architecture model trained with candle's autograd, written in VILA's
//!   checkpoint layout.
//!
//! The binary `navheads-lab` runs `train`, `train-vla`, `eval` and the end-to-end `demo` (server, simulator and
//! robot runtime in one process).

pub mod eval;
pub mod planners;
pub mod train;
pub mod vla;
