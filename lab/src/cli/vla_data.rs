//! `vla-data`: instruction-following episodes in landmark worlds, driven by the A* expert, written
//! as a JSONL manifest of poses (frames are rendered on demand from it).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use image::{RgbImage, imageops};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use navheads_lab::vla::eval::{DeviationChoice, deviation_for};
use navheads_lab::vla::learner::{LearnerOptions, NavilaLearner};
use navheads_lab::vla::{
    EpisodeConfig, EpisodeRecord, EpisodeSpec, Policy, Split, VlaDataset, run_episode,
    write_manifest,
};
use navheads_model::{LoadOptions, Navila};

/// Generate instruction-following episodes (world seeds from the split's range: train 0..,
/// val 1,000,000.., test 2,000,000..) and write them as a JSONL manifest, one episode a line.
#[derive(clap::Args)]
pub struct Args {
    /// Which split's world seeds to use.
    #[arg(long, value_enum)]
    split: Split,
    /// Episodes to generate (one world each).
    #[arg(long)]
    episodes: u64,
    /// Index of the first episode within the split (so that several files do not overlap).
    #[arg(long, default_value_t = 0)]
    first: u64,
    /// Probability that a step executes a random motion instead of the expert's (DART); the label
    /// stays the expert's.
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Deviation injected into each episode, for the attention study.
    #[arg(long, value_enum, default_value_t = DeviationChoice::None)]
    deviation: DeviationChoice,
    /// Step at which the deviation starts; by default drawn per episode in 3..=10.
    #[arg(long)]
    deviation_step: Option<usize>,
    /// Camera frames are N × N pixels.
    #[arg(long, default_value_t = navheads_sim::landmarks::DEFAULT_IMAGE_SIZE)]
    image_size: u32,
    #[command(flatten)]
    task: super::vla_task::TaskArgs,
    /// Steps before an episode ends without a stop.
    #[arg(long, default_value_t = 60)]
    max_steps: usize,
    /// DAgger: a NaVILA checkpoint (VILA-layout directory or hub id) that drives each step with
    /// probability 1 − β, the expert labelling every step. Frames are rendered at its image size.
    #[arg(long)]
    learner: Option<String>,
    /// DAgger's β: the probability that the expert, not the --learner, drives a step.
    #[arg(long, default_value_t = 0.5)]
    beta: f64,
    /// The manifest to write (JSONL).
    #[arg(long)]
    out: PathBuf,
    /// Also write, for the first 4 episodes, the 8 frames the model sees at a few steps (PNG,
    /// 4× enlarged) and the instruction with every step's answer (`.txt`), into this directory.
    #[arg(long)]
    preview: Option<PathBuf>,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.noise),
        "--noise must lie in [0, 1], not {}",
        args.noise
    );
    anyhow::ensure!(
        args.first + args.episodes <= navheads_lab::vla::SPLIT_SEEDS,
        "--first + --episodes past the split's {} world seeds",
        navheads_lab::vla::SPLIT_SEEDS
    );
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.beta),
        "--beta must lie in [0, 1], not {}",
        args.beta
    );
    anyhow::ensure!(
        args.learner.is_none() || args.noise == 0.0,
        "--noise is the expert's DART noise; with --learner the learner makes the mistakes (leave --noise at 0)"
    );
    let model = match &args.learner {
        Some(source) => Some(
            Navila::load(source, &LoadOptions::default())
                .with_context(|| format!("loading the learner {source}"))?,
        ),
        None => None,
    };
    let image_size = match &model {
        Some(m) => {
            let size = m.config().vision.image_size as u32;
            anyhow::ensure!(
                size == args.image_size,
                "--image-size {} differs from the learner's {size} × {size} frames (pass --image-size {size})",
                args.image_size
            );
            size
        }
        None => args.image_size,
    };
    let cfg = args.task.apply(EpisodeConfig {
        image_size,
        max_steps: args.max_steps,
        ..EpisodeConfig::default()
    });
    cfg.validate().context("episode parameters")?;
    let bar = ProgressBar::new(args.episodes);
    bar.set_style(
        ProgressStyle::with_template(
            "[{bar:30}] {pos}/{len} episodes {elapsed} ({per_sec}) {msg}",
        )?
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let records: Vec<EpisodeRecord> = (args.first..args.first + args.episodes)
        .into_par_iter()
        .map(|index| {
            let spec = EpisodeSpec::new(args.split, index);
            let deviation = deviation_for(args.deviation, args.deviation_step, spec);
            let r = match &model {
                Some(m) => {
                    let mut learner = NavilaLearner::new(m, LearnerOptions::default());
                    let mut policy = Policy::Learner {
                        learner: &mut learner,
                        beta: args.beta,
                    };
                    run_episode(&cfg, spec, &mut policy, deviation)
                }
                None => run_episode(
                    &cfg,
                    spec,
                    &mut Policy::Expert { noise: args.noise },
                    deviation,
                ),
            }
            .with_context(|| format!("episode {index} (world seed {})", spec.world_seed()));
            bar.inc(1);
            r
        })
        .collect::<anyhow::Result<_>>()?;
    bar.finish();
    let generate_s = started.elapsed().as_secs_f64();
    write_manifest(&args.out, &records)?;
    let n = records.len().max(1) as f64;
    let steps: usize = records.iter().map(|r| r.steps.len()).sum();
    let success = records.iter().filter(|r| r.success).count();
    println!(
        "{} episodes ({} split, noise {}, {}deviation {:?}) in {:.1} s: {:.1} episodes/s, {:.1} steps per episode, success {:.1}% ({} of {}), {} samples → {}",
        records.len(),
        format!("{:?}", args.split).to_lowercase(),
        args.noise,
        match &args.learner {
            Some(l) => format!("learner {l} at β {}, ", args.beta),
            None => String::new(),
        },
        args.deviation,
        generate_s,
        n / generate_s.max(1e-9),
        steps as f64 / n,
        100.0 * success as f64 / n,
        success,
        records.len(),
        steps,
        args.out.display()
    );
    let dataset = VlaDataset::from_records(records);
    report_render_speed(&dataset)?;
    if let Some(dir) = &args.preview {
        write_preview(&dataset, dir)?;
        println!("preview → {}", dir.display());
    }
    Ok(())
}

