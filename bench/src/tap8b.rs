//! `tap-8b`: the cost of tapping three heads and running the detector at NaVILA-8B shapes, isolated
//! from the rest of the forward pass (32 query heads, 8 KV heads, head_dim 128, 8 frames × 196 image
//! tokens inside the real prompt, ~40 instruction tokens).
//!
//! Two ways to get a tapped head's matrix are timed: reading it from the probabilities the eager
//! attention computes anyway (what navheads does), and recomputing the instruction rows from Q and K
//! (what a fused-attention path, which never materialises probabilities, would have to do).

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use clap::Args;
use navheads_heads::{Detector, DetectorConfig, FrameInstructionMatrix, Pose};
use navheads_model::TapPlan;
use serde::Serialize;

use crate::stats::{Summary, table};

const HEADS: usize = 32;
const KV_HEADS: usize = 8;
const HEAD_DIM: usize = 128;
const FRAMES: usize = 8;
const TOKENS_PER_FRAME: usize = 196;
/// The paper's measured NaVILA-8B step (Table 4): 583.5 ms.
const PAPER_STEP_MS: f64 = 583.5;

#[derive(Args)]
pub struct Tap8bArgs {
    /// Repetitions of each measured stage.
    #[arg(long, default_value_t = 200)]
    runs: usize,
    /// Instruction tokens (queries).
    #[arg(long, default_value_t = 40)]
    instruction_tokens: usize,
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Stage {
    stage: &'static str,
    median_us: f64,
    p90_us: f64,
}

/// Frames at NaVILA's positions (single-BOS Llama-3 layout: 65 text tokens, then frames back to back
/// except one gap of 27 text tokens before the current one), then the instruction near the end.
fn layout(n: usize) -> (Vec<std::ops::Range<usize>>, std::ops::Range<usize>, usize) {
    let mut spans = Vec::new();
    let mut at = 65;
    for k in 0..FRAMES {
        if k == FRAMES - 1 {
            at += 27;
        }
        spans.push(at..at + TOKENS_PER_FRAME);
        at += TOKENS_PER_FRAME;
    }
    let instruction = at + 13..at + 13 + n;
    (spans, instruction.clone(), instruction.end + 50)
}

fn time_us(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<Summary> {
    f()?;
    let mut samples = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        samples.push(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok(Summary::of(&samples, "µs"))
}

pub fn run(args: Tap8bArgs) -> Result<()> {
    let dev = Device::Cpu;
    let (spans, query, keys) = layout(args.instruction_tokens);
    let taps = [(0usize, 3usize), (0, 12), (0, 21)];
    // The instruction rows of one layer's probabilities, as the eager attention leaves them (values
    // do not matter for the cost).
    let probs = Tensor::full(
        1.0 / query.end as f32,
        (1, HEADS, query.len(), query.end),
        &dev,
    )?;
    let mut plan = TapPlan::new(&taps, (1, HEADS), query.clone(), &spans, keys, &dev)?;
    let build = time_us(args.runs, || {
        plan = TapPlan::new(&taps, (1, HEADS), query.clone(), &spans, keys, &dev)?;
        Ok(())
    })?;
    let mut reduced = Vec::new();
    let reduce = time_us(args.runs, || {
        reduced = plan
            .reduce_layer(0, &probs, 0..query.len())?
            .into_iter()
            .map(|(_, t)| t)
            .collect();
        Ok(())
    })?;
    let mut attention = plan.collect(reduced.clone())?;
    let collect = time_us(args.runs, || {
        attention = plan.collect(reduced.clone())?;
        Ok(())
    })?;
    let cfg = DetectorConfig {
        heads: taps.to_vec(),
        ..DetectorConfig::default()
    };
    let mut detector: Detector = Detector::new(cfg)?;
    let mut step = 0;
    let detect = time_us(args.runs, || {
        let matrices = (0..taps.len())
            .map(|h| {
                FrameInstructionMatrix::new(
                    attention.frames,
                    attention.tokens,
                    attention.head(h).to_vec(),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        step += 1;
        detector.update(step, Pose::default(), &matrices, ())?;
        Ok(())
    })?;

    // Recomputing the three heads' instruction rows from Q and K (scale, causal mask, softmax, pool).
    let n = query.len();
    let q = Tensor::randn(0f32, 1.0, (taps.len(), n, HEAD_DIM), &dev)?;
    let k = Tensor::randn(0f32, 1.0, (KV_HEADS, keys, HEAD_DIM), &dev)?;
    let kv_of = |h: usize| h / (HEADS / KV_HEADS);
    let mask: Vec<f32> = (0..n)
        .flat_map(|i| {
            (0..keys).map(move |j| {
                if j > query.start + i {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
        })
        .collect();
    let mask = Tensor::from_vec(mask, (n, keys), &dev)?;
    let mut pool = vec![0f32; keys * FRAMES];
    for (f, s) in spans.iter().enumerate() {
        for key in s.clone() {
            pool[key * FRAMES + f] = 1.0 / s.len() as f32;
        }
    }
    let pool = Tensor::from_vec(pool, (keys, FRAMES), &dev)?;
    let recompute = time_us(args.runs, || {
        for (i, &(_, h)) in taps.iter().enumerate() {
            let kh = k.get(kv_of(h))?;
            let scores =
                (q.get(i)?.matmul(&kh.t()?)? / (HEAD_DIM as f64).sqrt())?.broadcast_add(&mask)?;
            let p = candle_nn::ops::softmax_last_dim(&scores)?;
            let _ = p
                .matmul(&pool)?
                .t()?
                .to_dtype(DType::F32)?
                .to_vec2::<f32>()?;
        }
        Ok(())
    })?;

    let stages = [
        ("tap plan (pooling matrix)", build),
        ("reduce 3 heads from probabilities", reduce),
        ("gather to host", collect),
        ("detector update (3 heads)", detect),
        ("alternative: recompute 3 heads from Q, K", recompute),
    ];
    let ours = build.median + reduce.median + collect.median + detect.median;
    if args.json {
        let rows: Vec<Stage> = stages
            .iter()
            .map(|(stage, s)| Stage {
                stage,
                median_us: s.median,
                p90_us: s.p90,
            })
            .collect();
        let doc = serde_json::json!({
            "shapes": {"heads": HEADS, "kv_heads": KV_HEADS, "head_dim": HEAD_DIM, "keys": keys,
                        "instruction_tokens": n, "frames": FRAMES},
            "stages": rows,
            "total_us": ours,
            "percent_of_paper_step": 100.0 * ours / 1e3 / PAPER_STEP_MS,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "NaVILA-8B shapes: {HEADS} heads ({KV_HEADS} KV), head_dim {HEAD_DIM}, {keys} keys, {n} instruction tokens, {FRAMES} frames\n"
    );
    let rows: Vec<Vec<String>> = stages
        .iter()
        .map(|(name, s)| {
            vec![
                name.to_string(),
                format!("{:.1}", s.median),
                format!("{:.1}", s.p90),
            ]
        })
        .collect();
    print!("{}", table(&["stage", "median µs", "p90 µs"], &rows));
    println!(
        "\ntaps + detector: {ours:.1} µs per step = {:.4} % of the paper's {PAPER_STEP_MS} ms step",
        100.0 * ours / 1e3 / PAPER_STEP_MS
    );
    Ok(())
}
