//! The safetensors sidecar of a `record_heads: "all"` episode: every head's matrix on every step.
//!
//! One file per episode. Tensor `step.<n>` (n = step index, zero-padded to 6 digits so names sort
//! by step) is F32 of shape [H, T, N]: head i in the order of the `heads` metadata entry, then the
//! frame-by-instruction matrix. `__metadata__` holds `format` = `navheads-attention-v1`,
//! `episode_id`, and `heads` = a JSON array of [layer, head].
//!
//! The writer streams each step's bytes to `<file>.partial` and assembles the file on `finish`, so
//! an episode's matrices never sit in memory together (1,024 heads × 8 × N floats per step).

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, Metadata, SafeTensors, TensorInfo};

use crate::{FrameInstructionMatrix, HeadId, HeadsError};

const FORMAT: &str = "navheads-attention-v1";

/// Streams one episode's matrices into a sidecar file.
#[derive(Debug)]
pub struct SidecarWriter {
    path: PathBuf,
    partial: PathBuf,
    data: BufWriter<File>,
    episode_id: String,
    heads: Vec<HeadId>,
    tensors: Vec<(String, TensorInfo)>,
    offset: usize,
}

impl SidecarWriter {
    /// Starts a sidecar for `heads` (the order of every step's matrices).
    pub fn create(
        path: impl AsRef<Path>,
        episode_id: &str,
        heads: &[HeadId],
    ) -> Result<Self, HeadsError> {
        let path = path.as_ref().to_path_buf();
        if heads.is_empty() {
            return Err(HeadsError::config(
                "heads",
                "a sidecar needs at least one head",
            ));
        }
        let mut partial = path.clone().into_os_string();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        let file = File::create(&partial).map_err(|e| HeadsError::io(&partial, e))?;
        Ok(SidecarWriter {
            path,
            partial,
            data: BufWriter::new(file),
            episode_id: episode_id.into(),
            heads: heads.to_vec(),
            tensors: Vec::new(),
            offset: 0,
        })
    }

    /// Appends one step: `matrices[i]` belongs to `heads[i]`; all must share one shape. Steps must
    /// be written in increasing order.
    pub fn push_step(
        &mut self,
        step: usize,
        matrices: &[FrameInstructionMatrix],
    ) -> Result<(), HeadsError> {
        let what = format!("sidecar step {step}");
        if matrices.len() != self.heads.len() {
            return Err(HeadsError::shape(
                what,
                format!("{} matrices for {} heads", matrices.len(), self.heads.len()),
            ));
        }
        let (frames, tokens) = (matrices[0].frames, matrices[0].tokens);
        for m in matrices {
            m.validate()?;
            if (m.frames, m.tokens) != (frames, tokens) {
                return Err(HeadsError::shape(
                    what,
                    "matrices of one step differ in shape",
                ));
            }
        }
        let name = format!("step.{step:06}");
        if self.tensors.last().is_some_and(|(last, _)| *last >= name) {
            return Err(HeadsError::shape(
                what,
                "steps must be written in increasing order",
            ));
        }
        let bytes = matrices.len() * frames * tokens * 4;
        for v in matrices.iter().flat_map(|m| &m.values) {
            self.data
                .write_all(&v.to_le_bytes())
                .map_err(|e| HeadsError::io(&self.partial, e))?;
        }
        self.tensors.push((
            name,
            TensorInfo {
                dtype: Dtype::F32,
                shape: vec![matrices.len(), frames, tokens],
                data_offsets: (self.offset, self.offset + bytes),
            },
        ));
        self.offset += bytes;
        Ok(())
    }

