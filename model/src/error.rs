//! The one error type of the model crate: every variant names what is at fault.

use std::path::PathBuf;

/// Result alias used throughout the crate.
pub type Result<T> = std::result::Result<T, ModelError>;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid config: {source}")]
    Config {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {message}")]
    InvalidConfig { path: PathBuf, message: String },
    #[error("unsupported projector type `{found}` in {path} (supported: mlp_downsample)")]
    UnsupportedProjector { path: PathBuf, found: String },
    #[error("{component}: missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor {
        component: String,
        name: String,
        expected: Vec<usize>,
    },
    #[error("{component}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    TensorShape {
        component: String,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{0} is neither a checkpoint directory nor a hub id of the form owner/name")]
    BadSource(String),
    #[error("checkpoint file {file} of {repo}: {message}")]
    Hub {
        repo: String,
        file: String,
        message: String,
    },
    #[error("tokenizer {path}: {message}")]
    Tokenizer { path: PathBuf, message: String },
    #[error("image: {0}")]
    Image(String),
    #[error("image is {width}x{height}, the limit is {max_width}x{max_height}")]
    ImageTooLarge {
        width: u32,
        height: u32,
        max_width: u32,
        max_height: u32,
    },
    #[error("{message}")]
    DeviceUnavailable {
        message: String,
        #[source]
        source: Option<candle_core::Error>,
    },
    #[error("--dtype {precision}: {message}")]
    PrecisionUnsupported {
        precision: &'static str,
        message: String,
    },
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    #[error("tensor computation: {0}")]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn invalid_config(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::InvalidConfig {
            path: path.into(),
            message: message.into(),
        }
    }
}
