//! The HTTP handlers, the router, and the OpenAPI document generated from the handlers' own
//! annotations (utoipa-axum registers route and documentation together, so they cannot drift;
//! `crate::openapi` completes it with each route's errors, security and links).

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::body::Body;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::Router;
use http_body_util::BodyExt;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api::{
    CreateEpisodeRequest, CreateEpisodeResponse, EpisodeResponse, ErrorBody, ErrorCode,
    FinishRequest, FinishResponse, HealthResponse, ModelResponse, ReadyResponse, RollbackResponse,
    StepRequest, StepResponse, TimingMs, routes as paths,
};
use crate::episode::{Episode, EpisodeSettings};
use crate::error::ApiError;
use crate::extract::{ApiJson, EpisodeId};
use crate::metrics::Stage;
use crate::server::AppState;
use crate::validate::{check_detector, decode_step_image, field};
use crate::worker::Job;

type AppResult<T> = Result<T, ApiError>;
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
    tags((name = "service", description = "health, readiness, metrics, this document"),
         (name = "episodes", description = "the action API a robot drives"))
)]
struct ApiDoc;

/// The whole app: routes, auth on `/v1/*`, body limit, metrics, JSON 404/405. Also returns the
/// OpenAPI document of exactly these routes.
pub fn router(state: Arc<AppState>) -> (Router, utoipa::openapi::OpenApi) {
    let v1 = OpenApiRouter::new()
        .routes(routes!(get_model))
        .routes(routes!(create_episode, crate::events::list_episodes))
        .routes(routes!(get_episode, delete_episode))
        .routes(routes!(post_step))
        .routes(routes!(rollback))
        .routes(routes!(finish))
        .routes(routes!(crate::events::episode_events))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            require_api_key,
        ));
    let (router, openapi) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(openapi_json))
        .merge(v1)
        .split_for_parts();
    let router = crate::ui::routes(router)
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

async fn track_request(State(state): St, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().to_string();
    let started = Instant::now();
    let response = next.run(req).await;
    state.metrics.observe_request(
        &method,
        &route,
        response.status().as_u16(),
        started.elapsed().as_secs_f64(),
    );
    response
}

/// Liveness: the process answers.
#[utoipa::path(get, path = paths::HEALTHZ, tag = "service", responses((status = 200, description = "the process answers", body = HealthResponse)))]
async fn healthz() -> Json<HealthResponse> {
    Json(HealthResponse {
        status: "ok".into(),
    })
}

/// Readiness: 200 only once the model has completed a real forward pass (and not while draining).
#[utoipa::path(get, path = paths::READYZ, tag = "service", responses((status = 200, description = "the model is warm and the server takes episodes", body = ReadyResponse)))]
async fn readyz(State(state): St) -> AppResult<Json<ReadyResponse>> {
    state.accepting()?;
    state.ready()?;
    Ok(Json(ReadyResponse {
        status: "ready".into(),
    }))
}

/// Prometheus metrics (OpenMetrics text).
#[utoipa::path(get, path = paths::METRICS, tag = "service", responses((status = 200, description = "every metric of the server", content_type = "application/openmetrics-text", body = String)))]
async fn metrics(State(state): St) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        state.metrics.render(),
    )
}

/// This document.
#[utoipa::path(get, path = paths::OPENAPI, tag = "service", responses((status = 200, description = "the OpenAPI document of this server", content_type = "application/json", body = Object)))]
async fn openapi_json(State(state): St) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        state.openapi_json(),
    )
}

/// The served model and the server's detector.
#[utoipa::path(get, path = paths::MODEL, tag = "episodes", responses((status = 200, description = "the model and the server's detector", body = ModelResponse)))]
async fn get_model(State(state): St) -> AppResult<Json<ModelResponse>> {
    let ready = state.ready()?;
    let m = &ready.model;
    Ok(Json(ModelResponse {
        name: m.name.clone(),
        source: m.source.clone(),
        embedded_tiny: m.embedded_tiny,
        dtype: m.dtype.clone(),
        device: m.device.clone(),
        config: m.summary.clone(),
        detector: ready.detector.clone(),
        frame_bytes: m.frame_bytes,
        max_frames: state.config.max_frames,
    }))
}

