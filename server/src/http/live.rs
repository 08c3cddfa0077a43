//! The live view over HTTP: `GET /v1/episodes` (the list) and `GET /v1/episodes/{id}/events`, each
//! episode's [`EventStream`] as Server-Sent Events. Format: `docs/http-contract.md#live-events`.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use tokio::sync::watch;

use super::St;
use super::error::ApiError;
use super::extract::EpisodeId;
use crate::api::{EpisodeList, routes as paths};
use crate::events::{EventStream, Published};
use crate::state::AppState;
use crate::store::StoreError;

/// How often an open stream checks that the server still holds its episode (eviction and the
/// store's drop of an old finished episode happen without a request to announce them).
const REMOVAL_POLL: Duration = Duration::from_secs(1);
/// SSE comment lines keep idle connections (and proxies in between) open.
const KEEP_ALIVE: Duration = Duration::from_secs(15);

/// Live and recent episodes, newest first.
#[utoipa::path(get, path = paths::EPISODES, tag = "episodes", responses((status = 200,
    description = "every episode the server holds, then the latest it no longer holds", body = EpisodeList)))]
pub async fn list_episodes(axum::extract::State(state): St) -> Json<EpisodeList> {
    Json(EpisodeList {
        episodes: state.events.list(|id| state.holds(id)),
    })
}

/// The episode as it happens, as Server-Sent Events: first the episode so far, then each step,
/// camera frame, rollback and the finish as they happen. Event names and their data are in
/// `docs/http-contract.md`.
#[utoipa::path(get, path = paths::EVENTS, tag = "episodes",
    params(("id" = String, Path, description = "episode id")), responses((status = 200,
    description = "`text/event-stream`: `episode` first, then the journal, then live events; `event:` names the data's type (`EpisodeEvent`)",
    content_type = "text/event-stream", body = String)))]
pub async fn episode_events(
    axum::extract::State(state): St,
    EpisodeId(id): EpisodeId,
) -> Result<Response, ApiError> {
    let hub = state
        .events
        .get(&id)
        .ok_or_else(|| StoreError::NotFound(id.clone()))?;
    let listener = Listener {
        closing: state.events.closing(),
        events: hub.stream(),
        poll: tokio::time::interval(REMOVAL_POLL),
        state,
        id,
    };
    let stream = futures_util::stream::unfold(listener, Listener::next);
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(KEEP_ALIVE))
        .into_response())
}

/// One open stream: the episode's events until the last, the server's drain, or the client
/// leaving.
struct Listener {
    state: Arc<AppState>,
    id: String,
    events: EventStream,
    closing: watch::Receiver<bool>,
    poll: tokio::time::Interval,
}

impl Listener {
    async fn next(mut self) -> Option<(Result<Event, Infallible>, Self)> {
        loop {
            if *self.closing.borrow() {
                return None;
            }
            tokio::select! {
                changed = self.closing.changed() => {
                    if changed.is_err() {
                        return None;
                    }
                }
                event = self.events.next() => return event.map(|e| (Ok(sse(&e)), self)),
                _ = self.poll.tick() => {
                    if !self.state.holds(&self.id) {
                        self.events.hub().removed();
                    }
                }
            }
        }
    }
}

fn sse(event: &Published) -> Event {
    match event.json() {
        Ok(data) => Event::default().event(event.name()).data(data),
        Err(e) => Event::default().comment(format!("event not serialisable: {e}")),
    }
}
