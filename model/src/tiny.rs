//! Tiny NaVILA checkpoints with deterministic weights: written to disk in the real VILA layout
//! (`navheads make-tiny`) or built in memory (the server's embedded default).
//!
//! Weights come from our own seeded generator (candle's CPU RNG cannot be seeded): each tensor's
//! stream is seeded from the checkpoint seed and the tensor's name, so the values do not depend on
//! the order tensors are built in.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::Serialize;
use serde_json::{Value, json};
use tokenizers::Tokenizer;

use crate::checkpoint::Weights;
use crate::config::{
    LlamaConfig, NavilaConfig, ProjectorConfig, SiglipVisionConfig, TokenIds, TopConfig,
};
use crate::error::{ModelError, Result};
use crate::navila::{LoadOptions, Navila, Parts, TensorMap};
use crate::prompt::PromptTokenizer;

/// Model size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TinyPreset {
    /// SigLIP 32-wide × 3 layers, LLaMA 64-wide × 2 layers (4 heads, 2 KV heads): milliseconds per step.
    #[default]
    Tiny,
    /// Real shapes at ~100M parameters with the Llama-3 tokenizer: 384×384 frames, 196 tokens each,
    /// SigLIP 256-wide × 12 used layers, LLaMA 384-wide × 8 layers (6 heads of 64, 2 KV heads).
    Small,
    /// NaVILA-8B's exact shapes (SigLIP-So400M: 1152 wide × 27 layers, 16 heads; LLaMA-3-8B: 4096
    /// wide × 32 layers, 32 heads, 8 KV heads, MLP 14336; the Llama-3 vocabulary with `[PAD]`), in
    /// bf16 with the LLM in four shards like the release. Written to disk only (16 GB).
    Navila8b,
}

/// Which tokenizer the checkpoint ships.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum TinyTokenizer {
    /// A byte-level BPE of the 256 byte symbols plus Llama-3's special tokens, generated offline.
    #[default]
    Generated,
    /// A Llama-3 `tokenizer.json`, with `[PAD]` appended as NaVILA's training adds it.
    Llama3(PathBuf),
}

#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TinySpec {
    pub seed: u64,
    pub preset: TinyPreset,
    pub tokenizer: TinyTokenizer,
}

struct Dims {
    vision_hidden: usize,
    vision_intermediate: usize,
    vision_layers: usize,
    vision_heads: usize,
    hidden: usize,
    intermediate: usize,
    layers: usize,
    heads: usize,
    kv_heads: usize,
    weight_std: f32,
    /// Precision the files store.
    stored: DType,
    /// LLM shards: the release has four.
    shards: usize,
}

impl Dims {
    fn of(preset: TinyPreset) -> Self {
        match preset {
            TinyPreset::Tiny => Self {
                vision_hidden: 32,
                vision_intermediate: 64,
                vision_layers: 3,
                vision_heads: 4,
                hidden: 64,
                intermediate: 128,
                layers: 2,
                heads: 4,
                kv_heads: 2,
                weight_std: 0.1,
                stored: DType::F32,
                shards: 2,
            },
            TinyPreset::Small => Self {
                vision_hidden: 256,
                vision_intermediate: 1024,
                vision_layers: 13,
                vision_heads: 4,
                hidden: 384,
                intermediate: 1024,
                layers: 8,
                heads: 6,
                kv_heads: 2,
                weight_std: 0.04,
                stored: DType::F32,
                shards: 2,
            },
            TinyPreset::Navila8b => Self {
                vision_hidden: 1152,
                vision_intermediate: 4304,
                vision_layers: 27,
                vision_heads: 16,
                hidden: 4096,
                intermediate: 14336,
                layers: 32,
                heads: 32,
                kv_heads: 8,
                weight_std: 0.02,
                stored: DType::BF16,
                shards: 4,
            },
        }
    }
}

/// SplitMix64 with Box–Muller normals: tiny, fast and reproducible across platforms.
struct Rng(u64);

