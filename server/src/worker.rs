//! The inference worker: one OS thread that owns the model and runs jobs in arrival order from a
//! bounded queue (mistral.rs / TGI practice), in batches. It is the only code that touches
//! [`Navila`].
//!
//! - After taking a job the worker takes up to `max_batch − 1` more of those already waiting
//!   (waiting up to `batch_wait` for them when fewer are queued) and runs them as one batch
//!   (`crate::batch`): the steps of different episodes share each weight read. With `max_batch` 1
//!   it runs one job at a time and never waits.
//! - A full queue refuses at once (429 `queue_full`), it never blocks the caller. The queue holds
//!   the jobs waiting behind the running batch.
//! - Every job carries its request's deadline; a job whose deadline passed, or whose caller has
//!   gone, is skipped rather than run for nobody.
//! - [`Worker::close`] lets the queue drain: jobs already accepted still run, then the thread ends.
//! - The worker reports readiness only after a real forward pass (encode + step with a tap).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use image::RgbImage;
use navheads_model::{
    Decoding, FrameFeatures, LoadOptions, ModelError, Navila, StepOptions, StepOutput, TinySpec,
};
use tokio::runtime::Runtime;
use tokio::sync::mpsc::error::TryRecvError;
use tokio::sync::{mpsc, oneshot, watch};

use crate::batch::Batch;
use crate::config::ModelChoice;
use crate::metrics::Metrics;
use crate::report::{Panic, chain};

