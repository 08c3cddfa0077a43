//! The HTTP layer: the router and what runs around every route, the handlers, the extractors, the
//! one error answer and the OpenAPI document. The OpenAPI document is generated from the handlers'
//! own annotations (utoipa-axum registers route and documentation together, so they cannot
//! drift); [`openapi`] completes it with each route's errors, security and links.
//!
//! | module | what |
//! |---|---|
//! | [`service`] | `/` (the front door), `/healthz`, `/readyz`, `/metrics`, `/openapi.json` |
//! | [`episodes`] | `/v1/model` and the episode routes a robot drives |
//! | [`live`] | the episode list and each episode's Server-Sent Events |
//! | [`ui`] | the dashboard page at `/ui`, embedded in the binary |
//! | [`extract`] | the JSON body and path extractors (body limit, 400 vs 422) |
//! | [`error`] | [`ApiError`] and the one map from every domain error to its code |
//! | [`openapi`] | completes the document: each route's errors, security with `--api-key`, links, the model's bounds |

mod episodes;
pub mod error;
mod extract;
mod live;
pub mod openapi;
mod service;
mod ui;

use std::sync::Arc;
use std::time::Instant;

use axum::body::Body;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderValue, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::Router;
use http_body_util::BodyExt;
use tracing::Instrument;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api::{ErrorBody, ErrorCode};
use crate::state::AppState;
use error::ApiError;

type St = State<Arc<AppState>>;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "navheads HTTP action API",
        version = "1",
        description = "NaVILA actions with attention-head anomaly detection, safe checkpoints and rollback. \
                       Errors are always {\"error\": {\"code\", \"message\"}}."
    ),
    components(schemas(ErrorBody, ErrorCode)),
    tags((name = "service", description = "the front door, health, readiness, metrics, this document"),
         (name = "episodes", description = "the action API a robot drives"))
)]
struct ApiDoc;

/// The whole app: routes, auth on `/v1/*`, body limit, metrics, JSON 404/405. Also returns the
/// OpenAPI document of exactly these routes.
pub fn router(state: Arc<AppState>) -> (Router, utoipa::openapi::OpenApi) {
    let v1 = OpenApiRouter::new()
        .routes(routes!(episodes::get_model))
        .routes(routes!(episodes::create_episode, live::list_episodes))
        .routes(routes!(episodes::get_episode, episodes::delete_episode))
        .routes(routes!(episodes::post_step))
        .routes(routes!(episodes::rollback))
        .routes(routes!(episodes::finish))
        .routes(routes!(live::episode_events))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            require_api_key,
        ));
    let (router, openapi) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(service::index))
        .routes(routes!(service::healthz))
        .routes(routes!(service::readyz))
        .routes(routes!(service::metrics))
        .routes(routes!(service::openapi_json))
        .merge(v1)
        .split_for_parts();
    let router = ui::routes(router)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::extract::DefaultBodyLimit::max(
            state.config.body_limit,
        ))
        .layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            read_whole_body,
        ))
        .layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            track_request,
        ))
        .with_state(state);
    (router, openapi)
}

async fn not_found(req: Request) -> ApiError {
    ApiError::new(
        ErrorCode::NotFound,
        format!("no route {} {}", req.method(), req.uri().path()),
    )
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        ErrorCode::MethodNotAllowed,
        format!("{} is not allowed on {}", req.method(), req.uri().path()),
    )
}