impl Rng {
    fn for_tensor(seed: u64, name: &str) -> Self {
        // FNV-1a of the name, mixed with the seed.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in name.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        Self(h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15))
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        // 53 random bits in (0, 1].
        ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f32 {
        let (u1, u2) = (self.uniform(), self.uniform());
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
}

/// One tensor to generate: its name, shape and the normal distribution of its values.
#[derive(Debug, Clone)]
struct Spec {
    name: String,
    shape: Vec<usize>,
    mean: f32,
    std: f32,
}

impl Spec {
    fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    /// The values, from the tensor's own stream (so the order tensors are generated in is free).
    fn values(&self, seed: u64) -> impl Iterator<Item = f32> + '_ {
        let mut rng = Rng::for_tensor(seed, &self.name);
        (0..self.elements()).map(move |_| self.mean + self.std * rng.normal())
    }

    fn tensor(&self, seed: u64) -> Result<Tensor> {
        let data: Vec<f32> = self.values(seed).collect();
        Ok(Tensor::from_vec(data, self.shape.as_slice(), &Device::Cpu)?)
    }

    /// Little-endian bytes in `dtype` (f32 or bf16).
    fn bytes(&self, seed: u64, dtype: DType) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.elements() * dtype.size_in_bytes());
        if dtype == DType::BF16 {
            for v in self.values(seed) {
                out.extend_from_slice(&half::bf16::from_f32(v).to_le_bytes());
            }
        } else {
            for v in self.values(seed) {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }
}

#[derive(Default)]
struct Builder {
    specs: Vec<Spec>,
}

impl Builder {
    fn add(&mut self, name: &str, shape: &[usize], mean: f32, std: f32) {
        self.specs.push(Spec {
            name: name.to_string(),
            shape: shape.to_vec(),
            mean,
            std,
        });
    }
}

/// Writes a safetensors file tensor by tensor: the header first (every offset is known from the
/// shapes), then each tensor's bytes as they are generated, a few tensors in parallel. Memory stays
/// at a few tensors, never the file (the 8B preset's LLM is 16 GB).
fn write_streaming(path: &Path, specs: &[&Spec], seed: u64, dtype: DType) -> Result<()> {
    use std::io::Write;
    let mut specs: Vec<&Spec> = specs.to_vec();
    specs.sort_by(|a, b| a.name.cmp(&b.name));
    let tag = if dtype == DType::BF16 { "BF16" } else { "F32" };
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), json!({"format": "pt"}));
    let mut offset = 0usize;
    for s in &specs {
        let end = offset + s.elements() * dtype.size_in_bytes();
        header.insert(
            s.name.clone(),
            json!({"dtype": tag, "shape": s.shape, "data_offsets": [offset, end]}),
        );
        offset = end;
    }
    let mut text = Value::Object(header).to_string();
    // The data after the header stays 8-byte aligned, as safetensors writers keep it.
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let io = |e| ModelError::io(path, e);
    let mut file = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    file.write_all(&(text.len() as u64).to_le_bytes())
        .map_err(io)?;
    file.write_all(text.as_bytes()).map_err(io)?;
    for batch in specs.chunks(rayon::current_num_threads().max(1)) {
        use rayon::prelude::*;
        let bytes: Vec<Vec<u8>> = batch.par_iter().map(|s| s.bytes(seed, dtype)).collect();
        for b in bytes {
            file.write_all(&b).map_err(io)?;
        }
    }
    file.flush().map_err(io)
}

fn refs(specs: &[Spec]) -> Vec<&Spec> {
    specs.iter().collect()
}

fn tensors(specs: &[Spec], seed: u64) -> Result<TensorMap> {
    specs
        .iter()
        .map(|s| Ok((s.name.clone(), s.tensor(seed)?)))
        .collect()
}

const SPECIALS: [&str; 6] = [
    "<|begin_of_text|>",
    "<|end_of_text|>",
    "<|start_header_id|>",
    "<|end_header_id|>",
    "<|eot_id|>",
    "[PAD]",
];

/// GPT-2's byte-to-symbol table in its own order (printable bytes first).
fn byte_symbols() -> Vec<char> {
    let mut printable: Vec<u32> = (u32::from(b'!')..=u32::from(b'~'))
        .chain(0xA1..=0xAC)
        .chain(0xAE..=0xFF)
        .collect();
    let mut symbols: Vec<char> = printable
        .iter()
        .filter_map(|&b| char::from_u32(b))
        .collect();
    let mut extra = 0;
    for b in 0..256u32 {
        if !printable.contains(&b) {
            printable.push(b);
            symbols.push(char::from_u32(256 + extra).expect("valid code point"));
            extra += 1;
        }
    }
    symbols
}

