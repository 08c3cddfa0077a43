//! `batch`: N robots' steps at once through the model, batched (`Navila::encode_frames` over the N
//! new frames, then one `Navila::step_batch`) against the same N steps one after another
//! (`encode_frame` + `step` each), in alternating order on the same inputs. Each robot has its own
//! instruction (R2R lengths differ) and an 8-frame history, three tapped heads, constrained
//! decoding: what the server's worker does with a full queue.

use std::time::Instant;

use anyhow::{Result, bail};
use clap::Args;
use image::RgbImage;
use navheads_model::{Decoding, FrameFeatures, StepOptions, StepRequest};
use serde::Serialize;

use crate::frames::{INSTRUCTION, frame};
use crate::model::{ModelArgs, default_heads};
use crate::stats::{Summary, percentile, table};

/// Instructions of different lengths, as a fleet's robots would carry.
const INSTRUCTIONS: [&str; 4] = [
    INSTRUCTION,
    "Go forward and stop at the door.",
    "Turn left, walk past the kitchen counter and the fridge, then go through the doorway on the right and stop in front of the sofa.",
    "Exit the bedroom, walk down the hallway to the end and wait by the window.",
];

/// Frames in each robot's history (NaVILA's eight, the current one last).
const HISTORY: usize = 8;

#[derive(Args)]
pub struct BatchArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Robot counts to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    robots: Vec<usize>,
    /// Measured rounds per robot count after one warm-up round; each round runs both ways.
    #[arg(long, default_value_t = 3)]
    runs: usize,
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Row {
    robots: usize,
    /// Wall time of the whole batch (every robot's step answered), ms.
    batched_ms: Summary,
    /// p95 of the batched wall time over the rounds: each robot's step latency at this load.
    batched_p95_ms: f64,
    /// The same steps one after another, ms.
    sequential_ms: Summary,
    /// Steps per second, batched and sequential (median rounds).
    batched_steps_per_s: f64,
    sequential_steps_per_s: f64,
    /// Sequential over batched wall time (median rounds).
    speedup: f64,
    /// Whether batched and sequential gave every robot the same answer.
    same_answers: bool,
}

#[derive(Serialize)]
struct Report {
    model: serde_json::Value,
    history_frames: usize,
    heads: Vec<(usize, usize)>,
    rows: Vec<Row>,
}

pub fn run(args: BatchArgs) -> Result<()> {
    if args.runs == 0 || args.robots.contains(&0) {
        bail!("--runs and every --robots count must be at least 1");
    }
    let model = args.model.load()?;
    let options = StepOptions {
        taps: default_heads(&model),
        decoding: Decoding::Constrained,
        ..StepOptions::default()
    };
    let max = args.robots.iter().copied().max().unwrap_or(1);
    // Each robot's 7 past frames (encoded once, as the server's cache holds them) and its new one.
    let past: Vec<FrameFeatures> =
        model.encode_frames(&(0..HISTORY + max).map(frame).collect::<Vec<RgbImage>>())?;
    let new_frames: Vec<RgbImage> = (0..max).map(|r| frame(1000 + r)).collect();

    let mut rows = Vec::new();
    for &robots in &args.robots {
        let histories = |current: &[FrameFeatures]| -> Vec<Vec<FrameFeatures>> {
            (0..robots)
                .map(|r| {
                    let mut h = past[r..r + HISTORY - 1].to_vec();
                    h.push(current[r].clone());
                    h
                })
                .collect()
        };
        let mut batched = Vec::new();
        let mut sequential = Vec::new();
        let mut same = true;
        for round in 0..=args.runs {
            // Alternate which way goes first, so drift in the machine's speed hits both alike.
            let mut texts = [Vec::new(), Vec::new()];
            for way in [round % 2, 1 - round % 2] {
                let started = Instant::now();
                let outs = if way == 0 {
                    let current = model.encode_frames(&new_frames[..robots])?;
                    let histories = histories(&current);
                    let requests: Vec<StepRequest> = (0..robots)
                        .map(|r| StepRequest {
                            instruction: INSTRUCTIONS[r % INSTRUCTIONS.len()],
                            history: &histories[r],
                            options: &options,
                        })
                        .collect();
                    model
                        .step_batch(&requests)
                        .into_iter()
                        .collect::<navheads_model::Result<Vec<_>>>()?
                } else {
                    let current = new_frames[..robots]
                        .iter()
                        .map(|image| model.encode_frame(image))
                        .collect::<navheads_model::Result<Vec<_>>>()?;
                    let histories = histories(&current);
                    (0..robots)
                        .map(|r| {
                            model.step(
                                INSTRUCTIONS[r % INSTRUCTIONS.len()],
                                &histories[r],
                                &options,
                            )
                        })
                        .collect::<navheads_model::Result<Vec<_>>>()?
                };
                let ms = started.elapsed().as_secs_f64() * 1e3;
                texts[way] = outs.into_iter().map(|o| o.text).collect();
                if round > 0 {
                    if way == 0 {
                        batched.push(ms);
                    } else {
                        sequential.push(ms);
                    }
                }
            }
            same &= texts[0] == texts[1];
        }
        let (b, s) = (Summary::of(&batched, "ms"), Summary::of(&sequential, "ms"));
        let mut sorted = batched.clone();
        sorted.sort_by(f64::total_cmp);
        rows.push(Row {
            robots,
            batched_p95_ms: percentile(&sorted, 95.0),
            batched_steps_per_s: robots as f64 / (b.median / 1e3),
            sequential_steps_per_s: robots as f64 / (s.median / 1e3),
            speedup: s.median / b.median,
            batched_ms: b,
            sequential_ms: s,
            same_answers: same,
        });
        if !args.json {
            eprintln!("{robots} robots measured");
        }
    }

    let report = Report {
        model: serde_json::to_value(model.summary())?,
        history_frames: HISTORY,
        heads: options.taps.clone(),
        rows,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "batch: {} ({} frames a step, heads {:?}, constrained decoding), median of {} rounds\n",
        report.model["name"].as_str().unwrap_or("model"),
        HISTORY,
        report.heads,
        args.runs
    );
    let body: Vec<Vec<String>> = report
        .rows
        .iter()
        .map(|r| {
            vec![
                r.robots.to_string(),
                format!("{:.1}", r.sequential_ms.median),
                format!("{:.1}", r.batched_ms.median),
                format!("{:.1}", r.batched_p95_ms),
                format!("{:.2}", r.sequential_steps_per_s),
                format!("{:.2}", r.batched_steps_per_s),
                format!("{:.2}×", r.speedup),
                if r.same_answers { "yes" } else { "NO" }.to_string(),
            ]
        })
        .collect();
    println!(
        "{}",
        table(
            &[
                "robots",
                "one by one ms",
                "batched ms",
                "batched p95 ms",
                "one by one steps/s",
                "batched steps/s",
                "speedup",
                "same answers",
            ],
            &body
        )
    );
    Ok(())
}
