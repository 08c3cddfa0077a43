//! The live view of an episode: `GET /v1/episodes` (the episodes a server holds or held recently)
//! and the Server-Sent Events of `GET /v1/episodes/{id}/events`.
//!
//! Each SSE event's `event:` name says which type its `data:` line holds (one JSON object):
//!
//! | `event:` | `data:` |
//! |---|---|
//! | `episode` | [`EpisodeSummary`]: first on every stream, and again when the instruction's tokens become known (the first inference step) |
//! | `step` | [`StepEvent`] of an inference step, attention always included |
//! | `frame` | [`StepEvent`] of a frame posted with `infer: false` (no action, anomaly or attention) |
//! | `camera` | [`CameraFrame`]: the image posted with a step |
//! | `rollback` | [`RollbackResponse`] |
//! | `finish` | [`FinishEvent`]; the stream ends after it |
//! | `resync` | [`Resync`]: this listener fell behind; everything since `episode` is sent again |
//! | `removed` | [`EpisodeSummary`] with `removed: true`; the stream ends after it |
//!
//! The step, rollback and finish events reuse the answers the robot gets, so the stream and the
//! API cannot disagree on a field.

use serde::{Deserialize, Serialize};

use crate::{Anomaly, FinishRequest};
use crate::{DetectorConfig, EpisodeStatus, FinishResponse, Pose, RollbackResponse, StepResponse};

/// One episode as the list and the stream's `episode` event show it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeSummary {
    pub episode_id: String,
    pub instruction: String,
    pub status: EpisodeStatus,
    /// The server no longer holds the episode (deleted, evicted after its idle TTL, or dropped
    /// for a new one); what it sent is still listed until newer episodes push it out.
    pub removed: bool,
    pub detector: DetectorConfig,
    /// The instruction's tokens as the model reads them, in the order of the attention matrices'
    /// columns (`Attention.tokens` of them); empty until the first inference step.
    pub tokens: Vec<String>,
    /// When the episode was created, milliseconds since the Unix epoch.
    pub created_unix_ms: u64,
    /// When its last event happened, milliseconds since the Unix epoch.
    pub updated_unix_ms: u64,
    /// Inference steps run, rolled-back ones included.
    pub steps: u64,
    /// Frames posted (with and without inference).
    pub frames_posted: u64,
    pub anomalies_fired: u64,
    pub rollbacks: u64,
    /// The verdict of the last inference step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anomaly: Option<Anomaly>,
}

/// 200 answer to `GET /v1/episodes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeList {
    /// Newest first: every episode the server holds, then the most recent ones it no longer
    /// holds (`removed: true`).
    pub episodes: Vec<EpisodeSummary>,
}

/// A step as the stream sends it: the pose the robot posted and the server's whole answer,
/// with `attention` always present for an inference step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StepEvent {
    /// The robot's pose when the frame was taken.
    pub pose: Pose,
    #[serde(flatten)]
    pub answer: StepResponse,
}

/// The camera frame a step posted, as it was posted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CameraFrame {
    /// The `step` of the [`StepEvent`] this frame came with.
    pub step: u64,
    /// `image/png` or `image/jpeg`.
    pub media_type: String,
    /// The image, base64 (without a `data:` prefix).
    pub data: String,
}

/// The finish of an episode: the outcome the robot reported and the server's counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FinishEvent {
    /// What the robot posted to finish.
    pub outcome: FinishRequest,
    /// What the server answered.
    pub summary: FinishResponse,
}

/// Sent instead of the events a slow listener missed: its buffer overflowed, so the server
/// dropped them and starts the stream over (an `episode` event, then every event again).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Resync {
    /// Events this listener missed.
    pub missed: u64,
}

/// The `event:` names of the stream, as sent.
pub mod event_names {
    pub const EPISODE: &str = "episode";
    pub const STEP: &str = "step";
    pub const FRAME: &str = "frame";
    pub const CAMERA: &str = "camera";
    pub const ROLLBACK: &str = "rollback";
    pub const FINISH: &str = "finish";
    pub const RESYNC: &str = "resync";
    pub const REMOVED: &str = "removed";
}

