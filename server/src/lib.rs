//! navheads-server: the HTTP action API a robot talks to (`navheads serve`), per the contract in
//! `shared/DESIGN.md`.
//!
//! | module | what |
//! |---|---|
//! | [`api`] | the wire types of the contract (what clients depend on) |
//! | [`config`] | [`ServeConfig`]: every knob, defaults, validation |
//! | [`error`] | [`ApiError`]: error code → status and the contract's error body |
//! | [`extract`] | the JSON body extractor (body limit, 400 vs 422) |
//! | [`validate`] | request validation: images, poses, instructions, detector configs |
//! | [`auth`] | `--api-key` bearer check in constant time |
//! | [`metrics`] | Prometheus metrics |
//! | [`cache`] | frame-feature cache budget |
//! | [`worker`] | the inference worker thread (the only code that touches the model) |

pub mod api;
pub mod auth;
pub mod cache;
pub mod config;
pub mod error;
pub mod extract;
pub mod metrics;
pub mod validate;
pub mod worker;

pub use config::{ModelChoice, ServeConfig};
pub use error::ApiError;
