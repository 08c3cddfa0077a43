//! `train-vla`: train the small NaVILA-architecture model and write it in VILA's layout.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use navheads_lab::vla::train::{RunFiles, append_log, plot_curve, truncate_log, write_model};
use navheads_lab::vla::{
    EpisodeSource, ManifestSource, PositionInit, SampleSource, SideSource, SyntheticSource,
    VlaSize, VlaTokenizer, VlaTrainConfig, VlaTrainer,
};
use sha2::{Digest, Sha256};

/// Train the VLA. `--out` holds `state.safetensors` + `state.json` (the resumable checkpoint),
/// `log.csv`, `curve.png`, `model/` (the VILA-layout checkpoint in f16, for `navheads serve --model`) and
/// `train.json` (command, seed, sizes, data hash, metrics).
#[derive(clap::Args)]
pub struct Args {
    /// Training samples: the episodes `navheads-lab vla-data` writes (every step of every
    /// episode, frames rendered on demand), a JSONL manifest of PNG samples (`{"frames": [png or
    /// null ×8], "instruction", "answer"}` per line, paths relative to the file),
    /// `synthetic:N[:SEED]` (the current frame's colour decides the answer),
    /// `synthetic-side:N[:SEED]` (where the named colour is in the frame decides it) or
    /// `synthetic-side-single:N[:SEED]` (the same with the named block alone, the frame in all 8
    /// slots). A resumed run may change its data (a curriculum, DAgger rounds).
    #[arg(long)]
    data: String,
    /// Validation samples, as `--data`; default for synthetic data: 64 samples of the same task
    /// with seed SEED+1000.
    #[arg(long)]
    val: Option<String>,
    /// Run directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run saved in `--out` (its configuration; `--steps` may extend it).
    #[arg(long)]
    resume: bool,
    /// Optimiser steps in total. Default 1000.
    #[arg(long)]
    steps: Option<usize>,
    /// Samples per step. Default 8.
    #[arg(long)]
    batch: Option<usize>,
    /// Peak learning rate. Default 1e-3.
    #[arg(long)]
    lr: Option<f64>,
    /// Warmup steps. Default 100.
    #[arg(long)]
    warmup: Option<usize>,
    /// Seed of the weights and the sample order. Default 0.
    #[arg(long)]
    seed: Option<u64>,
    /// Model size: tiny (patch 8, 16 tokens per frame), tiny-p16 (4 tokens), tiny-p32 (1 token) or base. Default tiny.
    #[arg(long)]
    size: Option<String>,
    /// Validation every N steps. Default 200.
    #[arg(long)]
    val_every: Option<usize>,
    /// Checkpoint every N steps. Default 200.
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Pause at this step: save the checkpoint, `model/` and the curve, and exit. The schedule
    /// stays that of `--steps`, so a later `--resume` continues the same run (e.g. after
    /// collecting DAgger data with `vla-data --learner OUT/model`).
    #[arg(long, value_name = "STEP")]
    stop_at: Option<usize>,
    /// The tokenizer: `prompt` (byte-level BPE whose merges are learned from NaVILA's prompt and
    /// answers: a step's prompt text in about a quarter of the tokens) or `bytes` (a token per byte). Default
    /// prompt.
    #[arg(long, value_enum)]
    tokenizer: Option<VlaTokenizer>,
    /// How the vision tower's position embeddings start: `normal` (N(0, 0.02), as every other
    /// weight) or `sincos` (the patch grid's 2-D sine-cosine table). Default normal.
    #[arg(long, value_enum)]
    position_init: Option<PositionInit>,
}

/// The synthetic task a spec names (`synthetic`, `synthetic-side` or `synthetic-side-single`), if
/// it names one.
fn synthetic_kind(spec: &str) -> Option<&'static str> {
    ["synthetic-side-single", "synthetic-side", "synthetic"]
        .into_iter()
        .find(|kind| {
            spec.strip_prefix(kind)
                .is_some_and(|rest| rest.starts_with(':'))
        })
}

