//! Closed-loop evaluation of a driver (a NaVILA checkpoint, the same checkpoint blind, or the
//! expert) on a split's episodes, with its metrics and, for the attention study, the episode logs
//! `navheads study` reads and the episodes as VLN-CE R2R files.
//!
//! - [`evaluate_episode`] runs one episode with a [`Driver`] and the clean expert on the same seed
//!   (its driven length is SPL's reference), giving an [`EpisodeResult`];
//! - [`Summary`] aggregates them (success rate with a Wilson 95 % interval, SPL, path length,
//!   steps, collisions, stops too early, episodes never stopped);
//! - [`HeadLog`] writes an episode's log exactly as `navheads serve` does with
//!   `record_heads: all` (`<id>.jsonl` and the `<id>.heads.safetensors` sidecar);
//! - [`R2rWriter`] writes `sim.json.gz` and `sim_gt.json.gz` (reference paths and teacher paths in
//!   Habitat's frame, see [`habitat`]), so `navheads study label` labels the phases itself.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use navheads_heads::log::{
    EpisodeHeader, EpisodeLogWriter, EpisodeSummary, LogRecord, SidecarWriter, StepRecord,
};
use navheads_heads::{
    FrameInstructionMatrix, HeadId, HeadMetrics, HeadsError, Pose, RecordHeads, config::head_key,
};
use navheads_model::{StepOutput, answer_action};

use super::episode::{
    Deviation, EpisodeConfig, EpisodeError, EpisodeRecord, EpisodeSpec, Policy, run_episode,
};
use super::learner::NavilaLearner;
use super::route::{STOP_WITHIN_M, quantize};

/// Who drives an evaluated episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Driver {
    /// The checkpoint, given the episode's instruction.
    Model,
    /// The same checkpoint given a fixed text in place of the instruction (`go to the goal`).
    Blind,
    /// The A* expert (no model needed).
    Expert,
    /// The A* expert drives; the checkpoint, given the instruction, answers every step and is not
    /// obeyed (for the study: its attention on the expert's own trajectories).
    Watch,
}

/// Which deviation an episode gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DeviationChoice {
    /// Clean episodes.
    None,
    /// A forced wrong turn: 2 × 45° to one side, then 3 × 75 cm.
    WrongTurn,
    /// The robot pushed 2 m off the route and turned 60°.
    Push,
    /// Each episode one of none, wrong-turn and push, drawn from its seed.
    Mixed,
}

/// The episode's deviation: the kind chosen (for `mixed`, drawn from the episode's seed) at
/// `step`, by default drawn per episode in 3..=10. The same for every driver of a seed.
pub fn deviation_for(
    choice: DeviationChoice,
    step: Option<usize>,
    spec: EpisodeSpec,
) -> Option<Deviation> {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.episode_seed().wrapping_add(2));
    let at = step.unwrap_or_else(|| rng.random_range(3..=10));
    let kind = match choice {
        DeviationChoice::Mixed => [
            DeviationChoice::None,
            DeviationChoice::WrongTurn,
            DeviationChoice::Push,
        ][rng.random_range(0..3)],
        k => k,
    };
    match kind {
        DeviationChoice::None | DeviationChoice::Mixed => None,
        DeviationChoice::WrongTurn => Some(Deviation::wrong_turn(at)),
        DeviationChoice::Push => Some(Deviation::push(at, &mut rng)),
    }
}

/// One evaluated episode, a line of the per-episode JSONL.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub index: u64,
    pub world_seed: u64,
    /// The log's and the R2R file's episode id (the world seed in decimal).
    pub episode_id: String,
    pub driver: Driver,
    pub instruction: String,
    pub deviation: Option<Deviation>,
    /// Stopped within 1.0 m of the goal landmark's surface.
    pub success: bool,
    /// `success × expert_path_m / max(path_m, expert_path_m)`.
    pub spl: f64,
    pub stopped: bool,
    /// Stopped farther than 1.0 m from the goal.
    pub stop_too_early: bool,
    /// Ran out of steps without a stop.
    pub never_stopped: bool,
    pub steps: usize,
    /// Length driven (m).
    pub path_m: f64,
    /// Length the clean expert drives on this seed (m).
    pub expert_path_m: f64,
    /// Moves cut short (forward) or not made (turn) by an obstacle.
    pub collisions: usize,
    /// Steps a deviation acted on.
    pub injected_steps: usize,
    pub final_distance_m: f64,
    /// Answers that named no action (parsed as one forward primitive, as NaVILA's evaluation does).
    pub unparsed_answers: usize,
}

