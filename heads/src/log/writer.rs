//! Append-only writer of our episode log, flushed after every record.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::LogRecord;
use crate::HeadsError;

/// Writes [`LogRecord`]s as JSON lines. Each `write` ends with a flush, so a crash loses at most
/// the record being written and readers may follow the file while it grows.
#[derive(Debug)]
pub struct EpisodeLogWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EpisodeLogWriter {
    /// Creates (or truncates) the file.
    pub fn create(path: impl AsRef<Path>) -> Result<Self, HeadsError> {
        Self::open(
            path,
            OpenOptions::new().write(true).create(true).truncate(true),
        )
    }

    /// Creates the file, failing if it exists: for logs that must never replace another's.
    pub fn create_new(path: impl AsRef<Path>) -> Result<Self, HeadsError> {
        Self::open(path, OpenOptions::new().write(true).create_new(true))
    }

    /// Opens the file for appending, creating it if needed.
    pub fn append(path: impl AsRef<Path>) -> Result<Self, HeadsError> {
        Self::open(path, OpenOptions::new().create(true).append(true))
    }

    fn open(path: impl AsRef<Path>, options: &OpenOptions) -> Result<Self, HeadsError> {
        let path = path.as_ref();
        let file = options.open(path).map_err(|e| HeadsError::io(path, e))?;
        Ok(EpisodeLogWriter {
            path: path.into(),
            out: BufWriter::new(file),
        })
    }

    /// Appends one record and flushes.
    pub fn write(&mut self, record: &LogRecord) -> Result<(), HeadsError> {
        let err = |e| HeadsError::io(&self.path, e);
        serde_json::to_writer(&mut self.out, record).map_err(|e| err(e.into()))?;
        self.out.write_all(b"\n").map_err(err)?;
        self.out.flush().map_err(err)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}
