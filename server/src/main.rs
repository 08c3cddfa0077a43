//! `navheads`: the navheads command-line tool (serve, probe, make-tiny, study).

use clap::{Parser, Subcommand};

mod heads_arg;
mod make_tiny;
mod probe;

#[derive(Parser)]
#[command(name = "navheads", version, about = "VLA navigation with attention-based anomaly detection")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one full VLA step on given frames and print the answer, spans, taps and timings.
    Probe(probe::ProbeArgs),
    /// Write a tiny NaVILA checkpoint (real VILA layout, deterministic weights) for tests and demos.
    MakeTiny(make_tiny::MakeTinyArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Probe(args) => probe::run(args),
        Command::MakeTiny(args) => make_tiny::run(args),
    }
}