/// SPL of one episode: success weighted by `expert / max(own, expert)`.
pub fn spl(success: bool, own_m: f64, expert_m: f64) -> f64 {
    if !success {
        return 0.0;
    }
    let denom = own_m.max(expert_m);
    if denom <= 0.0 { 1.0 } else { expert_m / denom }
}

/// The Wilson score interval of `k` successes in `n` trials at `z` (1.96: 95 %); `(0, 1)` when
/// `n` is 0.
pub fn wilson(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// What one evaluated episode produced.
pub struct Evaluated {
    pub record: EpisodeRecord,
    /// The clean expert on the same seed.
    pub expert: EpisodeRecord,
    pub result: EpisodeResult,
    /// The model's output on every step (a model driver with kept outputs), in step order.
    pub outputs: Vec<StepOutput>,
}

/// Why an evaluated episode failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error("the {0:?} driver needs a model")]
    NoModel(Driver),
    #[error("{outputs} model outputs for {steps} steps")]
    Outputs { outputs: usize, steps: usize },
}

/// Runs one episode with `driver` (`learner` for the model and blind drivers, configured blind or
/// not by its options) and the clean expert on the same seed.
pub fn evaluate_episode(
    cfg: &EpisodeConfig,
    spec: EpisodeSpec,
    driver: Driver,
    learner: Option<&mut NavilaLearner<'_>>,
    deviation: Option<Deviation>,
) -> Result<Evaluated, EvalError> {
    let expert = run_episode(cfg, spec, &mut Policy::Expert { noise: 0.0 }, None)?;
    let (record, outputs) = match driver {
        Driver::Expert => {
            let record = if deviation.is_none() {
                expert.clone()
            } else {
                run_episode(cfg, spec, &mut Policy::Expert { noise: 0.0 }, deviation)?
            };
            (record, Vec::new())
        }
        Driver::Model | Driver::Blind | Driver::Watch => {
            let learner = learner.ok_or(EvalError::NoModel(driver))?;
            learner.reset();
            let mut policy = if driver == Driver::Watch {
                Policy::Watched {
                    learner: &mut *learner,
                }
            } else {
                Policy::Learner {
                    learner: &mut *learner,
                    beta: 0.0,
                }
            };
            let record = run_episode(cfg, spec, &mut policy, deviation)?;
            let outputs = learner.take_outputs();
            if !outputs.is_empty() && outputs.len() != record.steps.len() {
                return Err(EvalError::Outputs {
                    outputs: outputs.len(),
                    steps: record.steps.len(),
                });
            }
            (record, outputs)
        }
    };
    let unparsed_answers = outputs.iter().filter(|o| o.action.is_err()).count();
    let result = EpisodeResult {
        index: spec.index,
        world_seed: record.world_seed,
        episode_id: record.world_seed.to_string(),
        driver,
        instruction: record.instruction.clone(),
        deviation,
        success: record.success,
        spl: quantize(spl(record.success, record.driven_m, expert.driven_m)),
        stopped: record.stopped,
        stop_too_early: record.stopped && !record.success,
        never_stopped: !record.stopped,
        steps: record.steps.len(),
        path_m: record.driven_m,
        expert_path_m: expert.driven_m,
        collisions: record.steps.iter().filter(|s| s.collided).count(),
        injected_steps: record.steps.iter().filter(|s| s.injected).count(),
        final_distance_m: record.final_distance_m,
        unparsed_answers,
    };
    Ok(Evaluated {
        record,
        expert,
        result,
        outputs,
    })
}

