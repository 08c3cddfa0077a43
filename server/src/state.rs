//! What every request shares: the configuration, the worker, the episodes and their live events,
//! the frame cache, the metrics, and the readiness and drain flags. HTTP-free: the handlers in
//! `crate::http` read it, `crate::server` builds it and sets readiness.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use navheads_heads::{DetectorConfig, HeadId};

use crate::api::CreateEpisodeResponse;
use crate::auth::ApiKey;
use crate::cache::FrameCache;
use crate::config::ServeConfig;
use crate::events::{EventHub, EventRegistry};
use crate::metrics::Metrics;
use crate::shared::SharedState;
use crate::store::EpisodeStore;
use crate::worker::{ModelInfo, Worker, WorkerError};

/// Set once the model is warm.
#[derive(Debug)]
pub struct Ready {
    pub model: Arc<ModelInfo>,
    /// The server's detector, checked against the model.
    pub detector: DetectorConfig,
}

impl Ready {
    /// Every head of the model, for `record_heads: all`.
    pub fn all_heads(&self) -> Vec<HeadId> {
        let heads = self.model.heads;
        (0..self.model.layers)
            .flat_map(|l| (0..heads).map(move |h| (l, h)))
            .collect()
    }
}

/// Why the server takes no new work (503).
#[derive(Debug, thiserror::Error)]
pub enum Unavailable {
    #[error(transparent)]
    Worker(#[from] WorkerError),
    #[error("the model is warm but the server detector is not set up yet")]
    DetectorPending,
    #[error("the server is draining for shutdown")]
    Draining,
}

/// Everything the handlers share.
#[derive(Debug)]
pub struct AppState {
    pub config: ServeConfig,
    pub worker: Arc<Worker>,
    pub episodes: EpisodeStore,
    pub cache: Arc<FrameCache>,
    pub metrics: Arc<Metrics>,
    pub api_key: Option<ApiKey>,
    /// The shared episode state (`--state`); `None`: episodes live only in this process.
    pub shared: Option<SharedState>,
    /// Every episode's live events (`GET /v1/episodes/{id}/events`), held apart from the episodes
    /// so a listener never takes an episode's lock.
    pub events: EventRegistry,
    ready: OnceLock<Ready>,
    /// The document as generated and completed for this server's configuration.
    openapi: OnceLock<serde_json::Value>,
    /// The same, with the loaded model's bounds: what `/openapi.json` serves once it is set.
    openapi_with_model: OnceLock<String>,
    draining: AtomicBool,
}

impl AppState {
    /// The state of a server that is starting: not ready, not draining, no document yet.
    pub fn new(
        config: ServeConfig,
        worker: Arc<Worker>,
        metrics: Arc<Metrics>,
        shared: Option<SharedState>,
    ) -> Self {
        AppState {
            cache: FrameCache::new(
                config.cache_bytes(),
                metrics.cache_bytes.clone(),
                metrics.cached_frames.clone(),
            ),
            episodes: EpisodeStore::new(
                config.max_episodes,
                config.episode_ttl,
                metrics.active_episodes.clone(),
                metrics.episodes_evicted.clone(),
            ),
            api_key: config.api_key.as_deref().map(ApiKey::new),
            shared,
            events: EventRegistry::default(),
            worker,
            metrics,
            ready: OnceLock::new(),
            openapi: OnceLock::new(),
            openapi_with_model: OnceLock::new(),
            draining: AtomicBool::new(false),
            config,
        }
    }

    /// The model and server detector, or why not yet: the worker's reason, or the detector still
    /// being checked.
    pub fn ready(&self) -> Result<&Ready, Unavailable> {
        match self.ready.get() {
            Some(ready) => Ok(ready),
            None => Err(match self.worker.ready() {
                Err(why) => Unavailable::Worker(why),
                Ok(_) => Unavailable::DetectorPending,
            }),
        }
    }

    /// Marks the server warm; `openapi_with_model` is the document with the model's bounds, served
    /// from now on.
    pub fn set_ready(&self, ready: Ready, openapi_with_model: Option<String>) {
        if let Some(doc) = openapi_with_model {
            let _ = self.openapi_with_model.set(doc);
        }
        let _ = self.ready.set(ready);
    }

    /// Refuses new work once draining has begun.
    pub fn accepting(&self) -> Result<(), Unavailable> {
        if self.draining.load(Ordering::Acquire) {
            Err(Unavailable::Draining)
        } else {
            Ok(())
        }
    }

    /// Begins the drain: new work is refused, open event streams end (the server waits for open
    /// connections, so a stream left open would hold the drain forever).
    pub fn drain(&self) {
        self.draining.store(true, Ordering::Release);
        self.events.close();
    }

    /// Sets the generated and completed document (once, at start-up).
    pub fn set_openapi(&self, doc: serde_json::Value) {
        let _ = self.openapi.set(doc);
    }

    /// `/openapi.json`: with the model's head bounds once the model is loaded, before that without.
    pub fn openapi_json(&self) -> String {
        match self.openapi_with_model.get() {
            Some(doc) => doc.clone(),
            None => self
                .openapi
                .get()
                .map(serde_json::Value::to_string)
                .unwrap_or_default(),
        }
    }

    /// The document as completed at start-up (without the model's bounds).
    pub fn openapi(&self) -> Option<&serde_json::Value> {
        self.openapi.get()
    }

    /// Whether the store still holds an episode (its live view is kept a while after it goes).
    pub fn holds(&self, id: &str) -> bool {
        self.episodes.holds(id)
    }

    /// Registers the live view of an episode just created.
    pub fn open_events(&self, created: &CreateEpisodeResponse) -> Arc<EventHub> {
        self.events
            .register(EventHub::new(created), |id| self.holds(id))
    }

    /// A failed episode-log write: loud, counted, never fatal to the robot's step.
    pub fn log_failed(&self, episode: &str, error: &str) {
        self.metrics.log_errors.inc();
        tracing::error!(episode = %episode, "episode log write failed: {error}");
    }
}
