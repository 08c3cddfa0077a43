//! The server's shared state and life cycle: start the worker, serve HTTP at once (`/readyz` turns
//! 200 when the model is warm), evict idle episodes, and on shutdown drain in-flight steps, stop the
//! worker and close every episode log.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use navheads_heads::DetectorConfig;
use tokio::sync::oneshot;

use crate::api::ErrorCode;
use crate::auth::ApiKey;
use crate::cache::FrameCache;
use crate::config::{ConfigError, ModelChoice, ServeConfig};
use crate::error::ApiError;
use crate::events::EventRegistry;
use crate::handlers::router;
use crate::metrics::Metrics;
use crate::store::EpisodeStore;
use crate::validate::check_detector;
use crate::worker::{ModelInfo, Worker, WorkerOptions, WorkerStatus};

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("the model failed to start: {0}")]
    Model(String),
    #[error("the server's detector does not fit the model: {0}")]
    Detector(String),
    #[error("the server thread panicked")]
    Panicked,
    #[error("generating the OpenAPI document: {0}")]
    Document(String),
}

impl ServeError {
    fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        ServeError::Io {
            what: what.into(),
            source,
        }
    }
}

/// Set once the model is warm.
#[derive(Debug)]
pub struct Ready {
    pub model: Arc<ModelInfo>,
    /// The server's detector, checked against the model.
    pub detector: DetectorConfig,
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
    /// The model and server detector, or 503 `not_ready` with the worker's reason.
    pub fn ready(&self) -> Result<&Ready, ApiError> {
        match self.ready.get() {
            Some(ready) => Ok(ready),
            None => Err(self.worker.ready().err().unwrap_or_else(|| {
                ApiError::new(
                    ErrorCode::NotReady,
                    "the model is warm but the server detector is not set up yet",
                )
            })),
        }
    }

    /// 503 `shutting_down` once draining has begun.
    pub fn accepting(&self) -> Result<(), ApiError> {
        if self.draining.load(Ordering::Acquire) {
            Err(ApiError::new(
                ErrorCode::ShuttingDown,
                "the server is draining for shutdown",
            ))
        } else {
            Ok(())
        }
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

    /// A failed episode-log write: loud, counted, never fatal to the robot's step.
    pub fn log_failed(&self, episode: &str, error: &str) {
        self.metrics.log_errors.inc();
        tracing::error!(episode = %episode, "episode log write failed: {error}");
    }
}

/// The server's detector for this model: the configured one (it must fit), or the paper's default;
/// on a model too small for the paper's heads, the paper's W, P, τ on the last layer's first heads.
pub fn resolve_detector(
    configured: Option<&DetectorConfig>,
    model: &ModelInfo,
) -> Result<DetectorConfig, String> {
    if let Some(cfg) = configured {
        check_detector(cfg, model.layers, model.heads).map_err(|e| e.message)?;
        return Ok(cfg.clone());
    }
    let paper = DetectorConfig::default();
    if check_detector(&paper, model.layers, model.heads).is_ok() {
        return Ok(paper);
    }
    let last = model.layers.saturating_sub(1);
    let heads: Vec<_> = (0..model.heads.min(3)).map(|h| (last, h)).collect();
    let cfg = DetectorConfig { heads, ..paper };
    check_detector(&cfg, model.layers, model.heads).map_err(|e| e.message)?;
    tracing::warn!(
        "the paper's heads [21,12], [16,1], [14,1] do not exist in this {}x{} model; the default detector uses {:?}",
        model.layers,
        model.heads,
        cfg.heads
    );
    Ok(cfg)
}

/// Serves until `shutdown` completes (or the model fails to start), then drains: in-flight
/// requests finish, the worker runs what it accepted, every episode log is closed.
pub async fn serve(
    config: ServeConfig,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    config.validate()?;
    if let Some(dir) = &config.log_dir {
        std::fs::create_dir_all(dir)
            .map_err(|e| ServeError::io(format!("creating --log-dir {}", dir.display()), e))?;
    }
    if config.model == ModelChoice::EmbeddedTiny {
        warn_embedded_tiny();
    }
    let metrics = Arc::new(Metrics::new());
    let (worker, worker_thread) = Worker::spawn(
        config.model.clone(),
        WorkerOptions {
            queue: config.queue,
            load: config.load.clone(),
            delay: config.worker_delay,
        },
        metrics.queue_depth.clone(),
    )
    .map_err(|e| ServeError::io("starting the inference thread", e))?;
    let state = Arc::new(AppState {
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
        events: EventRegistry::default(),
        worker,
        metrics,
        ready: OnceLock::new(),
        openapi: OnceLock::new(),
        openapi_with_model: OnceLock::new(),
        draining: AtomicBool::new(false),
        config,
    });
    let (app, openapi) = router(Arc::clone(&state));
    let generated =
        serde_json::to_value(&openapi).map_err(|e| ServeError::Document(e.to_string()))?;
    let _ = state
        .openapi
        .set(crate::openapi::complete(generated, state.api_key.is_some()));

    let (fatal_tx, fatal_rx) = oneshot::channel::<ServeError>();
    let readiness = tokio::spawn(watch_readiness(Arc::clone(&state), fatal_tx));
    let evictor = tokio::spawn(evict_idle(Arc::clone(&state)));
    let addr = listener
        .local_addr()
        .map_err(|e| ServeError::io("reading the bound address", e))?;
    tracing::info!("listening on http://{addr}");

    let draining_state = Arc::clone(&state);
    let fatal = Arc::new(std::sync::Mutex::new(None));
    let fatal_slot = Arc::clone(&fatal);
    let stop = async move {
        tokio::select! {
            () = shutdown => tracing::info!("shutdown requested: draining in-flight requests"),
            Ok(err) = fatal_rx => {
                tracing::error!("{err}");
                if let Ok(mut slot) = fatal_slot.lock() {
                    *slot = Some(err);
                }
            }
        }
        draining_state.draining.store(true, Ordering::Release);
        // Open event streams would hold the drain forever: the server waits for connections.
        draining_state.events.close();
    };
    let served = axum::serve(listener, app)
        .with_graceful_shutdown(stop)
        .await;

    readiness.abort();
    evictor.abort();
    state.worker.close();
    let joined = tokio::task::spawn_blocking(move || worker_thread.join()).await;
    if !matches!(joined, Ok(Ok(()))) {
        tracing::error!("the inference thread ended abnormally");
    }
    state.episodes.close_all().await;
    tracing::info!("drained; all episode logs closed");
    served.map_err(|e| ServeError::io("serving HTTP", e))?;
    match fatal.lock().ok().and_then(|mut slot| slot.take()) {
        Some(err) => Err(err),
        None => Ok(()),
    }
}

fn warn_embedded_tiny() {
    let banner = "WARNING: no --model given: serving the EMBEDDED TINY model (random weights built in memory). \
                  Its actions and attention are MEANINGLESS; use it only to test the plumbing.";
    eprintln!("\n{}\n{banner}\n{}\n", "!".repeat(100), "!".repeat(100));
    tracing::warn!("{banner}");
}

async fn watch_readiness(state: Arc<AppState>, fatal: oneshot::Sender<ServeError>) {
    let mut status = state.worker.watch_status();
    let outcome = loop {
        let current = status.borrow_and_update().clone();
        match current {
            WorkerStatus::Ready(model) => {
                break match resolve_detector(state.config.detector.as_ref(), &model) {
                    Ok(detector) => {
                        tracing::info!(heads = ?detector.heads, window = detector.window, patience = detector.patience,
                            threshold = detector.threshold, "ready: server detector set");
                        if let Some(doc) = state.openapi.get() {
                            let doc = crate::openapi::with_model_bounds(
                                doc.clone(),
                                model.layers,
                                model.heads,
                            );
                            let _ = state.openapi_with_model.set(doc.to_string());
                        }
                        let _ = state.ready.set(Ready { model, detector });
                        None
                    }
                    Err(e) => Some(ServeError::Detector(e)),
                };
            }
            WorkerStatus::Failed(why) => break Some(ServeError::Model(why)),
            WorkerStatus::Starting => {
                if status.changed().await.is_err() {
                    break Some(ServeError::Model(
                        "the inference thread ended during start-up".into(),
                    ));
                }
            }
        }
    };
    if let Some(err) = outcome {
        let _ = fatal.send(err);
    }
}

async fn evict_idle(state: Arc<AppState>) {
    let period =
        (state.config.episode_ttl / 4).clamp(Duration::from_millis(50), Duration::from_secs(30));
    let mut tick = tokio::time::interval(period);
    loop {
        tick.tick().await;
        state.episodes.evict_idle();
    }
}

/// A server on its own thread and runtime: for tests, benchmarks and embedding. Dropping it shuts
/// it down like SIGTERM does.
#[derive(Debug)]
pub struct RunningServer {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), ServeError>>>,
}

