//! The trainable NaVILA: the inference model's computation (`navheads_model`'s `siglip`,
//! `projector`, `llama`) written in plain candle ops on `Var`s, so candle's autograd runs through it.
//!
//! The same choices as the inference model: patch convolution as one product over flattened
//! (channel, row, column) patches, learned position embeddings, pre-LN SigLIP blocks with tanh GELU
//! up to `mm_vision_select_layer` −2 (the last stored layer is never run), `mlp_downsample` (zero
//! padding to even sides, the 2 × 2 merge in its column-major token order, LayerNorm, Linear, exact
//! GELU, Linear), LLaMA with RMSNorm, RoPE (`rotate_half`, θ from the config), grouped KV heads and
//! SwiGLU, an untied `lm_head`. The prompt is `navheads_model`'s own (`PromptTokenizer::layout`),
//! with each frame's tokens spliced where its placeholder is. Norms, softmax and RoPE are composed
//! of differentiable ops (candle's fused kernels have no backward pass).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{D, DType, Device, IndexOp, Tensor, Var};
use image::RgbImage;
use navheads_model::{
    CheckpointParts, IMAGE_TOKEN_INDEX, LlamaConfig, PromptTokenizer, SiglipVisionConfig, TokenIds,
    generated_tokenizer, navila_top_config, preprocess, write_checkpoint,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dataset::VlaSample;

/// NaVILA's frames per step.
pub const NUM_FRAMES: usize = 8;
/// LLaMA-3's RoPE base.
const ROPE_THETA: f64 = 500_000.0;
/// SigLIP's LayerNorm epsilon (`layer_norm_eps`).
const VISION_LN_EPS: f64 = 1e-6;
/// The projector's LayerNorm epsilon (PyTorch's default, as VILA builds it).
const PROJECTOR_LN_EPS: f64 = 1e-5;
/// LLaMA-3's RMSNorm epsilon.
const RMS_EPS: f64 = 1e-5;
/// The standard deviation of initial weights (HF's `initializer_range`).
const INIT_STD: f32 = 0.02;

/// The model's sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct VlaSize {
    /// Frame side in pixels (frames are resized to it).
    pub image_size: usize,
    pub patch_size: usize,
    pub vision_hidden: usize,
    pub vision_intermediate: usize,
    /// Vision layers run (the checkpoint stores one more, as `mm_vision_select_layer` −2 skips it).
    pub vision_layers: usize,
    pub vision_heads: usize,
    pub hidden: usize,
    pub intermediate: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
}

impl VlaSize {
    /// 64 × 64 frames, patch 8 (16 tokens per frame), SigLIP 64 wide × 2 layers, LLaMA 128 × 4.
    pub const TINY: Self = Self {
        image_size: 64,
        patch_size: 8,
        vision_hidden: 64,
        vision_intermediate: 256,
        vision_layers: 2,
        vision_heads: 4,
        hidden: 128,
        intermediate: 384,
        layers: 4,
        heads: 4,
        kv_heads: 2,
    };
    /// 64 × 64 frames, patch 8, SigLIP 96 wide × 3 layers, LLaMA 192 × 4.
    pub const BASE: Self = Self {
        image_size: 64,
        patch_size: 8,
        vision_hidden: 96,
        vision_intermediate: 384,
        vision_layers: 3,
        vision_heads: 4,
        hidden: 192,
        intermediate: 512,
        layers: 4,
        heads: 4,
        kv_heads: 2,
    };

    pub fn named(name: &str) -> Option<Self> {
        match name {
            "tiny" => Some(Self::TINY),
            "base" => Some(Self::BASE),
            _ => None,
        }
    }

    fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Tokens per frame after the 2 × 2 merge.
    pub fn tokens_per_frame(&self) -> usize {
        let side = self.grid().div_ceil(2);
        side * side
    }

    fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }

    fn check(&self) -> Result<()> {
        if self.image_size < self.patch_size || self.patch_size == 0 {
            bail!(
                "image_size {} gives no patches of {}",
                self.image_size,
                self.patch_size
            );
        }
        if !self.vision_hidden.is_multiple_of(self.vision_heads)
            || !self.hidden.is_multiple_of(self.heads)
            || !self.heads.is_multiple_of(self.kv_heads)
            || !self.head_dim().is_multiple_of(2)
        {
            bail!("head counts do not divide the widths: {self:?}");
        }
        Ok(())
    }
}

