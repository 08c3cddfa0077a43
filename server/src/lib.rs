//! navheads-server: the HTTP action API a robot talks to (`navheads serve`), per the contract in
//! `docs/http-contract.md`.
//!
//! | module | what |
//! |---|---|
//! | [`api`] | the wire types of the contract: `navheads-api`, re-exported |
//! | [`config`] | [`ServeConfig`]: every knob, defaults, validation |
//! | [`server`] | [`serve`], [`RunningServer`]: life cycle, readiness, drain on shutdown |
//! | [`handlers`] | the routes and the OpenAPI document generated from them |
//! | [`openapi`] | completes that document: each route's errors, security with `--api-key`, links, the model's bounds |
//! | [`episode`] | one episode: frames, detector, checkpoint, rollback ban, trace, log |
//! | [`store`] | the live episodes: ids, limit, per-episode locking, idle eviction |
//! | [`events`] | the live view: each episode's event journal, the episode list, the SSE stream |
//! | [`ui`] | the dashboard page at `/ui`, embedded in the binary |
//! | [`worker`] | the inference worker thread (the only code that touches the model) |
//! | [`cache`] | the frame-feature cache budget |
//! | [`logs`] | episode logs (JSONL + safetensors sidecar) in the study's format |
//! | [`validate`] | request validation: images, poses, instructions, detector configs |
//! | [`extract`] | the JSON body and path extractors (body limit, 400 vs 422) |
//! | [`error`] | [`ApiError`]: error code → status and the contract's error body |
//! | [`auth`] | `--api-key` bearer check in constant time |
//! | [`metrics`] | Prometheus metrics |

pub mod auth;
pub mod cache;
pub mod config;
pub mod episode;
pub mod error;
pub mod events;
pub mod extract;
pub mod handlers;
pub mod logs;
pub mod metrics;
pub mod openapi;
pub mod server;
pub mod store;
pub mod ui;
pub mod validate;
pub mod worker;

pub use navheads_api as api;

pub use config::{ModelChoice, ServeConfig};
pub use error::ApiError;
pub use server::{RunningServer, ServeError, serve};
