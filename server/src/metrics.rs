//! Prometheus metrics, named once here (TGI practice) and served at `GET /metrics`.
//!
//! | metric | type | labels | what |
//! |---|---|---|---|
//! | `navheads_http_requests_total` | counter | method, route, status | requests answered |
//! | `navheads_http_request_duration_seconds` | histogram | route | wall time per request |
//! | `navheads_stage_duration_seconds` | histogram | stage | decode, queue, vision, llm, detect, step |
//! | `navheads_queue_depth` | gauge | | inference jobs waiting for the worker |
//! | `navheads_batch_size` | histogram | | jobs run together in one inference batch |
//! | `navheads_batches_total` | counter | | inference batches run |
//! | `navheads_active_episodes` | gauge | | episodes held (active or finished, not yet removed) |
//! | `navheads_cached_frames` | gauge | | frame features cached over all episodes |
//! | `navheads_frame_cache_bytes` | gauge | | memory those frames hold |
//! | `navheads_inference_steps_total` | counter | | VLA steps run |
//! | `navheads_anomalies_fired_total` | counter | | detector alarms |
//! | `navheads_rollbacks_total` | counter | | rollbacks done |
//! | `navheads_episodes_evicted_total` | counter | | episodes dropped after their idle TTL |
//! | `navheads_episodes_loaded_total` | counter | | episodes loaded from the shared state (`--state`), frames encoded again |
//! | `navheads_steps_replayed_total` | counter | | steps answered again from a repeated `seq`, not applied twice |
//! | `navheads_log_errors_total` | counter | | episode-log writes that failed |

use std::fmt::Write;

use prometheus_client::encoding::{EncodeLabelSet, EncodeLabelValue, LabelValueEncoder};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    pub method: String,
    pub route: String,
    pub status: u16,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    pub route: String,
}

/// The stages of a step, as in the response's `timing_ms`.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub enum Stage {
    /// base64 + image header + decode.
    Decode,
    /// Waiting in the inference queue.
    Queue,
    /// SigLIP + projector of the new frame.
    Vision,
    /// LLM prefill + decoding.
    Llm,
    /// Detector update.
    Detect,
    /// The whole step request.
    Step,
}

impl Stage {
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::Queue => "queue",
            Stage::Vision => "vision",
            Stage::Llm => "llm",
            Stage::Detect => "detect",
            Stage::Step => "step",
        }
    }
}

