//! Training the policy on the simulator (whose reward and curriculum are `navheads_sim`'s): GAE and
//! PPO (skrl's algorithm, Table 7), behaviour cloning / DAgger from an A* expert, checkpoints and
//! the learning-curve log.

pub mod dataset;
pub mod expert;
pub mod log;
pub mod ppo;
pub mod trainer;

pub use trainer::{TrainConfig, TrainError, TrainState, Trainer};