/// Starts an episode.
#[utoipa::path(post, path = paths::EPISODES, tag = "episodes", request_body = CreateEpisodeRequest, responses(
    (status = 201, description = "the episode and the settings in force", body = CreateEpisodeResponse, headers(("Location" = String, description = "`/v1/episodes/{id}` of the new episode"))),
))]
async fn create_episode(
    State(state): St,
    ApiJson(req): ApiJson<CreateEpisodeRequest>,
) -> AppResult<(
    StatusCode,
    [(header::HeaderName, String); 1],
    Json<CreateEpisodeResponse>,
)> {
    state.accepting()?;
    let ready = state.ready()?;
    field(req.validate())?;
    let detector = match &req.detector {
        Some(cfg) => {
            check_detector(cfg, ready.model.layers, ready.model.heads)?;
            cfg.clone()
        }
        None => ready.detector.clone(),
    };
    let settings = EpisodeSettings {
        instruction: req.instruction,
        source_episode_id: req.source_episode_id,
        detector,
        record_heads: req.record_heads.unwrap_or_default(),
        ban_after_rollback: req.ban_after_rollback.unwrap_or(true),
        max_frames: state.config.max_frames,
        all_heads: (0..ready.model.layers)
            .flat_map(|l| (0..ready.model.heads).map(move |h| (l, h)))
            .collect(),
    };
    let log_dir = state.config.log_dir.clone();
    let model_name = ready.model.name.clone();
    let slot = state
        .episodes
        .create(|id| Episode::new(id, settings, log_dir.as_deref(), &model_name))?;
    let created = slot.lock().await.created();
    crate::events::opened(&state, &created);
    if let Some(e) = &created.log_error {
        state.log_failed(&created.episode_id, e);
    }
    let location = paths::episode_path(paths::EPISODE, &created.episode_id);
    tracing::info!(episode = %created.episode_id, "episode created");
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(created),
    ))
}

/// The episode's state and trace.
#[utoipa::path(get, path = paths::EPISODE, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), responses((status = 200, description = "the episode's state and its latest trace events", body = EpisodeResponse)))]
async fn get_episode(
    State(state): St,
    EpisodeId(id): EpisodeId,
) -> AppResult<Json<EpisodeResponse>> {
    let slot = state.episodes.get(&id)?;
    let deadline = Instant::now() + state.config.deadline;
    let mut episode = tokio::time::timeout_at(deadline.into(), slot.lock())
        .await
        .map_err(|_| {
            ApiError::new(
                ErrorCode::DeadlineExceeded,
                format!("episode {id:?} stayed busy past the request deadline"),
            )
        })?;
    episode.touch();
    Ok(Json(episode.view()))
}

/// Deletes the episode and frees its frames (its log is closed, not removed).
#[utoipa::path(delete, path = paths::EPISODE, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), responses((status = 204, description = "deleted: frames freed, log closed")))]
async fn delete_episode(State(state): St, EpisodeId(id): EpisodeId) -> AppResult<StatusCode> {
    if let Some(e) = state.episodes.delete(&id)? {
        state.log_failed(&id, &e);
    }
    if let Some(hub) = state.events.get(&id) {
        hub.removed();
    }
    Ok(StatusCode::NO_CONTENT)
}