impl EncodeLabelValue for Stage {
    fn encode(&self, encoder: &mut LabelValueEncoder<'_>) -> Result<(), std::fmt::Error> {
        encoder.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabels {
    pub stage: Stage,
}

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

/// Seconds, 0.1 ms × 1.5ⁿ over 35 buckets (up to ≈ 97 s), TGI's duration buckets: the tiny model's
/// sub-millisecond stages and an 8B model's seconds both resolve.
fn duration_histogram() -> Histogram {
    Histogram::new(exponential_buckets(1e-4, 1.5, 35))
}

/// Jobs per batch: 1, 2, 4, … 128 (a batch never holds more than `--queue` + 1 jobs).
fn batch_size_histogram() -> Histogram {
    Histogram::new(exponential_buckets(1.0, 2.0, 8))
}

/// All metrics of one server instance, in their own registry.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    pub requests: Family<RequestLabels, Counter>,
    pub request_duration: HistogramFamily<RouteLabels>,
    pub stage_duration: HistogramFamily<StageLabels>,
    pub queue_depth: Gauge,
    pub batch_size: Histogram,
    pub batches: Counter,
    pub active_episodes: Gauge,
    pub cached_frames: Gauge,
    pub cache_bytes: Gauge,
    pub inference_steps: Counter,
    pub anomalies_fired: Counter,
    pub rollbacks: Counter,
    pub episodes_evicted: Counter,
    pub episodes_loaded: Counter,
    pub steps_replayed: Counter,
    pub log_errors: Counter,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("navheads");
        let requests = Family::<RequestLabels, Counter>::default();
        let request_duration =
            HistogramFamily::<RouteLabels>::new_with_constructor(duration_histogram);
        let stage_duration =
            HistogramFamily::<StageLabels>::new_with_constructor(duration_histogram);
        let m = Metrics {
            requests,
            request_duration,
            stage_duration,
            queue_depth: Gauge::default(),
            batch_size: batch_size_histogram(),
            batches: Counter::default(),
            active_episodes: Gauge::default(),
            cached_frames: Gauge::default(),
            cache_bytes: Gauge::default(),
            inference_steps: Counter::default(),
            anomalies_fired: Counter::default(),
            rollbacks: Counter::default(),
            episodes_evicted: Counter::default(),
            episodes_loaded: Counter::default(),
            steps_replayed: Counter::default(),
            log_errors: Counter::default(),
            registry: Registry::default(),
        };
        registry.register(
            "http_requests",
            "HTTP requests answered",
            m.requests.clone(),
        );
        registry.register(
            "http_request_duration_seconds",
            "Wall time per HTTP request, seconds",
            m.request_duration.clone(),
        );
        registry.register(
            "stage_duration_seconds",
            "Time per step stage (decode, queue, vision, llm, detect, step), seconds",
            m.stage_duration.clone(),
        );
        registry.register(
            "queue_depth",
            "Inference jobs waiting for the worker",
            m.queue_depth.clone(),
        );
        registry.register(
            "batch_size",
            "Inference jobs run together in one batch",
            m.batch_size.clone(),
        );
        registry.register("batches", "Inference batches run", m.batches.clone());
        registry.register(
            "active_episodes",
            "Episodes held by the server",
            m.active_episodes.clone(),
        );
        registry.register(
            "cached_frames",
            "Frame features cached over all episodes",
            m.cached_frames.clone(),
        );
        registry.register(
            "frame_cache_bytes",
            "Memory held by cached frame features, bytes",
            m.cache_bytes.clone(),
        );
        registry.register(
            "inference_steps",
            "VLA inference steps run",
            m.inference_steps.clone(),
        );
        registry.register(
            "anomalies_fired",
            "Detector alarms fired",
            m.anomalies_fired.clone(),
        );
        registry.register("rollbacks", "Episode rollbacks", m.rollbacks.clone());
        registry.register(
            "episodes_evicted",
            "Episodes evicted after their idle TTL",
            m.episodes_evicted.clone(),
        );
        registry.register(
            "episodes_loaded",
            "Episodes loaded from the shared state, their frames encoded again",
            m.episodes_loaded.clone(),
        );
        registry.register(
            "steps_replayed",
            "Steps answered again from a repeated seq",
            m.steps_replayed.clone(),
        );
        registry.register(
            "log_errors",
            "Episode-log writes that failed",
            m.log_errors.clone(),
        );
        Metrics { registry, ..m }
    }

    /// Records one stage's duration.
    pub fn observe_stage(&self, stage: Stage, seconds: f64) {
        self.stage_duration
            .get_or_create(&StageLabels { stage })
            .observe(seconds);
    }

    /// Records one answered request.
    pub fn observe_request(&self, method: &str, route: &str, status: u16, seconds: f64) {
        self.requests
            .get_or_create(&RequestLabels {
                method: method.into(),
                route: route.into(),
                status,
            })
            .inc();
        self.request_duration
            .get_or_create(&RouteLabels {
                route: route.into(),
            })
            .observe(seconds);
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail; an encoder error would be a bug in a metric's type.
        if let Err(e) = prometheus_client::encoding::text::encode(&mut out, &self.registry) {
            tracing::error!("encoding metrics failed: {e}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_every_family_with_labels() {
        let m = Metrics::new();
        m.observe_request("POST", "/v1/episodes/{id}/steps", 429, 0.002);
        m.observe_stage(Stage::Llm, 0.5);
        m.queue_depth.set(3);
        m.batch_size.observe(5.0);
        m.batches.inc();
        m.anomalies_fired.inc();
        let text = m.render();
        for needle in [
            "navheads_http_requests_total{method=\"POST\",route=\"/v1/episodes/{id}/steps\",status=\"429\"} 1",
            "navheads_stage_duration_seconds_count{stage=\"llm\"} 1",
            "navheads_queue_depth 3",
            "navheads_batch_size_bucket{le=\"4.0\"} 0",
            "navheads_batch_size_bucket{le=\"8.0\"} 1",
            "navheads_batch_size_sum 5.0",
            "navheads_batches_total 1",
            "navheads_anomalies_fired_total 1",
            "navheads_frame_cache_bytes 0",
            "# HELP navheads_http_request_duration_seconds",
        ] {
            assert!(text.contains(needle), "missing {needle:?} in\n{text}");
        }
    }
}