impl RunningServer {
    /// Binds `config.bind` (port 0 picks a free port) and starts serving.
    pub fn start(config: ServeConfig) -> Result<Self, ServeError> {
        config.validate()?;
        let bind = config.bind;
        let listener = std::net::TcpListener::bind(bind)
            .map_err(|e| ServeError::io(format!("binding {bind}"), e))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| ServeError::io("configuring the listener", e))?;
        let addr = listener
            .local_addr()
            .map_err(|e| ServeError::io("reading the bound address", e))?;
        let (stop, stopped) = oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("navheads-server".into())
            .spawn(move || {
                let runtime = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()
                    .map_err(|e| ServeError::io("building the runtime", e))?;
                runtime.block_on(async move {
                    let listener = tokio::net::TcpListener::from_std(listener)
                        .map_err(|e| ServeError::io("registering the listener", e))?;
                    serve(config, listener, async move {
                        let _ = stopped.await;
                    })
                    .await
                })
            })
            .map_err(|e| ServeError::io("starting the server thread", e))?;
        Ok(RunningServer {
            addr,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://<addr>`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Graceful shutdown (as SIGTERM): waits for in-flight requests and the log flush.
    pub fn shutdown(mut self) -> Result<(), ServeError> {
        self.stop_and_join()
    }

    /// Waits until the server stops by itself (a model that failed to start, a detector that does
    /// not fit it); blocks for as long as it serves.
    pub fn wait(mut self) -> Result<(), ServeError> {
        let _keep_running = self.stop.take();
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> Result<(), ServeError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match self.thread.take().map(std::thread::JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(ServeError::Panicked),
            None => Ok(()),
        }
    }
}

impl Drop for RunningServer {
    fn drop(&mut self) {
        if let Err(e) = self.stop_and_join() {
            tracing::error!("server stopped with an error: {e}");
        }
    }
}
