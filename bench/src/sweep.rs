//! `sweep`: the full (K, W, P, τ) grid — 9,000 configurations — over generated episodes (default
//! 3,600 × 30 labelled steps, 20 ranked heads, 40 % drifting episodes with three planted heads).

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use navheads_heads::ActionKind;
use navheads_study::dataset::{StudyEpisode, StudySet};
use navheads_study::labels::EpisodeCategory;
use navheads_study::sweep::{SweepGrid, run_sweep};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Args)]
pub struct SweepArgs {
    #[arg(long, default_value_t = 3_600)]
    episodes: usize,
    #[arg(long, default_value_t = 30)]
    steps: usize,
    #[arg(long, default_value_t = 11)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

fn study_set(args: &SweepArgs) -> StudySet {
    let heads: Vec<(usize, usize)> = (0..20).map(|i| (i, 0)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut set = StudySet::new(heads.clone());
    let steps = args.steps;
    for e in 0..args.episodes {
        let onset = (rng.random::<f64>() < 0.4).then(|| rng.random_range(0..steps / 2));
        let anomaly: Vec<bool> = (0..steps).map(|t| onset.is_some_and(|o| t >= o)).collect();
        let mut e_system = Vec::with_capacity(steps * heads.len());
        for t in 0..steps {
            for h in 0..heads.len() {
                let rise = match onset {
                    Some(o) if h < 3 && t >= o => 0.02 * (t + 1 - o) as f64,
                    _ => 0.0,
                };
                e_system.push(0.6 + rise + rng.random_range(-0.02..0.02));
            }
        }
        set.episodes.push(StudyEpisode {
            episode_id: e.to_string(),
            category: if onset.is_some() {
                EpisodeCategory::NormalToAnomaly
            } else {
                EpisodeCategory::OnlyNormal
            },
            steps: (0..steps).collect(),
            anomaly,
            positions: vec![[0.0; 3]; steps],
            actions: vec![ActionKind::Forward; steps],
            action_probs: vec![None; steps],
            e_system,
        });
    }
    set
}

pub fn run(args: SweepArgs) -> Result<()> {
    anyhow::ensure!(
        args.steps >= 2 && args.episodes >= 1,
        "--steps must be ≥ 2 and --episodes ≥ 1"
    );
    let set = study_set(&args);
    let threads = rayon::current_num_threads();
    let start = Instant::now();
    let result = run_sweep(&set, &SweepGrid::default(), &|_| ())?;
    let seconds = start.elapsed().as_secs_f64();
    let b = &result.best;
    if args.json {
        println!(
            "{}",
            serde_json::json!({"configurations": result.rows.len(), "episodes": args.episodes, "steps": args.steps,
                "threads": threads, "seconds": seconds,
                "best": {"K": b.k, "W": b.w, "P": b.p, "tau": b.tau, "EDR": b.edr, "FER": b.fer, "Gap": b.gap}})
        );
        return Ok(());
    }
    print!(
        "{}",
        crate::stats::table(
            &["configurations", "episodes × steps", "threads", "seconds"],
            &[vec![
                result.rows.len().to_string(),
                format!("{} × {}", args.episodes, args.steps),
                threads.to_string(),
                format!("{seconds:.2}"),
            ]]
        )
    );
    println!(
        "\nbest: K={} W={} P={} τ={} EDR={:.3} FER={:.3} Gap={:.3}",
        b.k, b.w, b.p, b.tau, b.edr, b.fer, b.gap
    );
    Ok(())
}
