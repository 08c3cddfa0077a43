//! navheads-server: the HTTP action API a robot talks to (`navheads serve`), per the contract in
//! `docs/http-contract.md`.
//!
//! The door: [`ServeConfig`] (every knob), then [`serve`] on a listener or [`RunningServer::start`]
//! on its own thread; [`api`] is the contract's wire types. [`EventHub`] and [`wire_attention`]
//! are the live view without HTTP, for measuring what a step costs it (`navheads-bench overhead
//! --listeners`).
//!
//! Inside, the layers stand apart: the domain (state, worker, episodes, cache, events, logs,
//! validation) knows no HTTP and returns its own errors; `http` holds every route and maps each of
//! those errors to its status in one place.
//!
//! | module | what |
//! |---|---|
//! | `config` | [`ServeConfig`]: every knob, defaults, validation |
//! | `server` | [`serve`], [`RunningServer`]: life cycle, readiness, drain on shutdown |
//! | `state` | what every request shares: worker, episodes, events, cache, metrics, readiness |
//! | `http` | the router, the handlers, the extractors, the one error answer, the OpenAPI document, the dashboard page |
//! | `episode` | one episode: frames, detector, checkpoint, rollback ban, trace, log |
//! | `store` | the live episodes: ids, limit, per-episode locking, idle eviction |
//! | `events` | the live view: each episode's event journal and its listeners' streams |
//! | `worker` | the inference worker thread (the only code that touches the model): queue and batches |
//! | `batch` | one batch of jobs: one frame encode, one batched step, each job answered alone |
//! | `cache` | the frame-feature cache budget |
//! | `logs` | episode logs (JSONL + safetensors sidecar) in the study's format |
//! | `validate` | request validation: images, poses, instructions, detector configs |
//! | `auth` | `--api-key` bearer check in constant time |
//! | `metrics` | Prometheus metrics |
//! | `report` | an error's cause chain on one line, a caught panic's message |

mod auth;
mod batch;
mod cache;
mod config;
mod episode;
mod events;
mod held;
mod http;
mod logs;
mod metrics;
mod report;
mod server;
mod shared;
mod state;
mod store;
mod validate;
mod worker;

pub use navheads_api as api;

pub use config::{ConfigError, ModelChoice, ServeConfig};
pub use episode::wire_attention;
pub use events::{EventHub, EventStream, Published};
pub use server::{RunningServer, ServeError, serve};
pub use validate::DetectorError;
pub use worker::StartError;
