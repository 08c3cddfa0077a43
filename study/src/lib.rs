//! The offline navigation-heads study (arXiv 2603.13782 §3.2–3.4; `docs/method.md`): from episode logs
//! to a model's navigation heads and detector settings, as a pipeline of stages that each read
//! files and write one (`navheads study …`). The online detector it tunes is `navheads-heads`.
//!
//! | module | what |
//! |---|---|
//! | [`r2r`] | VLN-CE R2R episodes and `_gt` paths |
//! | [`labels`] | phase labeler (§3.2), `labels.jsonl` |
//! | [`dataset`] | labelled steps joined with logs ([`dataset::StudySet`]); E_t and R_t series |
//! | [`evaluate`] | the patience rule over episodes (one pass for every P), EDR/FER/Gap/latency, step precision/recall/F1 (both scorings) |
//! | [`baselines`] | stagnation, action failure, action-probability uncertainty |
//! | [`select`] | I_diag ranking (H_tmp), Cohen's d ranking and the elbow rule (H_nav) |
//! | [`sweep`] | the (K, W, P, τ) grid search and best-config selection |
//! | [`study`] | the pipeline stages: label, htmp, select, sweep, compare, report |
//! | [`font`] | the run-time TrueType font of every figure (the study's and the lab's) |
//! | [`synth`] | seeded synthetic episodes with planted heads, for tests and benchmarks |
//! | [`StudyError`] | the crate's error type |
//!
//! Definitions and where they differ from the paper's code: `docs/method.md`.

pub mod baselines;
pub mod dataset;
mod error;
pub mod evaluate;
pub mod font;
pub mod labels;
pub mod r2r;
mod report;
pub mod select;
pub mod study;
pub mod sweep;
pub mod synth;

pub use error::{DrawError, StudyError};
