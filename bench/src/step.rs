//! `step`: one whole VLA step on 8 frames, timed by stage: SigLIP + projector over the 8 frames (one
//! batch), the prefill with the tapped heads, and the decode. With constrained decoding each run
//! also decodes the same step token by token (one forward per answer token), so the jump-forward
//! decode and the walk it replaced are timed side by side on the same inputs.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use navheads_model::{Decoding, ImageLimits, StepOptions, StepOutput, decode_image};
use serde::Serialize;

use crate::frames::{INSTRUCTION, frame};
use crate::model::{ModelArgs, default_heads};
use crate::stats::{Summary, table};

#[derive(Args)]
pub struct StepArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// The 8 frames (oldest first). Default: 8 synthetic 512×512 frames.
    #[arg(long, num_args = 8)]
    images: Option<Vec<PathBuf>>,
    /// The instruction. Default: an R2R val_seen instruction.
    #[arg(long)]
    instruction: Option<String>,
    /// Heads to tap, LAYER:HEAD,… (default: three heads spread over the layers; `none`: no taps).
    #[arg(long)]
    heads: Option<String>,
    /// `constrained` (NaVILA's answers, jump-forward and token-by-token both timed) or `free`
    /// (greedy, `--max-new-tokens` unless a stop token comes first).
    #[arg(long, value_enum, default_value_t = Decoding::Constrained)]
    decoding: Decoding,
    /// Free decoding's budget.
    #[arg(long, default_value_t = 8)]
    max_new_tokens: usize,
    /// Measured runs after one warm-up run; the table shows the best and the median.
    #[arg(long, default_value_t = 3)]
    runs: usize,
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Stages {
    vision_ms: Summary,
    prefill_ms: Summary,
    decode_ms: Summary,
    step_ms: Summary,
    /// Constrained decoding: the same step's decode walked one token per forward.
    token_by_token_decode_ms: Option<Summary>,
}

#[derive(Serialize)]
struct Report {
    model: serde_json::Value,
    frames: usize,
    sequence_tokens: usize,
    heads: Vec<(usize, usize)>,
    decoding: &'static str,
    generated_tokens: usize,
    text: String,
    prompt_token_ids: Vec<i64>,
    stages: Stages,
    /// Best token-by-token decode over best jump-forward decode.
    decode_speedup: Option<f64>,
}

pub fn run(args: StepArgs) -> Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let model = args.model.load()?;
    let heads = match args.heads.as_deref() {
        Some("none") => Vec::new(),
        Some(text) => navheads_heads::config::parse_head_list(text)?,
        None => default_heads(&model),
    };
    let images = match &args.images {
        Some(paths) => paths
            .iter()
            .map(|p| {
                let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
                decode_image(&bytes, &ImageLimits::default())
                    .with_context(|| format!("decoding {}", p.display()))
            })
            .collect::<Result<Vec<_>>>()?,
        None => (0..8).map(frame).collect(),
    };
    let instruction = args.instruction.as_deref().unwrap_or(INSTRUCTION);
    let decoding = args.decoding;
    let options = |jump_forward| StepOptions {
        taps: heads.clone(),
        decoding,
        max_new_tokens: args.max_new_tokens,
        jump_forward,
        ..StepOptions::default()
    };
    let compare = decoding == Decoding::Constrained;
    let (mut vision, mut prefill, mut decode, mut step, mut token) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut last: Option<StepOutput> = None;
    for run in 0..=args.runs {
        let started = Instant::now();
        let frames = model.encode_frames(&images)?;
        let vision_ms = started.elapsed().as_secs_f64() * 1e3;
        // Alternate which walk goes first, so drift falls on both.
        let mut jump = None;
        for jump_forward in if run % 2 == 0 {
            [true, false]
        } else {
            [false, true]
        } {
            if !jump_forward && !compare {
                continue;
            }
            let out = model.step(instruction, &frames, &options(jump_forward))?;
            if jump_forward {
                jump = Some(out);
            } else if run > 0 {
                token.push(out.timing.decode_ms);
            }
        }
        let out = jump.expect("the jump-forward step always runs");
        if run > 0 {
            vision.push(vision_ms);
            prefill.push(out.timing.prefill_ms);
            decode.push(out.timing.decode_ms);
            step.push(vision_ms + out.timing.prefill_ms + out.timing.decode_ms);
        }
        eprint!("\r{run}/{} runs", args.runs);
        last = Some(out);
    }
    eprintln!();
    let out = last.expect("at least one run");
    let stages = Stages {
        vision_ms: Summary::of(&vision, "ms"),
        prefill_ms: Summary::of(&prefill, "ms"),
        decode_ms: Summary::of(&decode, "ms"),
        step_ms: Summary::of(&step, "ms"),
        token_by_token_decode_ms: compare.then(|| Summary::of(&token, "ms")),
    };
    let report = Report {
        model: serde_json::to_value(model.summary())?,
        frames: images.len(),
        sequence_tokens: out.sequence_len,
        heads,
        decoding: if compare { "constrained" } else { "free" },
        generated_tokens: out.generated_token_ids.len(),
        text: out.text.clone(),
        prompt_token_ids: out.prompt_token_ids.clone(),
        decode_speedup: stages
            .token_by_token_decode_ms
            .map(|t| t.min / stages.decode_ms.min),
        stages,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "model {} ({} parameters, {} {}), {} frames, {} tokens, taps {:?}, {} decoding: {} tokens {:?}\n",
        report.model["name"],
        report.model["parameters"],
        report.model["device"],
        report.model["dtype"],
        report.frames,
        report.sequence_tokens,
        report.heads,
        report.decoding,
        report.generated_tokens,
        report.text
    );
    let s = &report.stages;
    let mut rows = vec![
        ("vision (SigLIP + projector, 8 frames)", &s.vision_ms),
        ("prefill", &s.prefill_ms),
        ("decode", &s.decode_ms),
        ("step", &s.step_ms),
    ];
    if let Some(t) = &s.token_by_token_decode_ms {
        rows.push(("decode, token by token (the walk before)", t));
    }
    let rows: Vec<Vec<String>> = rows
        .into_iter()
        .map(|(name, s)| {
            vec![
                name.to_string(),
                format!("{:.1}", s.min),
                format!("{:.1}", s.median),
                s.runs.to_string(),
            ]
        })
        .collect();
    print!(
        "{}",
        table(&["stage", "best ms", "median ms", "runs"], &rows)
    );
    if let Some(x) = report.decode_speedup {
        println!("\njump-forward decode: {x:.2}× faster than token by token (best against best)");
    }
    Ok(())
}
