//! `ServeConfig`: every knob of `navheads serve`, with the defaults of a real deployment and
//! validation that names the bad parameter.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use navheads_heads::DetectorConfig;
use navheads_model::{ImageLimits, LoadOptions};

/// VLN-CE's `MAX_EPISODE_STEPS` (`docs/conventions.md#primitive-sizes-and-the-episode-limit`): one
/// frame per 25 cm / 15° primitive, so an R2R episode never holds more frames than this.
pub const VLNCE_MAX_EPISODE_STEPS: usize = 500;

/// Longest `batch_wait` accepted: waiting longer for company than a step takes only adds latency.
pub const MAX_BATCH_WAIT: Duration = Duration::from_secs(1);

/// Events kept in an episode's trace (`GET /v1/episodes/{id}`); older ones are dropped.
pub const TRACE_CAP: usize = 1000;

/// Why a [`ServeConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid serve parameter `{parameter}`: {message}")]
pub struct ConfigError {
    /// The CLI flag / field name at fault.
    pub parameter: &'static str,
    pub message: String,
}

impl ConfigError {
    pub(crate) fn new(parameter: &'static str, message: impl Into<String>) -> Self {
        ConfigError {
            parameter,
            message: message.into(),
        }
    }
}

/// Which model the worker serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelChoice {
    /// `Navila::embedded_tiny()`: built in memory, no file; its actions are meaningless.
    EmbeddedTiny,
    /// A checkpoint directory or hub id, loaded with [`ServeConfig::load`].
    Load(String),
}

/// The server's settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Address to listen on. Default 127.0.0.1:8080 (loopback: expose it deliberately).
    pub bind: SocketAddr,
    /// The model. Default: the embedded tiny model.
    pub model: ModelChoice,
    /// Device and precision of the model, embedded or loaded (`--device`, `--dtype`). Default: the
    /// CPU in f32.
    pub load: LoadOptions,
    /// The server's detector, used by episodes that bring none. Default (`None`): the paper's
    /// K = 3, W = 10, P = 9, τ = 0.95 heads `[21,12], [16,1], [14,1]`; on a model too small for those
    /// heads, the same W, P, τ on the last layer's first heads.
    pub detector: Option<DetectorConfig>,
    /// Folder for episode logs (`<episode_id>.jsonl`, sidecars beside). Default: none (no logs).
    pub log_dir: Option<PathBuf>,
    /// Bearer key required on `/v1/*`. Default: none (open; only sensible on loopback).
    pub api_key: Option<String>,
    /// Inference jobs that may wait behind the running batch; more are answered 429. Default 8.
    pub queue: usize,
    /// Most jobs the worker runs as one batch (one `encode_frames`, one `step_batch`). Default 8: the
    /// default queue drains in one batch; a batch holds all its steps' KV caches at once (at
    /// NaVILA-8B shapes ≈ 220 MiB a step, so 1.7 GiB for 8); and on the CPU a batch of 64 gained
    /// nothing over 8 (`server/README.md#batching-and-throughput`). 1 turns batching off.
    pub max_batch: usize,
    /// How long the worker waits for more jobs once it holds one, when the queue has fewer than
    /// `max_batch` waiting. Default 0: a batch is what is already queued, so a lone robot never
    /// waits; at most [`MAX_BATCH_WAIT`]. Unused when `max_batch` is 1.
    pub batch_wait: Duration,
    /// Live episodes the server holds; more are answered 429. Default 16.
    pub max_episodes: usize,
    /// Frames one episode may hold; more are answered 422. Default 500 (VLN-CE's episode step limit).
    pub max_frames: usize,
    /// Memory budget of all episodes' cached frame features, MiB. Default 8192 (at 8B shapes a frame
    /// is 1.53 MiB in bf16, so ≈ 5,350 frames).
    pub cache_mib: usize,
    /// An episode untouched this long is evicted and its frames freed. Default 600 s.
    pub episode_ttl: Duration,
    /// Longest a request waits for the inference worker before 503 `deadline_exceeded`. Default 30 s.
    pub deadline: Duration,
    /// Largest request body, bytes; larger is 413. Default 8 MiB.
    pub body_limit: usize,
    /// Largest image accepted, checked from the header before decoding; larger is 413. Default 4096×4096.
    pub image_limits: ImageLimits,
    /// Where episodes live beside this process, so that replicas share them: `redis://HOST:PORT[/DB]`
    /// (`--state`). Default: none, episodes live in this process's memory only.
    pub state: Option<String>,
    /// How long a replica holds an episode in the shared state for one request before another
    /// replica may take it (`--lease-ms`): the longest a replica that died mid-request keeps its
    /// episodes waiting. Default 5 s.
    pub lease: Duration,
    /// Artificial pause before each inference batch (after its first job is taken, before the
    /// others are gathered), for tests that need a slow worker to fill the
    /// queue or overlap two steps of one episode. Default 0; never set it in production.
    pub worker_delay: Duration,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            bind: SocketAddr::from(([127, 0, 0, 1], 8080)),
            model: ModelChoice::EmbeddedTiny,
            load: LoadOptions::default(),
            detector: None,
            log_dir: None,
            api_key: None,
            queue: 8,
            max_batch: 8,
            batch_wait: Duration::ZERO,
            max_episodes: 16,
            max_frames: VLNCE_MAX_EPISODE_STEPS,
            cache_mib: 8192,
            episode_ttl: Duration::from_secs(600),
            deadline: Duration::from_secs(30),
            body_limit: 8 << 20,
            image_limits: ImageLimits::default(),
            state: None,
            lease: Duration::from_secs(5),
            worker_delay: Duration::ZERO,
        }
    }
}

