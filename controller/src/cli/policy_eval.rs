//! `policy-eval`: run the actor on given inputs.

use std::path::PathBuf;

use navheads_controller::costmap::{CELLS, GRID};
use navheads_controller::policy::{ACTION_DIM, CpuActor, NetworkWeights};
use navheads_controller::tensors::{TensorFile, write_f32};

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
    let weights = NetworkWeights::load(&args.weights, &args.prefix, ACTION_DIM)?;
    let mut actor = CpuActor::new(&weights)?;
    let inputs = TensorFile::open(&args.inputs)?;
    let (shape, costmap) = inputs.f32("costmap", &[None, Some(1), Some(GRID), Some(GRID)])?;
    let batch = shape[0];
    let (_, goal) = inputs.f32("goal", &[Some(batch), Some(2)])?;
    let mut action = Vec::with_capacity(batch * ACTION_DIM);
    for (map, goal) in costmap.chunks_exact(CELLS).zip(goal.chunks_exact(2)) {
        action.extend(actor.forward(map, [goal[0], goal[1]])?);
    }
    write_f32(&args.out, &[("action", vec![batch, ACTION_DIM], &action)])?;
    eprintln!("{batch} actions → {}", args.out.display());
    Ok(())
}