/// The generated byte-level tokenizer's `tokenizer.json` (what `make-tiny` ships without
/// `--tokenizer`).
pub fn generated_tokenizer() -> Value {
    let vocab: serde_json::Map<String, Value> = byte_symbols()
        .into_iter()
        .enumerate()
        .map(|(i, c)| (c.to_string(), json!(i)))
        .collect();
    let added: Vec<Value> = SPECIALS
        .iter()
        .enumerate()
        .map(|(i, t)| {
            json!({"id": 256 + i, "content": t, "single_word": false, "lstrip": false,
                   "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    let byte_level = |prefix: bool, trim: bool| json!({"type": "ByteLevel", "add_prefix_space": prefix, "trim_offsets": trim, "use_regex": true});
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": null,
        "pre_tokenizer": byte_level(false, true),
        // Like the Llama-3 file on PyPI: no BOS added, so the single-BOS branch of the prompt rule runs.
        "post_processor": byte_level(true, false),
        "decoder": byte_level(true, true),
        "model": {"type": "BPE", "dropout": null, "unk_token": null,
                  "continuing_subword_prefix": null, "end_of_word_suffix": null, "fuse_unk": false,
                  "byte_fallback": false, "ignore_merges": false, "vocab": vocab, "merges": []}
    })
}

/// [`generated_tokenizer`] with byte-pair merges learned from `corpus` (the library's BPE
/// trainer, Llama-3's byte-level pre-tokenizer), up to `vocab_size` entries, the special tokens
/// included. Every byte keeps its symbol, so any text still encodes; the corpus's frequent words
/// become single tokens, which shortens a prompt several times over.
pub fn trained_tokenizer<I, S>(corpus: I, vocab_size: usize) -> Result<Value>
where
    I: Iterator<Item = S> + Send,
    S: AsRef<str> + Send,
{
    use tokenizers::models::TrainerWrapper;
    use tokenizers::models::bpe::BpeTrainerBuilder;
    use tokenizers::pre_tokenizers::byte_level::ByteLevel;
    let min = 256 + SPECIALS.len();
    if vocab_size < min {
        return Err(ModelError::InvalidRequest(format!(
            "a byte-level vocabulary holds at least {min} entries, not {vocab_size}"
        )));
    }
    let fail =
        |e: tokenizers::Error| ModelError::InvalidRequest(format!("tokenizer training: {e}"));
    let mut tokenizer =
        Tokenizer::from_bytes(generated_tokenizer().to_string().as_bytes()).map_err(fail)?;
    let specials = SPECIALS
        .iter()
        .map(|t| tokenizers::AddedToken::from(t.to_string(), true))
        .collect();
    let mut trainer: TrainerWrapper = BpeTrainerBuilder::new()
        .vocab_size(vocab_size)
        .min_frequency(2)
        .show_progress(false)
        .special_tokens(specials)
        .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
        .build()
        .into();
    tokenizer.train(&mut trainer, corpus).map_err(fail)?;
    serde_json::from_str(&tokenizer.to_string(false).map_err(fail)?).map_err(|e| {
        ModelError::InvalidRequest(format!("the trained tokenizer does not serialise: {e}"))
    })
}

fn llama3_with_pad(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    let mut json: Value = serde_json::from_str(&text).map_err(|source| ModelError::Config {
        path: path.to_path_buf(),
        source,
    })?;
    let tokenizer = Tokenizer::from_bytes(text.as_bytes()).map_err(|e| ModelError::Tokenizer {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if tokenizer.token_to_id("[PAD]").is_none() {
        let id = tokenizer.get_vocab_size(true);
        let added = json
            .get_mut("added_tokens")
            .and_then(Value::as_array_mut)
            .ok_or_else(|| ModelError::Tokenizer {
                path: path.to_path_buf(),
                message: "no added_tokens list".into(),
            })?;
        added.push(
            json!({"id": id, "content": "[PAD]", "single_word": false, "lstrip": false,
                          "rstrip": false, "normalized": false, "special": true}),
        );
    }
    Ok(json)
}

/// A component's `config.json` as HF writes it: the class and model type, what the loader reads
/// ([`LlamaConfig`], [`SiglipVisionConfig`], [`ProjectorConfig`]) and the stored dtype.
#[derive(Serialize)]
struct ComponentFile<'a, C> {
    architectures: [&'static str; 1],
    model_type: &'static str,
    #[serde(flatten)]
    config: &'a C,
    torch_dtype: &'static str,
    /// The component's folder, where the top-level config embeds it; absent in its own file.
    #[serde(rename = "_name_or_path", skip_serializing_if = "Option::is_none")]
    name_or_path: Option<&'static str>,
}

/// The top-level `config.json` (`LlavaLlamaConfig`): [`TopConfig`], the sizes and dtype VILA
/// records, the seed, and each component's config under VILA's keys.
#[derive(Serialize)]
struct TopFile<'a> {
    architectures: [&'static str; 1],
    model_type: &'static str,
    #[serde(flatten)]
    config: &'a TopConfig,
    hidden_size: usize,
    mm_hidden_size: usize,
    model_dtype: String,
    /// The generator seed of a `make-tiny` checkpoint; absent in a trained one.
    #[serde(skip_serializing_if = "Option::is_none")]
    navheads_tiny_seed: Option<u64>,
    llm_cfg: ComponentFile<'a, LlamaConfig>,
    vision_tower_cfg: ComponentFile<'a, SiglipVisionConfig>,
    mm_projector_cfg: ComponentFile<'a, ProjectorConfig>,
}

/// A complete tiny checkpoint held in memory.
struct TinyCheckpoint {
    seed: u64,
    top: TopConfig,
    llm: LlamaConfig,
    vision: SiglipVisionConfig,
    projector: ProjectorConfig,
    tokenizer: Value,
    llm_specs: Vec<Spec>,
    vision_specs: Vec<Spec>,
    projector_specs: Vec<Spec>,
    dims: Dims,
}

impl TinyCheckpoint {
    /// HF's name of the stored precision.
    fn torch_dtype(&self) -> &'static str {
        if self.dims.stored == DType::BF16 {
            "bfloat16"
        } else {
            "float32"
        }
    }

    fn llm_file(&self, name_or_path: Option<&'static str>) -> ComponentFile<'_, LlamaConfig> {
        ComponentFile {
            architectures: ["LlamaForCausalLM"],
            model_type: "llama",
            config: &self.llm,
            torch_dtype: self.torch_dtype(),
            name_or_path,
        }
    }

    fn vision_file(
        &self,
        name_or_path: Option<&'static str>,
    ) -> ComponentFile<'_, SiglipVisionConfig> {
        ComponentFile {
            architectures: ["SiglipVisionModel"],
            model_type: "siglip_vision_model",
            config: &self.vision,
            torch_dtype: self.torch_dtype(),
            name_or_path,
        }
    }

    fn projector_file(
        &self,
        name_or_path: Option<&'static str>,
    ) -> ComponentFile<'_, ProjectorConfig> {
        ComponentFile {
            architectures: ["MultimodalProjector"],
            model_type: "v2l_projector",
            config: &self.projector,
            torch_dtype: self.torch_dtype(),
            name_or_path,
        }
    }

    fn top_file(&self) -> TopFile<'_> {
        TopFile {
            architectures: ["LlavaLlamaModel"],
            model_type: "llava_llama",
            config: &self.top,
            hidden_size: self.dims.hidden,
            mm_hidden_size: self.dims.vision_hidden,
            model_dtype: format!("torch.{}", self.torch_dtype()),
            navheads_tiny_seed: Some(self.seed),
            llm_cfg: self.llm_file(Some("./llm")),
            vision_tower_cfg: self.vision_file(Some("./vision_tower")),
            mm_projector_cfg: self.projector_file(Some("./mm_projector")),
        }
    }
}

fn build(spec: &TinySpec) -> Result<TinyCheckpoint> {
    let d = Dims::of(spec.preset);
    if spec.preset == TinyPreset::Navila8b && spec.tokenizer == TinyTokenizer::Generated {
        return Err(ModelError::InvalidRequest(
            "the navila-8b preset needs the Llama-3 tokenizer.json (`--tokenizer`): its 128,257 ids \
             give the release's embedding shape"
                .into(),
        ));
    }
    let tokenizer_json = match &spec.tokenizer {
        TinyTokenizer::Generated => generated_tokenizer(),
        TinyTokenizer::Llama3(path) => llama3_with_pad(path)?,
    };
    let tokenizer = Tokenizer::from_bytes(tokenizer_json.to_string().as_bytes()).map_err(|e| {
        ModelError::Tokenizer {
            path: "generated tokenizer.json".into(),
            message: e.to_string(),
        }
    })?;
    let vocab = tokenizer.get_vocab_size(true);
    let id = |t: &str| tokenizer.token_to_id(t);
    Ok(TinyCheckpoint {
        seed: spec.seed,
        top: top_config(),
        llm: llm_config(&d, vocab, id("<|begin_of_text|>"), id("<|end_of_text|>")),
        vision: vision_config(&d),
        projector: ProjectorConfig {
            mm_projector_type: "mlp_downsample".into(),
        },
        tokenizer: tokenizer_json,
        llm_specs: llm_specs(&d, vocab),
        vision_specs: vision_specs(&d),
        projector_specs: projector_specs(&d),
        dims: d,
    })
}

/// NaVILA's settings: layer −2 with every token, 8 frames, plain resize, no image start/end tokens.
fn top_config() -> TopConfig {
    TopConfig {
        mm_vision_select_layer: -2,
        mm_vision_select_feature: "cls_patch".into(),
        num_video_frames: 8,
        image_aspect_ratio: "resize".into(),
        mm_use_im_start_end: false,
        mm_use_im_patch_token: false,
    }
}

/// LLaMA-3's settings (θ 500,000, no rope scaling, untied head) at the preset's sizes.
fn llm_config(d: &Dims, vocab: usize, bos: Option<u32>, eos: Option<u32>) -> LlamaConfig {
    LlamaConfig {
        hidden_size: d.hidden,
        intermediate_size: d.intermediate,
        num_hidden_layers: d.layers,
        num_attention_heads: d.heads,
        num_key_value_heads: Some(d.kv_heads),
        head_dim: None,
        rms_norm_eps: 1e-5,
        rope_theta: Some(500000.0),
        rope_scaling: None,
        rope_parameters: None,
        max_position_embeddings: 8192,
        vocab_size: Some(vocab),
        tie_word_embeddings: false,
        bos_token_id: bos,
        eos_token_id: eos.map(TokenIds::One),
        hidden_act: "silu".into(),
        attention_bias: false,
        mlp_bias: false,
    }
}

/// SigLIP's settings (384 × 384 frames, 14-pixel patches, tanh GELU) at the preset's sizes.
fn vision_config(d: &Dims) -> SiglipVisionConfig {
    SiglipVisionConfig {
        hidden_size: d.vision_hidden,
        intermediate_size: d.vision_intermediate,
        num_hidden_layers: d.vision_layers,
        num_attention_heads: d.vision_heads,
        image_size: 384,
        patch_size: 14,
        num_channels: 3,
        layer_norm_eps: 1e-6,
        hidden_act: "gelu_pytorch_tanh".into(),
    }
}

/// The vision tower's tensors, named as in the released `vision_tower/`.
fn vision_specs(d: &Dims) -> Vec<Spec> {
    let std = d.weight_std;
    let mut b = Builder::default();
    let (vh, vi) = (d.vision_hidden, d.vision_intermediate);
    b.add(
        "vision_model.embeddings.patch_embedding.weight",
        &[vh, 3, 14, 14],
        0.0,
        std,
    );
    b.add(
        "vision_model.embeddings.patch_embedding.bias",
        &[vh],
        0.0,
        0.02,
    );
    b.add(
        "vision_model.embeddings.position_embedding.weight",
        &[729, vh],
        0.0,
        std,
    );
    for l in 0..d.vision_layers {
        let p = format!("vision_model.encoder.layers.{l}");
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            b.add(&format!("{p}.self_attn.{proj}.weight"), &[vh, vh], 0.0, std);
            b.add(&format!("{p}.self_attn.{proj}.bias"), &[vh], 0.0, 0.02);
        }
        for norm in ["layer_norm1", "layer_norm2"] {
            b.add(&format!("{p}.{norm}.weight"), &[vh], 1.0, 0.1);
            b.add(&format!("{p}.{norm}.bias"), &[vh], 0.0, 0.02);
        }
        b.add(&format!("{p}.mlp.fc1.weight"), &[vi, vh], 0.0, std);
        b.add(&format!("{p}.mlp.fc1.bias"), &[vi], 0.0, 0.02);
        b.add(&format!("{p}.mlp.fc2.weight"), &[vh, vi], 0.0, std);
        b.add(&format!("{p}.mlp.fc2.bias"), &[vh], 0.0, 0.02);
    }
    // Stored but never run, as in the released checkpoint.
    b.add("vision_model.post_layernorm.weight", &[vh], 1.0, 0.1);
    b.add("vision_model.post_layernorm.bias", &[vh], 0.0, 0.02);
    b.specs
}

