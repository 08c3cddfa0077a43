//! `navheads make-tiny`: write a complete tiny NaVILA checkpoint with deterministic weights.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use navheads_model::{TinyPreset, TinySpec, TinyTokenizer, make_tiny};

#[derive(Args)]
pub struct MakeTinyArgs {
    /// Directory to write (created if missing): config.json, llm/, vision_tower/, mm_projector/.
    #[arg(long)]
    out: PathBuf,
    /// Seed of the weight generator; the same seed always gives the same checkpoint.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A Llama-3 tokenizer.json to ship (with `[PAD]` appended, as NaVILA's training adds it).
    /// Default: a 262-token byte-level tokenizer generated offline.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// `tiny`: milliseconds per step. `small`: the real frame/prompt shapes at ~100M parameters
    /// (use it with --tokenizer for the real vocabulary). `navila-8b`: NaVILA-8B's exact shapes in
    /// bf16, the LLM in four shards like the release (needs --tokenizer; 17 GB on disk, written
    /// tensor by tensor in a few GB of memory).
    #[arg(long, value_enum, default_value_t = PresetArg::Tiny)]
    preset: PresetArg,
}

#[derive(Clone, Copy, ValueEnum)]
enum PresetArg {
    Tiny,
    Small,
    #[value(name = "navila-8b")]
    Navila8b,
}

pub fn run(args: MakeTinyArgs) -> Result<()> {
    let spec = TinySpec {
        seed: args.seed,
        preset: match args.preset {
            PresetArg::Tiny => TinyPreset::Tiny,
            PresetArg::Small => TinyPreset::Small,
            PresetArg::Navila8b => TinyPreset::Navila8b,
        },
        tokenizer: match args.tokenizer {
            Some(path) => TinyTokenizer::Llama3(path),
            None => TinyTokenizer::Generated,
        },
    };
    make_tiny(&args.out, &spec).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {}", args.out.display());
    Ok(())
}
