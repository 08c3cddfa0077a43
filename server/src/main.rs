//! `navheads`: the navheads command-line tool (serve, probe, make-tiny, study).

use clap::{Parser, Subcommand};

mod device_args;
#[cfg(test)]
mod docs_tables;
#[cfg(feature = "study")]
mod export_mcap;
mod make_tiny;
mod probe;
mod serve_cmd;
#[cfg(feature = "study")]
mod study;

#[derive(Parser)]
#[command(
    name = "navheads",
    version,
    about = "VLA navigation with attention-based anomaly detection"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the HTTP action API: VLA steps with anomaly detection, checkpoints and rollback.
    Serve(serve_cmd::ServeArgs),
    /// Run one full VLA step on given frames and print the answer, spans, taps and timings.
    Probe(probe::ProbeArgs),
    /// Write a tiny NaVILA checkpoint (real VILA layout, deterministic weights) for tests and demos.
    MakeTiny(make_tiny::MakeTinyArgs),
    /// Offline study on episode logs: label phases, rank heads (I_diag, Cohen's d), sweep
    /// (K, W, P, τ), compare with baselines and draw a report; the sweep's best_config.json is a
    /// detector config for `serve`.
    #[cfg(feature = "study")]
    Study {
        #[command(subcommand)]
        command: study::StudyCommand,
    },
}

/// `navheads_model::allocator`: freed model buffers stay mapped for the next step.
#[global_allocator]
static GLOBAL: navheads_model::allocator::Allocator = navheads_model::allocator::Allocator;

fn main() -> anyhow::Result<()> {
    navheads_model::allocator::keep_freed_pages();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => serve_cmd::run(args),
        Command::Probe(args) => probe::run(args),
        Command::MakeTiny(args) => make_tiny::run(args),
        #[cfg(feature = "study")]
        Command::Study { command } => study::run(command),
    }
}