/// `mlp_downsample`'s tensors: LayerNorm over 4 merged tokens, Linear, GELU, Linear.
fn projector_specs(d: &Dims) -> Vec<Spec> {
    let (std, merged) = (d.weight_std, 4 * d.vision_hidden);
    let mut b = Builder::default();
    b.add("layers.1.weight", &[merged], 1.0, 0.1);
    b.add("layers.1.bias", &[merged], 0.0, 0.02);
    b.add("layers.2.weight", &[d.hidden, merged], 0.0, std);
    b.add("layers.2.bias", &[d.hidden], 0.0, 0.02);
    b.add("layers.4.weight", &[d.hidden, d.hidden], 0.0, std);
    b.add("layers.4.bias", &[d.hidden], 0.0, 0.02);
    b.specs
}

/// The LLM's tensors, named as in the released `llm/`.
fn llm_specs(d: &Dims, vocab: usize) -> Vec<Spec> {
    let std = d.weight_std;
    let head_dim = d.hidden / d.heads;
    let (h, q, kv) = (d.hidden, d.heads * head_dim, d.kv_heads * head_dim);
    let mut b = Builder::default();
    b.add("model.embed_tokens.weight", &[vocab, h], 0.0, std);
    for l in 0..d.layers {
        let p = format!("model.layers.{l}");
        b.add(&format!("{p}.input_layernorm.weight"), &[h], 1.0, 0.1);
        b.add(
            &format!("{p}.post_attention_layernorm.weight"),
            &[h],
            1.0,
            0.1,
        );
        b.add(&format!("{p}.self_attn.q_proj.weight"), &[q, h], 0.0, std);
        b.add(&format!("{p}.self_attn.k_proj.weight"), &[kv, h], 0.0, std);
        b.add(&format!("{p}.self_attn.v_proj.weight"), &[kv, h], 0.0, std);
        b.add(&format!("{p}.self_attn.o_proj.weight"), &[h, q], 0.0, std);
        b.add(
            &format!("{p}.mlp.gate_proj.weight"),
            &[d.intermediate, h],
            0.0,
            std,
        );
        b.add(
            &format!("{p}.mlp.up_proj.weight"),
            &[d.intermediate, h],
            0.0,
            std,
        );
        b.add(
            &format!("{p}.mlp.down_proj.weight"),
            &[h, d.intermediate],
            0.0,
            std,
        );
    }
    b.add("model.norm.weight", &[h], 1.0, 0.1);
    b.add("lm_head.weight", &[vocab, h], 0.0, std);
    b.specs
}

