//! `navheads-lab`: train the policy, evaluate it against the classical planners (Table 9), and run
//! the whole system end to end in the simulator.

mod cli;
#[cfg(test)]
mod docs_tables;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "navheads-lab",
    version,
    about = "The navheads lab: policy training, the Table 9 evaluation and the end-to-end demo"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    Eval(cli::eval::Args),
    Train(cli::train::Args),
    /// Train the small NaVILA-architecture VLA and write it in VILA's checkpoint layout.
    TrainVla(cli::train_vla::Args),
    Demo(cli::demo::Args),
    VlaData(cli::vla_data::Args),
    VlaEval(cli::vla_eval::Args),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Eval(args) => cli::eval::run(&args),
        Command::Train(args) => cli::train::run(&args),
        Command::TrainVla(args) => cli::train_vla::run(&args),
        Command::Demo(args) => cli::demo::run(&args),
        Command::VlaData(args) => cli::vla_data::run(&args),
        Command::VlaEval(args) => cli::vla_eval::run(&args),
    }
}
