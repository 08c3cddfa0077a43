//! The online half of the training-free navigation-heads method (arXiv 2603.13782): what the server
//! runs on every step, with no ML, plotting or parallel dependencies. The offline study that finds a
//! model's heads and detector settings is `navheads-study`.
//!
//! Definitions follow the paper's public code where it and the paper differ; each choice is written
//! in `docs/method.md` and next to the function.
//!
//! | module | what |
//! |---|---|
//! | [`matrix`] | [`FrameInstructionMatrix`], one head's T×N attention on one step |
//! | [`scores`] | S_uniform, focus, S_peak, S_diag, S_shift, I_diag (Eq. 1–3) |
//! | [`entropy`] | normalised entropy, `e_system`, current-frame `s_peak` |
//! | [`stats`] | Cohen's d (Eq. 4) |
//! | [`config`] | head keys and lists, detector config files (the type is [`DetectorConfig`]) |
//! | [`detector`] | [`Detector`]: R_t (Eq. 5), the patience rule [`AlarmRule`], [`SafeCheckpoint`] |
//! | [`log`] | episode logs: our JSONL, the paper's JSONL, safetensors sidecar |
//!
//! The vocabulary shared with the wire ([`ActionKind`], [`Pose`], [`DetectorConfig`],
//! [`Direction`], [`Anomaly`], [`RecordHeads`]) is `navheads-api`'s, re-exported here.

pub mod config;
pub mod detector;
pub mod entropy;
mod error;
pub mod log;
pub mod matrix;
pub mod scores;
pub mod stats;

pub use detector::{AlarmRule, Detector, DetectorState, RuleStep, SafeCheckpoint};
pub use entropy::HeadMetrics;
pub use error::HeadsError;
pub use matrix::FrameInstructionMatrix;
pub use navheads_api::{
    ActionKind, Anomaly, AnomalyState, DetectorConfig, Direction, FieldError, HeadId, Pose,
    RecordHeads,
};
