//! `navheads-bench`: benchmarks that measure and print tables (`--json` for machines). They never
//! assert a time; the numbers in README.md come from these commands.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod frames;
mod overhead;
mod stats;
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
    /// The isolated cost of tapping three heads and running the detector at NaVILA-8B shapes.
    #[command(name = "tap-8b")]
    Tap8b(tap8b::Tap8bArgs),
}

/// `L:H,L:H` → (layer, head) pairs.
fn parse_heads(text: &str) -> Result<Vec<(usize, usize)>> {
    text.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|pair| {
            let (l, h) = pair
                .trim()
                .split_once(':')
                .ok_or_else(|| anyhow::anyhow!("`{pair}` is not LAYER:HEAD"))?;
            Ok((l.trim().parse()?, h.trim().parse()?))
        })
        .collect()
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Overhead(args) => overhead::run(args),
        Command::Tap8b(args) => tap8b::run(args),
    }
}