/// Renders the samples of up to 100 steps (8 frames each) and prints the rate, so the cost of
/// rendering on demand is on record with the data.
fn report_render_speed(dataset: &VlaDataset) -> anyhow::Result<()> {
    let index = dataset.index();
    let picked: Vec<_> = index
        .iter()
        .step_by((index.len() / 100).max(1))
        .take(100)
        .collect();
    let started = Instant::now();
    let mut rendered = 0;
    for &&(e, t) in &picked {
        dataset.sample(e, t)?;
        rendered += navheads_model::select_frames(t + 1, navheads_lab::vla::NUM_FRAMES)
            .iter()
            .filter(|slot| slot.is_some())
            .count();
    }
    let s = started.elapsed().as_secs_f64().max(1e-9);
    println!(
        "rendering: {} samples ({rendered} frames rendered, the rest black pads) in {:.3} s on one thread: {:.0} samples/s, {:.0} frames/s",
        picked.len(),
        s,
        picked.len() as f64 / s,
        rendered as f64 / s
    );
    Ok(())
}

/// For the first 4 episodes: the 8-frame strip at the first, middle and last step, 4× enlarged,
/// and the instruction with each step's pose and answers.
fn write_preview(dataset: &VlaDataset, dir: &std::path::Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (e, r) in dataset.episodes().iter().enumerate().take(4) {
        let last = r.steps.len() - 1;
        for t in [0, last / 2, last] {
            let sample = dataset.sample(e, t)?;
            let strip = strip(&sample.frames, 4);
            let path = dir.join(format!("episode{e}_step{t:02}.png"));
            strip
                .save(&path)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        let mut text = format!(
            "world seed {}, split {:?}\ninstruction: {}\nsuccess {}, {} steps, final distance {:.2} m\n",
            r.world_seed,
            r.split,
            r.instruction,
            r.success,
            r.steps.len(),
            r.final_distance_m
        );
        for (t, s) in r.steps.iter().enumerate() {
            text.push_str(&format!(
                "{t:2} [{:6.2} {:6.2} {:6.1}°] {:?} label: {} | executed: {}{}\n",
                s.pose[0],
                s.pose[1],
                s.pose[2].to_degrees(),
                s.source,
                s.answer,
                s.executed,
                if s.injected { " (injected)" } else { "" }
            ));
        }
        let path = dir.join(format!("episode{e}.txt"));
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The frames side by side, each enlarged `scale`× (nearest neighbour), 2 px apart.
fn strip(frames: &[RgbImage], scale: u32) -> RgbImage {
    let (w, h) = frames.first().map_or((0, 0), |f| f.dimensions());
    let (sw, sh) = (w * scale, h * scale);
    let gap = 2;
    let mut out = RgbImage::from_pixel(
        frames.len() as u32 * (sw + gap),
        sh,
        image::Rgb([255, 255, 255]),
    );
    for (i, f) in frames.iter().enumerate() {
        let big = imageops::resize(f, sw, sh, imageops::FilterType::Nearest);
        imageops::replace(&mut out, &big, i64::from(i as u32 * (sw + gap)), 0);
    }
    out
}
