//! `navheads-robot`: the robot-side tool. `drive --ros2` runs an episode on a robot over ROS 2,
//! `node --ros2` is the robot as a ROS 2 node taking instructions as an action;
//! debug commands replay logs through the costmap and the policy, so both can be checked from
//! outside.

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "navheads-robot",
    version,
    about = "Robot side of navheads: costmap, RL policy, smoother, rollback"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    CostmapReplay(cli::costmap_replay::Args),
    PolicyEval(cli::policy_eval::Args),
    #[cfg(feature = "ros2")]
    Drive(cli::drive::Args),
    #[cfg(feature = "ros2")]
    Node(cli::node::Args),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::CostmapReplay(args) => cli::costmap_replay::run(&args),
        Command::PolicyEval(args) => cli::policy_eval::run(&args),
        #[cfg(feature = "ros2")]
        Command::Drive(args) => cli::drive::run(&args),
        #[cfg(feature = "ros2")]
        Command::Node(args) => cli::node::run(&args),
    }
}
