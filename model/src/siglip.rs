//! The SigLIP vision tower up to the layer VILA selects (`mm_vision_select_layer`, −2 for NaVILA):
//! patch embedding, learned position embedding, pre-LN encoder blocks. Neither the post-layernorm
//! nor the attention-pool head is loaded: VILA never runs them (`docs/conventions.md#vision-tower-and-the-selected-layer`).

use crate::norm::Norm;
use candle_core::{DType, Module, Tensor};

use crate::attention::CpuAttention;
use crate::linear::{Linear, matmul_dtype};

use crate::checkpoint::Weights;
use crate::config::SiglipVisionConfig;
use crate::error::Result;

struct Attention {
    /// Q, K and V side by side: `[3 · hidden, hidden]`.
    qkv_proj: Linear,
    out_proj: Linear,
    heads: usize,
    head_dim: usize,
}

impl Attention {
    fn load(w: &Weights, cfg: &SiglipVisionConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        let part = |name: &str| w.pp(name).linear(h, h, true);
        Ok(Self {
            qkv_proj: Linear::concat(&[part("q_proj")?, part("k_proj")?, part("v_proj")?])?,
            out_proj: w.pp("out_proj").linear(h, h, true)?,
            heads: cfg.num_attention_heads,
            head_dim: h / cfg.num_attention_heads,
        })
    }

    /// `residual + attention(x)`.
    fn forward(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        // `[B, N, 3, heads, head_dim]`: Q, K and V are views of one product's output.
        let qkv = self
            .qkv_proj
            .forward(x)?
            .reshape((b, n, 3, self.heads, self.head_dim))?;
        let part = |i: usize| -> Result<Tensor> { Ok(qkv.narrow(2, i, 1)?.squeeze(2)?) };
        if x.device().is_cpu() {
            // Attended in place, without copies (`crate::attention`).
            let f32 = |i: usize| -> Result<Tensor> { Ok(part(i)?.to_dtype(DType::F32)?) };
            let scale = (self.head_dim as f32).powf(-0.5);
            let (out, _, _) =
                CpuAttention::new(scale, None, None).run(&f32(0)?, &f32(1)?, &f32(2)?)?;
            return Ok(self
                .out_proj
                .forward_residual(&out.to_dtype(x.dtype())?, residual)?);
        }
        let dt = matmul_dtype(x);
        let split = |i: usize| -> Result<Tensor> {
            Ok(part(i)?.transpose(1, 2)?.to_dtype(dt)?.contiguous()?)
        };
        let (q, k, v) = (split(0)?, split(1)?, split(2)?);
        let scale = (self.head_dim as f64).powf(-0.5);
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let probs = crate::fast::softmax_last_dim(&scores.to_dtype(DType::F32)?)?.to_dtype(dt)?;
        let out = probs
            .matmul(&v)?
            .to_dtype(x.dtype())?
            .transpose(1, 2)?
            .reshape((b, n, c))?;
        Ok(self.out_proj.forward_residual(&out, residual)?)
    }
}

struct Mlp {
    fc1: Linear,
    fc2: Linear,
    exact_gelu: bool,
}

impl Mlp {
    /// `residual + mlp(x)`.
    fn forward(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        let h = if self.exact_gelu {
            self.fc1.forward(x)?.gelu_erf()?
        } else {
            self.fc1.forward_gelu_tanh(x)?
        };
        Ok(self.fc2.forward_residual(&h, residual)?)
    }
}

struct EncoderLayer {
    layer_norm1: Norm,
    self_attn: Attention,
    layer_norm2: Norm,
    mlp: Mlp,
}

impl EncoderLayer {
    fn load(w: &Weights, cfg: &SiglipVisionConfig) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            layer_norm1: w.pp("layer_norm1").layer_norm(h, cfg.layer_norm_eps)?,
            self_attn: Attention::load(&w.pp("self_attn"), cfg)?,
            layer_norm2: w.pp("layer_norm2").layer_norm(h, cfg.layer_norm_eps)?,
            mlp: Mlp {
                fc1: w.pp("mlp.fc1").linear(h, i, true)?,
                fc2: w.pp("mlp.fc2").linear(i, h, true)?,
                // HF's "gelu" is the exact erf form; "gelu_pytorch_tanh"/"gelu_new" the tanh one.
                exact_gelu: cfg.hidden_act == "gelu",
            },
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.self_attn.forward(&self.layer_norm1.forward(x)?, x)?;
        self.mlp.forward(&self.layer_norm2.forward(&x)?, &x)
    }
}

/// SigLIP truncated after `layers_used` encoder layers.
pub struct VisionTower {
    /// The stride-p convolution as a product over flattened patches: `[hidden, 3·p·p]`.
    patch_embedding: Linear,
    patch: usize,
    grid: usize,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
}

impl VisionTower {
    /// `w` is rooted at the vision tower's safetensors (`vision_model.*` names).
    pub(crate) fn load(w: &Weights, cfg: &SiglipVisionConfig, layers_used: usize) -> Result<Self> {
        let w = w.pp("vision_model");
        let emb = w.pp("embeddings");
        let (h, p) = (cfg.hidden_size, cfg.patch_size);
        let patches = cfg.grid() * cfg.grid();
        let conv_w = emb
            .pp("patch_embedding")
            .get_stored((h, cfg.num_channels, p, p), "weight")?;
        let conv_b = emb.pp("patch_embedding").get(h, "bias")?;
        let patch_embedding = Linear::new(conv_w.flatten_from(1)?, Some(conv_b));
        let position_embedding = emb.pp("position_embedding").get((patches, h), "weight")?;
        let enc = w.pp("encoder.layers");
        let layers = (0..layers_used)
            .map(|i| EncoderLayer::load(&enc.pp(i), cfg))
            .collect::<Result<_>>()?;
        Ok(Self {
            patch_embedding,
            patch: p,
            grid: cfg.grid(),
            position_embedding,
            layers,
        })
    }

    /// `[B, 3, S, S]` pixels → `[B, patches, hidden]` hidden state of the selected layer.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        // A stride-p, p×p convolution without padding is one product over the patches (the
        // trailing S − g·p pixels are outside every patch, as the convolution drops them), with
        // each patch flattened as (channel, row, column) like the kernel.
        let (b, c, _, _) = pixels.dims4()?;
        let (g, p) = (self.grid, self.patch);
        let patches = pixels
            .narrow(2, 0, g * p)?
            .narrow(3, 0, g * p)?
            .reshape((b, c, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))? // [B, row, col, C, p, p]: token = row * g + col
            .contiguous()?
            .reshape((b, g * g, c * p * p))?;
        let x = self.patch_embedding.forward(&patches)?;
        let mut x = x.broadcast_add(&self.position_embedding)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        Ok(x)
    }
}
