//! A step (a frame and a pose in, an action and the detector's verdict out) and a rollback.

use serde::{Deserialize, Serialize};

use crate::{Action, FieldError, Pose};

/// How the answer is decoded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum Decoding {
    /// Only NaVILA's action sentences can be produced (default).
    #[default]
    Constrained,
    /// Unconstrained greedy decoding, as NaVILA's own evaluation does.
    Free,
}

/// `POST /v1/episodes/{id}/steps`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(example = json!({
    "image": "iVBORw0KGgoAAAANSUhEUgAAAAIAAAACCAIAAAD91JpzAAAAEklEQVR4nGM4UaEhF7WAAUIBACQ6BQGeGTxoAAAAAElFTkSuQmCC",
    "pose": {"x": 1.5, "y": -0.25, "z": 0.0, "yaw": 0.3}
})))]
pub struct StepRequest {
    /// The current RGB frame, base64 PNG or JPEG (a `data:image/…;base64,` prefix is accepted).
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::image))]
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
    /// The client's number for this step, counting up across the episode (0, 1, 2, … whether or
    /// not a rollback came between). Optional; with it a resent step is answered once: the same
    /// `seq` as the last step answered gets that answer again (`replayed: true`, the resent frame
    /// is not looked at), a lower one is refused (409 `stale_step`). Send the same `seq` again when
    /// an answer never arrived (a timeout, a gateway error) and the next number once one did.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::detector::optional_whole_number"
    )]
    pub seq: Option<u64>,
}

impl StepRequest {
    /// Every coordinate of the pose finite (JSON has no NaN or infinity, but a client built on these
    /// types can still hold them). The image is checked when it is decoded.
    pub fn validate(&self) -> Result<(), FieldError> {
        let p = &self.pose;
        for (field, v) in [
            ("pose.x", p.x),
            ("pose.y", p.y),
            ("pose.z", p.z),
            ("pose.yaw", p.yaw),
        ] {
            if !v.is_finite() {
                return Err(FieldError::new(
                    field,
                    format!("must be a finite number, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

fn default_true() -> bool {
    true
}

/// Detector state after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum AnomalyState {
    Normal,
    Anomaly,
}

/// The anomaly block of a step answer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Checkpoint {
    /// The inference step the checkpoint was taken at (0 = before any step).
    pub step: u64,
    /// The pose posted with that step's frame.
    pub pose: Pose,
    /// Frames in the history at the checkpoint (what a rollback truncates to).
    pub frames: usize,
}

/// Time spent per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
    /// true when this is the stored answer to a step already answered (the request repeated the
    /// last `seq`): nothing was applied again. Absent (false) otherwise.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub replayed: bool,
}

/// 200 answer to `POST /v1/episodes/{id}/rollback`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_request_defaults() {
        let req: StepRequest =
            serde_json::from_str(r#"{"image": "AAAA", "pose": {"x": 1.0, "y": 2.0, "yaw": 0.5}}"#)
                .unwrap();
        assert!(req.infer);
        assert_eq!(req.decoding, Decoding::Constrained);
        assert!(!req.return_attention);
        assert_eq!(req.pose.z, 0.0);
        assert_eq!(req.seq, None);
    }

    #[test]
    fn seq_is_a_whole_number_however_json_spells_it() {
        let parse = |seq: &str| {
            serde_json::from_str::<StepRequest>(&format!(
                r#"{{"image": "AAAA", "pose": {{"x": 0, "y": 0, "yaw": 0}}, "seq": {seq}}}"#
            ))
            .map(|r| r.seq)
        };
        assert_eq!(parse("7").unwrap(), Some(7));
        assert_eq!(parse("13760.0").unwrap(), Some(13760));
        assert_eq!(parse("null").unwrap(), None);
        assert!(parse("-1").is_err());
        assert!(parse("1.5").is_err());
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
            replayed: false,
        };
        let v = serde_json::to_value(&resp).unwrap();
        assert!(v.get("action").is_none());
        assert!(v.get("attention").is_none());
        let back: StepResponse = serde_json::from_value(v).unwrap();
        assert_eq!(back, resp);
    }
}
