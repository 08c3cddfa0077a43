//! The HTTP contract v1 as plain wire types (`shared/DESIGN.md`, "HTTP contract (v1)").
//!
//! Everything a robot-side client needs to talk to `navheads serve`: request and response bodies,
//! the error body and its codes, route paths. Deliberately free of model and detector types so the
//! contract stays stable while those crates change; the server converts at its edge.
//!
//! Units: metres, radians (`yaw`), degrees only in `angle_deg` (NaVILA's own text unit),
//! milliseconds in `timing_ms`. Robot frame: x forward, y left, yaw counter-clockwise.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Route paths of the contract, shared by the server's router and clients.
pub mod routes {
    pub const HEALTHZ: &str = "/healthz";
    pub const READYZ: &str = "/readyz";
    pub const METRICS: &str = "/metrics";
    pub const OPENAPI: &str = "/openapi.json";
    pub const MODEL: &str = "/v1/model";
    pub const EPISODES: &str = "/v1/episodes";
    pub const EPISODE: &str = "/v1/episodes/{id}";
    pub const STEPS: &str = "/v1/episodes/{id}/steps";
    pub const ROLLBACK: &str = "/v1/episodes/{id}/rollback";
    pub const FINISH: &str = "/v1/episodes/{id}/finish";

    /// A templated route with its `{id}` filled in.
    pub fn episode_path(template: &str, id: &str) -> String {
        template.replace("{id}", id)
    }
}

/// Every error: `{"error": {"code": "snake_case", "message": "…"}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// The machine-readable code and a message for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorDetail {
    pub code: ErrorCode,
    /// What was wrong, naming the field or limit at fault.
    pub message: String,
}

/// Error codes with the HTTP status each one is always sent with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// 400: the body is not syntactically valid JSON.
    MalformedJson,
    /// 400: `image` is not valid base64.
    BadBase64,
    /// 401: `/v1/*` needs `Authorization: Bearer <key>` and the key did not match.
    Unauthorized,
    /// 404: no episode with this id (never created, deleted, or evicted after its idle TTL).
    EpisodeNotFound,
    /// 404: no such route.
    NotFound,
    /// 405: the route exists but not with this method.
    MethodNotAllowed,
    /// 409: another request on this episode is still being processed.
    EpisodeBusy,
    /// 409: the episode was finished; it accepts no more steps or rollbacks.
    EpisodeFinished,
    /// 409: rollback asked for before any inference step established a checkpoint.
    NoCheckpoint,
    /// 409: the episode records every head into an append-only sidecar, which cannot be rolled back.
    RollbackNotSupported,
    /// 413: the request body is over the server's body limit.
    PayloadTooLarge,
    /// 413: the image header declares dimensions over the limit (checked before decoding).
    ImageTooLarge,
    /// 422: the JSON is well-formed but does not match the request schema (missing field, wrong type).
    InvalidBody,
    /// 422: a field has a value outside its allowed range (empty instruction, non-finite pose, …).
    InvalidField,
    /// 422: the bytes are not a decodable PNG or JPEG image.
    InvalidImage,
    /// 422: the detector config is invalid for this model (head out of range, bad window, …).
    InvalidDetector,
    /// 422: the episode already holds its maximum number of frames.
    FrameLimitExceeded,
    /// 429: the inference queue is full; retry later.
    QueueFull,
    /// 429: the server already holds its maximum number of live episodes.
    EpisodeLimitExceeded,
    /// 429: the frame-feature cache is at its memory budget.
    CacheFull,
    /// 503: the model has not completed its first forward pass yet.
    NotReady,
    /// 503: the request's deadline passed before the worker could answer.
    DeadlineExceeded,
    /// 503: the server is draining for shutdown.
    ShuttingDown,
    /// 500: the model failed on a valid input (a server fault, never caused by the request).
    Internal,
    /// A code this client version does not know (sent by a newer server).
    #[serde(other)]
    Unknown,
}

impl ErrorCode {
    /// The HTTP status this code is always sent with.
    pub fn status(self) -> u16 {
        use ErrorCode::*;
        match self {
            MalformedJson | BadBase64 => 400,
            Unauthorized => 401,
            EpisodeNotFound | NotFound => 404,
            MethodNotAllowed => 405,
            EpisodeBusy | EpisodeFinished | NoCheckpoint | RollbackNotSupported => 409,
            PayloadTooLarge | ImageTooLarge => 413,
            InvalidBody | InvalidField | InvalidImage | InvalidDetector | FrameLimitExceeded => 422,
            QueueFull | EpisodeLimitExceeded | CacheFull => 429,
            NotReady | DeadlineExceeded | ShuttingDown => 503,
            Internal | Unknown => 500,
        }
    }