/// Pretty JSON through a [`Value`], whose keys are sorted: a file's bytes do not depend on the
/// order of a struct's fields.
fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let encode = |source| ModelError::Config {
        path: path.to_path_buf(),
        source,
    };
    let value = serde_json::to_value(value).map_err(encode)?;
    let text = serde_json::to_string_pretty(&value).map_err(encode)?;
    std::fs::write(path, text).map_err(|e| ModelError::io(path, e))
}

/// Writes a complete VILA-layout checkpoint to `dir` (created if needed), streaming each tensor to
/// its file: the LLM in shards with an index like the released checkpoint (two for `tiny` and
/// `small`, the release's four for `navila-8b`), f32, or bf16 for `navila-8b`.
pub fn make_tiny(dir: &Path, spec: &TinySpec) -> Result<()> {
    let ckpt = build(spec)?;
    write_configs(
        dir,
        &ckpt.top_file(),
        &ckpt.llm_file(None),
        &ckpt.vision_file(None),
        &ckpt.projector_file(None),
        &ckpt.tokenizer,
    )?;
    let (seed, stored) = (spec.seed, ckpt.dims.stored);
    write_streaming(
        &dir.join("vision_tower/model.safetensors"),
        &refs(&ckpt.vision_specs),
        seed,
        stored,
    )?;
    write_streaming(
        &dir.join("mm_projector/model.safetensors"),
        &refs(&ckpt.projector_specs),
        seed,
        stored,
    )?;
    write_llm(&dir.join("llm"), &ckpt)
}

