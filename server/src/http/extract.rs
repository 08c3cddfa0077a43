//! The JSON body extractor: the body limit and every parse failure become contract errors
//! (axum's own `Json` answers plain text and insists on a content type).

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Path, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use serde::de::DeserializeOwned;

use super::error::ApiError;
use crate::api::ErrorCode;

/// A request body parsed as JSON whatever its content type (robots and `curl -d` send it without
/// `application/json` often enough that refusing would help nobody).
#[derive(Debug)]
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        let bytes = Bytes::from_request(req, state).await.map_err(|rejection| {
            if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    ErrorCode::PayloadTooLarge,
                    "request body is over the server's body limit (`--body-limit-mib`)",
                )
            } else {
                ApiError::new(
                    ErrorCode::MalformedJson,
                    format!("cannot read the request body: {}", rejection.body_text()),
                )
            }
        })?;
        parse_json(&bytes).map(ApiJson)
    }
}

/// The `{id}` of an episode route (a path that does not decode names no episode: 404).
#[derive(Debug)]
pub struct EpisodeId(pub String);

impl<S: Send + Sync> FromRequestParts<S> for EpisodeId {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        Path::<String>::from_request_parts(parts, state)
            .await
            .map(|Path(id)| EpisodeId(id))
            .map_err(|e| {
                ApiError::new(
                    ErrorCode::EpisodeNotFound,
                    format!(
                        "the episode id in the path is unreadable: {}",
                        e.body_text()
                    ),
                )
            })
    }
}

/// Parses a body: bad syntax is 400 `malformed_json`; JSON that does not match the schema (missing
/// field, wrong type, wrong shape, unknown enum value) is 422 `invalid_body` naming the field's
/// path (`detector.heads[0]`). The syntax is checked first, on its own, so that no shape error can
/// ever be reported as a syntax error.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| {
        ApiError::new(
            ErrorCode::MalformedJson,
            format!("request body is not valid JSON: {e}"),
        )
    })?;
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let message = if path == "." {
            format!("request body does not match the schema: {}", e.inner())
        } else {
            format!(
                "request body does not match the schema: `{path}`: {}",
                e.inner()
            )
        };
        ApiError::new(ErrorCode::InvalidBody, message)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::CreateEpisodeRequest;

    #[test]
    fn syntax_is_400_and_schema_is_422() {
        let cases: [(&[u8], ErrorCode); 5] = [
            (b"{\"instruction\": ", ErrorCode::MalformedJson),
            (b"", ErrorCode::MalformedJson),
            (b"not json", ErrorCode::MalformedJson),
            (b"{}", ErrorCode::InvalidBody),
            (b"{\"instruction\": 3}", ErrorCode::InvalidBody),
        ];
        for (body, code) in cases {
            let err = parse_json::<CreateEpisodeRequest>(body).unwrap_err();
            assert_eq!(err.code, code, "{}", String::from_utf8_lossy(body));
        }
        let err = parse_json::<CreateEpisodeRequest>(b"{}").unwrap_err();
        assert!(err.message.contains("instruction"), "{}", err.message);
    }

    #[test]
    fn a_wrong_shape_deep_inside_is_422_naming_its_path() {
        let heads = ["7"; 13].join(", ");
        let body = format!(
            r#"{{"instruction": "go", "detector": {{"heads": [[{heads}]], "window": 2, "patience": 1, "threshold": 1}}}}"#
        );
        let err = parse_json::<CreateEpisodeRequest>(body.as_bytes()).unwrap_err();
        assert_eq!(err.code, ErrorCode::InvalidBody, "{}", err.message);
        assert!(
            err.message
                .contains("`detector.heads[0]`: invalid length 13, expected a [layer, head] pair"),
            "{}",
            err.message
        );
        let err =
            parse_json::<CreateEpisodeRequest>(br#"{"instruction": "go", "record_heads": "some"}"#)
                .unwrap_err();
        assert!(err.message.contains("`record_heads`"), "{}", err.message);
    }

    #[test]
    fn valid_body_parses() {
        let req: CreateEpisodeRequest = parse_json(br#"{"instruction": "go"}"#).unwrap();
        assert_eq!(req.instruction, "go");
    }
}