/// The aggregate of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Wilson score interval of the success rate at 95 %.
    pub success_rate_95: [f64; 2],
    pub spl: f64,
    /// Mean length driven (m).
    pub mean_path_m: f64,
    /// Mean length the clean expert drives on the same seeds (m).
    pub mean_expert_path_m: f64,
    pub mean_steps: f64,
    /// Moves cut short or not made, all episodes.
    pub collisions: usize,
    pub collisions_per_episode: f64,
    pub stop_too_early: usize,
    pub never_stopped: usize,
    pub unparsed_answers: usize,
}

impl Summary {
    pub fn of(results: &[EpisodeResult]) -> Self {
        let n = results.len();
        let nf = n.max(1) as f64;
        let mean =
            |f: &dyn Fn(&EpisodeResult) -> f64| quantize(results.iter().map(f).sum::<f64>() / nf);
        let successes = results.iter().filter(|r| r.success).count();
        let (lo, hi) = wilson(successes, n, 1.96);
        let collisions = results.iter().map(|r| r.collisions).sum();
        Summary {
            episodes: n,
            successes,
            success_rate: quantize(successes as f64 / nf),
            success_rate_95: [quantize(lo), quantize(hi)],
            spl: mean(&|r| r.spl),
            mean_path_m: mean(&|r| r.path_m),
            mean_expert_path_m: mean(&|r| r.expert_path_m),
            mean_steps: mean(&|r| r.steps as f64),
            collisions,
            collisions_per_episode: quantize(collisions as f64 / nf),
            stop_too_early: results.iter().filter(|r| r.stop_too_early).count(),
            never_stopped: results.iter().filter(|r| r.never_stopped).count(),
            unparsed_answers: results.iter().map(|r| r.unparsed_answers).sum(),
        }
    }
}

/// The simulator's 2-D point in Habitat's frame (y up): `[x, 0, −y]`. The map keeps distances
/// and, being a rotation, turns counter-clockwise seen from above stay counter-clockwise about
/// Habitat's up axis, so a logged yaw is the simulator's.
pub fn habitat(x: f64, y: f64) -> [f64; 3] {
    [x, 0.0, if y == 0.0 { 0.0 } else { -y }]
}

/// A simulator pose `[x, y, yaw]` as the log's pose, in Habitat's frame like the R2R files.
pub fn log_pose(p: [f64; 3]) -> Pose {
    let [x, y, z] = habitat(p[0], p[1]);
    Pose { x, y, z, yaw: p[2] }
}

/// Spacing of the reference path's waypoints (m), about R2R's nav-graph edges: the labeler tracks
/// progress waypoint to waypoint and counts a step deviated when its distance to the next one
/// grows, which needs waypoints farther apart than a step.
pub const REFERENCE_SPACING_M: f64 = 2.0;

/// The route's path resampled every [`REFERENCE_SPACING_M`] (start and end kept), in the
/// simulator's frame.
pub fn reference_points(path: &[[f64; 2]]) -> Vec<[f64; 2]> {
    reference_points_every(path, REFERENCE_SPACING_M)
}