fn source(spec: &str, size: u32) -> Result<Box<dyn SampleSource>> {
    if let Some(kind) = synthetic_kind(spec) {
        let parsed = match kind {
            "synthetic-side" | "synthetic-side-single" => {
                SideSource::parse(spec, size).map(|s| Box::new(s) as Box<dyn SampleSource>)
            }
            _ => SyntheticSource::parse(spec, size).map(|s| Box::new(s) as Box<dyn SampleSource>),
        };
        return parsed.with_context(|| format!("`{spec}`: expected {kind}:N[:SEED]"));
    }
    let path = Path::new(spec);
    // Two manifests share the .jsonl extension: `vla-data`'s episodes (poses, a line per
    // episode) and PNG samples (a line per sample, with `frames`); the first line says which.
    let first = std::fs::read_to_string(path)
        .with_context(|| format!("reading {}", path.display()))?
        .lines()
        .find(|l| !l.trim().is_empty())
        .map(serde_json::from_str::<serde_json::Value>)
        .transpose()
        .with_context(|| format!("{}: the first line is not JSON", path.display()))?;
    match first {
        Some(v) if v.get("frames").is_some() => Ok(Box::new(ManifestSource::open(path)?)),
        Some(_) => Ok(Box::new(EpisodeSource::open(path)?)),
        None => bail!("{}: no samples", path.display()),
    }
}

