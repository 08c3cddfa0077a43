//! Seeded synthetic study data: R2R-style episodes and our episode logs with a planted signal, so the
//! whole pipeline can be tested and timed without a model.
//!
//! Geometry: a straight reference path with a waypoint every metre along +x. Normal steps move 0.5 m
//! along the path (or turn in place); an episode that goes astray turns off the path at its onset
//! and walks away from it, which the labeler sees as Δd > 0 on every forward step.
//!
//! Attention: every head's frame k is a Gaussian bump over the instruction tokens. *Aligned* heads
//! centre frame k on the diagonal k/(T−1)·(N−1) with a narrow bump (high I_diag); other heads put
//! wide bumps at random places. *Navigation* heads widen their bumps step by step after the onset
//! (E_t rises, current-frame s_peak falls). Some normal episodes get a short transient widening in
//! the navigation heads, so short patience settings produce false alarms as real data does.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::StudyError;
use crate::r2r::R2rEpisode;
use navheads_heads::config::head_key;
use navheads_heads::log::{EpisodeHeader, EpisodeLogWriter, EpisodeSummary, LogRecord, StepRecord};
use navheads_heads::{ActionKind, FrameInstructionMatrix, HeadId, HeadMetrics, Pose, RecordHeads};

/// Distance between waypoints, metres.
const WAYPOINT_SPACING_M: f64 = 1.0;
/// Length of a forward step, metres.
const STEP_M: f64 = 0.5;

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Number of episodes.
    pub episodes: usize,
    /// VLA steps per episode.
    pub steps: usize,
    /// Frames per matrix (T).
    pub frames: usize,
    /// Instruction tokens (N).
    pub tokens: usize,
    /// Every head logged.
    pub heads: Vec<HeadId>,
    /// Heads whose entropy rises after the onset (the planted H_nav).
    pub nav_heads: Vec<HeadId>,
    /// Heads with diagonal alignment (the planted H_tmp).
    pub aligned_heads: Vec<HeadId>,
    /// Share of episodes that go astray.
    pub anomaly_share: f64,
    /// Share of normal episodes with a transient widening in the navigation heads.
    pub burst_share: f64,
    /// Log matrices inline (`true`) or only their metrics (`false`, smaller files).
    pub matrices: bool,
    /// RNG seed; episode i uses a generator seeded from (seed, i).
    pub seed: u64,
}

impl Default for SynthConfig {
    /// 200 episodes of 30 steps, 16 heads (layers 0–3 × heads 0–3), navigation heads (2,1) and (3,2),
    /// aligned heads (1,0), (2,1), (3,2), (0,3).
    fn default() -> Self {
        SynthConfig {
            episodes: 200,
            steps: 30,
            frames: 8,
            tokens: 16,
            heads: (0..4).flat_map(|l| (0..4).map(move |h| (l, h))).collect(),
            nav_heads: vec![(2, 1), (3, 2)],
            aligned_heads: vec![(1, 0), (2, 1), (3, 2), (0, 3)],
            anomaly_share: 0.4,
            burst_share: 0.3,
            matrices: true,
            seed: 7,
        }
    }
}

/// One generated episode: its R2R entry and its log records.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthEpisode {
    pub r2r: R2rEpisode,
    pub header: EpisodeHeader,
    pub steps: Vec<StepRecord>,
    pub summary: EpisodeSummary,
    /// First step of the planted deviation, if the episode goes astray.
    pub onset: Option<usize>,
}

impl SynthEpisode {
    /// The records in log order.
    pub fn records(&self) -> impl Iterator<Item = LogRecord> + '_ {
        std::iter::once(LogRecord::Header(self.header.clone()))
            .chain(self.steps.iter().cloned().map(LogRecord::Step))
            .chain(std::iter::once(LogRecord::Summary(self.summary.clone())))
    }
}

/// Generates the episodes lazily, one at a time.
pub fn generate(cfg: &SynthConfig) -> impl Iterator<Item = SynthEpisode> + '_ {
    (0..cfg.episodes).map(move |i| episode(cfg, i))
}

/// The files [`write_study`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthFiles {
    /// R2R-format episodes (`episodes.json.gz`).
    pub episodes: PathBuf,
    /// Our episode log (`log.jsonl`).
    pub log: PathBuf,
}

/// Writes `episodes.json.gz` and `log.jsonl` into `dir`.
pub fn write_study(cfg: &SynthConfig, dir: impl AsRef<Path>) -> Result<SynthFiles, StudyError> {
    let dir = dir.as_ref();
    let files = SynthFiles {
        episodes: dir.join("episodes.json.gz"),
        log: dir.join("log.jsonl"),
    };
    let mut log = EpisodeLogWriter::create(&files.log)?;
    let mut r2r = Vec::with_capacity(cfg.episodes);
    for ep in generate(cfg) {
        for rec in ep.records() {
            log.write(&rec)?;
        }
        r2r.push(serde_json::json!({
            "episode_id": ep.r2r.episode_id.parse::<u64>().unwrap_or_default(),
            "scene_id": ep.r2r.scene_id,
            "start_position": ep.r2r.start_position,
            "instruction": {"instruction_text": ep.r2r.instruction},
            "reference_path": ep.r2r.reference_path,
        }));
    }
    let file =
        std::fs::File::create(&files.episodes).map_err(|e| StudyError::io(&files.episodes, e))?;
    let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
    serde_json::to_writer(&mut gz, &serde_json::json!({ "episodes": r2r })).map_err(|source| {
        StudyError::Json {
            path: files.episodes.clone(),
            line: 0,
            source,
        }
    })?;
    gz.finish()
        .map_err(|e| StudyError::io(&files.episodes, e))?;
    Ok(files)
}

