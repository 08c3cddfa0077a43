//! Checkpoint configuration: the VILA split layout's own `config.json` files, deserialized as they are.
//!
//! Fields the model cannot run without have no serde default, so a missing one is an error that names
//! the field and the file. Defaults that do exist are the values of the released NaVILA checkpoint
//! (`docs/conventions.md#checkpoint-layout-and-configuration`) or of the HF config classes.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Top-level `config.json` of a VILA checkpoint (`LlavaLlamaConfig`): only what inference reads.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TopConfig {
    /// Hidden state of the vision tower fed to the projector; −2 = output of the second-to-last layer.
    pub mm_vision_select_layer: i64,
    /// `cls_patch` keeps all tokens (SigLIP has no CLS token). `patch` would drop token 0 and leave 728
    /// tokens, which VILA's square reshape cannot take, so it is refused.
    pub mm_vision_select_feature: String,
    /// Frames per VLA step (7 history + current in NaVILA). Default 8.
    #[serde(default = "default_frames")]
    pub num_video_frames: usize,
    /// Only `resize` (plain 384×384 resize, NaVILA's setting) is implemented.
    #[serde(default = "default_aspect")]
    pub image_aspect_ratio: String,
    #[serde(default)]
    pub mm_use_im_start_end: bool,
    #[serde(default)]
    pub mm_use_im_patch_token: bool,
}

fn default_frames() -> usize {
    8
}
fn default_aspect() -> String {
    "resize".into()
}

/// `llm/config.json` (`LlamaForCausalLM`). Accepts both the transformers 4.x spelling
/// (`rope_theta`, `rope_scaling`) and the 5.x one (`rope_parameters`). Serialized (the tiny
/// checkpoints' files), the fields the release's 4.x file lacks stay out while unset.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LlamaConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    /// Defaults to `num_attention_heads` (no GQA), as in HF.
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    /// Defaults to `hidden_size / num_attention_heads`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_dim: Option<usize>,
    pub rms_norm_eps: f64,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub rope_scaling: Option<RopeScaling>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<RopeScaling>,
    pub max_position_embeddings: usize,
    /// Informational: the vocabulary size actually used is read from the embedding's shape.
    #[serde(default)]
    pub vocab_size: Option<usize>,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(default)]
    pub bos_token_id: Option<u32>,
    #[serde(default)]
    pub eos_token_id: Option<TokenIds>,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mlp_bias: bool,
}

fn default_act() -> String {
    "silu".into()
}

/// One token id or a list of them (HF allows both for `eos_token_id`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum TokenIds {
    One(u32),
    Many(Vec<u32>),
}

impl TokenIds {
    pub fn to_vec(&self) -> Vec<u32> {
        match self {
            TokenIds::One(id) => vec![*id],
            TokenIds::Many(ids) => ids.clone(),
        }
    }
}

/// `rope_scaling` (4.x) or `rope_parameters` (5.x). Only `default` and `llama3` are supported.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RopeScaling {
    #[serde(alias = "type", default = "default_rope_type")]
    pub rope_type: String,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub factor: Option<f64>,
    #[serde(default)]
    pub low_freq_factor: Option<f64>,
    #[serde(default)]
    pub high_freq_factor: Option<f64>,
    #[serde(default)]
    pub original_max_position_embeddings: Option<usize>,
}

fn default_rope_type() -> String {
    "default".into()
}

/// The resolved rotary embedding: base θ and, for Llama-3.1-style checkpoints, the frequency scaling.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rope {
    pub theta: f64,
    pub llama3: Option<Llama3Scaling>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Llama3Scaling {
    pub factor: f64,
    pub low_freq_factor: f64,
    pub high_freq_factor: f64,
    pub original_max_position_embeddings: usize,
}

