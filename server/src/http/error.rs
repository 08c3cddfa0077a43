//! The one server error answer, [`ApiError`]: an [`ErrorCode`] and a message, sent as the contract's
//! error body with the status its code maps to; and the one place every domain error (worker,
//! cache, store, episode, validation, readiness) gets its code ([`Coded`]), TGI practice. Every
//! 5xx answer is logged on the server with the message, which carries the whole cause chain.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use navheads_model::ModelError;

use crate::api::{ErrorBody, ErrorCode, ErrorDetail};
use crate::cache::CacheFull;
use crate::episode::EpisodeError;
use crate::held::HoldError;
use crate::report::chain;
use crate::shared::SharedError;
use crate::state::Unavailable;
use crate::store::StoreError;
use crate::validate::{DetectorError, ValidationError};
use crate::worker::WorkerError;

/// An error answered to a client. The message names the field, limit or episode at fault, then
/// each cause.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {message}", code.as_str())]
pub struct ApiError {
    pub code: ErrorCode,
    pub message: String,
}

/// A domain error's code, which decides its status.
pub trait Coded: std::error::Error + 'static {
    fn code(&self) -> ErrorCode;
}

impl<E: Coded> From<E> for ApiError {
    fn from(err: E) -> Self {
        ApiError::new(err.code(), chain(&err))
    }
}

impl Coded for WorkerError {
    fn code(&self) -> ErrorCode {
        match self {
            WorkerError::Starting | WorkerError::Failed(_) => ErrorCode::NotReady,
            WorkerError::Draining | WorkerError::Stopped => ErrorCode::ShuttingDown,
            WorkerError::QueueFull => ErrorCode::QueueFull,
            WorkerError::DeadlineExceeded => ErrorCode::DeadlineExceeded,
            WorkerError::Poisoned
            | WorkerError::NoAnswer
            | WorkerError::Model(_)
            | WorkerError::Panicked(_) => ErrorCode::Internal,
        }
    }
}

impl Coded for Unavailable {
    fn code(&self) -> ErrorCode {
        match self {
            Unavailable::Worker(e) => e.code(),
            Unavailable::DetectorPending => ErrorCode::NotReady,
            Unavailable::Draining => ErrorCode::ShuttingDown,
        }
    }
}

impl Coded for CacheFull {
    fn code(&self) -> ErrorCode {
        ErrorCode::CacheFull
    }
}

impl Coded for StoreError {
    fn code(&self) -> ErrorCode {
        match self {
            StoreError::NotFound(_) => ErrorCode::EpisodeNotFound,
            StoreError::Busy(_) => ErrorCode::EpisodeBusy,
            StoreError::LimitExceeded(_) => ErrorCode::EpisodeLimitExceeded,
            StoreError::Episode(e) => e.code(),
        }
    }
}

impl Coded for EpisodeError {
    fn code(&self) -> ErrorCode {
        match self {
            EpisodeError::InvalidDetector(_) => ErrorCode::InvalidDetector,
            EpisodeError::Finished(_) => ErrorCode::EpisodeFinished,
            EpisodeError::FrameLimit { .. } => ErrorCode::FrameLimitExceeded,
            EpisodeError::RollbackNotSupported(_) => ErrorCode::RollbackNotSupported,
            EpisodeError::NoCheckpoint(_) => ErrorCode::NoCheckpoint,
            EpisodeError::Invalid(e) => e.code(),
            EpisodeError::StaleStep { .. } => ErrorCode::StaleStep,
            EpisodeError::Record(..)
            | EpisodeError::AttentionShape { .. }
            | EpisodeError::TappedAttention(_)
            | EpisodeError::MissingHead(_)
            | EpisodeError::Detector(_)
            | EpisodeError::Restore(_)
            | EpisodeError::CheckpointVanished => ErrorCode::Internal,
        }
    }
}

