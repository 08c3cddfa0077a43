//! `train`: DAgger from the A* expert, then PPO, on the training terrain (seed 42, 20 tiles,
//! clearance 1.8), checkpointed every iteration into `--out`.

use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use navheads_lab::train::{TrainConfig, Trainer};
use navheads_sim::TerrainConfig;

/// Train the policy. A run directory holds `checkpoint.safetensors`, `state.json`, `log.csv`,
/// `curve.png` and `actor.safetensors` (f16, the shippable actor).
#[derive(clap::Args)]
pub struct Args {
    /// Run directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run saved in `--out`.
    #[arg(long)]
    resume: bool,
    /// A JSON `TrainConfig` (missing fields take their defaults); the flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed of weights, environments and sampling.
    #[arg(long)]
    seed: Option<u64>,
    /// Parallel environments.
    #[arg(long)]
    envs: Option<usize>,
    /// DAgger rounds in total (a resumed run continues up to this count).
    #[arg(long)]
    bc_rounds: Option<usize>,
    /// Control steps per environment per DAgger round.
    #[arg(long)]
    bc_steps: Option<usize>,
    /// PPO updates in total after cloning.
    #[arg(long)]
    ppo_iterations: Option<usize>,
    /// PPO rollout length per environment.
    #[arg(long)]
    rollouts: Option<usize>,
    /// Horizontal LiDAR step in training (degrees).
    #[arg(long)]
    azimuth_step: Option<f64>,
    /// Start a fresh run from this actor (e.g. `controller/policy/actor.safetensors`), e.g. to
    /// fine-tune it with PPO (`--bc-rounds 0 --ppo-iterations N`).
    #[arg(long)]
    init_actor: Option<PathBuf>,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    let mut cfg: TrainConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => TrainConfig::default(),
    };
    if args.resume && args.config.is_none() {
        let state = args.out.join("state.json");
        let text = std::fs::read_to_string(&state)
            .with_context(|| format!("reading {}", state.display()))?;
        let saved: navheads_lab::train::TrainState =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", state.display()))?;
        if let Some(c) = saved.config {
            cfg = c;
        }
    }
    if let Some(v) = args.seed {
        cfg.seed = v;
    }
    if let Some(v) = args.envs {
        cfg.envs = v;
    }
    if let Some(v) = args.bc_rounds {
        cfg.bc_rounds = v;
    }
    if let Some(v) = args.bc_steps {
        cfg.bc_steps = v;
    }
    if let Some(v) = args.ppo_iterations {
        cfg.ppo_iterations = v;
    }
    if let Some(v) = args.rollouts {
        cfg.ppo.rollouts = v;
    }
    if let Some(v) = args.azimuth_step {
        cfg.lidar_azimuth_step_deg = v;
    }
    let mut trainer = Trainer::open(
        cfg.clone(),
        &args.out,
        args.resume,
        TerrainConfig::training(),
    )?;
    if let Some(path) = &args.init_actor {
        anyhow::ensure!(
            !args.resume,
            "--init-actor starts a fresh run; it cannot be combined with --resume"
        );
        trainer
            .init_actor(path)
            .with_context(|| format!("--init-actor {}", path.display()))?;
        println!("starting from the actor {}", path.display());
    }
    let total = (cfg.bc_rounds + cfg.ppo_iterations) as u64;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("[{bar:30}] {pos}/{len} iterations {elapsed} {msg}")?
            .progress_chars("=> "),
    );
    let s = trainer.state();
    bar.set_position((s.bc_rounds_done + s.ppo_iterations_done) as u64);
    trainer.run(|p| {
        bar.set_position(p.done as u64);
        let r = &p.row;
        bar.suspend(|| println!(
            "{:>4} {:<3} steps {:>8} episodes {:>3} return {:>8.2} SR {:>5.1}% CR {:>5.1}% bc {:.4} pi {:.4} v {:.4} kl {:.4} lr {:.1e} level {:.2} wall {:.0}s",
            r.iteration, r.stage, r.timesteps, r.episodes, r.mean_return, 100.0 * r.success_rate, 100.0 * r.collision_rate,
            r.bc_loss, r.policy_loss, r.value_loss, r.kl, r.learning_rate, r.curriculum, r.wall_s
        ));
    })?;
    bar.finish();
    Ok(())
}
