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

/// Declares [`ErrorCode`] from one table: each code's wire spelling, the HTTP status it is always
/// sent with and what it means. The enum, [`ErrorCode::ALL`], [`ErrorCode::status`],
/// [`ErrorCode::as_str`] and [`ErrorCode::meaning`] all come from that table, and so do the error
/// table of `docs/http-contract.md` and the error responses of the OpenAPI document, so none of them
/// can drift from another.
macro_rules! error_codes {
    ($($(#[$attr:meta])* $variant:ident = ($status:literal, $wire:literal, $meaning:literal),)+) => {
        /// Error codes with the HTTP status each one is always sent with.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
        #[serde(rename_all = "snake_case")]
        pub enum ErrorCode {
            $(
                #[doc = concat!($status, ": ", $meaning)]
                $(#[$attr])*
                $variant,
            )+
            /// A code this client version does not know (sent by a newer server).
            #[serde(other)]
            Unknown,
        }

        impl ErrorCode {
            /// Every code a server sends (all but [`ErrorCode::Unknown`]), in declaration order:
            /// what the generated error table of the docs and the OpenAPI document list.
            pub const ALL: &'static [ErrorCode] = &[$(ErrorCode::$variant),+];

            /// The HTTP status this code is always sent with.
            pub fn status(self) -> u16 {
                match self {
                    $(ErrorCode::$variant => $status,)+
                    ErrorCode::Unknown => 500,
                }
            }

            /// The wire spelling, e.g. `"queue_full"`.
            pub fn as_str(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $wire,)+
                    ErrorCode::Unknown => "unknown",
                }
            }

            /// What the code means, one sentence for people (the docs' error table).
            pub fn meaning(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $meaning,)+
                    ErrorCode::Unknown => "a code this client version does not know (sent by a newer server)",
                }
            }
        }
    };
}

error_codes! {
    MalformedJson = (400, "malformed_json", "the body is not syntactically valid JSON, or could not be read"),
    BadBase64 = (400, "bad_base64", "`image` is not valid base64"),
    Unauthorized = (401, "unauthorized", "`/v1/*` needs `Authorization: Bearer <key>` and the key did not match"),
    EpisodeNotFound = (404, "episode_not_found", "no episode with this id (never created, deleted, or evicted after its idle TTL)"),
    NotFound = (404, "not_found", "no such route"),
    MethodNotAllowed = (405, "method_not_allowed", "the route exists but not with this method (the `Allow` header lists those it has)"),
    EpisodeBusy = (409, "episode_busy", "another request on this episode is still being processed"),
    EpisodeFinished = (409, "episode_finished", "the episode was finished; it accepts no more steps or rollbacks"),
    NoCheckpoint = (409, "no_checkpoint", "rollback asked for before any inference step established a checkpoint"),
    StaleStep = (409, "stale_step", "the step's `seq` is below the last one this episode answered: a late duplicate, not applied"),
    RollbackNotSupported = (409, "rollback_not_supported", "the episode records every head into an append-only sidecar, which cannot be rolled back"),
    PayloadTooLarge = (413, "payload_too_large", "the request body is over the server's body limit"),
    ImageTooLarge = (413, "image_too_large", "the image header declares dimensions over the limit (checked before decoding)"),
    InvalidBody = (422, "invalid_body", "the JSON is well-formed but does not match the request schema (missing field, wrong type, wrong shape); the message names the field"),
    InvalidField = (422, "invalid_field", "a field has a value outside its allowed range (blank instruction, SPL outside [0, 1], …); the message names the field"),
    InvalidImage = (422, "invalid_image", "the bytes are not a decodable PNG or JPEG image"),
    InvalidDetector = (422, "invalid_detector", "the detector config does not fit this model (head out of range, bad window, …); the message names the field"),
    FrameLimitExceeded = (422, "frame_limit_exceeded", "the episode already holds its maximum number of frames"),
    QueueFull = (429, "queue_full", "the inference queue is full; retry later"),
    EpisodeLimitExceeded = (429, "episode_limit_exceeded", "the server already holds its maximum number of live episodes"),
    CacheFull = (429, "cache_full", "the frame-feature cache is at its memory budget"),
    NotReady = (503, "not_ready", "the model has not completed its first forward pass yet"),
    DeadlineExceeded = (503, "deadline_exceeded", "the request's deadline passed before the worker could answer"),
    ShuttingDown = (503, "shutting_down", "the server is draining for shutdown"),
    StateUnavailable = (503, "state_unavailable", "the shared episode state (`serve --state redis://…`) could not be read or written; nothing was applied, retry"),
    Internal = (500, "internal", "the server or the model failed on a valid request (a server fault, never caused by the request)"),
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
        for &code in ErrorCode::ALL {
            let wire = serde_json::to_value(code).unwrap();
            assert_eq!(wire, serde_json::Value::String(code.as_str().into()));
            assert!((400..600).contains(&code.status()));
        }
        let later: ErrorCode = serde_json::from_str("\"some_future_code\"").unwrap();
        assert_eq!(later, ErrorCode::Unknown);
    }
}