impl LlamaConfig {
    pub fn num_kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim
            .unwrap_or(self.hidden_size / self.num_attention_heads.max(1))
    }

    /// θ defaults to 10,000 as in HF when neither spelling gives it.
    pub fn rope(&self, path: &Path) -> Result<Rope> {
        let scaling = self.rope_parameters.as_ref().or(self.rope_scaling.as_ref());
        let theta = self
            .rope_theta
            .or(scaling.and_then(|s| s.rope_theta))
            .unwrap_or(10_000.0);
        let llama3 = match scaling {
            None => None,
            Some(s) if s.rope_type == "default" => None,
            Some(s) if s.rope_type == "llama3" => {
                let need = |v: Option<f64>, name: &str| {
                    v.ok_or_else(|| {
                        ModelError::invalid_config(
                            path,
                            format!("llama3 rope scaling needs `{name}`"),
                        )
                    })
                };
                Some(Llama3Scaling {
                    factor: need(s.factor, "factor")?,
                    low_freq_factor: need(s.low_freq_factor, "low_freq_factor")?,
                    high_freq_factor: need(s.high_freq_factor, "high_freq_factor")?,
                    original_max_position_embeddings: s
                        .original_max_position_embeddings
                        .ok_or_else(|| {
                            ModelError::invalid_config(
                                path,
                                "llama3 rope scaling needs `original_max_position_embeddings`",
                            )
                        })?,
                })
            }
            Some(s) => {
                return Err(ModelError::invalid_config(
                    path,
                    format!(
                        "rope type `{}` is not supported (default, llama3)",
                        s.rope_type
                    ),
                ));
            }
        };
        Ok(Rope { theta, llama3 })
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Err(ModelError::invalid_config(path, m));
        if self.num_attention_heads == 0 || self.num_hidden_layers == 0 || self.hidden_size == 0 {
            return bad(
                "hidden_size, num_attention_heads and num_hidden_layers must be > 0".into(),
            );
        }
        if self.num_kv_heads() == 0 || !self.num_attention_heads.is_multiple_of(self.num_kv_heads())
        {
            return bad(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                self.num_attention_heads,
                self.num_kv_heads()
            ));
        }
        if !self.head_dim().is_multiple_of(2) {
            return bad(format!(
                "head_dim {} must be even for RoPE",
                self.head_dim()
            ));
        }
        if self.hidden_act != "silu" {
            return bad(format!(
                "hidden_act `{}` is not supported (silu)",
                self.hidden_act
            ));
        }
        if self.attention_bias || self.mlp_bias {
            return bad("attention_bias / mlp_bias are not supported (LLaMA has none)".into());
        }
        self.rope(path).map(|_| ())
    }
}

/// `vision_tower/config.json` (`SiglipVisionConfig`; a full `SiglipConfig` is accepted through its
/// `vision_config`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SiglipVisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub image_size: usize,
    pub patch_size: usize,
    #[serde(default = "default_channels")]
    pub num_channels: usize,
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_vision_act")]
    pub hidden_act: String,
}

fn default_channels() -> usize {
    3
}
fn default_ln_eps() -> f64 {
    1e-6
}
fn default_vision_act() -> String {
    "gelu_pytorch_tanh".into()
}

impl SiglipVisionConfig {
    /// Patches per side (27 for 384 / 14).
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Err(ModelError::invalid_config(path, m));
        if self.patch_size == 0 || self.image_size < self.patch_size {
            return bad(format!(
                "image_size {} / patch_size {} gives no patches",
                self.image_size, self.patch_size
            ));
        }
        if self.num_attention_heads == 0
            || !self.hidden_size.is_multiple_of(self.num_attention_heads)
        {
            return bad(format!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if !matches!(
            self.hidden_act.as_str(),
            "gelu_pytorch_tanh" | "gelu_new" | "gelu"
        ) {
            return bad(format!("hidden_act `{}` is not supported", self.hidden_act));
        }
        if self.num_channels != 3 {
            return bad(format!(
                "num_channels {} (RGB = 3 expected)",
                self.num_channels
            ));
        }
        Ok(())
    }
}

/// `mm_projector/config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ProjectorConfig {
    pub mm_projector_type: String,
}