/// Reads every request body to its end (under the body limit) before any handler or check runs.
/// A request refused early (401, 404, 409) with its body unread would otherwise make hyper drop
/// the keep-alive connection without saying so, and the client's next request on it fails with
/// EOF.
///
/// A body over the limit is answered 413 at once: before a byte of it is read when its
/// `Content-Length` says so (a client waiting on `Expect: 100-continue` then never sends it), else
/// as soon as the bytes read pass the limit. Either way the rest of the body is then read and
/// discarded in the background ([`discard_rest`]), so a client that writes its whole body before
/// reading, as Python's urllib and requests do, reads the 413 instead of a broken pipe.
async fn read_whole_body(State(state): St, req: Request, next: Next) -> Response {
    let (parts, mut body) = req.into_parts();
    let limit = state.config.body_limit;
    let declared = parts
        .headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    let waits_for_continue = parts
        .headers
        .get(header::EXPECT)
        .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
    if declared.is_some_and(|n| n > limit as u64) {
        let rest = if waits_for_continue { None } else { Some(body) };
        return too_large(limit, rest);
    }
    let mut kept: Vec<u8> = Vec::with_capacity(declared.map_or(0, |n| n as usize).min(limit));
    while let Some(frame) = body.frame().await {
        let frame = match frame {
            Ok(frame) => frame,
            Err(e) => {
                let mut response = ApiError::new(
                    ErrorCode::MalformedJson,
                    format!("cannot read the request body: {e}"),
                )
                .into_response();
                close_after(&mut response);
                return response;
            }
        };
        let Ok(data) = frame.into_data() else {
            continue;
        };
        if kept.len() + data.len() > limit {
            return too_large(limit, Some(body));
        }
        kept.extend_from_slice(&data);
    }
    next.run(Request::from_parts(parts, Body::from(kept))).await
}

/// The 413 for a body over `limit`; `rest` is what is left of the body to discard.
fn too_large(limit: usize, rest: Option<Body>) -> Response {
    if let Some(rest) = rest {
        tokio::spawn(discard_rest(rest));
    }
    let mut response = ApiError::new(
        ErrorCode::PayloadTooLarge,
        format!(
            "request body is over the server's body limit of {limit} bytes (`--body-limit-mib`)"
        ),
    )
    .into_response();
    close_after(&mut response);
    response
}

fn close_after(response: &mut Response) {
    response
        .headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
}

/// Most an oversized body is read past the 413 ([`discard_rest`]): enough for a client sending a
/// few hundred MiB by mistake to read its answer, not an unbounded sink.
const DISCARD_BYTES: usize = 1 << 30;
/// Longest an oversized body is read past the 413.
const DISCARD_TIME: std::time::Duration = std::time::Duration::from_secs(30);

/// Reads and drops the rest of an oversized body, up to [`DISCARD_BYTES`] or [`DISCARD_TIME`],
/// whichever comes first. While it reads, the connection stays open, so the client's writes
/// succeed and it goes on to read the 413 already sent; then the connection closes cleanly.
async fn discard_rest(mut body: Body) {
    let deadline = tokio::time::Instant::now() + DISCARD_TIME;
    let mut seen = 0usize;
    while let Ok(Some(Ok(frame))) = tokio::time::timeout_at(deadline, body.frame()).await {
        seen = seen.saturating_add(frame.data_ref().map_or(0, |d| d.len()));
        if seen > DISCARD_BYTES {
            break;
        }
    }
}

async fn require_api_key(State(state): St, req: Request, next: Next) -> Response {
    if let Some(key) = &state.api_key {
        let presented = req
            .headers()
            .get(header::AUTHORIZATION)
            .map(|v| v.as_bytes());
        if !key.accepts(presented) {
            return ApiError::new(
                ErrorCode::Unauthorized,
                "`/v1/*` needs `Authorization: Bearer <key>` with the server's key",
            )
            .into_response();
        }
    }
    next.run(req).await
}

/// Counts the request and runs it in a span naming it, so what the server logs while answering
/// (a 5xx among it) says which request it was.
async fn track_request(State(state): St, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().to_string();
    let span = tracing::info_span!("request", method = %method, path = %req.uri().path());
    let started = Instant::now();
    let response = next.run(req).instrument(span).await;
    state.metrics.observe_request(
        &method,
        &route,
        response.status().as_u16(),
        started.elapsed().as_secs_f64(),
    );
    response
}