impl ServeConfig {
    /// Checks every parameter; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let at_least_one = |parameter, value: usize| {
            if value == 0 {
                Err(ConfigError::new(parameter, "must be at least 1"))
            } else {
                Ok(())
            }
        };
        at_least_one("queue", self.queue)?;
        if self.max_batch == 0 {
            return Err(ConfigError::new(
                "max_batch",
                "--max-batch 0 runs nothing; 1 turns batching off",
            ));
        }
        if self.batch_wait > MAX_BATCH_WAIT {
            return Err(ConfigError::new(
                "batch_wait",
                format!(
                    "--batch-wait-ms {} is longer than the {} ms allowed",
                    self.batch_wait.as_millis(),
                    MAX_BATCH_WAIT.as_millis()
                ),
            ));
        }
        at_least_one("max_episodes", self.max_episodes)?;
        at_least_one("max_frames", self.max_frames)?;
        at_least_one("cache_mib", self.cache_mib)?;
        if self.body_limit < 1024 {
            return Err(ConfigError::new(
                "body_limit",
                format!("{} bytes cannot hold a frame", self.body_limit),
            ));
        }
        if self.episode_ttl.is_zero() {
            return Err(ConfigError::new("episode_ttl", "must be longer than 0 s"));
        }
        if self.deadline.is_zero() {
            return Err(ConfigError::new("deadline", "must be longer than 0 ms"));
        }
        let ImageLimits {
            max_width,
            max_height,
        } = self.image_limits;
        if max_width == 0 || max_height == 0 {
            return Err(ConfigError::new(
                "image_limits",
                format!("{max_width}x{max_height} admits no image"),
            ));
        }
        if let Some(detector) = &self.detector {
            detector
                .validate()
                .map_err(|e| ConfigError::new("detector", e.to_string()))?;
        }
        if let Some(url) = &self.state {
            if !url.starts_with("redis://") {
                return Err(ConfigError::new(
                    "state",
                    format!(
                        "{url:?} is not a redis://HOST:PORT URL (TLS to Redis is not built in)"
                    ),
                ));
            }
            redis::Client::open(url.as_str())
                .map_err(|e| ConfigError::new("state", format!("{url:?}: {e}")))?;
        }
        if self.lease < Duration::from_millis(100) || self.lease > Duration::from_secs(600) {
            return Err(ConfigError::new(
                "lease",
                format!("{:?} is outside 100 ms ..= 600 s", self.lease),
            ));
        }
        if let Some(key) = &self.api_key
            && key.trim().is_empty()
        {
            return Err(ConfigError::new("api_key", "must not be empty"));
        }
        Ok(())
    }

    /// The frame-cache budget in bytes.
    pub fn cache_bytes(&self) -> usize {
        self.cache_mib.saturating_mul(1 << 20)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_safe() {
        let cfg = ServeConfig::default();
        cfg.validate().unwrap();
        assert!(cfg.bind.ip().is_loopback());
        assert_eq!((cfg.max_batch, cfg.batch_wait), (8, Duration::ZERO));
        assert_eq!(cfg.body_limit, 8 * 1024 * 1024);
        assert_eq!(
            (cfg.image_limits.max_width, cfg.image_limits.max_height),
            (4096, 4096)
        );
    }

    #[test]
    fn each_bad_parameter_is_named() {
        let base = ServeConfig::default();
        let cases: Vec<(ServeConfig, &str)> = vec![
            (
                ServeConfig {
                    queue: 0,
                    ..base.clone()
                },
                "queue",
            ),
            (
                ServeConfig {
                    max_batch: 0,
                    ..base.clone()
                },
                "max_batch",
            ),
            (
                ServeConfig {
                    batch_wait: Duration::from_millis(1001),
                    ..base.clone()
                },
                "batch_wait",
            ),
            (
                ServeConfig {
                    max_episodes: 0,
                    ..base.clone()
                },
                "max_episodes",
            ),
            (
                ServeConfig {
                    max_frames: 0,
                    ..base.clone()
                },
                "max_frames",
            ),
            (
                ServeConfig {
                    cache_mib: 0,
                    ..base.clone()
                },
                "cache_mib",
            ),
            (
                ServeConfig {
                    body_limit: 10,
                    ..base.clone()
                },
                "body_limit",
            ),
            (
                ServeConfig {
                    episode_ttl: Duration::ZERO,
                    ..base.clone()
                },
                "episode_ttl",
            ),
            (
                ServeConfig {
                    deadline: Duration::ZERO,
                    ..base.clone()
                },
                "deadline",
            ),
            (
                ServeConfig {
                    state: Some("http://127.0.0.1:6379".into()),
                    ..base.clone()
                },
                "state",
            ),
            (
                ServeConfig {
                    state: Some("redis://127.0.0.1:notaport".into()),
                    ..base.clone()
                },
                "state",
            ),
            (
                ServeConfig {
                    lease: Duration::from_millis(10),
                    ..base.clone()
                },
                "lease",
            ),
            (
                ServeConfig {
                    api_key: Some(" ".into()),
                    ..base.clone()
                },
                "api_key",
            ),
            (
                ServeConfig {
                    detector: Some(DetectorConfig {
                        window: 0,
                        ..DetectorConfig::default()
                    }),
                    ..base.clone()
                },
                "detector",
            ),
        ];
        for (cfg, parameter) in cases {
            assert_eq!(cfg.validate().unwrap_err().parameter, parameter);
        }
    }

    #[test]
    fn batching_bounds() {
        let at = |max_batch, wait_ms| ServeConfig {
            max_batch,
            batch_wait: Duration::from_millis(wait_ms),
            ..ServeConfig::default()
        };
        at(1, 0).validate().unwrap();
        at(64, 1000).validate().unwrap();
        let err = at(8, 1500).validate().unwrap_err();
        assert!(err.to_string().contains("--batch-wait-ms 1500"), "{err}");
        assert!(
            at(0, 0)
                .validate()
                .unwrap_err()
                .to_string()
                .contains("--max-batch 0")
        );
    }
}
