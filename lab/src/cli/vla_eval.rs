//! `vla-eval`: a NaVILA checkpoint (or the same checkpoint blind, or the expert) driving a split's
//! episodes in landmark worlds, closed loop; per-episode results, a summary, and optionally the
//! episode logs and R2R files `navheads study` reads.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use navheads_lab::vla::eval::{
    DeviationChoice, Driver, EpisodeResult, HeadLog, R2rWriter, Summary, deviation_for,
    evaluate_episode,
};
use navheads_lab::vla::learner::{LearnerOptions, NavilaLearner, all_heads};
use navheads_lab::vla::{EpisodeConfig, EpisodeSpec, SPLIT_SEEDS, Split};
use navheads_model::{LoadOptions, Navila};

/// Drive a split's episodes closed loop with a NaVILA checkpoint (`model`), the same checkpoint
/// given a fixed text instead of the instruction (`blind`), or the A* expert, and score them:
/// success (stop within 1.0 m of the goal landmark), SPL, path length, steps, collisions. The
/// same seeds and deviations for every driver.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoint: a VILA-layout directory or a hub id (needed by the model and blind
    /// drivers). Frames are rendered at its image size.
    #[arg(long)]
    model: Option<String>,
    /// Which split's world seeds to use.
    #[arg(long, value_enum)]
    split: Split,
    /// Episodes to run (one world each).
    #[arg(long)]
    episodes: u64,
    /// Index of the first episode within the split.
    #[arg(long, default_value_t = 0)]
    first: u64,
    /// Who drives.
    #[arg(long, value_enum, default_value_t = Driver::Model)]
    driver: Driver,
    /// Deviation injected into each episode (the study's "lost" phases).
    #[arg(long, value_enum, default_value_t = DeviationChoice::None)]
    deviation: DeviationChoice,
    /// Step at which the deviation starts; by default drawn per episode in 3..=10.
    #[arg(long)]
    deviation_step: Option<usize>,
    #[command(flatten)]
    task: super::vla_task::TaskArgs,
    /// Steps before an episode ends without a stop.
    #[arg(long, default_value_t = 60)]
    max_steps: usize,
    /// Write each episode's log with every head's matrices (as `navheads serve` does with
    /// `record_heads: all`) into this directory, with the episodes as `sim.json.gz` and
    /// `sim_gt.json.gz` (VLN-CE R2R format) for `navheads study label`.
    #[arg(long)]
    log_heads: Option<PathBuf>,
    /// The summary (JSON); the per-episode results go beside it as `<stem>.episodes.jsonl`.
    #[arg(long)]
    out: PathBuf,
}

/// The summary file.
#[derive(Serialize)]
struct Report<'a> {
    driver: Driver,
    model: Option<&'a str>,
    split: Split,
    first: u64,
    episodes: u64,
    deviation: DeviationChoice,
    deviation_step: Option<usize>,
    max_steps: usize,
    image_size: u32,
    /// Most landmarks a route visits.
    route_landmarks: u8,
    /// Landmarks per world, [min, max].
    world_landmarks: (usize, usize),
    summary: Summary,
    wall_s: f64,
    steps_per_s: f64,
    /// Frames the model encoded (each distinct frame of an episode once).
    frames_encoded: usize,
    episodes_file: String,
    log_dir: Option<String>,
}

