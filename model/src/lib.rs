//! NaVILA (SigLIP-So400M + `mlp_downsample` + LLaMA-3-8B) on candle, loading the released checkpoint
//! layout, with attention taps that hand out the instruction-to-frame attention of chosen heads from
//! the normal forward pass.
//!
//! The door is [`Navila`]: [`Navila::load`] a checkpoint directory or hub id, [`Navila::encode_frame`]
//! each new frame once, [`Navila::step`] over the frame history with [`StepOptions`] (taps, decoding).
//!
//! One step, in the order it runs:
//! - loading: `checkpoint` (directory or hub, tensors by name), `hub` (the hub cache), `config`
//!   (the checkpoint's own `config.json` files), `tiny` (seeded checkpoints for tests and the
//!   server's default);
//! - a frame: `image` (NaVILA's resize and normalisation), `siglip` (the vision tower up to the
//!   selected layer), `projector` (`mlp_downsample`);
//! - the prompt: `prompt` (frame selection, the llama_3 template, image placeholders);
//! - the LLM: `llama` (LLaMA-3 with its KV cache), `taps` (the chosen heads'
//!   instruction-to-frame attention), `decode` (greedy, free or constrained to the answers),
//!   `action` (the answer sentences and their parsing); `navila` ties them into one step;
//! - the CPU kernels under them: `attention`, `linear`, `norm`, `fast`; `allocator` is the
//!   binaries' mimalloc;
//! - [`ModelError`] (`error`) names what is at fault in every failure.

mod action;
pub mod allocator;
mod attention;
mod checkpoint;
mod config;
mod decode;
mod error;
mod fast;
mod hub;
mod image;
mod linear;
mod llama;
mod navila;
mod norm;
mod projector;
mod prompt;
mod siglip;
mod taps;
mod tiny;

#[cfg(test)]
mod parity_tests;
#[cfg(test)]
mod testing;

pub use action::{ANSWERS, ParseError, answer_action, answer_sentence, parse_action};
pub use checkpoint::{ModelSource, component_files};
pub use config::{
    LlamaConfig, NavilaConfig, ProjectorConfig, Rope, SiglipVisionConfig, TokenIds, TopConfig,
};
pub use decode::Decoding;
pub use error::{ModelError, Result};
pub use hub::{HubSettings, resolve as resolve_hub};
pub use image::{ImageLimits, decode_image, preprocess, resize_bicubic};
pub use llama::LlamaDims;
/// The one action type, the wire's: what [`parse_action`] and [`StepOutput::action`] give.
pub use navheads_api::{Action, ActionKind};
pub use navila::{
    DeviceChoice, FrameFeatures, LoadOptions, ModelSummary, Navila, Precision, StepOptions,
    StepOutput, StepRequest, StepTiming,
};
/// `mlp_downsample`'s parameter-free 2 × 2 merge, in NaVILA's token order (plain tensor ops, so the
/// trainer differentiates through the same code).
pub use projector::downsample;
pub use prompt::{IMAGE_TOKEN_INDEX, PromptLayout, PromptTokenizer, prompt_text, select_frames};
pub use taps::{TapPlan, TappedAttention};
pub use tiny::{
    CheckpointParts, TinyPreset, TinySpec, TinyTokenizer, generated_tokenizer, make_tiny,
    navila_top_config, trained_tokenizer, write_checkpoint,
};

/// Re-exported so callers can choose a device and precision without depending on candle directly.
pub use candle_core::{DType, Device};