/// SHA-256 of the data file (or of the synthetic spec).
fn data_hash(spec: &str) -> Result<String> {
    let bytes = if synthetic_kind(spec).is_some() {
        spec.as_bytes().to_vec()
    } else {
        std::fs::read(spec).with_context(|| format!("reading {spec}"))?
    };
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

pub fn run(args: &Args) -> Result<()> {
    let files = RunFiles {
        out: args.out.clone(),
    };
    let mut trainer = if args.resume {
        let t = VlaTrainer::resume(&args.out)?;
        if args.seed.is_some()
            || args.size.is_some()
            || args.batch.is_some()
            || args.lr.is_some()
            || args.tokenizer.is_some()
            || args.position_init.is_some()
        {
            bail!("--resume continues the saved run: only --steps may change");
        }
        t
    } else {
        let mut cfg = VlaTrainConfig::default();
        if let Some(s) = &args.size {
            cfg.size = VlaSize::named(s)
                .with_context(|| format!("--size {s}: tiny, tiny-p16, tiny-p32 or base"))?;
        }
        macro_rules! set {
            ($($field:ident),*) => { $(if let Some(v) = args.$field { cfg.$field = v; })* };
        }
        set!(
            batch,
            lr,
            warmup,
            seed,
            val_every,
            checkpoint_every,
            tokenizer,
            position_init
        );
        if args.out.join("state.json").exists() {
            bail!(
                "{} already holds a run: --resume it or choose another --out",
                args.out.display()
            );
        }
        std::fs::create_dir_all(&args.out)?;
        VlaTrainer::new(cfg)?
    };
    if let Some(steps) = args.steps {
        trainer.cfg.steps = steps;
    }
    let cfg = trainer.cfg.clone();
    let size = cfg.size.image_size as u32;
    let train = source(&args.data, size)?;
    let val_spec = match (&args.val, synthetic_kind(&args.data)) {
        (Some(v), _) => v.clone(),
        (None, Some(kind)) => format!("{kind}:64:{}", cfg.seed + 1000),
        (None, None) => bail!("--val is needed with a data file (a held-out split)"),
    };
    let val = source(&val_spec, size)?;
    truncate_log(&files.log(), trainer.step())?;
    println!(
        "VLA {} parameters ({:?}); {} training samples, {} validation; step {} of {}",
        trainer.net.parameter_count(),
        cfg.size,
        train.len(),
        val.len(),
        trainer.step(),
        cfg.steps
    );
    let end = args.stop_at.unwrap_or(cfg.steps);
    if end < trainer.step() || end > cfg.steps || (args.stop_at.is_some() && end == trainer.step())
    {
        bail!(
            "--stop-at {end} must lie after the run's step {} and at most --steps {}",
            trainer.step(),
            cfg.steps
        );
    }
    let bar = ProgressBar::new(cfg.steps as u64);
    bar.set_style(
        ProgressStyle::with_template("[{bar:30}] {pos}/{len} steps {elapsed}<{eta} {msg}")?
            .progress_chars("=> "),
    );
    bar.set_position(trainer.step() as u64);
    let started = Instant::now();
    let mut last_val = None;
    let mut ema: Option<f32> = None;
    let mut trained_seconds = 0f64;
    let first_step = trainer.step();
    while trainer.step() < end {
        let r = trainer.train_step(train.as_ref())?;
        trained_seconds += r.seconds;
        let step = trainer.step();
        ema = Some(ema.map_or(r.loss, |e| 0.95 * e + 0.05 * r.loss));
        let sps = cfg.batch as f64 / r.seconds;
        let mut val_cols = ",".to_string();
        if step % cfg.val_every == 0 || step == end {
            let v = trainer.validate(val.as_ref())?;
            val_cols = format!("{:.5},{:.4}", v.loss, v.answer_accuracy);
            bar.suspend(|| {
                println!(
                    "step {step}: train loss {:.4}, val loss {:.4}, val answers {:.1}%",
                    ema.unwrap_or(r.loss),
                    v.loss,
                    100.0 * v.answer_accuracy
                )
            });
            last_val = Some(v);
        }
        append_log(
            &files.log(),
            &format!(
                "{step},{:.6e},{:.5},{:.4},{sps:.3},{val_cols}",
                r.lr, r.loss, r.grad_norm
            ),
        )?;
        if step % cfg.checkpoint_every == 0 || step == end {
            trainer.save(&args.out)?;
        }
        bar.set_position(step as u64);
        bar.set_message(format!(
            "loss {:.4} · {sps:.2} samples/s",
            ema.unwrap_or(r.loss)
        ));
    }
    bar.finish();
    write_model(&trainer, &files.model())?;
    plot_curve(&files.log(), &files.curve())?;
    let done = trainer.step() - first_step;
    let train_sha256 = data_hash(&args.data)?;
    // Each invocation of the run, in order: a paused and resumed run (DAgger rounds between)
    // keeps its whole history here.
    let mut invocations: Vec<serde_json::Value> = std::fs::read_to_string(files.summary())
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .filter(|_| args.resume)
        .and_then(|v| v.get("invocations")?.as_array().cloned())
        .unwrap_or_default();
    invocations.push(serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>(),
        "from_step": first_step,
        "to_step": trainer.step(),
        "train": args.data,
        "train_sha256": train_sha256,
        "wall_s": started.elapsed().as_secs_f64(),
    }));
    let summary = serde_json::json!({
        "invocations": invocations,
        "command": std::env::args().collect::<Vec<_>>(),
        "seed": cfg.seed,
        "config": cfg,
        "parameters": trainer.net.parameter_count(),
        "tokens_per_frame": cfg.size.tokens_per_frame(),
        "data": {"train": args.data, "train_sha256": train_sha256,
                 "train_samples": train.len(), "val": val_spec, "val_samples": val.len()},
        "metrics": {
            "steps": trainer.step(),
            "final_train_loss_ema": ema,
            "val_loss": last_val.map(|v| v.loss),
            "val_answer_accuracy": last_val.map(|v| v.answer_accuracy),
            "samples_per_s": if trained_seconds > 0.0 { (done * cfg.batch) as f64 / trained_seconds } else { 0.0 },
            "wall_s_this_invocation": started.elapsed().as_secs_f64(),
        },
        "model": "model/ (VILA layout, f16)",
    });
    std::fs::write(files.summary(), serde_json::to_string_pretty(&summary)?)?;
    println!("model written to {}", files.model().display());
    Ok(())
}
