//! A small model of NaVILA's architecture (SigLIP-style tower → `mlp_downsample` → LLaMA), trained
//! with candle's autograd on (8 frames, instruction, answer) samples and written in VILA's
//! checkpoint layout, so `navheads serve --model DIR` and every tool that loads a checkpoint run it.
//!
//! - [`net`]: the trainable forward (the inference model's computation on `Var`s) and the writer.
//! - [`train`]: AdamW with warmup and cosine decay, validation, resumable checkpoints, the log.
//! - [`data`]: the sample type, the [`SampleSource`] trait, a JSONL manifest and a synthetic task.

pub mod data;
pub mod net;
pub mod train;

pub use data::{ManifestSource, SampleSource, SyntheticSource, VlaSample};
pub use net::{VlaNet, VlaSize};
pub use train::{VlaTrainConfig, VlaTrainer};
