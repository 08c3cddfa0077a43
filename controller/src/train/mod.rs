//! Training the policy on the simulator: the reward and curriculum of the paper code, GAE and
//! PPO (skrl's algorithm, Table 7), behaviour cloning / DAgger from an A* expert, checkpoints and
//! the learning-curve log.

pub mod curriculum;
pub mod dataset;
pub mod expert;
pub mod log;
pub mod ppo;
pub mod reward;
pub mod trainer;

pub use trainer::{TrainConfig, TrainError, TrainState, Trainer};