/// `<out stem>.episodes.jsonl` beside `out`.
pub fn episodes_path(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .map_or_else(|| "results".into(), |s| s.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}.episodes.jsonl"))
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(
        args.first + args.episodes <= SPLIT_SEEDS,
        "--first + --episodes past the split's {SPLIT_SEEDS} world seeds"
    );
    anyhow::ensure!(args.max_steps > 0, "--max-steps must be at least 1");
    let needs_model = args.driver != Driver::Expert;
    anyhow::ensure!(
        !needs_model || args.model.is_some(),
        "the {:?} driver needs --model DIR",
        args.driver
    );
    anyhow::ensure!(
        needs_model || args.log_heads.is_none(),
        "--log-heads logs a model's heads: use --driver model or blind"
    );
    let model = match (&args.model, needs_model) {
        (Some(source), true) => Some(
            Navila::load(source, &LoadOptions::default())
                .with_context(|| format!("loading the model {source}"))?,
        ),
        _ => None,
    };
    let image_size = model
        .as_ref()
        .map_or(navheads_sim::landmarks::DEFAULT_IMAGE_SIZE, |m| {
            m.config().vision.image_size as u32
        });
    let cfg = args.task.apply(EpisodeConfig {
        image_size,
        max_steps: args.max_steps,
        ..EpisodeConfig::default()
    });
    cfg.validate().context("episode parameters")?;
    if let Some(dir) = &args.log_heads {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut learner = model.as_ref().map(|m| {
        NavilaLearner::new(
            m,
            LearnerOptions {
                blind: args.driver == Driver::Blind,
                tap_all_heads: args.log_heads.is_some(),
                keep_outputs: true,
            },
        )
    });
    let heads = model.as_ref().map(all_heads).unwrap_or_default();
    let model_name = model.as_ref().map(|m| m.summary().name);

    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let episodes_file = episodes_path(&args.out);
    let mut jsonl = std::io::BufWriter::new(
        std::fs::File::create(&episodes_file)
            .with_context(|| format!("creating {}", episodes_file.display()))?,
    );
    let bar = ProgressBar::new(args.episodes);
    bar.set_style(
        ProgressStyle::with_template(
            "[{bar:30}] {pos}/{len} episodes {elapsed} (eta {eta}) {msg}",
        )?
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut results: Vec<EpisodeResult> = Vec::new();
    let mut r2r = R2rWriter::default();
    for index in args.first..args.first + args.episodes {
        let spec = EpisodeSpec::new(args.split, index);
        let deviation = deviation_for(args.deviation, args.deviation_step, spec);
        let evaluated = evaluate_episode(&cfg, spec, args.driver, learner.as_mut(), deviation)
            .with_context(|| format!("episode {index} (world seed {})", spec.world_seed()))?;
        if let (Some(dir), Some(l)) = (&args.log_heads, &learner) {
            let seen = l
                .prompt_instruction(&evaluated.record.instruction)
                .to_string();
            HeadLog::write(
                dir,
                &evaluated,
                &heads,
                model_name.as_deref().unwrap_or("model"),
                &seen,
            )
            .with_context(|| format!("writing the log of episode {index}"))?;
            r2r.push(&evaluated);
        }
        serde_json::to_writer(&mut jsonl, &evaluated.result)?;
        writeln!(jsonl)?;
        results.push(evaluated.result);
        let ok = results.iter().filter(|r| r.success).count();
        bar.set_message(format!("success {ok}/{}", results.len()));
        bar.inc(1);
    }
    bar.finish();
    jsonl.flush()?;
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(dir) = &args.log_heads {
        r2r.write(dir, "sim")
            .with_context(|| format!("writing the R2R files into {}", dir.display()))?;
    }
    let summary = Summary::of(&results);
    let steps: usize = results.iter().map(|r| r.steps).sum();
    let report = Report {
        driver: args.driver,
        model: args.model.as_deref().filter(|_| needs_model),
        split: args.split,
        first: args.first,
        episodes: args.episodes,
        deviation: args.deviation,
        deviation_step: args.deviation_step,
        max_steps: args.max_steps,
        image_size,
        route_landmarks: args.task.route_landmarks,
        world_landmarks: args.task.world_landmarks,
        summary: summary.clone(),
        wall_s,
        steps_per_s: steps as f64 / wall_s.max(1e-9),
        frames_encoded: learner.as_ref().map_or(0, |l| l.frames_encoded),
        episodes_file: episodes_file.display().to_string(),
        log_dir: args.log_heads.as_ref().map(|d| d.display().to_string()),
    };
    std::fs::write(&args.out, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{:?} on {} {:?} episodes (deviation {:?}): success {:.1}% ({} of {}, 95% {:.1}–{:.1}%), SPL {:.3}, path {:.2} m (expert {:.2} m), {:.1} steps, {} collisions, {} stopped early, {} never stopped; {:.1} steps/s → {}",
        args.driver,
        summary.episodes,
        args.split,
        args.deviation,
        100.0 * summary.success_rate,
        summary.successes,
        summary.episodes,
        100.0 * summary.success_rate_95[0],
        100.0 * summary.success_rate_95[1],
        summary.spl,
        summary.mean_path_m,
        summary.mean_expert_path_m,
        summary.mean_steps,
        summary.collisions,
        summary.stop_too_early,
        summary.never_stopped,
        report.steps_per_s,
        args.out.display()
    );
    Ok(())
}
