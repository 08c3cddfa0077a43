//! The inference worker: one OS thread that owns the model and runs jobs in arrival order from a
//! bounded queue (mistral.rs / TGI practice). It is the only code that touches [`Navila`].
//!
//! - A full queue refuses at once (429 `queue_full`), it never blocks the caller.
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
use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{mpsc, oneshot, watch};

use crate::config::ModelChoice;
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
    /// SigLIP + projector time, ms.
    pub vision_ms: f64,
    /// Time spent waiting in the queue, ms.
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
    depth: Gauge,
    status: watch::Receiver<WorkerStatus>,
}

/// Settings of the worker thread.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// Jobs that may wait behind the running one.
    pub queue: usize,
    /// Pause before each job (test hook, see `ServeConfig::worker_delay`).
    pub delay: Duration,
    /// Device and precision the model is built or loaded with.
    pub load: LoadOptions,
}

impl Worker {
    /// Starts the thread: it loads `model`, warms up, then serves the queue. `depth` tracks the
    /// number of waiting jobs.
    pub fn spawn(
        model: ModelChoice,
        options: WorkerOptions,
        depth: Gauge,
    ) -> std::io::Result<(Arc<Worker>, JoinHandle<()>)> {
        let (tx, rx) = mpsc::channel(options.queue);
        let (status_tx, status) = watch::channel(WorkerStatus::Starting);
        let thread_depth = depth.clone();
        let thread = std::thread::Builder::new()
            .name("navheads-inference".into())
            .spawn(move || run_thread(model, options, rx, status_tx, thread_depth))?;
        Ok((
            Arc::new(Worker {
                tx: Mutex::new(Some(tx)),
                depth,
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
            self.depth.inc();
            if let Err(e) = tx.try_send(envelope) {
                self.depth.dec();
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

fn run_thread(
    choice: ModelChoice,
    options: WorkerOptions,
    mut rx: mpsc::Receiver<Envelope>,
    status: watch::Sender<WorkerStatus>,
    depth: Gauge,
) {
    let delay = options.delay;
    let started = catch_unwind(AssertUnwindSafe(|| start_model(&choice, &options.load)))
        .unwrap_or_else(|payload| Err(StartError::Panicked(Panic::from_payload(&*payload))));
    let model = match started {
        Ok((model, info)) => {
            tracing::info!(
                model = %info.name, device = %info.device, dtype = %info.dtype,
                frame_bytes = info.frame_bytes, "model warm"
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
    while let Some(envelope) = rx.blocking_recv() {
        depth.dec();
        let queue_ms = envelope.enqueued.elapsed().as_secs_f64() * 1e3;
        if !delay.is_zero() {
            std::thread::sleep(delay);
        }
        if envelope.reply.is_closed() {
            continue;
        }
        if Instant::now() >= envelope.deadline {
            let _ = envelope.reply.send(Err(WorkerError::DeadlineExceeded));
            continue;
        }
        let result = catch_unwind(AssertUnwindSafe(|| run_job(&model, envelope.job)))
            .unwrap_or_else(|payload| Err(WorkerError::Panicked(Panic::from_payload(&*payload))));
        let _ = envelope.reply.send(result.map(|mut out| {
            out.queue_ms = queue_ms;
            out
        }));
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

fn run_job(model: &Navila, job: Job) -> Result<JobOutput, WorkerError> {
    let encode = |image: &RgbImage| {
        let started = Instant::now();
        let frame = model.encode_frame(image).map_err(WorkerError::Model)?;
        Ok::<_, WorkerError>((frame, started.elapsed().as_secs_f64() * 1e3))
    };
    match job {
        Job::Encode { image } => {
            let (frame, vision_ms) = encode(&image)?;
            Ok(JobOutput {
                frame,
                step: None,
                vision_ms,
                queue_ms: 0.0,
                tokens: None,
            })
        }
        Job::Step {
            instruction,
            mut history,
            image,
            options,
            label_tokens,
        } => {
            let (frame, vision_ms) = encode(&image)?;
            history.push(frame.clone());
            let out = model
                .step(&instruction, &history, &options)
                .map_err(WorkerError::Model)?;
            let tokens = label_tokens.then(|| instruction_tokens(model, &out));
            Ok(JobOutput {
                frame,
                step: Some(out),
                vision_ms,
                queue_ms: 0.0,
                tokens,
            })
        }
    }
}

/// The instruction's tokens as text, one per column of the tapped matrices. The instruction comes
/// after every image in NaVILA's prompt, so its span in the unexpanded ids is the expanded span
/// moved back by what the image placeholders grew by.
fn instruction_tokens(model: &Navila, out: &StepOutput) -> Vec<String> {
    let grown = out.sequence_len.saturating_sub(out.prompt_token_ids.len());
    let (start, end) = out.instruction_span;
    let ids = out
        .prompt_token_ids
        .get(start.saturating_sub(grown)..end.saturating_sub(grown))
        .unwrap_or_default();
    ids.iter()
        .map(|&id| {
            u32::try_from(id)
                .ok()
                .and_then(|id| model.tokenizer().decode(&[id]).ok())
                .unwrap_or_else(|| format!("#{id}"))
        })
        .collect()
}