    /// The wire spelling, e.g. `"queue_full"`.
    pub fn as_str(self) -> &'static str {
        use ErrorCode::*;
        match self {
            MalformedJson => "malformed_json",
            BadBase64 => "bad_base64",
            Unauthorized => "unauthorized",
            EpisodeNotFound => "episode_not_found",
            NotFound => "not_found",
            MethodNotAllowed => "method_not_allowed",
            EpisodeBusy => "episode_busy",
            EpisodeFinished => "episode_finished",
            NoCheckpoint => "no_checkpoint",
            RollbackNotSupported => "rollback_not_supported",
            PayloadTooLarge => "payload_too_large",
            ImageTooLarge => "image_too_large",
            InvalidBody => "invalid_body",
            InvalidField => "invalid_field",
            InvalidImage => "invalid_image",
            InvalidDetector => "invalid_detector",
            FrameLimitExceeded => "frame_limit_exceeded",
            QueueFull => "queue_full",
            EpisodeLimitExceeded => "episode_limit_exceeded",
            CacheFull => "cache_full",
            NotReady => "not_ready",
            DeadlineExceeded => "deadline_exceeded",
            ShuttingDown => "shutting_down",
            Internal => "internal",
            Unknown => "unknown",
        }
    }
}

/// `GET /healthz`: the process is up (liveness only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HealthResponse {
    /// Always `"ok"`.
    pub status: String,
}

/// `GET /readyz` when ready: the model has completed a real forward pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReadyResponse {
    /// Always `"ready"` (not ready is a 503 error body with code `not_ready`).
    pub status: String,
}

/// A robot pose in the world frame of the episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Pose {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Metres; 0 when omitted (ground robots).
    #[serde(default)]
    pub z: f64,
    /// Radians, counter-clockwise.
    pub yaw: f64,
}

/// Which way R_t must cross τ to count as anomalous.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// Anomalous when R_t > τ (attention disperses: the paper's case).
    Above,
    /// Anomalous when R_t < τ.
    Below,
}

/// The detector's parameters (K heads, W, P, τ), as in `study sweep`'s `best_config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DetectorSpec {
    /// The navigation heads as `[layer, head]` pairs (0-based); K = their number.
    pub heads: Vec<[usize; 2]>,
    /// W: number of past steps in the entropy buffer that R_t is relative to.
    pub window: usize,
    /// P: consecutive anomalous steps before the alarm fires.
    pub patience: usize,
    /// τ: the threshold on R_t.
    pub threshold: f64,
    /// Which side of τ is anomalous; the server's default (`above`) when omitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction: Option<Direction>,
}

/// Which tapped attention matrices the episode log keeps per step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RecordHeads {
    /// Only the detector's heads (their entropies go into the JSONL log).
    #[default]
    Selected,
    /// Every head of every layer, in a safetensors sidecar (what head selection needs; slow).
    All,
}

/// `POST /v1/episodes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CreateEpisodeRequest {
    /// The navigation instruction, verbatim.
    pub instruction: String,
    /// Per-episode detector; the server's when omitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detector: Option<DetectorSpec>,
    /// `selected` (default) or `all`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_heads: Option<RecordHeads>,
    /// After a rollback, ban the checkpoint step's answer once (default true).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ban_after_rollback: Option<bool>,
    /// The dataset episode this run follows (an R2R `episode_id`), written to the log header so
    /// `navheads study label` finds its reference path; the server's id is used when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_episode_id: Option<String>,
}

/// 201 answer to `POST /v1/episodes`: the id and the settings in force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CreateEpisodeResponse {
    pub episode_id: String,
    pub instruction: String,
    /// The detector this episode runs (the server's or its own), direction filled in.
    pub detector: DetectorSpec,
    pub record_heads: RecordHeads,
    pub ban_after_rollback: bool,
    /// Frames this episode may hold before steps are refused with `frame_limit_exceeded`.
    pub max_frames: usize,
}

/// How the answer is decoded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Decoding {
    /// Only NaVILA's action sentences can be produced (default).
    #[default]
    Constrained,
    /// Unconstrained greedy decoding, as NaVILA's own evaluation does.
    Free,
}

/// `POST /v1/episodes/{id}/steps`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepRequest {
    /// The current RGB frame, base64 PNG or JPEG (a `data:image/…;base64,` prefix is accepted).
    pub image: String,
    /// The robot's pose when the frame was taken.
    pub pose: Pose,
    /// false: only append the frame to the history (a queued primitive, as NaVILA does); default true.
    #[serde(default = "default_true")]
    pub infer: bool,
    /// Default `constrained`.
    #[serde(default)]
    pub decoding: Decoding,
    /// Add the tapped frame × instruction matrices to the answer; default false.
    #[serde(default)]
    pub return_attention: bool,
}

