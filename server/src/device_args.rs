//! `--device` and `--dtype`, shared by `serve` and `probe`.

use anyhow::Context;
use clap::Args;
use navheads_model::{DeviceChoice, LoadOptions, Precision};

#[derive(Debug, Clone, Args)]
pub struct DeviceArgs {
    /// Where the model runs: `cpu`, or `cuda` (GPU 0). Default: cuda in a build with `--features
    /// cuda`, else cpu. CUDA without a usable GPU is an error, never a silent fall-back to the CPU.
    #[arg(long, value_name = "cpu|cuda")]
    device: Option<DeviceChoice>,
    /// Precision of the weights: `f32`, `bf16`, `f16`, or `q8_0` (the LLM's decoder-block linears
    /// block-quantised as GGUF's Q8_0, the rest bf16). Activations are in it on CUDA and f32 on
    /// the CPU; attention probabilities, taps and logits are f32 in every case. Default: bf16 on
    /// CUDA, f32 on the CPU.
    #[arg(long, value_name = "f32|bf16|f16|q8_0")]
    dtype: Option<Precision>,
}

impl DeviceArgs {
    /// Opens the device; the error says how to run on the CPU instead.
    pub fn load_options(&self) -> anyhow::Result<LoadOptions> {
        let device = self.device.unwrap_or_else(DeviceChoice::build_default);
        LoadOptions::new(device, self.dtype).context("--device")
    }
}
