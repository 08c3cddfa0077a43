//! `/v1/model` and the episode routes a robot drives: create, read, delete, step, rollback,
//! finish. Each handler validates, then calls the episode, store, cache and worker, whose errors
//! become answers through `super::error`.

use std::time::Instant;

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};

use super::St;
use super::error::ApiError;
use super::extract::{ApiJson, EpisodeId};
use crate::api::{
    Batching, CreateEpisodeRequest, CreateEpisodeResponse, EpisodeResponse, ErrorCode,
    FinishRequest, FinishResponse, ModelResponse, RollbackResponse, StepRequest, StepResponse,
    TimingMs, routes as paths,
};
use crate::api::{FieldError, RecordHeads};
use crate::episode::{Episode, EpisodeSettings};
use crate::held;
use crate::metrics::Stage;
use crate::validate::{check_detector, decode_step_image, field};
use crate::worker::Job;

type AppResult<T> = Result<T, ApiError>;

/// The served model and the server's detector.
#[utoipa::path(get, path = paths::MODEL, tag = "episodes", responses((status = 200, description = "the model and the server's detector", body = ModelResponse)))]
pub async fn get_model(State(state): St) -> AppResult<Json<ModelResponse>> {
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
        batching: Batching {
            max_batch: state.config.max_batch,
            batch_wait_ms: state.config.batch_wait.as_millis() as u64,
        },
    }))
}

/// Starts an episode.
#[utoipa::path(post, path = paths::EPISODES, tag = "episodes", request_body = CreateEpisodeRequest, responses(
    (status = 201, description = "the episode and the settings in force", body = CreateEpisodeResponse, headers(("Location" = String, description = "`/v1/episodes/{id}` of the new episode"))),
))]
pub async fn create_episode(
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
    let record_heads = req.record_heads.unwrap_or_default();
    if state.shared.is_some() && record_heads == RecordHeads::All {
        field(Err(FieldError::new(
            "record_heads",
            "`all` streams every head into a sidecar file on one replica, which a shared episode \
             (`serve --state`) cannot keep whole; use `selected`",
        )))?;
    }
    let settings = EpisodeSettings {
        instruction: req.instruction,
        source_episode_id: req.source_episode_id,
        detector,
        record_heads,
        ban_after_rollback: req.ban_after_rollback.unwrap_or(true),
        max_frames: state.config.max_frames,
        all_heads: ready.all_heads(),
        shared: state.shared.is_some(),
    };
    let log_dir = state.config.log_dir.clone();
    let model_name = ready.model.name.clone();
    let created = match &state.shared {
        // Stored there only: the replica its steps reach loads it (`crate::held`).
        Some(shared) => {
            let id = state.episodes.new_id();
            let mut episode = Episode::new(id.clone(), settings, log_dir.as_deref(), &model_name)?;
            let created = episode.created();
            if let Some(changes) = episode.changes() {
                shared.create(&id, changes).await?;
            }
            created
        }
        None => {
            let slot = state
                .episodes
                .create(|id| Episode::new(id, settings, log_dir.as_deref(), &model_name))?;
            let created = slot.lock().await.created();
            state.open_events(&created);
            created
        }
    };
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
pub async fn get_episode(
    State(state): St,
    EpisodeId(id): EpisodeId,
) -> AppResult<Json<EpisodeResponse>> {
    let deadline = Instant::now() + state.config.deadline;
    match held::view(&state, &id, deadline).await {
        Err(held::HoldError::Worker(crate::worker::WorkerError::DeadlineExceeded)) => {
            Err(ApiError::new(
                ErrorCode::DeadlineExceeded,
                format!("episode {id:?} stayed busy past the request deadline"),
            ))
        }
        other => Ok(Json(other?)),
    }
}

/// Deletes the episode and frees its frames (its log is closed, not removed).
#[utoipa::path(delete, path = paths::EPISODE, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), responses((status = 204, description = "deleted: frames freed, log closed")))]
pub async fn delete_episode(State(state): St, EpisodeId(id): EpisodeId) -> AppResult<StatusCode> {
    match &state.shared {
        Some(shared) => {
            let deadline = Instant::now() + state.config.deadline;
            let episode = held::hold(&state, &id, deadline).await?;
            // The log as committed becomes the file, without a summary (as a deleted episode's
            // log in memory is closed as it stands).
            if let Some(path) = episode.view().log_path
                && !episode.is_finished()
                && let Err(e) = shared.write_log(&id, std::path::Path::new(&path)).await
            {
                state.log_failed(&id, &crate::report::chain(&e));
            }
            state.episodes.forget(&id);
            episode.delete_shared().await?;
        }
        None => {
            if let Some(e) = state.episodes.delete(&id)? {
                state.log_failed(&id, &e);
            }
        }
    }
    if let Some(hub) = state.events.get(&id) {
        hub.removed();
    }
    Ok(StatusCode::NO_CONTENT)
}

/// One step: the robot's current frame and pose in, the action, anomaly block and checkpoint out.
#[utoipa::path(post, path = paths::STEPS, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), request_body = StepRequest, responses((status = 200, description = "the step's answer", body = StepResponse)))]
pub async fn post_step(
    State(state): St,
    EpisodeId(id): EpisodeId,
    ApiJson(req): ApiJson<StepRequest>,
) -> AppResult<Json<StepResponse>> {
    let started = Instant::now();
    let deadline = started + state.config.deadline;
    state.accepting()?;
    state.ready()?;
    field(req.validate())?;
    let mut episode = held::hold(&state, &id, deadline).await?;
    // Every way out gives the lease back before the answer goes, so the robot's next request
    // finds the episode free.
    match run_step(&state, &id, &mut episode, req, started, deadline).await {
        Ok(Ran::Replayed(answer)) => {
            episode.release().await;
            Ok(Json(*answer))
        }
        Ok(Ran::Applied(applied)) => {
            episode.commit(&state).await?;
            let Applied {
                response,
                pose,
                attention,
                tokens,
                posted,
                hub,
            } = *applied;
            if let Some(hub) = hub {
                if let Some(tokens) = tokens {
                    hub.set_tokens(tokens);
                }
                hub.step(pose, &response, attention, Some(posted));
            }
            Ok(Json(response))
        }
        Err(e) => {
            episode.release().await;
            Err(e)
        }
    }
}

/// What a step request came to, before its commit.
enum Ran {
    /// A repeated `seq`: the stored answer, nothing applied.
    Replayed(Box<StepResponse>),
    Applied(Box<Applied>),
}

/// An applied step and what its live view needs once it is committed.
struct Applied {
    response: StepResponse,
    pose: crate::api::Pose,
    attention: Option<crate::api::Attention>,
    tokens: Option<Vec<String>>,
    posted: String,
    hub: Option<std::sync::Arc<crate::events::EventHub>>,
}

async fn run_step(
    state: &crate::state::AppState,
    id: &str,
    episode: &mut held::Held,
    req: StepRequest,
    started: Instant,
    deadline: Instant,
) -> AppResult<Ran> {
    if let Some(answer) = episode.replay(req.seq)? {
        state.metrics.steps_replayed.inc();
        tracing::info!(episode = %id, seq = req.seq, step = answer.step, "step repeated: its first answer again");
        return Ok(Ran::Replayed(Box::new(answer)));
    }
    episode.check_can_post()?;
    let ready = state.ready()?;

    let limits = state.config.image_limits;
    let image_b64 = req.image;
    let decode_started = Instant::now();
    // The posted base64 comes back with the image: the live view shows it as it was posted.
    let (image, posted) = tokio::task::spawn_blocking(move || {
        decode_step_image(&image_b64, &limits).map(|image| (image, image_b64))
    })
    .await
    .map_err(|e| ApiError::internal(format!("image decoding task failed: {e}")))??;
    let hub = state.events.get(id);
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
            let applied = episode.apply_step(
                frame,
                &posted,
                req.pose,
                step,
                ban_enforced,
                req.return_attention,
            )?;
            attention = Some(applied.attention);
            state.metrics.inference_steps.inc();
            if applied.fired {
                state.metrics.anomalies_fired.inc();
                tracing::warn!(episode = %id, step = applied.response.step, "anomaly detector fired");
            }
            if let Some(e) = &applied.log_error {
                state.log_failed(id, e);
            }
            let mut response = applied.response;
            response.timing_ms.llm = step.timing.prefill_ms + step.timing.decode_ms;
            response
        }
        None => episode.append_frame(frame, &posted, req.pose),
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
    episode.answered(req.seq, &response);
    Ok(Ran::Applied(Box::new(Applied {
        response,
        pose: req.pose,
        attention,
        tokens: output.tokens,
        posted,
        hub,
    })))
}

