//! Named float tensors in safetensors files, read and written without an ML framework: what the
//! policy weights, `policy-eval` and `costmap-replay` exchange with PyTorch and the lab.

use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensorError, SafeTensors};

/// A safetensors file that could not be read, or a tensor in it that is missing or mis-shaped.
#[derive(Debug, thiserror::Error)]
pub enum TensorError {
    #[error("reading {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a safetensors file: {source}", path.display())]
    Format {
        path: PathBuf,
        source: SafeTensorError,
    },
    #[error("{}: no tensor named `{name}`", path.display())]
    Missing { path: PathBuf, name: String },
    #[error("{}: tensor `{name}` has shape {got:?}, expected [{expected}]", path.display())]
    Shape {
        path: PathBuf,
        name: String,
        got: Vec<usize>,
        expected: String,
    },
    #[error("{}: tensor `{name}` is {dtype:?}; f16, bf16, f32 or f64 is needed", path.display())]
    Dtype {
        path: PathBuf,
        name: String,
        dtype: Dtype,
    },
    #[error("writing {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: SafeTensorError,
    },
}

/// A whole safetensors file in memory, its tensors read by name as f32.
pub struct TensorFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl TensorFile {
    /// Reads `path` and checks its header.
    pub fn open(path: &Path) -> Result<Self, TensorError> {
        let bytes = std::fs::read(path).map_err(|source| TensorError::Io {
            path: path.into(),
            source,
        })?;
        Self::from_bytes(bytes, path)
    }

    /// A file already in memory; `path` names it in errors.
    pub fn from_bytes(bytes: Vec<u8>, path: &Path) -> Result<Self, TensorError> {
        SafeTensors::deserialize(&bytes).map_err(|source| TensorError::Format {
            path: path.into(),
            source,
        })?;
        Ok(Self {
            path: path.into(),
            bytes,
        })
    }

    /// The file's path, for messages.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The names of every tensor in the file.
    pub fn names(&self) -> Vec<String> {
        self.parsed()
            .names()
            .into_iter()
            .map(String::from)
            .collect()
    }

    /// The tensor `name` as f32 with its shape, checked against `dims` (`None` = any size on that
    /// axis; `dims` empty = any shape).
    pub fn f32(
        &self,
        name: &str,
        dims: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<f32>), TensorError> {
        let (shape, values) = self.f64(name, dims)?;
        Ok((shape, values.into_iter().map(|v| v as f32).collect()))
    }

    /// [`TensorFile::f32`] in f64, so f64 data (odometry poses) keeps its precision.
    pub fn f64(
        &self,
        name: &str,
        dims: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<f64>), TensorError> {
        let tensors = self.parsed();
        let view = tensors.tensor(name).map_err(|_| TensorError::Missing {
            path: self.path.clone(),
            name: name.into(),
        })?;
        let shape = view.shape().to_vec();
        let fits = dims.is_empty()
            || (shape.len() == dims.len()
                && shape
                    .iter()
                    .zip(dims)
                    .all(|(g, d)| d.is_none_or(|d| *g == d)));
        if !fits {
            let expected: Vec<String> = dims
                .iter()
                .map(|d| d.map_or("_".to_string(), |d| d.to_string()))
                .collect();
            return Err(TensorError::Shape {
                path: self.path.clone(),
                name: name.into(),
                got: shape,
                expected: expected.join(", "),
            });
        }
        let values = to_f64(&view).ok_or_else(|| TensorError::Dtype {
            path: self.path.clone(),
            name: name.into(),
            dtype: view.dtype(),
        })?;
        Ok((shape, values))
    }

    fn parsed(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("header checked when the file was opened")
    }
}

fn to_f64(view: &TensorView<'_>) -> Option<Vec<f64>> {
    let data = view.data();
    Some(match view.dtype() {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
            .collect(),
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f64())
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f64())
            .collect(),
        _ => return None,
    })
}

/// Writes f32 tensors `(name, shape, values)` to `path` (overwritten).
pub fn write_f32(path: &Path, tensors: &[(&str, Vec<usize>, &[f32])]) -> Result<(), TensorError> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, values)| values.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), data)| {
            TensorView::new(Dtype::F32, shape.clone(), data).map(|v| (name.to_string(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|source| TensorError::Write {
            path: path.into(),
            source,
        })?;
    safetensors::serialize_to_file(views, None, path).map_err(|source| TensorError::Write {
        path: path.into(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_named_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.safetensors");
        write_f32(&path, &[("a", vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])]).unwrap();
        let file = TensorFile::open(&path).unwrap();
        let (shape, values) = file.f32("a", &[None, Some(3)]).unwrap();
        assert_eq!((shape, values[5]), (vec![2, 3], 6.0));
        assert!(matches!(
            file.f32("b", &[]),
            Err(TensorError::Missing { .. })
        ));
        let err = file.f32("a", &[Some(3), Some(2)]).unwrap_err().to_string();
        assert!(err.contains("`a`") && err.contains("[3, 2]"), "{err}");
        std::fs::write(&path, b"not safetensors").unwrap();
        assert!(matches!(
            TensorFile::open(&path),
            Err(TensorError::Format { .. })
        ));
    }
}
