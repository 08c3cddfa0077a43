//! The Table 9 evaluation (`docs/conventions.md#table-9-protocol`) with one protocol for every controller: spawn at the
//! centre of the evaluation tile, goal at 5, 10, 15, 20 m in a uniform direction (redrawn until
//! it lies in [3, 57]²), a uniform yaw, goals re-aimed from a second stream until the point and
//! its 8 probes of 0.7 m are free; one zero-action refresh step, then the controller drives
//! until the episode ends. The paper code spawns classical trials elsewhere; we do not.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::planners::Planner;
use crate::train::expert::{ClearanceMap, Expert};
use navheads_controller::costmap::{CELLS, GRID};
use navheads_controller::geometry::{Pose2, pose2};
use navheads_controller::policy::{Actor, CpuActor, PolicyError};
use navheads_sim::env::probe_free;
use navheads_sim::{EnvConfig, NavEnv, Outcome, Terrain};

/// Protocol parameters; defaults are the paper's (`docs/conventions.md#table-9-protocol`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Goal distances (m). Default [5, 10, 15, 20].
    pub distances: Vec<f64>,
    /// Trials per distance. Default 512.
    pub trials: usize,
    /// Seed of the trial stream (angles, yaws). Default 42.
    pub seed: u64,
    /// Seed of the stream that re-aims invalid goals. Default 12345.
    pub revalidate_seed: u64,
    /// Goals must lie in [bound, tile − bound]² of the tile (m). Default 3.
    pub bound_m: f64,
    /// Clearance probes around a goal (m). Default 0.7.
    pub goal_probe_m: f64,
    /// Environments run side by side (the policy's batch). Default 64.
    pub batch: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            distances: vec![5.0, 10.0, 15.0, 20.0],
            trials: 512,
            seed: 42,
            revalidate_seed: 12345,
            bound_m: 3.0,
            goal_probe_m: 0.7,
            batch: 64,
        }
    }
}

/// One trial: where the robot starts and where it must go.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    /// Nominal goal distance (m).
    pub distance: f64,
    /// Start pose (world).
    pub spawn: Pose2,
    /// Goal (world).
    pub goal: Vector2<f64>,
}

/// The fixed trial list for a terrain (tile 0).
pub fn make_trials(cfg: &EvalConfig, terrain: &Terrain) -> Vec<Trial> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut fix = ChaCha8Rng::seed_from_u64(cfg.revalidate_seed);
    let origin = terrain.origins()[0];
    let size = terrain.config().tile_size_m;
    let tile_lo = origin - Vector2::repeat(size / 2.0);
    let inside = |g: Vector2<f64>| {
        let l = g - tile_lo;
        (cfg.bound_m..=size - cfg.bound_m).contains(&l.x)
            && (cfg.bound_m..=size - cfg.bound_m).contains(&l.y)
    };
    let at = |d: f64, a: f64| origin + d * Vector2::new(a.cos(), a.sin());
    let mut out = Vec::new();
    for &d in &cfg.distances {
        for _ in 0..cfg.trials {
            let mut goal = at(d, rng.random_range(0.0..std::f64::consts::TAU));
            while !inside(goal) {
                goal = at(d, rng.random_range(0.0..std::f64::consts::TAU));
            }
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            for _ in 0..1000 {
                if probe_free(terrain, goal, cfg.goal_probe_m) {
                    break;
                }
                let candidate = at(d, fix.random_range(0.0..std::f64::consts::TAU));
                if inside(candidate) {
                    goal = candidate;
                }
            }
            out.push(Trial {
                distance: d,
                spawn: pose2(origin.x, origin.y, yaw),
                goal,
            });
        }
    }
    out
}

/// How one trial ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    /// Nominal goal distance (m).
    pub distance: f64,
    /// How it ended.
    pub outcome: Outcome,
    /// Distance to the goal after the refresh step (m).
    pub d0: f64,
    /// Distance driven (m).
    pub path_length: f64,
    /// Pre-step distance at the end (NE, m; 0 on success as in the paper code).
    pub final_distance: f64,
    /// Control steps driven.
    pub steps: usize,
    /// Where the robot was when the trial ended (world, m).
    pub end: [f64; 2],
}

