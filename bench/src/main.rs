//! `navheads-bench`: benchmarks that measure and print tables (`--json` for machines). They never
//! assert a time; the numbers in README.md come from these commands.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod batch;
mod events;
mod frames;
mod model;
mod overhead;
mod policy;
mod server;
mod stats;
mod step;
mod sweep;
mod tap8b;

#[derive(Parser)]
#[command(
    name = "navheads-bench",
    version,
    about = "navheads benchmarks (tables on stdout, --json for machines)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// One full VLA step with taps + detector against the same step without (interleaved A/B).
    Overhead(overhead::OverheadArgs),
    /// One whole VLA step on 8 frames, by stage (vision, prefill, decode); constrained decoding times
    /// jump-forward against token by token.
    Step(step::StepArgs),
    /// N robots' steps through the model at once (one batched forward) against one after another.
    Batch(batch::BatchArgs),
    /// The isolated cost of tapping three heads and running the detector at NaVILA-8B shapes.
    #[command(name = "tap-8b")]
    Tap8b(tap8b::Tap8bArgs),
    /// Policy forward (batch 1 and 64), costmap update from a 57,632-point scan, smoother step.
    Policy(policy::PolicyArgs),
    /// The full 9,000-configuration (K, W, P, τ) sweep over generated episodes.
    Sweep(sweep::SweepArgs),
    /// N concurrent simulated robots against the HTTP API: throughput, p50/p99 latency, errors;
    /// sweeps robot counts, batching off vs on and models.
    Server(server::ServerArgs),
}

/// Timings are taken with the allocator `navheads serve` ships with.
#[global_allocator]
static GLOBAL: navheads_model::allocator::Allocator = navheads_model::allocator::Allocator;

fn main() -> Result<()> {
    navheads_model::allocator::keep_freed_pages();
    match Cli::parse().command {
        Command::Overhead(args) => overhead::run(args),
        Command::Step(args) => step::run(args),
        Command::Batch(args) => batch::run(args),
        Command::Tap8b(args) => tap8b::run(args),
        Command::Policy(args) => policy::run(args),
        Command::Sweep(args) => sweep::run(args),
        Command::Server(args) => server::run(args),
    }
}