/// Everything read from a checkpoint directory, validated against itself.
#[derive(Debug, Clone, Serialize)]
pub struct NavilaConfig {
    pub top: TopConfig,
    pub llm: LlamaConfig,
    pub vision: SiglipVisionConfig,
    pub projector: ProjectorConfig,
    /// Resolved from `llm` at load time.
    pub rope: Rope,
    /// Number of vision-tower layers run (from `mm_vision_select_layer`).
    pub vision_layers_used: usize,
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| ModelError::Config {
        path: path.to_path_buf(),
        source,
    })
}

impl NavilaConfig {
    /// Reads `config.json`, `llm/config.json`, `vision_tower/config.json` and `mm_projector/config.json`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let top_path = dir.join("config.json");
        let top: TopConfig = read_json(&top_path)?;
        let llm_path = dir.join("llm").join("config.json");
        let llm: LlamaConfig = read_json(&llm_path)?;
        llm.validate(&llm_path)?;
        let vision_path = dir.join("vision_tower").join("config.json");
        let vision = read_vision_config(&vision_path)?;
        vision.validate(&vision_path)?;
        let projector_path = dir.join("mm_projector").join("config.json");
        let projector: ProjectorConfig = read_json(&projector_path)?;
        if projector.mm_projector_type != "mlp_downsample" {
            return Err(ModelError::UnsupportedProjector {
                path: projector_path,
                found: projector.mm_projector_type,
            });
        }
        Self::assemble(top, llm, vision, projector, &top_path, &llm_path)
    }

    pub(crate) fn assemble(
        top: TopConfig,
        llm: LlamaConfig,
        vision: SiglipVisionConfig,
        projector: ProjectorConfig,
        top_path: &Path,
        llm_path: &Path,
    ) -> Result<Self> {
        let n = vision.num_hidden_layers as i64;
        let index = if top.mm_vision_select_layer < 0 {
            n + 1 + top.mm_vision_select_layer
        } else {
            top.mm_vision_select_layer
        };
        if !(1..=n).contains(&index) {
            return Err(ModelError::invalid_config(
                top_path,
                format!(
                    "mm_vision_select_layer {} is out of range for a {n}-layer vision tower",
                    top.mm_vision_select_layer
                ),
            ));
        }
        if top.mm_vision_select_feature != "cls_patch" {
            return Err(ModelError::invalid_config(
                top_path,
                format!(
                    "mm_vision_select_feature `{}` is not supported (cls_patch)",
                    top.mm_vision_select_feature
                ),
            ));
        }
        if top.image_aspect_ratio != "resize" {
            return Err(ModelError::invalid_config(
                top_path,
                format!(
                    "image_aspect_ratio `{}` is not supported (resize)",
                    top.image_aspect_ratio
                ),
            ));
        }
        if top.mm_use_im_start_end || top.mm_use_im_patch_token {
            return Err(ModelError::invalid_config(
                top_path,
                "mm_use_im_start_end / mm_use_im_patch_token are not supported (NaVILA sets both false)",
            ));
        }
        if top.num_video_frames < 2 {
            return Err(ModelError::invalid_config(
                top_path,
                format!("num_video_frames {} (at least 2)", top.num_video_frames),
            ));
        }
        let rope = llm.rope(llm_path)?;
        Ok(Self {
            top,
            llm,
            vision,
            projector,
            rope,
            vision_layers_used: index as usize,
        })
    }

    /// Vision tokens per frame after the 2×2 merge (196 for 27×27 patches).
    pub fn tokens_per_frame(&self) -> usize {
        let side = self.vision.grid().div_ceil(2);
        side * side
    }
}

fn read_vision_config(path: &Path) -> Result<SiglipVisionConfig> {
    let value: serde_json::Value = read_json(path)?;
    let inner = value.get("vision_config").cloned().unwrap_or(value);
    serde_json::from_value(inner).map_err(|source| ModelError::Config {
        path: PathBuf::from(path),
        source,
    })
}
