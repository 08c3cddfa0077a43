//! The study's one error type. Errors of the logs and detector configs it reads stay
//! `navheads-heads`' own, kept whole as the source; the study's own files, parameters and figures
//! each have a variant that names the file, field or figure.

use std::path::PathBuf;

use navheads_heads::{FieldError, HeadsError};
use plotters::backend::DrawingBackend;
use plotters::prelude::{BitMapBackend, DrawingAreaErrorKind};

use crate::font::FontError;

/// What plotters reports when drawing into a figure's bitmap fails.
pub type DrawError = DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

/// Everything that can go wrong in `navheads-study`. No function in this crate panics on bad input.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// Reading a log or a detector config failed (the error names the file and line).
    #[error(transparent)]
    Heads(#[from] HeadsError),
    /// A study parameter or detector setting is out of range (its `field` names it).
    #[error(transparent)]
    Config(#[from] FieldError),
    /// Reading or writing one of the study's files failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A JSON document or JSONL line did not parse or could not be written (`line` is 1-based, 0
    /// for a whole-file document).
    #[error("{}:{line}: {source}", path.display())]
    Json {
        path: PathBuf,
        line: usize,
        source: serde_json::Error,
    },
    /// A file parsed but its content breaks its documented format.
    #[error("{}:{line}: {message}", path.display())]
    Format {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// The inputs do not fit together (an empty reference path, no labelled steps, an episode
    /// that is not in the study set).
    #[error("{0}")]
    Data(String),
    /// One episode could not go through a stage.
    #[error("episode {episode}: {source}")]
    Episode {
        episode: String,
        #[source]
        source: Box<StudyError>,
    },
    /// The figures' font could not be registered.
    #[error(transparent)]
    Font(#[from] FontError),
    /// Drawing a report figure failed.
    #[error("figure {}: {source}", path.display())]
    Draw {
        path: PathBuf,
        #[source]
        source: DrawError,
    },
    /// Saving a report figure as PNG failed.
    #[error("figure {}: {source}", path.display())]
    Save {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
}

impl StudyError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        StudyError::Io {
            path: path.into(),
            source,
        }
    }

    pub fn config(field: &'static str, message: impl Into<String>) -> Self {
        StudyError::Config(FieldError::new(field, message))
    }
}