fn episode(cfg: &SynthConfig, index: usize) -> SynthEpisode {
    let mut rng =
        ChaCha8Rng::seed_from_u64(cfg.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let id = index.to_string();
    let n_wp = (cfg.steps as f64 * STEP_M / WAYPOINT_SPACING_M).ceil() as usize + 2;
    let reference_path: Vec<[f64; 3]> = (0..n_wp)
        .map(|i| [i as f64 * WAYPOINT_SPACING_M, 0.0, 0.0])
        .collect();
    let astray = rng.random::<f64>() < cfg.anomaly_share;
    let onset = astray.then(|| rng.random_range(0..=cfg.steps / 2));
    let burst = (!astray && rng.random::<f64>() < cfg.burst_share).then(|| {
        (
            rng.random_range(cfg.steps / 3..cfg.steps),
            rng.random_range(2..=6usize),
        )
    });

    // Poses before each action, then the final pose.
    let mut poses = Vec::with_capacity(cfg.steps + 1);
    let mut actions = Vec::with_capacity(cfg.steps);
    let mut pose = Pose::default();
    poses.push(pose);
    for t in 0..cfg.steps {
        let off_path = onset.is_some_and(|o| t >= o);
        let turn = rng.random::<f64>() < 0.2 && !(off_path && onset == Some(t));
        let action = if turn {
            if rng.random::<bool>() {
                ActionKind::TurnLeft
            } else {
                ActionKind::TurnRight
            }
        } else {
            ActionKind::Forward
        };
        if action == ActionKind::Forward {
            if off_path {
                // Away from the path: sideways and back.
                pose.yaw = 0.75 * PI;
            } else {
                pose.yaw = 0.0;
            }
            pose.x += STEP_M * pose.yaw.cos();
            pose.z += STEP_M * pose.yaw.sin();
        }
        actions.push(action);
        poses.push(pose);
    }

    let header = EpisodeHeader {
        episode_id: id.clone(),
        source_episode_id: None,
        instruction: format!("synthetic instruction {index}"),
        detector: None,
        heads: cfg.heads.clone(),
        record_heads: RecordHeads::Selected,
        sidecar: None,
        model: Some("synthetic".into()),
    };
    let steps = (0..cfg.steps)
        .map(|t| {
            let widen = match (onset, burst) {
                (Some(o), _) if t >= o => 1.0 + 0.15 * (t - o + 1) as f64,
                (_, Some((b, len))) if t >= b && t < b + len => 1.0 + 0.12 * (t - b + 1) as f64,
                _ => 1.0,
            };
            let mut matrices = std::collections::BTreeMap::new();
            let mut metrics = std::collections::BTreeMap::new();
            for head in &cfg.heads {
                let nav = cfg.nav_heads.contains(head);
                let m = head_matrix(
                    cfg,
                    &mut rng,
                    cfg.aligned_heads.contains(head),
                    if nav { widen } else { 1.0 },
                );
                if cfg.matrices {
                    matrices.insert(head_key(*head), m);
                } else {
                    metrics.insert(head_key(*head), HeadMetrics::from_matrix(&m));
                }
            }
            let off_path = onset.is_some_and(|o| t >= o);
            StepRecord {
                episode_id: id.clone(),
                step: t,
                action: actions[t],
                action_prob: Some(if off_path {
                    rng.random_range(0.3..0.9)
                } else {
                    rng.random_range(0.45..1.0)
                }),
                pose: poses[t],
                raw_text: None,
                anomaly: None,
                matrices,
                metrics_per_head: metrics,
            }
        })
        .collect();
    let spl = if astray {
        0.0
    } else if rng.random::<bool>() {
        1.0
    } else {
        0.8
    };
    let summary = EpisodeSummary {
        episode_id: id.clone(),
        success: !astray,
        spl,
        final_pose: poses.last().copied(),
        distance_to_goal: None,
        ndtw: None,
    };
    let r2r = R2rEpisode {
        episode_id: id,
        instruction: header.instruction.clone(),
        reference_path,
        start_position: [0.0; 3],
        scene_id: "synthetic".into(),
    };
    SynthEpisode {
        r2r,
        header,
        steps,
        summary,
        onset,
    }
}

fn head_matrix(
    cfg: &SynthConfig,
    rng: &mut ChaCha8Rng,
    aligned: bool,
    widen: f64,
) -> FrameInstructionMatrix {
    let (t, n) = (cfg.frames, cfg.tokens);
    let mut values = Vec::with_capacity(t * n);
    for k in 0..t {
        let (centre, width) = if aligned {
            let ideal = k as f64 / (t.max(2) - 1) as f64 * (n.max(2) - 1) as f64;
            (
                ideal + rng.random_range(-0.3..0.3),
                0.8 * rng.random_range(0.9..1.1) * widen,
            )
        } else {
            (
                rng.random_range(0.0..n as f64),
                rng.random_range(1.5..4.0) * widen,
            )
        };
        let energy = rng.random_range(0.7..1.0) * 0.05;
        for j in 0..n {
            let z = (j as f64 - centre) / width;
            values.push(((-0.5 * z * z).exp() + 0.01) as f32 * energy as f32);
        }
    }
    FrameInstructionMatrix {
        frames: t,
        tokens: n,
        values,
    }
}