/// Why the model could not be served: kept for `/readyz` and for the server's exit.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Load(ModelError),
    #[error("warm-up forward pass")]
    WarmUp(#[source] ModelError),
    #[error("the model panicked while loading")]
    Panicked(#[source] Panic),
    #[error("the inference thread ended during start-up")]
    ThreadEnded,
}

/// Why a job did not run or did not finish. `crate::http::error` gives each its HTTP status.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("the model is still loading or running its warm-up pass")]
    Starting,
    #[error("the model failed to start")]
    Failed(#[source] Arc<StartError>),
    #[error("the server is draining for shutdown")]
    Draining,
    #[error("the inference queue is full (`--queue`); retry after the current steps finish")]
    QueueFull,
    #[error("the inference worker has stopped")]
    Stopped,
    #[error("the request's deadline (`--deadline-ms`) passed before the worker answered")]
    DeadlineExceeded,
    #[error("worker handle poisoned")]
    Poisoned,
    #[error("the inference worker stopped before answering")]
    NoAnswer,
    #[error("the model failed on this step")]
    Model(#[source] ModelError),
    #[error("the model panicked on this step")]
    Panicked(#[source] Panic),
}

/// What the server knows about the loaded model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub name: String,
    /// Directory or hub id, or `embedded`.
    pub source: String,
    pub embedded_tiny: bool,
    pub dtype: String,
    pub device: String,
    pub layers: usize,
    pub heads: usize,
    /// Input side of the vision tower, pixels.
    pub image_size: u32,
    /// Memory one cached frame holds, measured on the warm-up frame.
    pub frame_bytes: usize,
    /// The model crate's summary, serialized.
    pub summary: serde_json::Value,
}

/// Where the worker is in its life.
#[derive(Debug, Clone)]
pub enum WorkerStatus {
    /// Loading the model or running the warm-up pass.
    Starting,
    /// Warm and serving.
    Ready(Arc<ModelInfo>),
    /// Loading or warm-up failed.
    Failed(Arc<StartError>),
}

/// One unit of model work.
#[derive(Debug)]
pub enum Job {
    /// Encode a frame only (`infer: false`).
    Encode { image: RgbImage },
    /// Encode the current frame, then one VLA step over `history` + that frame.
    Step {
        instruction: Arc<str>,
        history: Vec<FrameFeatures>,
        image: RgbImage,
        options: StepOptions,
        /// Also return the instruction's tokens as text (the live view's heatmap labels; asked
        /// for once per episode).
        label_tokens: bool,
    },
}

/// What a job produced.
#[derive(Debug)]
pub struct JobOutput {
    /// The new frame's features.
    pub frame: FrameFeatures,
    /// The step's output, for [`Job::Step`].
    pub step: Option<StepOutput>,
    /// SigLIP + projector time of the job's batch, ms: the frames of a batch are encoded in one
    /// pass, so every job of the batch reports that pass's whole time.
    pub vision_ms: f64,
    /// From the job's arrival in the queue to the start of its batch, ms: waiting behind the
    /// running batch, and for company (`batch_wait`).
    pub queue_ms: f64,
    /// The instruction's tokens as text, when the step asked for them.
    pub tokens: Option<Vec<String>>,
}

struct Envelope {
    job: Job,
    enqueued: Instant,
    deadline: Instant,
    reply: oneshot::Sender<Result<JobOutput, WorkerError>>,
}

/// The handle requests use to reach the worker thread.
#[derive(Debug)]
pub struct Worker {
    tx: Mutex<Option<mpsc::Sender<Envelope>>>,
    metrics: Arc<Metrics>,
    status: watch::Receiver<WorkerStatus>,
}

/// Settings of the worker thread.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// Jobs that may wait behind the running batch.
    pub queue: usize,
    /// Most jobs in one batch (`ServeConfig::max_batch`).
    pub max_batch: usize,
    /// Longest wait for more jobs once one is taken (`ServeConfig::batch_wait`).
    pub batch_wait: Duration,
    /// Pause before each batch (test hook, see `ServeConfig::worker_delay`).
    pub delay: Duration,
    /// Device and precision the model is built or loaded with.
    pub load: LoadOptions,
}

impl Worker {
    /// Starts the thread: it loads `model`, warms up, then serves the queue. It keeps the queue
    /// depth and the batch metrics in `metrics`.
    pub fn spawn(
        model: ModelChoice,
        options: WorkerOptions,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Arc<Worker>, JoinHandle<()>)> {
        let (tx, rx) = mpsc::channel(options.queue);
        let (status_tx, status) = watch::channel(WorkerStatus::Starting);
        // Waiting for company with a timeout needs a timer; the thread has no runtime of its own.
        let timer = if options.max_batch > 1 && !options.batch_wait.is_zero() {
            Some(
                tokio::runtime::Builder::new_current_thread()
                    .enable_time()
                    .build()?,
            )
        } else {
            None
        };
        let queue = Queue {
            rx,
            metrics: Arc::clone(&metrics),
            max_batch: options.max_batch,
            batch_wait: options.batch_wait,
            delay: options.delay,
            timer,
        };
        let thread = std::thread::Builder::new()
            .name("navheads-inference".into())
            .spawn(move || run_thread(model, options.load, queue, status_tx))?;
        Ok((
            Arc::new(Worker {
                tx: Mutex::new(Some(tx)),
                metrics,
                status,
            }),
            thread,
        ))
    }

    /// A receiver that sees every status change.
    pub fn watch_status(&self) -> watch::Receiver<WorkerStatus> {
        self.status.clone()
    }

    /// The model info once warm, else why not.
    pub fn ready(&self) -> Result<Arc<ModelInfo>, WorkerError> {
        match &*self.status.borrow() {
            WorkerStatus::Ready(info) => Ok(Arc::clone(info)),
            WorkerStatus::Starting => Err(WorkerError::Starting),
            WorkerStatus::Failed(why) => Err(WorkerError::Failed(Arc::clone(why))),
        }
    }

    /// Queues `job` and waits for it until `deadline`.
    pub async fn run(&self, job: Job, deadline: Instant) -> Result<JobOutput, WorkerError> {
        let (reply, answer) = oneshot::channel();
        let envelope = Envelope {
            job,
            enqueued: Instant::now(),
            deadline,
            reply,
        };
        {
            let guard = self.tx.lock().map_err(|_| WorkerError::Poisoned)?;
            let Some(tx) = guard.as_ref() else {
                return Err(WorkerError::Draining);
            };
            self.metrics.queue_depth.inc();
            if let Err(e) = tx.try_send(envelope) {
                self.metrics.queue_depth.dec();
                return Err(match e {
                    mpsc::error::TrySendError::Full(_) => WorkerError::QueueFull,
                    mpsc::error::TrySendError::Closed(_) => WorkerError::Stopped,
                });
            }
        }
        match tokio::time::timeout_at(deadline.into(), answer).await {
            Err(_) => Err(WorkerError::DeadlineExceeded),
            Ok(Err(_)) => Err(WorkerError::NoAnswer),
            Ok(Ok(result)) => result,
        }
    }

    /// Stops accepting jobs; accepted ones still run, then the thread ends.
    pub fn close(&self) {
        if let Ok(mut guard) = self.tx.lock() {
            guard.take();
        }
    }
}

/// The worker thread's end of the queue and how it forms batches.
struct Queue {
    rx: mpsc::Receiver<Envelope>,
    metrics: Arc<Metrics>,
    max_batch: usize,
    batch_wait: Duration,
    delay: Duration,
    /// Set only when the worker may wait for company (`max_batch` > 1, `batch_wait` > 0).
    timer: Option<Runtime>,
}

impl Queue {
    /// The next batch: a job (waiting for one as long as the queue is open), then those that
    /// join it; `None` once the queue is closed and empty.
    fn next_batch(&mut self) -> Option<Vec<Envelope>> {
        let first = self.rx.blocking_recv()?;
        self.metrics.queue_depth.dec();
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        let mut batch = vec![first];
        let until = Instant::now() + self.batch_wait;
        while batch.len() < self.max_batch {
            let next = match self.rx.try_recv() {
                Ok(envelope) => Some(envelope),
                Err(TryRecvError::Disconnected) => None,
                Err(TryRecvError::Empty) => match &self.timer {
                    // The timeout's timer is created inside the runtime, which drives it.
                    Some(timer) => timer
                        .block_on(async {
                            tokio::time::timeout_at(until.into(), self.rx.recv()).await
                        })
                        .ok()
                        .flatten(),
                    None => None,
                },
            };
            let Some(envelope) = next else { break };
            self.metrics.queue_depth.dec();
            batch.push(envelope);
        }
        Some(batch)
    }
}

fn run_thread(
    choice: ModelChoice,
    load: LoadOptions,
    mut queue: Queue,
    status: watch::Sender<WorkerStatus>,
) {
    let started = catch_unwind(AssertUnwindSafe(|| start_model(&choice, &load)))
        .unwrap_or_else(|payload| Err(StartError::Panicked(Panic::from_payload(&*payload))));
    let model = match started {
        Ok((model, info)) => {
            tracing::info!(
                model = %info.name, device = %info.device, dtype = %info.dtype,
                frame_bytes = info.frame_bytes, max_batch = queue.max_batch,
                batch_wait_ms = queue.batch_wait.as_millis() as u64, "model warm"
            );
            status.send_replace(WorkerStatus::Ready(Arc::new(info)));
            model
        }
        Err(why) => {
            tracing::error!("model failed to start: {}", chain(&why));
            status.send_replace(WorkerStatus::Failed(Arc::new(why)));
            return;
        }
    };
    while let Some(taken) = queue.next_batch() {
        let started = Instant::now();
        let mut jobs = Vec::with_capacity(taken.len());
        let mut replies = Vec::with_capacity(taken.len());
        for Envelope {
            job,
            enqueued,
            deadline,
            reply,
        } in taken
        {
            if reply.is_closed() {
                continue;
            }
            if started >= deadline {
                let _ = reply.send(Err(WorkerError::DeadlineExceeded));
                continue;
            }
            jobs.push(job);
            replies.push((reply, (started - enqueued).as_secs_f64() * 1e3));
        }
        if jobs.is_empty() {
            continue;
        }
        queue.metrics.batch_size.observe(jobs.len() as f64);
        queue.metrics.batches.inc();
        let answers = Batch::new(jobs).run(&model);
        for ((reply, queue_ms), answer) in replies.into_iter().zip(answers) {
            let _ = reply.send(answer.map(|mut out| {
                out.queue_ms = queue_ms;
                out
            }));
        }
    }
    tracing::info!("inference worker drained and stopped");
}

fn start_model(
    choice: &ModelChoice,
    load: &LoadOptions,
) -> Result<(Navila, ModelInfo), StartError> {
    let (model, source, embedded_tiny) = match choice {
        ModelChoice::EmbeddedTiny => (
            Navila::tiny_with(&TinySpec::default(), load),
            "embedded".to_string(),
            true,
        ),
        ModelChoice::Load(source) => (Navila::load(source, load), source.clone(), false),
    };
    let model = model.map_err(StartError::Load)?;
    let info = warm_up(&model, source, embedded_tiny).map_err(StartError::WarmUp)?;
    Ok((model, info))
}

/// A real forward pass: a black frame through the vision tower and a tapped step over it.
fn warm_up(model: &Navila, source: String, embedded_tiny: bool) -> Result<ModelInfo, ModelError> {
    let summary = model.summary();
    let size = summary.image_size as u32;
    let frame = model.encode_frame(&RgbImage::new(size, size))?;
    let options = StepOptions {
        taps: vec![(0, 0)],
        decoding: Decoding::Constrained,
        ..Default::default()
    };
    model.step(
        "Walk forward and stop.",
        std::slice::from_ref(&frame),
        &options,
    )?;
    Ok(ModelInfo {
        name: summary.name.clone(),
        source,
        embedded_tiny,
        dtype: summary.dtype.clone(),
        device: summary.device.clone(),
        layers: model.num_layers(),
        heads: model.num_heads(),
        image_size: size,
        frame_bytes: frame.bytes(),
        summary: serde_json::to_value(&summary).unwrap_or(serde_json::Value::Null),
    })
}