/// The path resampled every `spacing` m (start and end kept; a point closer than half the spacing
/// to the end is replaced by the end).
pub fn reference_points_every(path: &[[f64; 2]], spacing: f64) -> Vec<[f64; 2]> {
    let Some(&first) = path.first() else {
        return Vec::new();
    };
    let dist = |a: [f64; 2], b: [f64; 2]| ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let mut out = vec![first];
    // Arc length of the next waypoint, and of the current segment's start.
    let (mut next, mut s0) = (spacing, 0.0);
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = dist(a, b);
        while len > 0.0 && next <= s0 + len {
            let f = (next - s0) / len;
            out.push([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
            next += spacing;
        }
        s0 += len;
    }
    // The end is a waypoint; one closer than half the spacing to it is replaced by it.
    let last = *path.last().expect("not empty");
    if out.len() > 1 && dist(*out.last().expect("not empty"), last) < 0.5 * spacing {
        out.pop();
    }
    if dist(*out.last().expect("not empty"), last) > 1e-9 {
        out.push(last);
    }
    out.into_iter()
        .map(|p| [quantize(p[0]), quantize(p[1])])
        .collect()
}

/// One R2R episode (`{split}.json.gz`'s `episodes[i]`) of an evaluated episode: its start, goal,
/// instruction and the expert's route as the reference path, in Habitat's frame.
pub fn r2r_episode(record: &EpisodeRecord) -> serde_json::Value {
    let route = &record.route;
    let reference: Vec<[f64; 3]> = reference_points(&route.path)
        .into_iter()
        .map(|p| habitat(p[0], p[1]))
        .collect();
    let goal = route.path.last().map_or([0.0; 3], |p| habitat(p[0], p[1]));
    serde_json::json!({
        "episode_id": record.world_seed,
        "trajectory_id": record.world_seed,
        "scene_id": format!("landmarks/{}", record.world_seed),
        "start_position": habitat(route.start[0], route.start[1]),
        "start_rotation_yaw": route.start[2],
        "info": {"geodesic_distance": route.path_length_m},
        "goals": [{"position": goal, "radius": STOP_WITHIN_M, "landmark": route.goal()}],
        "instruction": {"instruction_text": record.instruction},
        "reference_path": reference,
    })
}

/// The teacher path (`{split}_gt.json.gz`'s entry) of an expert episode in VLN-CE's units: each
/// move split into 25 cm forwards (id 1) and 15° turns (2 left, 3 right), ending with stop (0);
/// `locations` the start and the position after each forward.
pub fn gt_path(expert: &EpisodeRecord) -> serde_json::Value {
    let mut locations = vec![habitat(expert.steps[0].pose[0], expert.steps[0].pose[1])];
    let mut actions: Vec<u8> = Vec::new();
    let mut forward_steps = 0usize;
    for (t, s) in expert.steps.iter().enumerate() {
        let next = expert
            .steps
            .get(t + 1)
            .map_or(expert.final_pose, |n| n.pose);
        let action = answer_action(&s.executed);
        match action.kind {
            navheads_heads::ActionKind::Forward => {
                let units = (action.distance_or_primitive() / 0.25).round().max(1.0) as usize;
                for u in 1..=units {
                    let f = u as f64 / units as f64;
                    let x = s.pose[0] + f * (next[0] - s.pose[0]);
                    let y = s.pose[1] + f * (next[1] - s.pose[1]);
                    let [hx, hy, hz] = habitat(x, y);
                    locations.push([quantize(hx), hy, quantize(hz)]);
                    actions.push(1);
                    forward_steps += 1;
                }
            }
            navheads_heads::ActionKind::TurnLeft | navheads_heads::ActionKind::TurnRight => {
                let units = (action.angle_or_primitive() / 15.0).round().max(1.0) as usize;
                let id = if action.kind == navheads_heads::ActionKind::TurnLeft {
                    2
                } else {
                    3
                };
                actions.extend(std::iter::repeat_n(id, units));
            }
            navheads_heads::ActionKind::Stop => actions.push(0),
        }
    }
    if actions.last() != Some(&0) {
        actions.push(0);
    }
    serde_json::json!({
        "locations": locations,
        "actions": actions,
        "forward_steps": forward_steps,
    })
}

/// Collects R2R episodes and teacher paths, written as `<dir>/<name>.json.gz` and
/// `<dir>/<name>_gt.json.gz`.
#[derive(Default)]
pub struct R2rWriter {
    episodes: Vec<serde_json::Value>,
    gt: serde_json::Map<String, serde_json::Value>,
}

impl R2rWriter {
    /// Adds an evaluated episode (its route) and the clean expert's teacher path.
    pub fn push(&mut self, evaluated: &Evaluated) {
        self.episodes.push(r2r_episode(&evaluated.record));
        self.gt.insert(
            evaluated.record.world_seed.to_string(),
            gt_path(&evaluated.expert),
        );
    }

    /// Writes both files; returns their paths.
    pub fn write(&self, dir: &Path, name: &str) -> std::io::Result<(PathBuf, PathBuf)> {
        let episodes = dir.join(format!("{name}.json.gz"));
        let gt = dir.join(format!("{name}_gt.json.gz"));
        write_gz(&episodes, &serde_json::json!({ "episodes": self.episodes }))?;
        write_gz(&gt, &serde_json::Value::Object(self.gt.clone()))?;
        Ok((episodes, gt))
    }
}

fn write_gz(path: &Path, value: &serde_json::Value) -> std::io::Result<()> {
    let file = std::fs::File::create(path)?;
    let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::default());
    serde_json::to_writer(&mut gz, value)?;
    gz.finish()?;
    Ok(())
}

