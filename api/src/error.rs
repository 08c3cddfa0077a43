//! The error body every failure carries, and the one map from error code to HTTP status.

use serde::{Deserialize, Serialize};

/// Every error: `{"error": {"code": "snake_case", "message": "…"}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// The machine-readable code and a message for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorDetail {
    pub code: ErrorCode,
    /// What was wrong, naming the field or limit at fault.
    pub message: String,
}

/// Error codes with the HTTP status each one is always sent with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
    /// Every code a server sends (all but [`ErrorCode::Unknown`]), in declaration order: what the
    /// generated error table of the docs and the OpenAPI document list.
    pub const ALL: [ErrorCode; 24] = {
        use ErrorCode::*;
        [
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
        ]
    };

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
        for code in ErrorCode::ALL {
            let wire = serde_json::to_value(code).unwrap();
            assert_eq!(wire, serde_json::Value::String(code.as_str().into()));
            assert!((400..600).contains(&code.status()));
        }
        let later: ErrorCode = serde_json::from_str("\"some_future_code\"").unwrap();
        assert_eq!(later, ErrorCode::Unknown);
    }
}
