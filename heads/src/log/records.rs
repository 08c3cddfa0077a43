//! The record types of our episode log (one JSON object per line, tagged by `"type"`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::{
    ActionKind, Anomaly, DetectorConfig, FrameInstructionMatrix, HeadId, HeadMetrics, Pose,
    RecordHeads,
};

/// One line of an episode log. Every record carries its `episode_id`, so several episodes may be
/// interleaved in one file (episodes served at the same time) or written to a file each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum LogRecord {
    /// First record of an episode.
    Header(EpisodeHeader),
    /// One VLA step (only steps that ran inference).
    Step(StepRecord),
    /// The episode rolled back: logged steps after `to_step` were undone.
    Rollback(RollbackRecord),
    /// Last record of an episode, written by `finish`.
    Summary(EpisodeSummary),
}

/// `{"type": "header", …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeHeader {
    /// The server's episode id; labels and joins use it.
    pub episode_id: String,
    /// The dataset episode the client ran (the R2R `episode_id`), used to find the reference path;
    /// `episode_id` is used when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_episode_id: Option<String>,
    /// The instruction text.
    pub instruction: String,
    /// The detector config of the episode, if one ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detector: Option<DetectorConfig>,
    /// The heads whose data this log holds, as [layer, head].
    pub heads: Vec<HeadId>,
    /// Which heads' data the log holds: `selected` (the detector's, matrices inline in each step
    /// record) or `all` (every head: matrices in the safetensors sidecar, metrics inline).
    #[serde(default)]
    pub record_heads: RecordHeads,
    /// File name of the episode's safetensors sidecar, relative to the log file's folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sidecar: Option<String>,
    /// Model name, for the record.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
}

/// `{"type": "step", …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Episode id (as in the header).
    pub episode_id: String,
    /// VLA step index, 0-based.
    pub step: usize,
    /// The action the VLA chose.
    pub action: ActionKind,
    /// Probability of the action's first decisive token (`action_prob`, `docs/conventions.md#action-probability`); `null` if unknown.
    #[serde(default)]
    pub action_prob: Option<f64>,
    /// The pose the robot posted with this step's image, i.e. *before* the action. The study takes
    /// the next step's pose (or the summary's `final_pose`) as the position after the action.
    pub pose: Pose,
    /// The model's raw text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub raw_text: Option<String>,
    /// The detector's decision on this step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anomaly: Option<Anomaly>,
    /// Per-head matrices, keyed `"l,h"`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub matrices: BTreeMap<String, FrameInstructionMatrix>,
    /// Per-head metrics, keyed `"l,h"` (the paper's `metrics_per_head`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub metrics_per_head: BTreeMap<String, HeadMetrics>,
}

/// `{"type": "rollback", …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RollbackRecord {
    /// Episode id.
    pub episode_id: String,
    /// The checkpoint step the episode returned to.
    pub to_step: usize,
}

/// `{"type": "summary", …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Episode id.
    pub episode_id: String,
    /// Whether the episode succeeded (Habitat: STOP within 3 m of the goal).
    pub success: bool,
    /// Success weighted by path length, in [0, 1]; the H_tmp stage uses episodes with SPL = 1.
    pub spl: f64,
    /// The pose after the last step's action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_pose: Option<Pose>,
    /// Final geodesic distance to the goal, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_to_goal: Option<f64>,
    /// nDTW against the teacher path, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ndtw: Option<f64>,
}