impl Coded for SharedError {
    fn code(&self) -> ErrorCode {
        match self {
            SharedError::Unreachable(_) => ErrorCode::StateUnavailable,
            SharedError::NotFound(_) => ErrorCode::EpisodeNotFound,
            SharedError::Leased(_) | SharedError::Conflict(_) => ErrorCode::EpisodeBusy,
            SharedError::Corrupt { .. } | SharedError::Exists(_) => ErrorCode::Internal,
        }
    }
}

impl Coded for HoldError {
    fn code(&self) -> ErrorCode {
        match self {
            HoldError::Store(e) => e.code(),
            HoldError::Shared(e) => e.code(),
            HoldError::Episode(e) => e.code(),
            HoldError::Worker(e) => e.code(),
            HoldError::Cache(e) => e.code(),
            HoldError::Frame { .. } | HoldError::Task(_) => ErrorCode::Internal,
        }
    }
}

impl Coded for ValidationError {
    fn code(&self) -> ErrorCode {
        match self {
            ValidationError::Base64(_) => ErrorCode::BadBase64,
            ValidationError::Image(ModelError::ImageTooLarge { .. }) => ErrorCode::ImageTooLarge,
            ValidationError::Image(_) => ErrorCode::InvalidImage,
            ValidationError::Field(_) => ErrorCode::InvalidField,
            ValidationError::Detector(e) => e.code(),
        }
    }
}

impl Coded for DetectorError {
    fn code(&self) -> ErrorCode {
        ErrorCode::InvalidDetector
    }
}