/// The parameters, by checkpoint name (`llm/…`, `vision_tower/…`, `mm_projector/…`), in f32.
pub struct VlaNet {
    size: VlaSize,
    vars: BTreeMap<String, Var>,
    tokenizer: PromptTokenizer,
    tokenizer_json: serde_json::Value,
    /// The answer's stop token (`<|eot_id|>`, what NaVILA's template ends a reply with).
    eot: u32,
    bos: Option<u32>,
    eos: Option<u32>,
    vocab: usize,
    device: Device,
    /// Run the prompt's text before the first frame once per batch (see [`Self::llm_hidden`]).
    shared_prefix: bool,
}

/// Box–Muller normals from a seeded ChaCha stream.
fn normals(rng: &mut ChaCha8Rng, n: usize, mean: f32, std: f32) -> Vec<f32> {
    use rand::Rng;
    (0..n)
        .map(|_| {
            let u1: f64 = 1.0 - rng.random::<f64>();
            let u2: f64 = rng.random::<f64>();
            let z = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
            mean + std * z as f32
        })
        .collect()
}

/// A sample laid out for the LLM: unexpanded prompt ids, its expanded length, the answer ids.
struct Laid {
    token_ids: Vec<i64>,
    /// Ids before the first frame: the same for every instruction.
    prefix_len: usize,
    prompt_len: usize,
    answer: Vec<u32>,
}

impl VlaNet {
    /// Fresh weights from `seed`: weights N(0, 0.02), norms 1, biases 0. With `jitter`, norms and
    /// biases are drawn too (1 ± 0.1, ± 0.02), so a comparison with the inference model exercises
    /// every tensor.
    pub fn new(size: VlaSize, seed: u64, jitter: bool) -> Result<Self> {
        size.check()?;
        let device = Device::Cpu;
        let tokenizer_json = generated_tokenizer();
        let tokenizer = tokenizers::Tokenizer::from_bytes(tokenizer_json.to_string().as_bytes())
            .map_err(|e| anyhow::anyhow!("the generated tokenizer: {e}"))?;
        let vocab = tokenizer.get_vocab_size(true);
        let id = |t: &str| tokenizer.token_to_id(t);
        let (bos, eos, eot) = (
            id("<|begin_of_text|>"),
            id("<|end_of_text|>"),
            id("<|eot_id|>").context("the tokenizer has no <|eot_id|>")?,
        );
        let tokenizer = PromptTokenizer::new(tokenizer, bos, &[]);
        let mut vars = BTreeMap::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (name, shape, kind) in Self::specs(&size, vocab) {
            let n: usize = shape.iter().product();
            let data = match kind {
                Kind::Weight => normals(&mut rng, n, 0.0, INIT_STD),
                Kind::Norm if jitter => normals(&mut rng, n, 1.0, 0.1),
                Kind::Norm => vec![1.0; n],
                Kind::Bias if jitter => normals(&mut rng, n, 0.0, 0.02),
                Kind::Bias => vec![0.0; n],
            };
            let t = Tensor::from_vec(data, shape.as_slice(), &device)?;
            vars.insert(name, Var::from_tensor(&t)?);
        }
        Ok(Self {
            size,
            vars,
            tokenizer,
            tokenizer_json,
            eot,
            bos,
            eos,
            vocab,
            device,
            shared_prefix: true,
        })
    }

