//! Checkpoint files: where they come from (a directory or the hub) and how tensors are read from them.
//!
//! A VILA checkpoint is split in three components, `llm/`, `vision_tower/` and `mm_projector/`, each
//! with its own safetensors (the LLM sharded through `model.safetensors.index.json`). Every tensor read
//! goes through [`Weights::get`], so a missing or mis-shaped tensor is an error naming the component,
//! the tensor and the shape the model expected.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;

use crate::error::{ModelError, Result};

/// Where to load a model from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    /// A local checkpoint directory in the VILA split layout.
    Dir(PathBuf),
    /// A hub repository id such as `a8cheng/navila-llama3-8b-8f`, optionally `@revision`.
    Hub { repo: String, revision: String },
}

impl ModelSource {
    /// An existing directory wins; otherwise `owner/name[@revision]` is a hub id.
    pub fn parse(source: &str) -> Result<Self> {
        let path = Path::new(source);
        if path.is_dir() {
            return Ok(Self::Dir(path.to_path_buf()));
        }
        let (repo, revision) = match source.split_once('@') {
            Some((repo, rev)) if !rev.is_empty() => (repo, rev),
            Some(_) => return Err(ModelError::BadSource(source.into())),
            None => (source, "main"),
        };
        let mut parts = repo.split('/');
        let valid = |s: &str| {
            !s.is_empty()
                && s.chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        };
        match (parts.next(), parts.next(), parts.next()) {
            (Some(owner), Some(name), None) if valid(owner) && valid(name) => Ok(Self::Hub {
                repo: repo.into(),
                revision: revision.into(),
            }),
            _ => Err(ModelError::BadSource(source.into())),
        }
    }
}

#[derive(Deserialize)]
struct ShardIndex {
    weight_map: HashMap<String, String>,
}

/// The safetensors files of one component: the shards named by `model.safetensors.index.json`, or
/// the single `model.safetensors`.
pub fn component_files(component_dir: &Path) -> Result<Vec<PathBuf>> {
    let index_path = component_dir.join("model.safetensors.index.json");
    let files: Vec<PathBuf> = if index_path.is_file() {
        let index: ShardIndex = crate::config::read_json(&index_path)?;
        let unique: BTreeSet<&String> = index.weight_map.values().collect();
        unique.into_iter().map(|f| component_dir.join(f)).collect()
    } else {
        vec![component_dir.join("model.safetensors")]
    };
    for file in &files {
        if !file.is_file() {
            return Err(ModelError::io(
                file,
                std::io::Error::new(std::io::ErrorKind::NotFound, "safetensors file not found"),
            ));
        }
    }
    Ok(files)
}

/// Shard file names listed by an index file (used to fetch them from the hub).
pub(crate) fn shard_names(index_path: &Path) -> Result<Vec<String>> {
    let index: ShardIndex = crate::config::read_json(index_path)?;
    let unique: BTreeSet<String> = index.weight_map.into_values().collect();
    Ok(unique.into_iter().collect())
}

/// Tensor access for one checkpoint component with errors that name the tensor.
#[derive(Clone)]
pub(crate) struct Weights {
    vb: VarBuilder<'static>,
    component: String,
    /// The dtype of everything but the products' weights and the embedding (norms, biases,
    /// position embeddings): the activations' ([`crate::linear::activation_dtype`]).
    compute: DType,
    /// The decoder blocks' linears are block-quantised to Q8_0 (`--dtype q8_0`).
    q8_0: bool,
}

impl Weights {
    /// Memory-maps the component's safetensors; the products' weights and the embedding are
    /// converted to `dtype` as they are read, the rest to the activations' dtype for `dtype`.
    pub fn open(root: &Path, component: &str, dtype: DType, device: &Device) -> Result<Self> {
        let files = component_files(&root.join(component))?;
        // SAFETY: the files are opened read-only and must not be modified while the model is loaded,
        // the same contract as every mmap-based loader (candle, transformers).
        let vb =
            unsafe { VarBuilder::from_mmaped_safetensors(&files, dtype, device) }.map_err(|e| {
                ModelError::invalid_config(root.join(component), format!("safetensors: {e}"))
            })?;
        Ok(Self {
            vb,
            component: format!("{component}/"),
            compute: crate::linear::activation_dtype(dtype, device),
            q8_0: false,
        })
    }

    pub fn from_tensors(
        tensors: HashMap<String, Tensor>,
        component: &str,
        dtype: DType,
        device: &Device,
    ) -> Self {
        Self {
            vb: VarBuilder::from_tensors(tensors, dtype, device),
            component: format!("{component}/"),
            compute: crate::linear::activation_dtype(dtype, device),
            q8_0: false,
        }
    }