fn default_true() -> bool {
    true
}

/// A NaVILA mid-level action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    Forward,
    TurnLeft,
    TurnRight,
    Stop,
}

/// The parsed action and the text it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Action {
    pub kind: ActionKind,
    /// Metres, for `forward`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f64>,
    /// Degrees, positive, for `turn_left` / `turn_right`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_deg: Option<f64>,
    /// The model's answer as decoded.
    pub raw_text: String,
    /// true when `raw_text` named no action and `kind` is the fallback (forward 0.25 m, as HiVLA
    /// maps an unparsed answer); only possible with `decoding: free`.
    #[serde(default)]
    pub fallback: bool,
}

/// Detector state after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AnomalyState {
    Normal,
    Anomaly,
}

/// The anomaly block of a step answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Anomaly {
    pub state: AnomalyState,
    /// true only at the step where the alarm fires (patience reached).
    pub fired: bool,
    /// R_t (Eq. 5): E_t over the mean of the previous W values of E; `null` during the warm-up
    /// (until W earlier values are buffered).
    pub r_t: Option<f64>,
    /// E_t: the mean normalized entropy of the K heads at this step.
    pub e_t: f64,
    /// Consecutive steps R_t has been on the anomalous side of τ.
    pub consecutive: usize,
}

/// The last safe state: where a rollback returns to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Checkpoint {
    /// The inference step the checkpoint was taken at (0 = before any step).
    pub step: u64,
    /// The pose posted with that step's frame.
    pub pose: Pose,
    /// Frames in the history at the checkpoint (what a rollback truncates to).
    pub frames: usize,
}

/// Time spent per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TimingMs {
    /// Image decode, preprocessing, SigLIP and projector for the new frame.
    pub vision: f64,
    /// LLM prefill and decoding.
    pub llm: f64,
    /// Detector update.
    pub detect: f64,
    /// Waiting in the inference queue.
    pub queue: f64,
    /// Whole request, as seen by the server.
    pub total: f64,
}

/// Tapped frame × instruction attention: `A[k][j]` = mean attention of instruction token j over
/// frame k's 196 tokens, per head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Attention {
    /// `[layer, head]` of each matrix, in `values` order.
    pub heads: Vec<[usize; 2]>,
    /// T: frames per step (8).
    pub frames: usize,
    /// N: instruction tokens.
    pub tokens: usize,
    /// `[head][frame][token]`.
    pub values: Vec<Vec<Vec<f32>>>,
}

/// 200 answer to a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepResponse {
    /// 0-based index of this inference step, as in the episode log; for `infer: false`, the index
    /// the next inference step will get.
    pub step: u64,
    /// Frames in the history after this request.
    pub frames: usize,
    /// The action; absent for `infer: false`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<Action>,
    /// The detector's verdict; absent for `infer: false`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anomaly: Option<Anomaly>,
    /// The safe checkpoint after this step; absent until the detector has recorded one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<Checkpoint>,
    /// The answer sentence that was banned for this step (the first step after a rollback).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub banned_answer: Option<String>,
    pub timing_ms: TimingMs,
    /// Only with `return_attention: true` on an inference step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attention: Option<Attention>,
}

/// 200 answer to `POST /v1/episodes/{id}/rollback`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RollbackResponse {
    /// The checkpoint restored (drive back to its pose).
    pub checkpoint: Checkpoint,
    /// The index the next inference step will get (`checkpoint.step + 1`).
    pub next_step: u64,
    /// History length after the rollback (= `checkpoint.frames`).
    pub frames: usize,
    /// The answer the next inference step may not give, if the episode bans after rollback.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub banned_answer: Option<String>,
}

/// `POST /v1/episodes/{id}/finish`: the outcome, written to the episode summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FinishRequest {
    /// Whether the episode reached its goal.
    pub success: bool,
    /// Success weighted by path length, in [0, 1].
    pub spl: f64,
    /// Any further metrics (e.g. `ndtw`, `distance_to_goal`), kept verbatim in the summary.
    #[serde(flatten)]
    #[schema(value_type = Object)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// 200 answer to finish.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FinishResponse {
    pub episode_id: String,
    /// Inference steps run, rolled-back ones included.
    pub steps: u64,
    /// Frames posted (including `infer: false` ones and frames later rolled back).
    pub frames_posted: u64,
    /// Times the alarm fired.
    pub anomalies_fired: u64,
    pub rollbacks: u64,
    /// The JSONL log of the episode, when the server logs (`--log-dir`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_path: Option<String>,
}

/// Whether an episode still accepts steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeStatus {
    Active,
    Finished,
}