    /// Every parameter: name, shape, how it is initialised.
    fn specs(s: &VlaSize, vocab: usize) -> Vec<(String, Vec<usize>, Kind)> {
        let mut out = Vec::new();
        let mut add = |name: String, shape: &[usize], kind: Kind| {
            out.push((name, shape.to_vec(), kind));
        };
        let (vh, vi, p) = (s.vision_hidden, s.vision_intermediate, s.patch_size);
        let v = "vision_tower/vision_model";
        add(
            format!("{v}.embeddings.patch_embedding.weight"),
            &[vh, 3 * p * p],
            Kind::Weight,
        );
        add(
            format!("{v}.embeddings.patch_embedding.bias"),
            &[vh],
            Kind::Bias,
        );
        add(
            format!("{v}.embeddings.position_embedding.weight"),
            &[s.grid() * s.grid(), vh],
            Kind::Weight,
        );
        // One more layer than is run: the one `mm_vision_select_layer` −2 leaves out.
        for l in 0..=s.vision_layers {
            let pre = format!("{v}.encoder.layers.{l}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                add(
                    format!("{pre}.self_attn.{proj}.weight"),
                    &[vh, vh],
                    Kind::Weight,
                );
                add(format!("{pre}.self_attn.{proj}.bias"), &[vh], Kind::Bias);
            }
            for norm in ["layer_norm1", "layer_norm2"] {
                add(format!("{pre}.{norm}.weight"), &[vh], Kind::Norm);
                add(format!("{pre}.{norm}.bias"), &[vh], Kind::Bias);
            }
            add(format!("{pre}.mlp.fc1.weight"), &[vi, vh], Kind::Weight);
            add(format!("{pre}.mlp.fc1.bias"), &[vi], Kind::Bias);
            add(format!("{pre}.mlp.fc2.weight"), &[vh, vi], Kind::Weight);
            add(format!("{pre}.mlp.fc2.bias"), &[vh], Kind::Bias);
        }
        add(format!("{v}.post_layernorm.weight"), &[vh], Kind::Norm);
        add(format!("{v}.post_layernorm.bias"), &[vh], Kind::Bias);
        let (h, merged) = (s.hidden, 4 * vh);
        add("mm_projector/layers.1.weight".into(), &[merged], Kind::Norm);
        add("mm_projector/layers.1.bias".into(), &[merged], Kind::Bias);
        add(
            "mm_projector/layers.2.weight".into(),
            &[h, merged],
            Kind::Weight,
        );
        add("mm_projector/layers.2.bias".into(), &[h], Kind::Bias);
        add("mm_projector/layers.4.weight".into(), &[h, h], Kind::Weight);
        add("mm_projector/layers.4.bias".into(), &[h], Kind::Bias);
        let hd = s.head_dim();
        let (q, kv, i) = (s.heads * hd, s.kv_heads * hd, s.intermediate);
        add(
            "llm/model.embed_tokens.weight".into(),
            &[vocab, h],
            Kind::Weight,
        );
        for l in 0..s.layers {
            let pre = format!("llm/model.layers.{l}");
            add(format!("{pre}.input_layernorm.weight"), &[h], Kind::Norm);
            add(
                format!("{pre}.post_attention_layernorm.weight"),
                &[h],
                Kind::Norm,
            );
            add(
                format!("{pre}.self_attn.q_proj.weight"),
                &[q, h],
                Kind::Weight,
            );
            add(
                format!("{pre}.self_attn.k_proj.weight"),
                &[kv, h],
                Kind::Weight,
            );
            add(
                format!("{pre}.self_attn.v_proj.weight"),
                &[kv, h],
                Kind::Weight,
            );
            add(
                format!("{pre}.self_attn.o_proj.weight"),
                &[h, q],
                Kind::Weight,
            );
            add(format!("{pre}.mlp.gate_proj.weight"), &[i, h], Kind::Weight);
            add(format!("{pre}.mlp.up_proj.weight"), &[i, h], Kind::Weight);
            add(format!("{pre}.mlp.down_proj.weight"), &[h, i], Kind::Weight);
        }
        add("llm/model.norm.weight".into(), &[h], Kind::Norm);
        add("llm/lm_head.weight".into(), &[vocab, h], Kind::Weight);
        out
    }

    /// Whether the prompt's text before the first frame runs once per batch (default) or in
    /// every sample; the values are the same, the cost is not.
    pub fn set_shared_prefix(&mut self, on: bool) {
        self.shared_prefix = on;
    }

    pub fn size(&self) -> &VlaSize {
        &self.size
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn parameter_count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    fn w(&self, name: &str) -> Result<&Tensor> {
        self.vars
            .get(name)
            .map(|v| v.as_tensor())
            .with_context(|| format!("no parameter {name}"))
    }

    /// `x · wᵀ (+ b)` over the last dimension.
    fn linear(&self, x: &Tensor, w: &str, b: Option<&str>) -> Result<Tensor> {
        let w = self.w(w)?;
        let dims = x.dims().to_vec();
        let (out_dim, in_dim) = w.dims2()?;
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((rows, in_dim))?.matmul(&w.t()?)?;
        let y = match b {
            Some(b) => y.broadcast_add(self.w(b)?)?,
            None => y,
        };
        let mut shape = dims;
        *shape.last_mut().expect("at least one dimension") = out_dim;
        Ok(y.reshape(shape)?)
    }

    fn layer_norm(&self, x: &Tensor, prefix: &str, eps: f64) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let x = x.broadcast_sub(&mean)?;
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        let x = x.broadcast_div(&(var + eps)?.sqrt()?)?;
        Ok(x.broadcast_mul(self.w(&format!("{prefix}.weight"))?)?
            .broadcast_add(self.w(&format!("{prefix}.bias"))?)?)
    }

    fn rms_norm(&self, x: &Tensor, weight: &str) -> Result<Tensor> {
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        let x = x.broadcast_div(&(ms + RMS_EPS)?.sqrt()?)?;
        Ok(x.broadcast_mul(self.w(weight)?)?)
    }

    /// `[F, 3, S, S]` normalised pixels → `[F, tokens_per_frame, hidden]` projected frame tokens.
    pub fn encode_pixels(&self, pixels: &Tensor) -> Result<Tensor> {
        let s = &self.size;
        let (f, c, _, _) = pixels.dims4()?;
        let (g, p, vh) = (s.grid(), s.patch_size, s.vision_hidden);
        let patches = pixels
            .narrow(2, 0, g * p)?
            .narrow(3, 0, g * p)?
            .reshape((f, c, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((f, g * g, c * p * p))?;
        let v = "vision_tower/vision_model";
        let mut x = self
            .linear(
                &patches,
                &format!("{v}.embeddings.patch_embedding.weight"),
                Some(&format!("{v}.embeddings.patch_embedding.bias")),
            )?
            .broadcast_add(self.w(&format!("{v}.embeddings.position_embedding.weight"))?)?;
        let (heads, hd) = (s.vision_heads, vh / s.vision_heads);
        for l in 0..s.vision_layers {
            let pre = format!("{v}.encoder.layers.{l}");
            let h = self.layer_norm(&x, &format!("{pre}.layer_norm1"), VISION_LN_EPS)?;
            let proj = |name: &str| -> Result<Tensor> {
                let w = format!("{pre}.self_attn.{name}.weight");
                let b = format!("{pre}.self_attn.{name}.bias");
                Ok(self
                    .linear(&h, &w, Some(&b))?
                    .reshape((f, g * g, heads, hd))?
                    .transpose(1, 2)?
                    .contiguous()?)
            };
            let (q, k, vv) = (proj("q_proj")?, proj("k_proj")?, proj("v_proj")?);
            let scores = (q.matmul(&k.t()?)? * (hd as f64).powf(-0.5))?;
            let probs = candle_nn::ops::softmax(&scores, D::Minus1)?;
            let out = probs
                .matmul(&vv)?
                .transpose(1, 2)?
                .reshape((f, g * g, vh))?;
            x = (x + self.linear(
                &out,
                &format!("{pre}.self_attn.out_proj.weight"),
                Some(&format!("{pre}.self_attn.out_proj.bias")),
            )?)?;
            let h = self.layer_norm(&x, &format!("{pre}.layer_norm2"), VISION_LN_EPS)?;
            let h = self
                .linear(
                    &h,
                    &format!("{pre}.mlp.fc1.weight"),
                    Some(&format!("{pre}.mlp.fc1.bias")),
                )?
                .gelu()?;
            x = (x + self.linear(
                &h,
                &format!("{pre}.mlp.fc2.weight"),
                Some(&format!("{pre}.mlp.fc2.bias")),
            )?)?;
        }
        let x = navheads_model::downsample(&x)?;
        let x = self.layer_norm(&x, "mm_projector/layers.1", PROJECTOR_LN_EPS)?;
        let x = self
            .linear(
                &x,
                "mm_projector/layers.2.weight",
                Some("mm_projector/layers.2.bias"),
            )?
            .gelu_erf()?;
        self.linear(
            &x,
            "mm_projector/layers.4.weight",
            Some("mm_projector/layers.4.bias"),
        )
    }

    /// `[3, S, S]` normalised pixels of a frame, as the inference model prepares them.
    pub fn pixels(&self, frame: &RgbImage) -> Result<Tensor> {
        Ok(preprocess(
            frame,
            self.size.image_size as u32,
            &self.device,
        )?)
    }

    /// `[F, 3, S, S]` pixels of every slot of every sample.
    fn batch_pixels(&self, samples: &[&VlaSample]) -> Result<Tensor> {
        let mut all = Vec::new();
        for s in samples {
            if s.frames.len() != NUM_FRAMES {
                bail!(
                    "a sample has {} frame slots, the model takes {NUM_FRAMES}",
                    s.frames.len()
                );
            }
            for f in &s.frames {
                all.push(self.pixels(f)?);
            }
        }
        Ok(Tensor::stack(&all, 0)?)
    }

    fn lay_out(&self, instruction: &str, answer: &[u32]) -> Result<Laid> {
        let layout =
            self.tokenizer
                .layout(instruction, NUM_FRAMES, self.size.tokens_per_frame())?;
        let prefix_len = layout
            .token_ids
            .iter()
            .position(|&id| id == IMAGE_TOKEN_INDEX)
            .context("a prompt without frames")?;
        Ok(Laid {
            prefix_len,
            token_ids: layout.token_ids,
            prompt_len: layout.expanded_len,
            answer: answer.to_vec(),
        })
    }

    /// The answer's ids as the model must generate them: the text, then `<|eot_id|>`.
    pub fn answer_ids(&self, answer: &str) -> Result<Vec<u32>> {
        let mut ids = self.tokenizer.encode_plain(answer)?;
        ids.push(self.eot);
        Ok(ids)
    }

    /// `[len, head_dim]` cos and sin of positions `pos..pos + len` (f32 angles, as the
    /// inference model's tables).
    fn rope_tables(&self, pos: usize, len: usize) -> Result<(Tensor, Tensor)> {
        let d = self.size.head_dim();
        let base = ROPE_THETA as f32;
        let freqs: Vec<f32> = (0..d / 2)
            .map(|i| 1.0 / base.powf((2 * i) as f32 / d as f32))
            .collect();
        let (mut cos, mut sin) = (Vec::with_capacity(len * d), Vec::with_capacity(len * d));
        for p in pos..pos + len {
            // Each half of the head sees the same angles (`rotate_half`'s layout).
            for _ in 0..2 {
                for f in &freqs {
                    let a = p as f32 * f;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
        Ok((
            Tensor::from_vec(cos, (len, d), &self.device)?,
            Tensor::from_vec(sin, (len, d), &self.device)?,
        ))
    }

    /// One decoder layer over `x` `[B, n, hidden]` at positions `pos..pos + n`, whose rows also see
    /// `past` keys and values `[B, kv_heads, p, head_dim]` (the shared prefix) before their own
    /// causal keys. Returns the layer's output and this segment's keys and values.
    fn layer(
        &self,
        layer: usize,
        x: &Tensor,
        pos: usize,
        past: Option<&(Tensor, Tensor)>,
    ) -> Result<(Tensor, (Tensor, Tensor))> {
        let s = &self.size;
        let (b, n, _) = x.dims3()?;
        let (hd, heads, kvh) = (s.head_dim(), s.heads, s.kv_heads);
        let rep = heads / kvh;
        let (cos, sin) = self.rope_tables(pos, n)?;
        let rope = |t: &Tensor| -> Result<Tensor> {
            let half = hd / 2;
            let x1 = t.narrow(D::Minus1, 0, half)?;
            let x2 = t.narrow(D::Minus1, half, half)?;
            let rotated = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
            Ok((t.broadcast_mul(&cos)? + rotated.broadcast_mul(&sin)?)?)
        };
        let pre = format!("llm/model.layers.{layer}");
        let h = self.rms_norm(x, &format!("{pre}.input_layernorm.weight"))?;
        let split = |name: &str, nh: usize| -> Result<Tensor> {
            Ok(self
                .linear(&h, &format!("{pre}.self_attn.{name}.weight"), None)?
                .reshape((b, n, nh, hd))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = rope(&split("q_proj", heads)?)?;
        let k = rope(&split("k_proj", kvh)?)?;
        let v = split("v_proj", kvh)?;
        let p = past.map_or(Ok(0), |(pk, _)| pk.dim(2))?;
        let (keys, values) = match past {
            Some((pk, pv)) => (
                Tensor::cat(&[&pk.broadcast_as((b, kvh, p, hd))?, &k], 2)?,
                Tensor::cat(&[&pv.broadcast_as((b, kvh, p, hd))?, &v], 2)?,
            ),
            None => (k.clone(), v.clone()),
        };
        let total = p + n;
        // Query head j reads KV head j / rep (HF's `repeat_kv`).
        let expand = |t: &Tensor| -> Result<Tensor> {
            Ok(t.unsqueeze(2)?
                .broadcast_as((b, kvh, rep, total, hd))?
                .contiguous()?
                .reshape((b, heads, total, hd))?)
        };
        let mask: Vec<f32> = (0..n)
            .flat_map(|i| (0..total).map(move |j| if j > p + i { f32::NEG_INFINITY } else { 0.0 }))
            .collect();
        let mask = Tensor::from_vec(mask, (n, total), &self.device)?;
        let scores =
            (q.matmul(&expand(&keys)?.t()?)? * (hd as f64).powf(-0.5))?.broadcast_add(&mask)?;
        let probs = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let out = probs
            .matmul(&expand(&values)?)?
            .transpose(1, 2)?
            .reshape((b, n, heads * hd))?;
        let x = (x + self.linear(&out, &format!("{pre}.self_attn.o_proj.weight"), None)?)?;
        let h = self.rms_norm(&x, &format!("{pre}.post_attention_layernorm.weight"))?;
        let gate = self
            .linear(&h, &format!("{pre}.mlp.gate_proj.weight"), None)?
            .silu()?;
        let up = self.linear(&h, &format!("{pre}.mlp.up_proj.weight"), None)?;
        let x = (&x + self.linear(&(gate * up)?, &format!("{pre}.mlp.down_proj.weight"), None)?)?;
        Ok((x, (k, v)))
    }

    /// Final hidden states `[B, n, hidden]` of right-padded sequences `suffix` `[B, n, hidden]`
    /// that all follow the same `prefix` `[1, p, hidden]`. The prefix runs once for the batch
    /// (its rows see only the prefix, so they are the same in every sample) and the suffix rows
    /// attend to its keys; with `shared_prefix` off the prefix is run in every row of the batch,
    /// which computes the same values.
    fn llm_hidden(&self, prefix: &Tensor, suffix: &Tensor) -> Result<Tensor> {
        let p = prefix.dim(1)?;
        let mut x = suffix.clone();
        if !self.shared_prefix || p == 0 {
            let b = suffix.dim(0)?;
            let full = Tensor::cat(
                &[&prefix.broadcast_as((b, p, self.size.hidden))?, suffix],
                1,
            )?;
            let mut y = full;
            for layer in 0..self.size.layers {
                y = self.layer(layer, &y, 0, None)?.0;
            }
            let n = suffix.dim(1)?;
            return self.rms_norm(&y.narrow(1, p, n)?, "llm/model.norm.weight");
        }
        let mut xp = prefix.clone();
        for layer in 0..self.size.layers {
            let (yp, kv) = self.layer(layer, &xp, 0, None)?;
            x = self.layer(layer, &x, p, Some(&kv))?.0;
            xp = yp;
        }
        self.rms_norm(&x, "llm/model.norm.weight")
    }

    fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        if let Some(bad) = ids.iter().find(|&&id| id as usize >= self.vocab) {
            bail!("token id {bad} is outside the vocabulary of {}", self.vocab);
        }
        Ok(self
            .w("llm/model.embed_tokens.weight")?
            .index_select(&Tensor::new(ids, &self.device)?, 0)?)
    }

    /// Input embeddings of one sample after the shared prefix (the text before the first frame):
    /// text runs embedded, each placeholder replaced by its frame's tokens, then the answer tokens
    /// fed (all but the last).
    fn splice(&self, laid: &Laid, frames: &Tensor) -> Result<Tensor> {
        let mut pieces = Vec::new();
        let mut run: Vec<u32> = Vec::new();
        let mut frame = 0;
        for &id in &laid.token_ids[laid.prefix_len..] {
            if id == IMAGE_TOKEN_INDEX {
                if !run.is_empty() {
                    pieces.push(self.embed(&run)?);
                    run.clear();
                }
                pieces.push(frames.i(frame)?);
                frame += 1;
            } else {
                run.push(u32::try_from(id).context("negative token id in the prompt")?);
            }
        }
        run.extend_from_slice(&laid.answer[..laid.answer.len().saturating_sub(1)]);
        if !run.is_empty() {
            pieces.push(self.embed(&run)?);
        }
        Ok(Tensor::cat(&pieces, 0)?)
    }

    /// Logits `[Σ answer tokens, vocab]` of the positions that predict each sample's answer tokens.
    /// After the shared prefix, the samples are right-padded to one length (causal attention:
    /// padding at the end changes nothing before it) and run as one batch.
    fn answer_logits(&self, samples: &[&VlaSample], answers: &[Vec<u32>]) -> Result<Tensor> {
        let frames = self.encode_pixels(&self.batch_pixels(samples)?)?;
        let (tpf, h) = (self.size.tokens_per_frame(), self.size.hidden);
        let frames = frames.reshape((samples.len(), NUM_FRAMES, tpf, h))?;
        let mut seqs = Vec::with_capacity(samples.len());
        let mut lens = Vec::with_capacity(samples.len());
        let mut prefix_ids: Option<Vec<i64>> = None;
        for (i, (s, ans)) in samples.iter().zip(answers).enumerate() {
            if ans.is_empty() {
                bail!("an empty answer");
            }
            let laid = self.lay_out(&s.instruction, ans)?;
            let own = &laid.token_ids[..laid.prefix_len];
            match &prefix_ids {
                None => prefix_ids = Some(own.to_vec()),
                Some(p) if p.as_slice() != own => {
                    bail!("the prompts differ before the first frame")
                }
                Some(_) => {}
            }
            seqs.push(self.splice(&laid, &frames.i(i)?)?);
            lens.push((laid.prompt_len - laid.prefix_len, ans.len()));
        }
        let prefix_ids = prefix_ids.context("an empty batch")?;
        let prefix_ids: Vec<u32> = prefix_ids
            .iter()
            .map(|&id| u32::try_from(id))
            .collect::<std::result::Result<_, _>>()
            .context("negative token id in the prompt")?;
        let prefix = self.embed(&prefix_ids)?.unsqueeze(0)?;
        let max = seqs
            .iter()
            .map(|t| t.dim(0))
            .collect::<candle_core::Result<Vec<_>>>()?
            .into_iter()
            .max()
            .context("an empty batch")?;
        let padded = seqs
            .iter()
            .map(|t| {
                let n = t.dim(0)?;
                if n == max {
                    Ok(t.clone())
                } else {
                    let pad = Tensor::zeros((max - n, h), DType::F32, &self.device)?;
                    Tensor::cat(&[t, &pad], 0)
                }
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut rows: Vec<u32> = Vec::new();
        for (i, &(prompt, n)) in lens.iter().enumerate() {
            rows.extend((0..n).map(|k| (i * max + prompt - 1 + k) as u32));
        }
        let hidden = self.llm_hidden(&prefix, &Tensor::stack(&padded, 0)?)?;
        let picked = hidden
            .reshape((samples.len() * max, h))?
            .index_select(&Tensor::new(rows.as_slice(), &self.device)?, 0)?;
        Ok(picked.matmul(&self.w("llm/lm_head.weight")?.t()?)?)
    }

    /// Mean cross-entropy over every answer token of the batch (NaVILA's reply and its stop token),
    /// and how many samples the greedy walk would answer exactly (every answer token the argmax).
    pub fn loss(&self, samples: &[&VlaSample]) -> Result<(Tensor, usize)> {
        let answers = samples
            .iter()
            .map(|s| self.answer_ids(&s.answer))
            .collect::<Result<Vec<_>>>()?;
        let logits = self.answer_logits(samples, &answers)?;
        let targets: Vec<u32> = answers.iter().flatten().copied().collect();
        let loss = candle_nn::loss::cross_entropy(
            &logits,
            &Tensor::new(targets.as_slice(), &self.device)?,
        )?;
        let argmax: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
        let mut at = 0;
        let mut exact = 0;
        for a in &answers {
            exact += usize::from(argmax[at..at + a.len()] == a[..]);
            at += a.len();
        }
        Ok((loss, exact))
    }

    /// Logits `[continuation.len() + 1, vocab]` after the prompt of `sample` followed by
    /// `continuation`: row k predicts the token after the prompt and `continuation[..k]`.
    pub fn continuation_logits(&self, sample: &VlaSample, continuation: &[u32]) -> Result<Tensor> {
        let mut fed = continuation.to_vec();
        // The last fed id is dropped by the splice, as an answer's stop token is.
        fed.push(0);
        self.answer_logits(&[sample], &[fed])
    }

    /// The greedy reply (free decoding) up to a stop token or `max_new` tokens.
    pub fn greedy(&self, sample: &VlaSample, max_new: usize) -> Result<Vec<u32>> {
        let mut ids = Vec::new();
        while ids.len() < max_new {
            let logits = self.continuation_logits(sample, &ids)?;
            let last = logits.i(ids.len())?.argmax(0)?.to_scalar::<u32>()?;
            ids.push(last);
            if self.tokenizer.stop_ids().contains(&last) {
                break;
            }
        }
        Ok(ids)
    }

    /// The configs this net's checkpoint carries.
    fn configs(&self) -> (LlamaConfig, SiglipVisionConfig) {
        let s = &self.size;
        let llm = LlamaConfig {
            hidden_size: s.hidden,
            intermediate_size: s.intermediate,
            num_hidden_layers: s.layers,
            num_attention_heads: s.heads,
            num_key_value_heads: Some(s.kv_heads),
            head_dim: None,
            rms_norm_eps: RMS_EPS,
            rope_theta: Some(ROPE_THETA),
            rope_scaling: None,
            rope_parameters: None,
            max_position_embeddings: 8192,
            vocab_size: Some(self.vocab),
            tie_word_embeddings: false,
            bos_token_id: self.bos,
            eos_token_id: self.eos.map(TokenIds::One),
            hidden_act: "silu".into(),
            attention_bias: false,
            mlp_bias: false,
        };
        let vision = SiglipVisionConfig {
            hidden_size: s.vision_hidden,
            intermediate_size: s.vision_intermediate,
            num_hidden_layers: s.vision_layers + 1,
            num_attention_heads: s.vision_heads,
            image_size: s.image_size,
            patch_size: s.patch_size,
            num_channels: 3,
            layer_norm_eps: VISION_LN_EPS,
            hidden_act: "gelu_pytorch_tanh".into(),
        };
        (llm, vision)
    }

    /// Writes the net in VILA's layout (`navheads_model::write_checkpoint`) in `dtype`.
    pub fn write_vila(&self, dir: &Path, dtype: DType) -> Result<()> {
        let (llm, vision) = self.configs();
        let mut parts: [HashMap<String, Tensor>; 3] = Default::default();
        let p = self.size.patch_size;
        for (name, var) in &self.vars {
            let (component, inner) = name.split_once('/').context("a parameter name")?;
            let mut t = var.as_tensor().clone();
            if inner == "vision_model.embeddings.patch_embedding.weight" {
                t = t.reshape((self.size.vision_hidden, 3, p, p))?;
            }
            let slot = match component {
                "llm" => 0,
                "vision_tower" => 1,
                _ => 2,
            };
            parts[slot].insert(inner.to_string(), t);
        }
        let top = navila_top_config();
        write_checkpoint(
            dir,
            &CheckpointParts {
                top: &top,
                llm: &llm,
                vision: &vision,
                tokenizer: &self.tokenizer_json,
                llm_tensors: &parts[0],
                vision_tensors: &parts[1],
                projector_tensors: &parts[2],
                dtype,
            },
        )
        .with_context(|| format!("writing the checkpoint {}", dir.display()))
    }

    /// Every parameter's current values (for the training checkpoint).
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Sets every parameter from saved values (same names and shapes).
    pub fn load_tensors(&self, saved: &HashMap<String, Tensor>) -> Result<()> {
        for (name, var) in &self.vars {
            let t = saved
                .get(name)
                .with_context(|| format!("the saved state has no {name}"))?;
            var.set(t)?;
        }
        Ok(())
    }
}

#[derive(Clone, Copy)]
enum Kind {
    Weight,
    Norm,
    Bias,
}