/// An episode's log as `navheads serve` writes it with `record_heads: all`: `<id>.jsonl` (header,
/// one step record per step with every head's metrics inline, summary) and
/// `<id>.heads.safetensors` with every head's instruction-to-frame matrix on every step.
///
/// Step records hold the pose before the step's action (in Habitat's frame, [`log_pose`]), the
/// action executed (on a forced wrong turn the forced one, the model's own answer in `raw_text`)
/// and the model's `action_prob`; no detector ran, so `anomaly` is absent.
pub struct HeadLog;

impl HeadLog {
    /// Writes the log of `evaluated` (its kept outputs must have tapped `heads`) into `dir`;
    /// returns the JSONL's path.
    pub fn write(
        dir: &Path,
        evaluated: &Evaluated,
        heads: &[HeadId],
        model_name: &str,
        instruction_seen: &str,
    ) -> Result<PathBuf, HeadsError> {
        let record = &evaluated.record;
        let id = evaluated.result.episode_id.clone();
        let sidecar_name = format!("{id}.heads.safetensors");
        let mut sidecar = SidecarWriter::create(dir.join(&sidecar_name), &id, heads)?;
        let mut log = EpisodeLogWriter::create_new(dir.join(format!("{id}.jsonl")))?;
        log.write(&LogRecord::Header(EpisodeHeader {
            episode_id: id.clone(),
            source_episode_id: None,
            instruction: instruction_seen.to_string(),
            detector: None,
            heads: heads.to_vec(),
            record_heads: RecordHeads::All,
            sidecar: Some(sidecar_name),
            model: Some(model_name.to_string()),
        }))?;
        for (t, (s, out)) in record.steps.iter().zip(&evaluated.outputs).enumerate() {
            let matrices = matrices(out)?;
            if out.attention.heads != heads {
                return Err(HeadsError::config(
                    "heads",
                    "the step tapped other heads than the log's",
                ));
            }
            sidecar.push_step(t, &matrices)?;
            log.write(&LogRecord::Step(StepRecord {
                episode_id: id.clone(),
                step: t,
                action: answer_action(&s.executed).kind,
                action_prob: Some(f64::from(out.action_prob)),
                pose: log_pose(s.pose),
                raw_text: Some(out.text.clone()),
                anomaly: None,
                matrices: Default::default(),
                metrics_per_head: heads
                    .iter()
                    .zip(&matrices)
                    .map(|(h, m)| (head_key(*h), HeadMetrics::from_matrix(m)))
                    .collect(),
            }))?;
        }
        log.write(&LogRecord::Summary(EpisodeSummary {
            episode_id: id,
            success: record.success,
            spl: evaluated.result.spl,
            final_pose: Some(log_pose(record.final_pose)),
            distance_to_goal: Some(record.final_distance_m),
            ndtw: None,
        }))?;
        sidecar.finish()?;
        Ok(log.path().to_path_buf())
    }
}

/// A step's tapped heads as matrices, in tap order.
pub fn matrices(out: &StepOutput) -> Result<Vec<FrameInstructionMatrix>, HeadsError> {
    let att = &out.attention;
    let per = att.frames * att.tokens;
    if att.values.len() != per * att.heads.len() {
        return Err(HeadsError::config(
            "attention",
            format!(
                "{} values for {} heads of {} × {}",
                att.values.len(),
                att.heads.len(),
                att.frames,
                att.tokens
            ),
        ));
    }
    (0..att.heads.len())
        .map(|i| FrameInstructionMatrix::new(att.frames, att.tokens, att.head(i).to_vec()))
        .collect()
}
