//! Times the full (K, W, P, τ) sweep — 9,000 settings — over 3,600 episodes of 30 labelled steps
//! with 20 ranked heads, the size the issue sets as the target (< 10 s on 2 cores).
//!
//! `cargo run --release -p navheads-heads --example sweep_speed [-- EPISODES STEPS]`

use std::time::Instant;

use navheads_heads::ActionName;
use navheads_heads::dataset::{StudyEpisode, StudySet};
use navheads_heads::labels::EpisodeCategory;
use navheads_heads::sweep::{SweepGrid, run_sweep};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn main() {
    let mut args = std::env::args()
        .skip(1)
        .map(|a| a.parse::<usize>().expect("EPISODES STEPS are integers"));
    let episodes = args.next().unwrap_or(3_600);
    let steps = args.next().unwrap_or(30);
    let heads: Vec<(usize, usize)> = (0..20).map(|i| (i, 0)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut set = StudySet::new(heads.clone());
    for e in 0..episodes {
        let onset = (rng.random::<f64>() < 0.4).then(|| rng.random_range(0..steps / 2));
        let anomaly: Vec<bool> = (0..steps).map(|t| onset.is_some_and(|o| t >= o)).collect();
        let mut e_system = Vec::with_capacity(steps * heads.len());
        for t in 0..steps {
            for h in 0..heads.len() {
                let planted = h < 3 && onset.is_some_and(|o| t >= o);
                let rise = if planted {
                    0.02 * (t + 1 - onset.unwrap_or(0)) as f64
                } else {
                    0.0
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
            actions: vec![ActionName::Forward; steps],
            action_probs: vec![None; steps],
            e_system,
        });
    }
    let threads = rayon::current_num_threads();
    let start = Instant::now();
    let result = run_sweep(&set, &SweepGrid::default(), &|_| ()).expect("sweep");
    let elapsed = start.elapsed();
    let b = &result.best;
    println!(
        "sweep: {} settings x {} episodes x {} steps on {threads} threads: {:.2} s",
        result.rows.len(),
        episodes,
        steps,
        elapsed.as_secs_f64()
    );
    println!(
        "best: K={} W={} P={} tau={} EDR={:.3} FER={:.3} Gap={:.3}",
        b.k, b.w, b.p, b.tau, b.edr, b.fer, b.gap
    );
}