/// The type each event's `data` holds, for readers that parse the stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", content = "data", rename_all = "snake_case")]
pub enum EpisodeEvent {
    Episode(EpisodeSummary),
    Step(StepEvent),
    Frame(StepEvent),
    Camera(CameraFrame),
    Rollback(RollbackResponse),
    Finish(FinishEvent),
    Resync(Resync),
    Removed(EpisodeSummary),
}

impl EpisodeEvent {
    /// The SSE `event:` name.
    pub fn name(&self) -> &'static str {
        use event_names::*;
        match self {
            EpisodeEvent::Episode(_) => EPISODE,
            EpisodeEvent::Step(_) => STEP,
            EpisodeEvent::Frame(_) => FRAME,
            EpisodeEvent::Camera(_) => CAMERA,
            EpisodeEvent::Rollback(_) => ROLLBACK,
            EpisodeEvent::Finish(_) => FINISH,
            EpisodeEvent::Resync(_) => RESYNC,
            EpisodeEvent::Removed(_) => REMOVED,
        }
    }

    /// The `data:` line: the payload alone, as JSON.
    pub fn data_json(&self) -> serde_json::Result<String> {
        match self {
            EpisodeEvent::Episode(s) | EpisodeEvent::Removed(s) => serde_json::to_string(s),
            EpisodeEvent::Step(s) | EpisodeEvent::Frame(s) => serde_json::to_string(s),
            EpisodeEvent::Camera(c) => serde_json::to_string(c),
            EpisodeEvent::Rollback(r) => serde_json::to_string(r),
            EpisodeEvent::Finish(f) => serde_json::to_string(f),
            EpisodeEvent::Resync(r) => serde_json::to_string(r),
        }
    }

    /// Reads one event back from its SSE `event:` name and `data:` text.
    pub fn parse(name: &str, data: &str) -> Result<Self, serde_json::Error> {
        let value: serde_json::Value = serde_json::from_str(data)?;
        serde_json::from_value(serde_json::json!({"event": name, "data": value}))
    }

    /// Whether the stream ends after this event.
    pub fn ends_stream(&self) -> bool {
        matches!(self, EpisodeEvent::Finish(_) | EpisodeEvent::Removed(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Action, ActionKind, AnomalyState, TimingMs};

    #[test]
    fn a_step_event_is_the_answer_with_its_pose_and_reads_back() {
        let event = EpisodeEvent::Step(StepEvent {
            pose: Pose {
                x: 1.0,
                y: 2.0,
                z: 0.0,
                yaw: 0.5,
            },
            answer: StepResponse {
                step: 3,
                frames: 4,
                action: Some(Action {
                    kind: ActionKind::Forward,
                    distance_m: Some(0.75),
                    angle_deg: None,
                    raw_text: "The next action is move forward 75 cm.".into(),
                    fallback: false,
                }),
                anomaly: Some(Anomaly {
                    state: AnomalyState::Normal,
                    fired: false,
                    r_t: None,
                    e_t: 0.9,
                    consecutive: 0,
                }),
                checkpoint: None,
                banned_answer: None,
                timing_ms: TimingMs::default(),
                attention: None,
                replayed: false,
            },
        });
        let data = event.data_json().unwrap();
        let v: serde_json::Value = serde_json::from_str(&data).unwrap();
        // Flattened: the answer's fields sit beside the pose, as in the step answer.
        assert_eq!(v["step"], 3);
        assert_eq!(v["pose"]["yaw"], 0.5);
        assert_eq!(v["action"]["kind"], "forward");
        assert_eq!(EpisodeEvent::parse(event.name(), &data).unwrap(), event);
    }

    #[test]
    fn names_match_the_serde_tags() {
        let resync = EpisodeEvent::Resync(Resync { missed: 7 });
        let tagged = serde_json::to_value(&resync).unwrap();
        assert_eq!(tagged["event"], resync.name());
        assert!(!resync.ends_stream());
        assert!(EpisodeEvent::parse("resync", "{\"missed\": 7}").is_ok());
        assert!(EpisodeEvent::parse("no_such_event", "{}").is_err());
    }
}
