//! The server's life cycle: start the worker, serve HTTP at once (`/readyz` turns 200 when the
//! model is warm), evict idle episodes, and on shutdown drain in-flight steps, stop the worker and
//! close every episode log.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use navheads_heads::DetectorConfig;
use tokio::sync::oneshot;

use crate::config::{ConfigError, ModelChoice, ServeConfig};
use crate::http::openapi::{complete, with_model_bounds};
use crate::http::router;
use crate::metrics::Metrics;
use crate::report::chain;
use crate::shared::SharedState;
use crate::state::{AppState, Ready};
use crate::validate::{DetectorError, check_detector};
use crate::worker::{ModelInfo, StartError, Worker, WorkerOptions, WorkerStatus};

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("{what}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("the model failed to start")]
    Model(#[source] Arc<StartError>),
    #[error("the server's detector does not fit the model")]
    Detector(#[source] DetectorError),
    #[error("the server thread panicked")]
    Panicked,
    #[error("generating the OpenAPI document")]
    Document(#[source] serde_json::Error),
}

impl ServeError {
    fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        ServeError::Io {
            what: what.into(),
            source,
        }
    }
}

/// The server's detector for this model: the configured one (it must fit), or the paper's default;
/// on a model too small for the paper's heads, the paper's W, P, τ on the last layer's first heads.
pub fn resolve_detector(
    configured: Option<&DetectorConfig>,
    model: &ModelInfo,
) -> Result<DetectorConfig, DetectorError> {
    if let Some(cfg) = configured {
        check_detector(cfg, model.layers, model.heads)?;
        return Ok(cfg.clone());
    }
    let paper = DetectorConfig::default();
    if check_detector(&paper, model.layers, model.heads).is_ok() {
        return Ok(paper);
    }
    let last = model.layers.saturating_sub(1);
    let heads: Vec<_> = (0..model.heads.min(3)).map(|h| (last, h)).collect();
    let cfg = DetectorConfig { heads, ..paper };
    check_detector(&cfg, model.layers, model.heads)?;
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
            max_batch: config.max_batch,
            batch_wait: config.batch_wait,
            load: config.load.clone(),
            delay: config.worker_delay,
        },
        Arc::clone(&metrics),
    )
    .map_err(|e| ServeError::io("starting the inference thread", e))?;
    let shared = match &config.state {
        Some(url) => {
            let shared = SharedState::new(url, config.lease, config.episode_ttl)
                .map_err(|e| ConfigError::new("state", format!("{url:?}: {e}")))?;
            match shared.ping().await {
                Ok(()) => tracing::info!("episode state shared through {url}"),
                // Not fatal: requests answer 503 `state_unavailable` until it answers.
                Err(e) => {
                    tracing::error!("the shared state {url} does not answer yet: {}", chain(&e))
                }
            }
            Some(shared)
        }
        None => None,
    };
    let state = Arc::new(AppState::new(config, worker, metrics, shared));
    let (app, openapi) = router(Arc::clone(&state));
    let generated = serde_json::to_value(&openapi).map_err(ServeError::Document)?;
    state.set_openapi(complete(generated, state.api_key.is_some()));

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
                tracing::error!("{}", chain(&err));
                if let Ok(mut slot) = fatal_slot.lock() {
                    *slot = Some(err);
                }
            }
        }
        draining_state.drain();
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
                        let bounded = state.openapi().map(|doc| {
                            with_model_bounds(doc.clone(), model.layers, model.heads).to_string()
                        });
                        state.set_ready(Ready { model, detector }, bounded);
                        None
                    }
                    Err(e) => Some(ServeError::Detector(e)),
                };
            }
            WorkerStatus::Failed(why) => break Some(ServeError::Model(why)),
            WorkerStatus::Starting => {
                if status.changed().await.is_err() {
                    break Some(ServeError::Model(Arc::new(StartError::ThreadEnded)));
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
            tracing::error!("server stopped with an error: {}", chain(&e));
        }
    }
}