/// One step: the robot's current frame and pose in, the action, anomaly block and checkpoint out.
#[utoipa::path(post, path = paths::STEPS, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), request_body = StepRequest, responses((status = 200, description = "the step's answer", body = StepResponse)))]
async fn post_step(
    State(state): St,
    EpisodeId(id): EpisodeId,
    ApiJson(req): ApiJson<StepRequest>,
) -> AppResult<Json<StepResponse>> {
    let started = Instant::now();
    let deadline = started + state.config.deadline;
    state.accepting()?;
    let ready = state.ready()?;
    field(req.validate())?;
    let mut episode = state.episodes.lock(&id)?;
    episode.check_can_post()?;

    let limits = state.config.image_limits;
    let image_b64 = req.image;
    let decode_started = Instant::now();
    // The posted base64 comes back with the image: the live view shows it as it was posted.
    let (image, posted) = tokio::task::spawn_blocking(move || {
        decode_step_image(&image_b64, &limits).map(|image| (image, image_b64))
    })
    .await
    .map_err(|e| ApiError::internal(format!("image decoding task failed: {e}")))??;
    let hub = state.events.get(&id);
    let decode_ms = decode_started.elapsed().as_secs_f64() * 1e3;
    state.metrics.observe_stage(Stage::Decode, decode_ms / 1e3);

    let reservation = state.cache.reserve(ready.model.frame_bytes)?;
    let options = episode.step_options(req.decoding);
    let ban_enforced = !options.banned_answers.is_empty();
    let job = if req.infer {
        Job::Step {
            instruction: episode.instruction(),
            history: episode.history(),
            image,
            options,
            label_tokens: hub.as_ref().is_some_and(|h| h.needs_tokens()),
        }
    } else {
        Job::Encode { image }
    };
    let output = state.worker.run(job, deadline).await?;
    let frame = reservation.hold(output.frame);

    let mut attention = None;
    let mut response = match &output.step {
        Some(step) => {
            let applied =
                episode.apply_step(frame, req.pose, step, ban_enforced, req.return_attention)?;
            attention = Some(applied.attention);
            state.metrics.inference_steps.inc();
            if applied.fired {
                state.metrics.anomalies_fired.inc();
                tracing::warn!(episode = %id, step = applied.response.step, "anomaly detector fired");
            }
            if let Some(e) = &applied.log_error {
                state.log_failed(&id, e);
            }
            let mut response = applied.response;
            response.timing_ms.llm = step.timing.prefill_ms + step.timing.decode_ms;
            response
        }
        None => episode.append_frame(frame, req.pose),
    };
    response.timing_ms = TimingMs {
        vision: decode_ms + output.vision_ms,
        queue: output.queue_ms,
        total: started.elapsed().as_secs_f64() * 1e3,
        ..response.timing_ms
    };
    let t = &response.timing_ms;
    for (stage, ms) in [
        (Stage::Queue, t.queue),
        (Stage::Vision, output.vision_ms),
        (Stage::Llm, t.llm),
        (Stage::Detect, t.detect),
    ] {
        state.metrics.observe_stage(stage, ms / 1e3);
    }
    state.metrics.observe_stage(Stage::Step, t.total / 1e3);
    if let Some(hub) = hub {
        if let Some(tokens) = output.tokens {
            hub.set_tokens(tokens);
        }
        hub.step(req.pose, &response, attention, Some(posted));
    }
    Ok(Json(response))
}

/// Restores frame history, detector buffer and step counter to the safe checkpoint.
#[utoipa::path(post, path = paths::ROLLBACK, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), responses((status = 200, description = "the checkpoint restored", body = RollbackResponse)))]
async fn rollback(State(state): St, EpisodeId(id): EpisodeId) -> AppResult<Json<RollbackResponse>> {
    let mut episode = state.episodes.lock(&id)?;
    let (response, log_error) = episode.rollback()?;
    state.metrics.rollbacks.inc();
    if let Some(e) = log_error {
        state.log_failed(&id, &e);
    }
    tracing::info!(episode = %id, to_step = response.checkpoint.step, "rolled back");
    if let Some(hub) = state.events.get(&id) {
        hub.rollback(&response);
    }
    Ok(Json(response))
}

/// Closes the episode and writes its summary to the log.
#[utoipa::path(post, path = paths::FINISH, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), request_body = FinishRequest, responses((status = 200, description = "the episode's counts; its log is closed", body = FinishResponse)))]
async fn finish(
    State(state): St,
    EpisodeId(id): EpisodeId,
    ApiJson(req): ApiJson<FinishRequest>,
) -> AppResult<Json<FinishResponse>> {
    let mut episode = state.episodes.lock(&id)?;
    let (response, log_error) = episode.finish(&req)?;
    if let Some(e) = log_error {
        state.log_failed(&id, &e);
    }
    tracing::info!(episode = %id, success = req.success, spl = req.spl, "episode finished");
    if let Some(hub) = state.events.get(&id) {
        hub.finish(req, &response);
    }
    Ok(Json(response))
}