/// One request in an episode's trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EpisodeResponse {
    pub episode_id: String,
    pub instruction: String,
    pub status: EpisodeStatus,
    /// The index the next inference step will get (= inference steps in the current history).
    pub next_step: u64,
    pub frames: usize,
    /// Memory held by this episode's cached frame features, bytes.
    pub cache_bytes: usize,
    pub detector: DetectorSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<Checkpoint>,
    /// The last inference step's verdict.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anomaly: Option<Anomaly>,
    /// The most recent events, oldest first (at most the server's trace cap, 1,000).
    pub trace: Vec<TraceEvent>,
}

/// 200 answer to `GET /v1/model`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelResponse {
    /// Model name, e.g. `navila-llama3-8b-8f`, or `embedded-tiny`.
    pub name: String,
    /// Where it was loaded from (directory, hub id, or `embedded`).
    pub source: String,
    /// true for the built-in tiny model, whose actions are meaningless.
    pub embedded_tiny: bool,
    pub dtype: String,
    pub device: String,
    /// The model's config summary (layers, heads, hidden size, …) as the model crate reports it.
    #[schema(value_type = Object)]
    pub config: serde_json::Value,
    /// The server's default detector.
    pub detector: DetectorSpec,
    /// Memory one cached frame holds, bytes (0 until the first frame is encoded).
    pub frame_bytes: usize,
    /// Frames an episode may hold.
    pub max_frames: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_body_has_the_contract_shape() {
        let body = ErrorBody {
            error: ErrorDetail {
                code: ErrorCode::QueueFull,
                message: "full".into(),
            },
        };
        assert_eq!(
            serde_json::to_value(&body).unwrap(),
            serde_json::json!({"error": {"code": "queue_full", "message": "full"}})
        );
    }

    #[test]
    fn every_code_spells_as_serde_does_and_unknown_codes_parse() {
        use ErrorCode::*;
        for code in [
            MalformedJson,
            BadBase64,
            Unauthorized,
            EpisodeNotFound,
            NotFound,
            MethodNotAllowed,
            EpisodeBusy,
            EpisodeFinished,
            NoCheckpoint,
            RollbackNotSupported,
            PayloadTooLarge,
            ImageTooLarge,
            InvalidBody,
            InvalidField,
            InvalidImage,
            InvalidDetector,
            FrameLimitExceeded,
            QueueFull,
            EpisodeLimitExceeded,
            CacheFull,
            NotReady,
            DeadlineExceeded,
            ShuttingDown,
            Internal,
        ] {
            let wire = serde_json::to_value(code).unwrap();
            assert_eq!(wire, serde_json::Value::String(code.as_str().into()));
            assert!((400..600).contains(&code.status()));
        }
        let later: ErrorCode = serde_json::from_str("\"some_future_code\"").unwrap();
        assert_eq!(later, Unknown);
    }

    #[test]
    fn step_request_defaults() {
        let req: StepRequest =
            serde_json::from_str(r#"{"image": "AAAA", "pose": {"x": 1.0, "y": 2.0, "yaw": 0.5}}"#)
                .unwrap();
        assert!(req.infer);
        assert_eq!(req.decoding, Decoding::Constrained);
        assert!(!req.return_attention);
        assert_eq!(req.pose.z, 0.0);
    }

    #[test]
    fn detector_spec_wire_form() {
        let spec: DetectorSpec = serde_json::from_str(
            r#"{"heads": [[21, 12], [16, 1]], "window": 10, "patience": 9, "threshold": 0.95, "direction": "above"}"#,
        )
        .unwrap();
        assert_eq!(spec.heads, vec![[21, 12], [16, 1]]);
        assert_eq!(spec.direction, Some(Direction::Above));
    }

    #[test]
    fn finish_keeps_extra_metrics() {
        let req: FinishRequest =
            serde_json::from_str(r#"{"success": true, "spl": 0.8, "ndtw": 0.7}"#).unwrap();
        assert_eq!(req.extra["ndtw"], serde_json::json!(0.7));
        let back = serde_json::to_value(&req).unwrap();
        assert_eq!(back["ndtw"], serde_json::json!(0.7));
    }

    #[test]
    fn step_response_omits_absent_blocks() {
        let resp = StepResponse {
            step: 0,
            frames: 1,
            action: None,
            anomaly: None,
            checkpoint: Some(Checkpoint {
                step: 0,
                pose: Pose {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    yaw: 0.0,
                },
                frames: 0,
            }),
            banned_answer: None,
            timing_ms: TimingMs::default(),
            attention: None,
        };
        let v = serde_json::to_value(&resp).unwrap();
        assert!(v.get("action").is_none());
        assert!(v.get("attention").is_none());
        let back: StepResponse = serde_json::from_value(v).unwrap();
        assert_eq!(back, resp);
    }
}