/// Every JSON file of the layout: the top-level and component configs, the generation config,
/// the tokenizer and its settings, SigLIP's preprocessor config (at the tower's `image_size`).
fn write_configs(
    dir: &Path,
    top: &TopFile<'_>,
    llm: &ComponentFile<'_, LlamaConfig>,
    vision: &ComponentFile<'_, SiglipVisionConfig>,
    projector: &ComponentFile<'_, ProjectorConfig>,
    tokenizer: &Value,
) -> Result<()> {
    for sub in ["llm", "vision_tower", "mm_projector"] {
        let p = dir.join(sub);
        std::fs::create_dir_all(&p).map_err(|e| ModelError::io(&p, e))?;
    }
    write_json(&dir.join("config.json"), top)?;
    write_json(&dir.join("llm/config.json"), llm)?;
    write_json(
        &dir.join("llm/generation_config.json"),
        &json!({"bos_token_id": llm.config.bos_token_id, "eos_token_id": llm.config.eos_token_id}),
    )?;
    write_json(&dir.join("llm/tokenizer.json"), tokenizer)?;
    write_json(
        &dir.join("llm/tokenizer_config.json"),
        &json!({"bos_token": "<|begin_of_text|>", "eos_token": "<|end_of_text|>", "pad_token": "[PAD]",
                "model_max_length": 4096, "padding_side": "right"}),
    )?;
    write_json(
        &dir.join("llm/special_tokens_map.json"),
        &json!({"bos_token": "<|begin_of_text|>", "eos_token": "<|end_of_text|>", "pad_token": "[PAD]"}),
    )?;
    write_json(&dir.join("vision_tower/config.json"), vision)?;
    let size = vision.config.image_size;
    write_json(
        &dir.join("vision_tower/preprocessor_config.json"),
        &json!({"do_resize": true, "size": {"height": size, "width": size}, "resample": 3,
                "do_rescale": true, "rescale_factor": 1.0 / 255.0, "do_normalize": true,
                "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
                "image_processor_type": "SiglipImageProcessor"}),
    )?;
    write_json(&dir.join("mm_projector/config.json"), projector)
}

/// NaVILA's top-level settings (`mm_vision_select_layer` −2 with every token, 8 frames, plain
/// resize, no image start/end tokens), as `make-tiny` writes them.
pub fn navila_top_config() -> TopConfig {
    top_config()
}

/// A model's own tensors and configs, for [`write_checkpoint`]. Tensor names are the released
/// checkpoint's within each component (`model.layers.0.self_attn.q_proj.weight`,
/// `vision_model.embeddings.patch_embedding.weight` as `[hidden, 3, p, p]`, `layers.2.weight`).
pub struct CheckpointParts<'a> {
    pub top: &'a TopConfig,
    pub llm: &'a LlamaConfig,
    pub vision: &'a SiglipVisionConfig,
    /// The `tokenizer.json` to ship (e.g. [`generated_tokenizer`]).
    pub tokenizer: &'a Value,
    pub llm_tensors: &'a HashMap<String, Tensor>,
    pub vision_tensors: &'a HashMap<String, Tensor>,
    pub projector_tensors: &'a HashMap<String, Tensor>,
    /// What the files store: F32, F16 or BF16.
    pub dtype: DType,
}

/// Writes given tensors in the same VILA layout as [`make_tiny`] (the same JSON files; one
/// `model.safetensors` per component), so [`Navila::load`] reads it with no special code.
pub fn write_checkpoint(dir: &Path, parts: &CheckpointParts<'_>) -> Result<()> {
    let torch_dtype = match parts.dtype {
        DType::F32 => "float32",
        DType::F16 => "float16",
        DType::BF16 => "bfloat16",
        other => {
            return Err(ModelError::InvalidRequest(format!(
                "checkpoints are written in f32, f16 or bf16, not {other:?}"
            )));
        }
    };
    let projector = ProjectorConfig {
        mm_projector_type: "mlp_downsample".into(),
    };
    let llm_file = |n| ComponentFile {
        architectures: ["LlamaForCausalLM"],
        model_type: "llama",
        config: parts.llm,
        torch_dtype,
        name_or_path: n,
    };
    let vision_file = |n| ComponentFile {
        architectures: ["SiglipVisionModel"],
        model_type: "siglip_vision_model",
        config: parts.vision,
        torch_dtype,
        name_or_path: n,
    };
    let projector_file = |n| ComponentFile {
        architectures: ["MultimodalProjector"],
        model_type: "v2l_projector",
        config: &projector,
        torch_dtype,
        name_or_path: n,
    };
    let top = TopFile {
        architectures: ["LlavaLlamaModel"],
        model_type: "llava_llama",
        config: parts.top,
        hidden_size: parts.llm.hidden_size,
        mm_hidden_size: parts.vision.hidden_size,
        model_dtype: format!("torch.{torch_dtype}"),
        navheads_tiny_seed: None,
        llm_cfg: llm_file(Some("./llm")),
        vision_tower_cfg: vision_file(Some("./vision_tower")),
        mm_projector_cfg: projector_file(Some("./mm_projector")),
    };
    write_configs(
        dir,
        &top,
        &llm_file(None),
        &vision_file(None),
        &projector_file(None),
        parts.tokenizer,
    )?;
    for (sub, tensors) in [
        ("llm", parts.llm_tensors),
        ("vision_tower", parts.vision_tensors),
        ("mm_projector", parts.projector_tensors),
    ] {
        let path = dir.join(sub).join("model.safetensors");
        let converted = tensors
            .iter()
            .map(|(name, t)| Ok((name.clone(), t.to_dtype(parts.dtype)?.contiguous()?)))
            .collect::<Result<HashMap<String, Tensor>>>()?;
        candle_core::safetensors::save(&converted, &path)
            .map_err(|e| ModelError::invalid_config(&path, format!("writing safetensors: {e}")))?;
    }
    Ok(())
}

