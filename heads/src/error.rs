//! The crate's one error type; every variant says which file, field or parameter is at fault.

use std::path::PathBuf;

use navheads_api::FieldError;

/// Everything that can go wrong in `navheads-heads`. No function in this crate panics on bad input.
#[derive(Debug, thiserror::Error)]
pub enum HeadsError {
    /// A configuration field is out of range (its `field` is the wire name).
    #[error(transparent)]
    Config(#[from] FieldError),
    /// An attention matrix or a list of matrices has the wrong shape or values.
    #[error("invalid attention input ({what}): {message}")]
    Shape { what: String, message: String },
    /// `Detector::update` was called with a step index that does not move forward.
    #[error("step {step} does not follow the last step {last}")]
    StepOrder { step: usize, last: usize },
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
    /// A JSON document or JSONL line did not parse (`line` is 1-based, 0 for a whole-file document).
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
    /// Study inputs are inconsistent (e.g. an empty reference path, no labelled steps).
    #[error("{0}")]
    Data(String),
    /// Drawing or saving a report figure failed.
    #[error("figure {}: {message}", path.display())]
    Plot { path: PathBuf, message: String },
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