/// What decides the actions of the robots in a batch.
pub trait Driver {
    /// A new trial starts in slot `slot`.
    fn begin(&mut self, slot: usize);
    /// The normalised actions of the robots in `active` (slot indices into `envs`).
    fn actions(&mut self, envs: &[NavEnv], active: &[usize]) -> Result<Vec<[f32; 2]>, PolicyError>;
}

/// The policy's deterministic mean action. On the CPU each rayon thread runs its own copy of the
/// robot's batch-1 path ([`CpuActor`]), so the table measures the code the robot runs; on
/// another device the batch goes through candle.
pub struct PolicyDriver<'a> {
    actor: &'a Actor,
    device: Device,
    cpu: Vec<CpuActor>,
}

impl<'a> PolicyDriver<'a> {
    /// Packs one [`CpuActor`] per rayon thread when `device` is the CPU.
    pub fn new(actor: &'a Actor, device: Device) -> Result<Self, PolicyError> {
        let cpu = if device.is_cpu() {
            let weights = actor.weights()?;
            (0..rayon::current_num_threads())
                .map(|_| CpuActor::new(&weights))
                .collect::<Result<_, _>>()?
        } else {
            Vec::new()
        };
        Ok(Self { actor, device, cpu })
    }
}

impl Driver for PolicyDriver<'_> {
    fn begin(&mut self, _slot: usize) {}

    fn actions(&mut self, envs: &[NavEnv], active: &[usize]) -> Result<Vec<[f32; 2]>, PolicyError> {
        if self.cpu.is_empty() {
            return batch_actions(self.actor, &self.device, active.iter().map(|&k| &envs[k]));
        }
        let per_actor = active.len().div_ceil(self.cpu.len()).max(1);
        let chunks: Vec<Vec<[f32; 2]>> = active
            .par_chunks(per_actor)
            .zip(self.cpu.par_iter_mut())
            .map(|(slots, actor)| {
                let mut visual = vec![0.0f32; CELLS];
                let mut state = [0.0f32; 2];
                slots
                    .iter()
                    .map(|&k| {
                        envs[k].observe(&mut visual, &mut state);
                        actor.forward(&visual, state)
                    })
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<_, _>>()?;
        Ok(chunks.into_iter().flatten().collect())
    }
}

/// Mean actions of the actor for a batch of environments.
pub fn batch_actions<'e>(
    actor: &Actor,
    device: &Device,
    envs: impl ExactSizeIterator<Item = &'e NavEnv>,
) -> Result<Vec<[f32; 2]>, PolicyError> {
    let n = envs.len();
    let mut visual = vec![0.0f32; n * CELLS];
    let mut state = vec![0.0f32; n * 2];
    for (k, e) in envs.enumerate() {
        e.observe(
            &mut visual[k * CELLS..(k + 1) * CELLS],
            &mut state[k * 2..k * 2 + 2],
        );
    }
    let err = |source| PolicyError::Candle {
        context: "eval batch",
        source,
    };
    let v = Tensor::from_vec(visual, (n, 1, GRID, GRID), device).map_err(err)?;
    let s = Tensor::from_vec(state, (n, 2), device).map_err(err)?;
    let a = actor.forward(&v, &s)?.to_vec2::<f32>().map_err(err)?;
    Ok(a.into_iter().map(|r| [r[0], r[1]]).collect())
}

/// A classical planner per slot.
pub struct PlannerDriver {
    /// One planner per slot.
    pub planners: Vec<Box<dyn Planner>>,
}

impl Driver for PlannerDriver {
    fn begin(&mut self, slot: usize) {
        self.planners[slot].reset();
    }