/// Restores frame history, detector buffer and step counter to the safe checkpoint.
#[utoipa::path(post, path = paths::ROLLBACK, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), responses((status = 200, description = "the checkpoint restored", body = RollbackResponse)))]
pub async fn rollback(
    State(state): St,
    EpisodeId(id): EpisodeId,
) -> AppResult<Json<RollbackResponse>> {
    let deadline = Instant::now() + state.config.deadline;
    let mut episode = held::hold(&state, &id, deadline).await?;
    let (response, log_error) = match episode.rollback() {
        Ok(done) => done,
        Err(e) => {
            episode.release().await;
            return Err(e.into());
        }
    };
    episode.commit(&state).await?;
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
pub async fn finish(
    State(state): St,
    EpisodeId(id): EpisodeId,
    ApiJson(req): ApiJson<FinishRequest>,
) -> AppResult<Json<FinishResponse>> {
    let deadline = Instant::now() + state.config.deadline;
    let mut episode = held::hold(&state, &id, deadline).await?;
    let (mut response, mut log_error) = match episode.finish(&req) {
        Ok(done) => done,
        Err(e) => {
            episode.release().await;
            return Err(e.into());
        }
    };
    episode.commit(&state).await?;
    if let (Some(shared), Some(path)) = (&state.shared, &response.log_path)
        && let Err(e) = shared.write_log(&id, std::path::Path::new(path)).await
    {
        let message = crate::report::chain(&e);
        response.log_path = None;
        response.log_error = Some(format!("episode log stopped: {message}"));
        log_error = Some(message);
    }
    if let Some(e) = log_error {
        state.log_failed(&id, &e);
    }
    tracing::info!(episode = %id, success = req.success, spl = req.spl, "episode finished");
    if let Some(hub) = state.events.get(&id) {
        hub.finish(req, &response);
    }
    Ok(Json(response))
}