/// The LLM in `dims.shards` files with the index that maps each tensor to its file, as the
/// release lays it out: layers spread evenly, the final norm and `lm_head` in the last shard.
fn write_llm(llm_dir: &Path, ckpt: &TinyCheckpoint) -> Result<()> {
    let (seed, stored) = (ckpt.seed, ckpt.dims.stored);
    let n = ckpt.dims.shards;
    let layers = ckpt.dims.layers;
    let shard_of = |name: &str| -> usize {
        if name.starts_with("lm_head") || name.starts_with("model.norm") {
            return n - 1;
        }
        match name
            .strip_prefix("model.layers.")
            .and_then(|rest| rest.split('.').next())
            .and_then(|l| l.parse::<usize>().ok())
        {
            // Two shards: layer 1 and the head in the second, as the parity fixture splits them.
            Some(l) if n == 2 => usize::from(l == 1),
            Some(l) => l * n / layers,
            None => 0,
        }
    };
    let files: Vec<String> = (1..=n)
        .map(|i| format!("model-{i:05}-of-{n:05}.safetensors"))
        .collect();
    let mut weight_map = serde_json::Map::new();
    let mut total = 0usize;
    for s in &ckpt.llm_specs {
        total += s.elements() * stored.size_in_bytes();
        weight_map.insert(s.name.clone(), json!(files[shard_of(&s.name)]));
    }
    for (i, file) in files.iter().enumerate() {
        let shard: Vec<&Spec> = ckpt
            .llm_specs
            .iter()
            .filter(|s| shard_of(&s.name) == i)
            .collect();
        write_streaming(&llm_dir.join(file), &shard, seed, stored)?;
    }
    write_json(
        &llm_dir.join("model.safetensors.index.json"),
        &json!({"metadata": {"total_size": total}, "weight_map": weight_map}),
    )
}

impl Navila {
    /// The default tiny model built in memory (seed 0, generated tokenizer): no file, no download.
    /// Its answers are meaningless; it exists so the whole system runs anywhere.
    pub fn embedded_tiny() -> Result<Self> {
        Self::tiny(&TinySpec::default())
    }

    /// Any tiny checkpoint, built in memory on the CPU in f32.
    pub fn tiny(spec: &TinySpec) -> Result<Self> {
        Self::tiny_with(spec, &LoadOptions::default())
    }

