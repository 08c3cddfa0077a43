//! The training-free navigation-heads method of HiVLA (arXiv 2603.13782) as a library with no ML
//! dependencies, and the offline study that finds a model's navigation heads and detector settings.
//!
//! Exact definitions follow the paper's public code (`shared/reference/hivla.md` §C); where it and
//! the paper differ the choice is documented next to the function.
//!
//! | module | what |
//! |---|---|
//! | [`matrix`] | [`FrameInstructionMatrix`], one head's T×N attention on one step |
//! | [`scores`] | S_uniform, focus, S_peak, S_diag, S_shift, I_diag (Eq. 1–3) |
//! | [`entropy`] | normalised entropy, `e_system`, current-frame `s_peak` (§C.2) |
//! | [`stats`] | Cohen's d (Eq. 4) |
//! | [`config`] | [`DetectorConfig`] (HTTP wire form), [`Direction`], head ids, config files |
//! | [`detector`] | [`Detector`]: R_t (Eq. 5), patience, [`SafeCheckpoint`] |
//! | [`r2r`] | VLN-CE R2R episodes and `_gt` paths |
//! | [`dataset`] | labelled steps joined with logs ([`dataset::StudySet`]); E_t and R_t series |
//! | [`labels`] | phase labeler (§3.2), `labels.jsonl` |
//! | [`log`] | episode logs: our JSONL, the paper's JSONL, safetensors sidecar |
//! | [`font`] | the run-time TrueType font of every figure |
//! | [`evaluate`] | alarm rule and EDR/FER/Gap/latency, step precision/recall/F1 (both scorings) |
//! | [`baselines`] | stagnation, action failure, action-probability uncertainty (§C.6) |
//! | [`select`] | I_diag ranking (H_tmp), Cohen's d ranking and the elbow rule (H_nav) |
//! | [`sweep`] | the (K, W, P, τ) grid search and best-config selection (§C.5) |
//! | [`study`] | the pipeline stages: label, htmp, select, sweep, compare, report |
//! | [`synth`] | seeded synthetic episodes with planted heads, for tests and benchmarks |

pub mod action;
pub mod baselines;
pub mod config;
pub mod dataset;
pub mod detector;
pub mod entropy;
mod error;
pub mod evaluate;
pub mod font;
pub mod labels;
pub mod log;
pub mod matrix;
pub mod r2r;
mod report;
pub mod scores;
pub mod select;
pub mod stats;
pub mod study;
pub mod sweep;
pub mod synth;

pub use action::ActionName;
pub use config::{DetectorConfig, Direction, HeadId};
pub use detector::{Decision, Detector, Pose, SafeCheckpoint, State};
pub use entropy::HeadMetrics;
pub use error::HeadsError;
pub use matrix::FrameInstructionMatrix;
