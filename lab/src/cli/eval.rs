//! `eval`: Table 9 on the evaluation tile for the policy and the classical planners.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::{Actor, NetworkWeights, PolicyConfig};
use navheads_lab::eval::{
    Driver, EvalConfig, ExpertDriver, PlannerDriver, PolicyDriver, Report, TrialResult,
    make_trials, run_trials, table,
};
use navheads_lab::planners;
use navheads_lab::train::expert::{ClearanceMap, Expert, ExpertConfig};
use navheads_sim::{EnvConfig, LidarConfig, ScanMode, Terrain, TerrainConfig};

/// Evaluate controllers on the evaluation tile (seed 10, clearance 2.0): SR, CR, TR per goal
/// distance and on average, plus SPL. Every controller runs the same trials.
#[derive(clap::Args)]
pub struct Args {
    /// Comma-separated controllers: rl, apf, dwa, mppi, teb, expert (A* on the known map).
    #[arg(long, default_value = "rl,apf,dwa,mppi,teb")]
    planner: String,
    /// Actor weights for `rl` (safetensors, paper tensor names; f16 or f32); the shipped actor,
    /// embedded in the binary, when omitted.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Trials per distance.
    #[arg(long, default_value_t = 512)]
    trials: usize,
    /// Comma-separated goal distances (m).
    #[arg(long, default_value = "5,10,15,20")]
    distances: String,
    /// Trial seed.
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Environments run side by side.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Azimuth step of the LiDAR (degrees); 0.2 is the paper's full 57,632-ray scan.
    #[arg(long, default_value_t = 0.2)]
    azimuth_step: f64,
    /// Floor of the norm of `rl`'s encoded goal (the goal in metres / 20). The default 0.25 is
    /// the robot's encoding (docs/conventions.md#goal-encoding-and-its-025-floor), which the shipped policy runs with; 0 gives the
    /// paper's IsaacLab encoding, under which a goal 1 m away reaches the network as a 0.05 vector.
    #[arg(long, default_value_t = 0.25)]
    min_goal_norm: f64,
    /// Print the reports as JSON instead of the table.
    #[arg(long)]
    json: bool,
    /// Also write the reports as JSON to this file.
    #[arg(long)]
    json_out: Option<PathBuf>,
    /// Also write every trial (controller, spawn, goal, outcome, end position) to this file as
    /// JSON Lines, to look into the failures.
    #[arg(long)]
    trials_out: Option<PathBuf>,
}

/// One line of `--trials-out`.
#[derive(serde::Serialize)]
struct TrialLine<'a> {
    controller: &'a str,
    trial: usize,
    spawn: [f64; 3],
    goal: [f64; 2],
    #[serde(flatten)]
    result: &'a TrialResult,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    let distances = args
        .distances
        .split(',')
        .map(|d| {
            d.trim()
                .parse::<f64>()
                .with_context(|| format!("--distances: `{d}` is not a number"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let cfg = EvalConfig {
        distances: distances.clone(),
        trials: args.trials,
        seed: args.seed,
        batch: args.batch,
        ..EvalConfig::default()
    };
    let terrain = Arc::new(Terrain::generate(TerrainConfig::evaluation())?);
    let env_cfg = EnvConfig {
        lidar: LidarConfig {
            azimuth_step_deg: args.azimuth_step,
            mode: ScanMode::Columns,
            ..LidarConfig::default()
        },
        policy: PolicyConfig {
            min_goal_norm: (args.min_goal_norm != 0.0).then_some(args.min_goal_norm),
            ..PolicyConfig::simulation()
        },
        ..EnvConfig::default()
    };
    env_cfg.validate()?;
    let trials = make_trials(&cfg, &terrain);
    let device = Device::Cpu;
    // Created before the runs, so a bad path fails before an hour of evaluation.
    let mut trials_out = args
        .trials_out
        .as_ref()
        .map(|path| {
            std::fs::File::create(path)
                .map(std::io::BufWriter::new)
                .with_context(|| format!("creating {}", path.display()))
        })
        .transpose()?;
    let mut reports = Vec::new();
    for name in args.planner.split(',').map(str::trim) {
        let batch = cfg.batch.min(trials.len()).max(1);
        let actor;
        let mut driver: Box<dyn Driver> = match name {
            "rl" => {
                let weights = match &args.weights {
                    Some(path) => NetworkWeights::load(path, "", ACTION_DIM)?,
                    None => NetworkWeights::shipped_actor(),
                };
                actor = Actor::from_weights(&weights, &device)?;
                Box::new(PolicyDriver::new(&actor, device.clone())?)
            }
            "expert" => Box::new(ExpertDriver {
                map: Arc::new(ClearanceMap::new(&terrain, ExpertConfig::default())?),
                experts: vec![Expert::default(); batch],
            }),
            other => {
                let planners = (0..batch)
                    .map(|k| planners::by_name(other, args.seed.wrapping_add(k as u64)))
                    .collect::<Option<Vec<_>>>();
                let Some(planners) = planners else {
                    bail!(
                        "--planner: unknown controller `{other}` (rl, apf, dwa, mppi, teb, expert)"
                    );
                };
                Box::new(PlannerDriver { planners })
            }
        };
        let bar = ProgressBar::new(trials.len() as u64);
        bar.set_style(
            ProgressStyle::with_template("{prefix:>6} [{bar:40}] {pos}/{len} trials {elapsed}")?
                .progress_chars("=> "),
        );
        bar.set_prefix(name.to_string());
        let results = run_trials(&trials, &env_cfg, &terrain, batch, driver.as_mut(), |n| {
            bar.set_position(n as u64)
        })?;
        bar.finish_and_clear();
        if let Some(out) = &mut trials_out {
            for (k, (t, result)) in trials.iter().zip(&results).enumerate() {
                let line = TrialLine {
                    controller: name,
                    trial: k,
                    spawn: [
                        t.spawn.translation.x,
                        t.spawn.translation.y,
                        t.spawn.rotation.angle(),
                    ],
                    goal: [t.goal.x, t.goal.y],
                    result,
                };
                serde_json::to_writer(&mut *out, &line)?;
                out.write_all(b"\n")?;
            }
            out.flush()?;
        }
        reports.push(Report::new(name, &distances, &results));
    }
    let json = serde_json::to_string_pretty(&reports)?;
    if let Some(path) = &args.json_out {
        std::fs::write(path, &json).with_context(|| format!("writing {}", path.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", table(&reports));
    }
    Ok(())
}
