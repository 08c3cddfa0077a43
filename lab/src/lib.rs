//! navheads-lab: everything that makes and measures the robot's policy, off the robot.
//!
//! - [`train`]: PPO (skrl's algorithm, the paper's Table 7), behaviour cloning / DAgger from an A*
//!   expert, checkpoints and the learning-curve log, on `navheads-sim`.
//! - [`planners`]: APF, DWA, MPPI and TEB on the same costmap and goal as the policy.
//! - [`eval`]: the Table 9 protocol for the policy and every planner.
//! - [`vla`]: instruction-following data for a NaVILA-architecture model: landmark routes and
//!   their instructions, the A* expert in NaVILA's action vocabulary, recovery data, splits and
//!   injected deviations; a small model of NaVILA's architecture trained on them with candle's
//!   autograd and written in VILA's checkpoint layout; its closed-loop evaluation.
//!
//! The binary `navheads-lab` runs `train`, `eval` and the end-to-end `demo` (server, simulator and
//! robot runtime in one process).

pub mod eval;
pub mod planners;
pub mod train;
pub mod vla;
