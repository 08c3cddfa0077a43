//! `policy-eval`: run the actor on given inputs.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use navheads_controller::Actor;
use navheads_controller::costmap::GRID;

use super::{load_tensors, take};

/// Evaluate the actor (tanh mean actions) on a batch of observations.
///
/// Weights: safetensors with the paper code's names (`net_cnn.0.weight`, …, `net_fusion.4.bias`),
/// optionally under a prefix. Inputs: `costmap` [B, 1, 128, 128] in policy orientation, values in
/// [0, 1], and `goal` [B, 2], already encoded (robot-frame metres ÷ 20, clamped). Output:
/// `action` [B, 2], a₀ (→ v) and a₁ (→ ω), each in [−1, 1].
#[derive(clap::Args)]
pub struct Args {
    /// Actor weights (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// Name prefix of the actor's tensors in the weights file (e.g. `policy`); none by default.
    #[arg(long, default_value = "")]
    prefix: String,
    /// Observations (safetensors with `costmap` and `goal`).
    #[arg(long)]
    inputs: PathBuf,
    /// Output file (safetensors with `action`), overwritten.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let actor = Actor::load(&args.weights, &args.prefix, &device)?;
    let inputs = load_tensors(&args.inputs)?;
    let costmap = take(
        &inputs,
        &args.inputs,
        "costmap",
        &[None, Some(1), Some(GRID), Some(GRID)],
    )?
    .to_dtype(DType::F32)?;
    let batch = costmap.dims()[0];
    let goal =
        take(&inputs, &args.inputs, "goal", &[Some(batch), Some(2)])?.to_dtype(DType::F32)?;
    let action = actor.forward(&costmap, &goal)?;
    let out: HashMap<String, Tensor> = [("action".to_string(), action)].into();
    candle_core::safetensors::save(&out, &args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("{batch} actions → {}", args.out.display());
    Ok(())
}