    /// These weights with [`Self::block_linear`]s block-quantised to Q8_0 by [`Self::finish`].
    pub fn with_q8_0(self, q8_0: bool) -> Self {
        Self { q8_0, ..self }
    }

    pub fn is_q8_0(&self) -> bool {
        self.q8_0
    }

    /// The activations' dtype for these weights.
    pub fn compute_dtype(&self) -> DType {
        self.compute
    }

    pub fn pp(&self, prefix: impl ToString) -> Self {
        Self {
            vb: self.vb.pp(prefix),
            component: self.component.clone(),
            compute: self.compute,
            q8_0: self.q8_0,
        }
    }

    fn full_name(&self, name: &str) -> String {
        let prefix = self.vb.prefix();
        if prefix.is_empty() {
            name.to_string()
        } else {
            format!("{prefix}.{name}")
        }
    }

    /// A tensor that must exist with exactly this shape, in the activations' dtype.
    pub fn get(&self, shape: impl Into<Shape>, name: &str) -> Result<Tensor> {
        self.checked(shape.into(), name, self.compute)
    }

    /// [`Self::get`] in the weights' own dtype (a product's weight matrix).
    pub fn get_stored(&self, shape: impl Into<Shape>, name: &str) -> Result<Tensor> {
        self.checked(shape.into(), name, self.vb.dtype())
    }

    fn checked(&self, shape: Shape, name: &str, dtype: DType) -> Result<Tensor> {
        let tensor = self.get_any_as(name, shape.dims(), dtype)?;
        if tensor.dims() != shape.dims() {
            return Err(ModelError::TensorShape {
                component: self.component.clone(),
                name: self.full_name(name),
                expected: shape.dims().to_vec(),
                found: tensor.dims().to_vec(),
            });
        }
        Ok(tensor)
    }

    /// A tensor whose shape the caller checks itself (e.g. the embedding, which defines the
    /// vocabulary), in the weights' own dtype; `expected` is only used in the error when the
    /// tensor is missing.
    pub fn get_any(&self, name: &str, expected: &[usize]) -> Result<Tensor> {
        self.get_any_as(name, expected, self.vb.dtype())
    }

    fn get_any_as(&self, name: &str, expected: &[usize], dtype: DType) -> Result<Tensor> {
        if !self.vb.contains_tensor(name) {
            return Err(ModelError::MissingTensor {
                component: self.component.clone(),
                name: self.full_name(name),
                expected: expected.to_vec(),
            });
        }
        Ok(self.vb.get_unchecked_dtype(name, dtype)?)
    }

    pub fn shape_error(&self, name: &str, expected: Vec<usize>, found: Vec<usize>) -> ModelError {
        ModelError::TensorShape {
            component: self.component.clone(),
            name: self.full_name(name),
            expected,
            found,
        }
    }

    pub fn linear(
        &self,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<crate::linear::Linear> {
        let weight = self.get_stored((out_dim, in_dim), "weight")?;
        let bias = if bias {
            Some(self.get(out_dim, "bias")?)
        } else {
            None
        };
        Ok(crate::linear::Linear::new(weight, bias))
    }

    /// A decoder block's linear before [`Self::finish`]: with Q8_0 chosen, its weight is read as
    /// f32 from the file (quantised from the checkpoint's own values, not from a rounded copy), else
    /// as [`Self::linear`].
    pub fn block_linear(&self, in_dim: usize, out_dim: usize) -> Result<crate::linear::Linear> {
        if !self.q8_0 {
            return self.linear(in_dim, out_dim, false);
        }
        let weight = self.checked((out_dim, in_dim).into(), "weight", DType::F32)?;
        Ok(crate::linear::Linear::new(weight, None))
    }

    /// A block linear (fused or not) as it is kept: quantised to Q8_0 when that is chosen, its
    /// error naming the layer and the flag.
    pub fn finish(
        &self,
        layer: crate::linear::Linear,
        name: &str,
    ) -> Result<crate::linear::Linear> {
        if !self.q8_0 {
            return Ok(layer);
        }
        layer
            .to_q8_0()
            .map_err(|e| ModelError::PrecisionUnsupported {
                precision: "q8_0",
                message: format!("{}{}: {e}", self.component, self.full_name(name)),
            })
    }

    pub fn layer_norm(&self, dim: usize, eps: f64) -> Result<crate::norm::Norm> {
        Ok(crate::norm::Norm::layer_norm(
            self.get(dim, "weight")?,
            self.get(dim, "bias")?,
            eps,
        ))
    }
}
