//! The one server error type: an [`ErrorCode`] and a message, sent as the contract's error body with
//! the status its code maps to (TGI practice: one place decides status and shape).

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::api::{ErrorBody, ErrorCode, ErrorDetail};

/// An error answered to a client. The message names the field, limit or episode at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {message}", code.as_str())]
pub struct ApiError {
    pub code: ErrorCode,
    pub message: String,
}

impl ApiError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ApiError {
            code,
            message: message.into(),
        }
    }

    pub fn episode_not_found(id: &str) -> Self {
        Self::new(
            ErrorCode::EpisodeNotFound,
            format!("no episode {id:?} (never created, deleted, or evicted after its idle TTL)"),
        )
    }

    pub fn episode_busy(id: &str) -> Self {
        Self::new(
            ErrorCode::EpisodeBusy,
            format!(
                "episode {id:?} is still processing another request; steps of one episode run in order"
            ),
        )
    }

    pub fn invalid_field(field: &str, message: impl std::fmt::Display) -> Self {
        Self::new(ErrorCode::InvalidField, format!("`{field}`: {message}"))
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
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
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
    fn unauthorized_asks_for_a_bearer_token() {
        let response = ApiError::new(ErrorCode::Unauthorized, "no key").into_response();
        assert_eq!(response.headers()[header::WWW_AUTHENTICATE], "Bearer");
    }
}