    fn actions(&mut self, envs: &[NavEnv], active: &[usize]) -> Result<Vec<[f32; 2]>, PolicyError> {
        let mut chosen: Vec<(usize, &mut Box<dyn Planner>)> = self
            .planners
            .iter_mut()
            .enumerate()
            .filter(|(k, _)| active.contains(k))
            .collect();
        Ok(chosen
            .par_iter_mut()
            .map(|(k, p)| {
                let e = &envs[*k];
                p.act(e.costmap().inflated(), e.goal_in_robot())
            })
            .collect())
    }
}

/// The A* expert on the known map (an upper reference, not a local planner).
pub struct ExpertDriver {
    /// The clearance grid of the evaluation terrain.
    pub map: Arc<ClearanceMap>,
    /// One expert per slot.
    pub experts: Vec<Expert>,
}

impl Driver for ExpertDriver {
    fn begin(&mut self, slot: usize) {
        self.experts[slot].reset();
    }

    fn actions(&mut self, envs: &[NavEnv], active: &[usize]) -> Result<Vec<[f32; 2]>, PolicyError> {
        let map = &self.map;
        let mut chosen: Vec<(usize, &mut Expert)> = self
            .experts
            .iter_mut()
            .enumerate()
            .filter(|(k, _)| active.contains(k))
            .collect();
        Ok(chosen
            .par_iter_mut()
            .map(|(k, x)| x.act(map, &envs[*k].pose(), envs[*k].goal()))
            .collect())
    }
}

/// Runs every trial with `driver`, `batch` at a time; results in trial order.
pub fn run_trials(
    trials: &[Trial],
    env_cfg: &EnvConfig,
    terrain: &Arc<Terrain>,
    batch: usize,
    driver: &mut dyn Driver,
    mut progress: impl FnMut(usize),
) -> Result<Vec<TrialResult>, PolicyError> {
    let batch = batch.clamp(1, trials.len().max(1));
    let mut envs: Vec<NavEnv> = (0..batch)
        .map(|k| NavEnv::new(env_cfg.clone(), terrain.clone(), 0, 0, k as u64))
        .collect::<Result<_, _>>()?;
    let mut slot_trial: Vec<Option<usize>> = vec![None; batch];
    let mut stats = vec![(0.0f64, 0.0f64, 0usize); batch];
    let mut results: Vec<Option<TrialResult>> = vec![None; trials.len()];
    let mut next = 0;
    let start = |slot: usize,
                 envs: &mut [NavEnv],
                 next: &mut usize,
                 slot_trial: &mut [Option<usize>],
                 stats: &mut [(f64, f64, usize)],
                 driver: &mut dyn Driver| {
        if *next < trials.len() {
            let t = trials[*next];
            envs[slot].reset_to(t.spawn, t.goal);
            envs[slot].step([0.0, 0.0]);
            driver.begin(slot);
            let d0 = (t.goal - envs[slot].pose().translation.vector).norm();
            stats[slot] = (d0, 0.0, 0);
            slot_trial[slot] = Some(*next);
            *next += 1;
        } else {
            slot_trial[slot] = None;
        }
    };
    for slot in 0..batch {
        start(
            slot,
            &mut envs,
            &mut next,
            &mut slot_trial,
            &mut stats,
            driver,
        );
    }
    let mut done = 0;
    loop {
        let active: Vec<usize> = (0..batch).filter(|&k| slot_trial[k].is_some()).collect();
        if active.is_empty() {
            break;
        }
        let actions = driver.actions(&envs, &active)?;
        let mut stepped: Vec<(usize, &mut NavEnv)> = envs
            .iter_mut()
            .enumerate()
            .filter(|(k, _)| active.contains(k))
            .collect();
        let outs: Vec<_> = stepped
            .par_iter_mut()
            .zip(&actions)
            .map(|((_, e), &a)| e.step(a))
            .collect();
        for (&slot, r) in active.iter().zip(outs) {
            stats[slot].1 += r.step_disp;
            stats[slot].2 += 1;
            if let Some(outcome) = r.outcome {
                let trial = slot_trial[slot].unwrap_or_default();
                let (d0, path_length, steps) = stats[slot];
                let end = envs[slot].pose().translation.vector;
                let final_distance = if outcome == Outcome::Success {
                    0.0
                } else {
                    r.distance_before
                };
                results[trial] = Some(TrialResult {
                    distance: trials[trial].distance,
                    outcome,
                    d0,
                    path_length,
                    final_distance,
                    steps,
                    end: [end.x, end.y],
                });
                done += 1;
                progress(done);
                start(
                    slot,
                    &mut envs,
                    &mut next,
                    &mut slot_trial,
                    &mut stats,
                    driver,
                );
            }
        }
    }
    Ok(results.into_iter().flatten().collect())
}

