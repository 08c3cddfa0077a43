//! `navheads`: the navheads command-line tool (serve, probe, make-tiny, study).

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "navheads", version, about = "VLA navigation with attention-based anomaly detection")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {}
}