impl ApiError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ApiError {
            code,
            message: message.into(),
        }
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Internal, message)
    }

    /// The HTTP status of this error's code.
    pub fn status(&self) -> StatusCode {
        StatusCode::from_u16(self.code.status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
    }

    fn body(&self) -> ErrorBody {
        ErrorBody {
            error: ErrorDetail {
                code: self.code,
                message: self.message.clone(),
            },
        }
    }

    /// A 5xx is the server's failure (500) or its refusal to take work (503): either way the
    /// operator must see it, not only the client. A 500 is an error; a 503 a warning.
    fn log(&self) {
        let status = self.status();
        if status == StatusCode::INTERNAL_SERVER_ERROR {
            tracing::error!(
                status = status.as_u16(),
                code = self.code.as_str(),
                "{}",
                self.message
            );
        } else if status.is_server_error() {
            tracing::warn!(
                status = status.as_u16(),
                code = self.code.as_str(),
                "{}",
                self.message
            );
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        self.log();
        let mut response = (self.status(), Json(self.body())).into_response();
        match self.code {
            ErrorCode::Unauthorized => {
                response
                    .headers_mut()
                    .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            code if retry_after(code) => {
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            }
            _ => {}
        }
        response
    }
}

/// Whether a code's answer carries `Retry-After: 1`: the refusals that clear by themselves.
pub fn retry_after(code: ErrorCode) -> bool {
    matches!(
        code,
        ErrorCode::QueueFull
            | ErrorCode::CacheFull
            | ErrorCode::EpisodeLimitExceeded
            | ErrorCode::NotReady
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn response_has_status_and_contract_body() {
        let response =
            ApiError::new(ErrorCode::QueueFull, "the inference queue is full").into_response();
        assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(response.headers()[header::RETRY_AFTER], "1");
        let bytes = axum::body::to_bytes(response.into_body(), 1 << 16)
            .await
            .unwrap();
        let body: ErrorBody = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(body.error.code, ErrorCode::QueueFull);
        assert_eq!(body.error.message, "the inference queue is full");
    }

    #[test]
    fn statuses_follow_the_contract() {
        let cases = [
            (ErrorCode::MalformedJson, 400),
            (ErrorCode::Unauthorized, 401),
            (ErrorCode::EpisodeNotFound, 404),
            (ErrorCode::EpisodeBusy, 409),
            (ErrorCode::PayloadTooLarge, 413),
            (ErrorCode::InvalidBody, 422),
            (ErrorCode::FrameLimitExceeded, 422),
            (ErrorCode::QueueFull, 429),
            (ErrorCode::NotReady, 503),
        ];
        for (code, status) in cases {
            assert_eq!(
                ApiError::new(code, "x").status().as_u16(),
                status,
                "{code:?}"
            );
        }
    }

    #[test]
    fn each_domain_error_gets_its_code_and_keeps_its_causes() {
        let cases: Vec<(ApiError, ErrorCode, &str)> = vec![
            (
                WorkerError::QueueFull.into(),
                ErrorCode::QueueFull,
                "the inference queue is full (`--queue`); retry after the current steps finish",
            ),
            (
                WorkerError::Failed(std::sync::Arc::new(crate::worker::StartError::ThreadEnded))
                    .into(),
                ErrorCode::NotReady,
                "the model failed to start: the inference thread ended during start-up",
            ),
            (
                Unavailable::Draining.into(),
                ErrorCode::ShuttingDown,
                "the server is draining for shutdown",
            ),
            (
                StoreError::Busy("ep-1".into()).into(),
                ErrorCode::EpisodeBusy,
                "episode \"ep-1\" is still processing another request; steps of one episode run in order",
            ),
            (
                StoreError::Episode(EpisodeError::Finished("ep-1".into())).into(),
                ErrorCode::EpisodeFinished,
                "episode \"ep-1\" is finished",
            ),
            (
                EpisodeError::Invalid(ValidationError::Field(crate::api::FieldError::new(
                    "spl",
                    "must be in [0, 1]",
                )))
                .into(),
                ErrorCode::InvalidField,
                "`spl`: must be in [0, 1]",
            ),
            (
                ValidationError::Image(ModelError::ImageTooLarge {
                    width: 5000,
                    height: 10,
                    max_width: 4096,
                    max_height: 4096,
                })
                .into(),
                ErrorCode::ImageTooLarge,
                "`image`: image is 5000x10, the limit is 4096x4096",
            ),
            (
                EpisodeError::MissingHead((3, 1)).into(),
                ErrorCode::Internal,
                "the model returned no attention for head [3, 1]",
            ),
        ];
        for (error, code, message) in cases {
            assert_eq!((error.code, error.message.as_str()), (code, message));
        }
    }

    /// A log sink for one test's subscriber.
    #[derive(Clone, Default)]
    struct Captured(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

    impl std::io::Write for Captured {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }

        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn every_5xx_is_logged_on_the_server_with_its_cause_chain() {
        let sink = Captured::default();
        let writer = sink.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .finish();
        tracing::subscriber::with_default(subscriber, || {
            let model = WorkerError::Model(ModelError::InvalidRequest(
                "the history holds no frame".into(),
            ));
            let _ = ApiError::from(model).into_response();
            let panic = crate::report::Panic::from_payload(&"index 7 out of range");
            let _ = ApiError::from(WorkerError::Panicked(panic)).into_response();
            let _ = ApiError::from(Unavailable::Draining).into_response();
            let _ = ApiError::from(StoreError::NotFound("ep-404".into())).into_response();
        });
        let log = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
        let line = |needle: &str| {
            log.lines()
                .find(|l| l.contains(needle))
                .unwrap_or_else(|| panic!("no log line with {needle:?} in\n{log}"))
        };
        let model =
            line("the model failed on this step: invalid request: the history holds no frame");
        assert!(
            model.contains("ERROR") && model.contains("internal"),
            "{model}"
        );
        let panic = line("the model panicked on this step: index 7 out of range");
        assert!(panic.contains("ERROR") && panic.contains("500"), "{panic}");
        let draining = line("the server is draining for shutdown");
        assert!(
            draining.contains("WARN") && draining.contains("shutting_down"),
            "{draining}"
        );
        assert!(
            !log.contains("ep-404"),
            "a 4xx is the client's: not logged\n{log}"
        );
    }

    #[test]
    fn unauthorized_asks_for_a_bearer_token() {
        let response = ApiError::new(ErrorCode::Unauthorized, "no key").into_response();
        assert_eq!(response.headers()[header::WWW_AUTHENTICATE], "Bearer");
    }
}