/// SR, CR, TR and SPL over a set of trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Goal distance (m); `None` for the average row.
    pub distance: Option<f64>,
    /// Trials counted.
    pub trials: usize,
    /// Success rate.
    pub sr: f64,
    /// Collision rate.
    pub cr: f64,
    /// Termination rate (stall + timeout), Table 9's TR.
    pub tr: f64,
    /// Stall rate (part of TR).
    pub stall: f64,
    /// Timeout rate (part of TR).
    pub timeout: f64,
    /// Success weighted by path length.
    pub spl: f64,
    /// Mean final distance to the goal (m).
    pub ne: f64,
}

impl Metrics {
    /// Metrics of `results` (any mix of distances).
    pub fn of(distance: Option<f64>, results: &[&TrialResult]) -> Self {
        let n = results.len().max(1) as f64;
        let rate = |o: Outcome| results.iter().filter(|r| r.outcome == o).count() as f64 / n;
        let spl = results
            .iter()
            .filter(|r| r.outcome == Outcome::Success)
            .map(|r| r.d0 / r.d0.max(r.path_length))
            .sum::<f64>()
            / n;
        let (stall, timeout) = (rate(Outcome::Stall), rate(Outcome::Timeout));
        Self {
            distance,
            trials: results.len(),
            sr: rate(Outcome::Success),
            cr: rate(Outcome::Collision),
            tr: stall + timeout,
            stall,
            timeout,
            spl,
            ne: results.iter().map(|r| r.final_distance).sum::<f64>() / n,
        }
    }
}

/// One controller's row of Table 9.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Controller name (`rl`, `apf`, …).
    pub name: String,
    /// Per-distance metrics, in the configured order.
    pub per_distance: Vec<Metrics>,
    /// Over all trials.
    pub average: Metrics,
}

impl Report {
    /// Groups `results` by distance.
    pub fn new(name: &str, distances: &[f64], results: &[TrialResult]) -> Self {
        let per_distance = distances
            .iter()
            .map(|&d| {
                Metrics::of(
                    Some(d),
                    &results
                        .iter()
                        .filter(|r| r.distance == d)
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        Self {
            name: name.to_string(),
            per_distance,
            average: Metrics::of(None, &results.iter().collect::<Vec<_>>()),
        }
    }
}

/// Table 9 as Markdown: SR/CR/TR per distance, then the average with SPL.
pub fn table(reports: &[Report]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let Some(first) = reports.first() else {
        return s;
    };
    let pct = |x: f64| format!("{:.1}", 100.0 * x);
    let _ = write!(s, "| method |");
    for m in &first.per_distance {
        let d = m.distance.unwrap_or_default();
        let _ = write!(s, " SR {d} m | CR {d} m | TR {d} m |");
    }
    let _ = writeln!(s, " SR avg | CR avg | TR avg | SPL | trials |");
    let _ = writeln!(
        s,
        "|---|{}",
        "---|".repeat(first.per_distance.len() * 3 + 5)
    );
    for r in reports {
        let _ = write!(s, "| {} |", r.name);
        for m in &r.per_distance {
            let _ = write!(s, " {} | {} | {} |", pct(m.sr), pct(m.cr), pct(m.tr));
        }
        let a = &r.average;
        let _ = writeln!(
            s,
            " {} | {} | {} | {:.3} | {} |",
            pct(a.sr),
            pct(a.cr),
            pct(a.tr),
            a.spl,
            a.trials
        );
    }
    s
}
