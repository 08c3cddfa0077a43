//! Episode creation, finish, state and trace.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::limits::{MAX_INSTRUCTION_CHARS, MAX_SOURCE_ID_CHARS, SPL_MAX, SPL_MIN, check_text};
use crate::{Action, Anomaly, Checkpoint, DetectorConfig, FieldError, Pose};

/// Which tapped attention matrices the episode log keeps per step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RecordHeads {
    /// Only the detector's heads (their entropies go into the JSONL log).
    #[default]
    Selected,
    /// Every head of every layer, in a safetensors sidecar (what head selection needs; slow).
    All,
}

/// `POST /v1/episodes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(example = json!({
    "instruction": "Walk past the sofa and stop at the door.",
    "detector": {"heads": [[1, 0], [1, 1]], "window": 3, "patience": 2, "threshold": 1.05},
    "source_episode_id": "1"
})))]
pub struct CreateEpisodeRequest {
    /// The navigation instruction, verbatim: not blank, at most [`MAX_INSTRUCTION_CHARS`]
    /// characters.
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::instruction))]
    pub instruction: String,
    /// Per-episode detector; the server's when omitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detector: Option<DetectorConfig>,
    /// `selected` (default) or `all`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_heads: Option<RecordHeads>,
    /// After a rollback, ban the checkpoint step's answer once (default true).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ban_after_rollback: Option<bool>,
    /// The dataset episode this run follows (an R2R `episode_id`), written to the log header so
    /// `navheads study label` finds its reference path; the server's id is used when absent. Not
    /// blank, at most [`MAX_SOURCE_ID_CHARS`] characters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(schema_with = crate::schema::source_episode_id)
    )]
    pub source_episode_id: Option<String>,
}

impl CreateEpisodeRequest {
    /// Checks the fields that need no model: the instruction and the source id (the detector is
    /// checked against the model by the server). The error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        check_text("instruction", &self.instruction, MAX_INSTRUCTION_CHARS)?;
        if let Some(source) = &self.source_episode_id {
            check_text("source_episode_id", source, MAX_SOURCE_ID_CHARS)?;
        }
        Ok(())
    }
}

/// 201 answer to `POST /v1/episodes`: the id and the settings in force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CreateEpisodeResponse {
    pub episode_id: String,
    pub instruction: String,
    /// The detector this episode runs (the server's or its own), direction filled in.
    pub detector: DetectorConfig,
    pub record_heads: RecordHeads,
    pub ban_after_rollback: bool,
    /// Frames this episode may hold before steps are refused with `frame_limit_exceeded`.
    pub max_frames: usize,
    /// Why the episode runs without a log although the server logs (`--log-dir`): its log could
    /// not be created. Absent when it logs, or the server does not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_error: Option<String>,
}

/// `POST /v1/episodes/{id}/finish`: the outcome, written to the episode summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(example = json!({"success": true, "spl": 0.8, "ndtw": 0.7})))]
pub struct FinishRequest {
    /// Whether the episode reached its goal.
    pub success: bool,
    /// Success weighted by path length, in [0, 1].
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::spl))]
    pub spl: f64,
    /// Any further metrics (e.g. `ndtw`, `distance_to_goal`), kept verbatim in the summary.
    #[serde(flatten)]
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl FinishRequest {
    /// `spl` in [[`SPL_MIN`], [`SPL_MAX`]].
    pub fn validate(&self) -> Result<(), FieldError> {
        if !(SPL_MIN..=SPL_MAX).contains(&self.spl) {
            return Err(FieldError::new(
                "spl",
                format!("must be in [0, 1], got {}", self.spl),
            ));
        }
        Ok(())
    }
}

/// 200 answer to finish.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FinishResponse {
    pub episode_id: String,
    /// Inference steps run, rolled-back ones included.
    pub steps: u64,
    /// Frames posted (including `infer: false` ones and frames later rolled back).
    pub frames_posted: u64,
    /// Times the alarm fired.
    pub anomalies_fired: u64,
    pub rollbacks: u64,
    /// The JSONL log of the episode, when the server logs (`--log-dir`) and its log was closed
    /// whole.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_path: Option<String>,
    /// Why the log stopped before the episode ended (creating or writing it failed); the file then
    /// holds the whole records written before the failure.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_error: Option<String>,
}

/// Whether an episode still accepts steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EpisodeStatus {
    Active,
    Finished,
}

/// One request in an episode's trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TraceEvent {
    /// An inference step.
    Step {
        step: u64,
        frames: usize,
        pose: Pose,
        action: Action,
        anomaly: Anomaly,
    },
    /// A frame appended with `infer: false`.
    Frame {
        step: u64,
        frames: usize,
        pose: Pose,
    },
    /// A rollback to `checkpoint`.
    Rollback { checkpoint: Checkpoint },
    /// The finish outcome.
    Finish { success: bool, spl: f64 },
}

/// 200 answer to `GET /v1/episodes/{id}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeResponse {
    pub episode_id: String,
    pub instruction: String,
    pub status: EpisodeStatus,
    /// The index the next inference step will get (= inference steps in the current history).
    pub next_step: u64,
    pub frames: usize,
    /// Memory held by this episode's cached frame features, bytes.
    pub cache_bytes: usize,
    pub detector: DetectorConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<Checkpoint>,
    /// The last inference step's verdict.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anomaly: Option<Anomaly>,
    /// The most recent events, oldest first (at most the server's trace cap, 1,000).
    pub trace: Vec<TraceEvent>,
    /// The episode's JSONL log, when the server logs (`--log-dir`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_path: Option<String>,
    /// Why the log stopped (or never started): its creation or a write failed, and the episode
    /// goes on without it. The file holds the whole records written before the failure.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_error: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finish_keeps_extra_metrics() {
        let req: FinishRequest =
            serde_json::from_str(r#"{"success": true, "spl": 0.8, "ndtw": 0.7}"#).unwrap();
        assert_eq!(req.extra["ndtw"], serde_json::json!(0.7));
        let back = serde_json::to_value(&req).unwrap();
        assert_eq!(back["ndtw"], serde_json::json!(0.7));
    }
}