    /// Writes the final file (header, then the streamed data) and removes the partial file.
    pub fn finish(mut self) -> Result<PathBuf, HeadsError> {
        self.data
            .flush()
            .map_err(|e| HeadsError::io(&self.partial, e))?;
        drop(self.data);
        let heads_json = serde_json::to_string(&self.heads).map_err(|source| HeadsError::Json {
            path: self.path.clone(),
            line: 0,
            source,
        })?;
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("episode_id".to_string(), self.episode_id.clone()),
            ("heads".to_string(), heads_json),
        ]);
        let metadata =
            Metadata::new(Some(meta), self.tensors).map_err(|source| HeadsError::Safetensors {
                path: self.path.clone(),
                source,
            })?;
        let mut header = serde_json::to_string(&metadata).map_err(|source| HeadsError::Json {
            path: self.path.clone(),
            line: 0,
            source,
        })?;
        // The format wants the data to start 8-byte aligned; pad the header with spaces.
        while header.len() % 8 != 0 {
            header.push(' ');
        }
        let out = File::create(&self.path).map_err(|e| HeadsError::io(&self.path, e))?;
        let mut out = BufWriter::new(out);
        let io = |e| HeadsError::io(&self.path, e);
        out.write_all(&(header.len() as u64).to_le_bytes())
            .map_err(io)?;
        out.write_all(header.as_bytes()).map_err(io)?;
        let mut data = File::open(&self.partial).map_err(|e| HeadsError::io(&self.partial, e))?;
        std::io::copy(&mut data, &mut out).map_err(io)?;
        out.flush().map_err(io)?;
        std::fs::remove_file(&self.partial).map_err(|e| HeadsError::io(&self.partial, e))?;
        Ok(self.path)
    }
}

/// A sidecar read back: the heads and, per step, one matrix per head.
#[derive(Debug, Clone, PartialEq)]
pub struct Sidecar {
    /// The episode id in the metadata.
    pub episode_id: String,
    /// The heads, in matrix order.
    pub heads: Vec<HeadId>,
    /// (step index, matrices in `heads` order), by increasing step.
    pub steps: Vec<(usize, Vec<FrameInstructionMatrix>)>,
}

/// Reads a whole sidecar (one episode) into memory.
pub fn read_sidecar(path: impl AsRef<Path>) -> Result<Sidecar, HeadsError> {
    let path = path.as_ref();
    let bad = |message: String| HeadsError::Format {
        path: path.into(),
        line: 0,
        message,
    };
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| HeadsError::io(path, e))?;
    let safetensors = |source| HeadsError::Safetensors {
        path: path.into(),
        source,
    };
    let st = SafeTensors::deserialize(&bytes).map_err(safetensors)?;
    let (_, metadata) = SafeTensors::read_metadata(&bytes).map_err(safetensors)?;
    let meta = metadata.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(bad(format!("not a {FORMAT} file")));
    }
    let heads: Vec<HeadId> = serde_json::from_str(
        meta.get("heads")
            .ok_or_else(|| bad("no heads metadata".into()))?,
    )
    .map_err(|source| HeadsError::Metadata {
        path: path.into(),
        key: "heads",
        source,
    })?;
    let mut names: Vec<&str> = st.names();
    names.sort_unstable();
    let mut steps = Vec::with_capacity(names.len());
    for name in names {
        let step: usize = name
            .strip_prefix("step.")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad(format!("unexpected tensor {name}")))?;
        let view = st.tensor(name).map_err(safetensors)?;
        let shape = view.shape();
        if view.dtype() != Dtype::F32 || shape.len() != 3 || shape[0] != heads.len() {
            return Err(bad(format!(
                "{name}: expected F32 [{}, T, N], got {:?} {shape:?}",
                heads.len(),
                view.dtype()
            )));
        }
        let (frames, tokens) = (shape[1], shape[2]);
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let per = frames * tokens;
        let matrices = values
            .chunks_exact(per.max(1))
            .map(|c| FrameInstructionMatrix::new(frames, tokens, c.to_vec()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|source| HeadsError::Tensor {
                path: path.into(),
                tensor: name.into(),
                source: Box::new(source),
            })?;
        steps.push((step, matrices));
    }
    Ok(Sidecar {
        episode_id: meta.get("episode_id").cloned().unwrap_or_default(),
        heads,
        steps,
    })
}