    /// Any tiny checkpoint, built in memory and moved to the options' device and precision.
    pub fn tiny_with(spec: &TinySpec, opts: &LoadOptions) -> Result<Self> {
        if spec.preset == TinyPreset::Navila8b {
            return Err(ModelError::InvalidRequest(
                "the navila-8b preset is only written to disk (`navheads make-tiny --preset \
                 navila-8b`); load it from there"
                    .into(),
            ));
        }
        let ckpt = build(spec)?;
        let config = NavilaConfig::assemble(
            ckpt.top,
            ckpt.llm,
            ckpt.vision,
            ckpt.projector,
            Path::new("config.json"),
            Path::new("llm/config.json"),
        )?;
        let tokenizer =
            Tokenizer::from_bytes(ckpt.tokenizer.to_string().as_bytes()).map_err(|e| {
                ModelError::Tokenizer {
                    path: "generated tokenizer.json".into(),
                    message: e.to_string(),
                }
            })?;
        let bos = tokenizer.token_to_id("<|begin_of_text|>");
        let tokenizer = PromptTokenizer::new(tokenizer, bos, &[]);
        let (dev, dt) = (&opts.device, opts.dtype);
        let parts = Parts {
            llm: Weights::from_tensors(tensors(&ckpt.llm_specs, spec.seed)?, "llm", dt, dev)
                .with_q8_0(opts.q8_0),
            vision: Weights::from_tensors(
                tensors(&ckpt.vision_specs, spec.seed)?,
                "vision_tower",
                dt,
                dev,
            ),
            projector: Weights::from_tensors(
                tensors(&ckpt.projector_specs, spec.seed)?,
                "mm_projector",
                dt,
                dev,
            ),
        };
        let name = match spec.preset {
            TinyPreset::Tiny => "navheads-tiny",
            TinyPreset::Small => "navheads-small",
            TinyPreset::Navila8b => "navheads-navila-8b",
        };
        Self::from_parts(config, parts, tokenizer, name.into(), dt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trained_tokenizer_shortens_its_corpus_and_still_encodes_every_text() {
        let corpus = [
            "Walk past the red pillar, then stop at the green box.",
            "Go past the blue wall, then stop at the red box.",
            "The next action is turn left 45 degree.",
        ];
        let json = trained_tokenizer(corpus.iter().cycle().take(30), 400).unwrap();
        assert_eq!(
            json,
            trained_tokenizer(corpus.iter().cycle().take(30), 400).unwrap(),
            "training is deterministic"
        );
        let tok = Tokenizer::from_bytes(json.to_string().as_bytes()).unwrap();
        assert!(tok.get_vocab_size(true) <= 400);
        for special in SPECIALS {
            assert!(tok.token_to_id(special).is_some(), "{special} kept");
        }
        let bytes = Tokenizer::from_bytes(generated_tokenizer().to_string().as_bytes()).unwrap();
        for text in corpus.iter().chain(&["Zebra crossing: ünïcode ✓ 42!"]) {
            let ids = tok.encode(*text, false).unwrap();
            assert_eq!(
                tok.decode(ids.get_ids(), true).unwrap(),
                *text,
                "round trip"
            );
            let n_bytes = bytes.encode(*text, false).unwrap().len();
            if corpus.contains(text) {
                assert!(ids.len() * 3 < n_bytes, "{text}: {} tokens", ids.len());
            }
        }
        assert!(
            trained_tokenizer(corpus.iter(), 100).is_err(),
            "too small for the bytes"
        );
    }

    #[test]
    fn streamed_files_hold_the_generated_values_in_f32_and_bf16() {
        let dir = tempfile::tempdir().unwrap();
        let specs = [
            Spec {
                name: "b".into(),
                shape: vec![3, 5],
                mean: 1.0,
                std: 0.5,
            },
            Spec {
                name: "a".into(),
                shape: vec![7],
                mean: 0.0,
                std: 2.0,
            },
        ];
        for dtype in [DType::F32, DType::BF16] {
            let path = dir.path().join("t.safetensors");
            write_streaming(&path, &refs(&specs), 9, dtype).unwrap();
            let read = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
            for s in &specs {
                let want = s.tensor(9).unwrap().to_dtype(dtype).unwrap();
                let got = &read[&s.name];
                assert_eq!((got.dtype(), got.dims()), (dtype, want.dims()));
                let diff = crate::testing::max_abs_diff(got, &want);
                assert_eq!(diff, 0.0, "{dtype:?} {}", s.name);
            }
        }
    }

    /// The release's shapes (shared with NaVILA's llm/, vision_tower/, mm_projector/ safetensors).
    #[test]
    fn navila_8b_preset_has_the_release_shapes() {
        let Some(tokenizer) = std::env::var_os("NAVHEADS_LLAMA3_TOKENIZER") else {
            panic!("NAVHEADS_LLAMA3_TOKENIZER must point at the Llama-3 tokenizer.json");
        };
        let ckpt = build(&TinySpec {
            seed: 0,
            preset: TinyPreset::Navila8b,
            tokenizer: TinyTokenizer::Llama3(tokenizer.into()),
        })
        .unwrap();
        let shape = |specs: &[Spec], name: &str| -> Vec<usize> {
            specs.iter().find(|s| s.name == name).unwrap().shape.clone()
        };
        let l = &ckpt.llm_specs;
        assert_eq!(shape(l, "model.embed_tokens.weight"), [128_257, 4096]);
        assert_eq!(shape(l, "lm_head.weight"), [128_257, 4096]);
        assert_eq!(
            shape(l, "model.layers.31.self_attn.k_proj.weight"),
            [1024, 4096]
        );
        assert_eq!(
            shape(l, "model.layers.0.mlp.down_proj.weight"),
            [4096, 14336]
        );
        let v = &ckpt.vision_specs;
        assert_eq!(
            shape(v, "vision_model.embeddings.patch_embedding.weight"),
            [1152, 3, 14, 14]
        );
        assert_eq!(
            shape(v, "vision_model.encoder.layers.26.mlp.fc1.weight"),
            [4304, 1152]
        );
        assert_eq!(
            shape(&ckpt.projector_specs, "layers.2.weight"),
            [4096, 4608]
        );
        let count = |specs: &[Spec]| specs.iter().map(Spec::elements).sum::<usize>();
        // LLaMA-3-8B with the [PAD] row: 8,030,261,248 + 2 × 4096 (embedding and lm_head rows).
        assert_eq!(count(l), 8_030_269_440);
        assert_eq!(count(&ckpt.projector_specs), 35_668_992);
        assert_eq!((ckpt.dims.stored, ckpt.dims.shards), (DType::BF16, 4));
        let llm_file = serde_json::to_value(ckpt.llm_file(None)).unwrap();
        assert_eq!(llm_file["num_key_value_heads"], 8);
        assert_eq!(llm_file["torch_dtype"], "bfloat16");
        assert!(
            Navila::tiny(&TinySpec {
                preset: TinyPreset::Navila8b,
                ..TinySpec::default()
            })
            .is_err()
        );
    }
}
