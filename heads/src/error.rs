//! The crate's one error type; every variant says which file, field or parameter is at fault, and
//! an error met while reading something else (a matrix inside a log record, a sidecar of an
//! episode) is kept as the typed source of the error that says where.

use std::path::PathBuf;

use navheads_api::FieldError;

use crate::HeadId;
use crate::config::head_key;

/// Everything that can go wrong in `navheads-heads`. No function in this crate panics on bad input.
#[derive(Debug, thiserror::Error)]
pub enum HeadsError {
    /// A configuration field is out of range (its `field` is the wire name).
    #[error(transparent)]
    Config(#[from] FieldError),
    /// An attention matrix or a list of matrices has the wrong shape or values.
    #[error("invalid attention input ({what}): {message}")]
    Shape { what: String, message: String },
    /// One configured head's input to the detector is invalid.
    #[error("head {}: {source}", head_key(*head))]
    Head {
        head: HeadId,
        #[source]
        source: Box<HeadsError>,
    },
    /// `Detector::update` was called with a step index that does not move forward.
    #[error("step {step} does not follow the last step {last}")]
    StepOrder { step: usize, last: usize },
    /// A head key is not `"layer,head"`.
    #[error("head key {key:?} is not \"layer,head\"")]
    HeadKey { key: String },
    /// An entry of a command-line head list is not `LAYER:HEAD`.
    #[error("head {entry:?} is not LAYER:HEAD (e.g. 21:12)")]
    HeadList { entry: String },
    /// The paths given to the log reader hold no `*.jsonl` or `*.jsonl.gz` file.
    #[error("no log files found")]
    NoLogFiles,
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Reading a line of a log failed part-way through the file (a truncated or corrupt gzip
    /// stream, bytes that are not UTF-8): `line` is the 1-based line being read.
    #[error("{}:{line}: cannot read the line: {source}", path.display())]
    Read {
        path: PathBuf,
        line: usize,
        source: std::io::Error,
    },
    /// A JSON document or JSONL line did not parse or could not be written (`line` is 1-based, 0
    /// for a whole-file document or a record being written).
    #[error("{}:{line}: {source}", path.display())]
    Json {
        path: PathBuf,
        line: usize,
        source: serde_json::Error,
    },
    /// A file parsed but its content breaks the documented format.
    #[error("{}:{line}: {message}", path.display())]
    Format {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// A log record parsed, but what it holds did not pass (a bad head key, a malformed matrix):
    /// `line` is the record's 1-based line.
    #[error("{}:{line}: {source}", path.display())]
    Record {
        path: PathBuf,
        line: usize,
        #[source]
        source: Box<HeadsError>,
    },
    /// An episode of a log could not be completed (its sidecar is missing or broken): `line` is
    /// the episode's header line.
    #[error("{}:{line}: episode {episode}: {source}", path.display())]
    Episode {
        path: PathBuf,
        line: usize,
        episode: String,
        #[source]
        source: Box<HeadsError>,
    },
    /// A safetensors sidecar could not be read or written.
    #[error("{}: {source}", path.display())]
    Safetensors {
        path: PathBuf,
        source: safetensors::SafeTensorError,
    },
    /// An entry of a sidecar's `__metadata__` is not the JSON its format says.
    #[error("{}: metadata {key}: {source}", path.display())]
    Metadata {
        path: PathBuf,
        key: &'static str,
        source: serde_json::Error,
    },
    /// A tensor of a sidecar holds an invalid matrix.
    #[error("{}: {tensor}: {source}", path.display())]
    Tensor {
        path: PathBuf,
        tensor: String,
        #[source]
        source: Box<HeadsError>,
    },
}

impl HeadsError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        HeadsError::Io {
            path: path.into(),
            source,
        }
    }

    pub fn config(field: &'static str, message: impl Into<String>) -> Self {
        HeadsError::Config(FieldError::new(field, message))
    }

    pub fn shape(what: impl Into<String>, message: impl Into<String>) -> Self {
        HeadsError::Shape {
            what: what.into(),
            message: message.into(),
        }
    }
}
