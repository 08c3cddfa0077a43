//! The subcommands of `navheads-lab`.

pub mod demo;
pub mod eval;
pub mod train;
pub mod train_vla;
pub mod vla_data;
pub mod vla_eval;
pub mod vla_task;
