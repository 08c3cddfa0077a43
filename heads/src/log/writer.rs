//! Append-only writer of our episode log, flushed after every record.

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::LogRecord;
use crate::HeadsError;

/// Writes [`LogRecord`]s as JSON lines, so that the file is always whole records:
///
/// - each record goes to the file in one `write` of the complete line, newline included, so a
///   process killed between two records (SIGKILL included) leaves only whole lines, and readers may
///   follow the file while it grows;
/// - a write that fails part-way (disk full, file size limit) is undone: the file is cut back to
///   the end of the last whole record, so the log stays valid JSONL up to it.
#[derive(Debug)]
pub struct EpisodeLogWriter {
    path: PathBuf,
    file: File,
    /// Bytes of whole records in the file.
    len: u64,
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
        let err = |e| HeadsError::io(path, e);
        let mut file = options.open(path).map_err(err)?;
        let len = file.seek(SeekFrom::End(0)).map_err(err)?;
        Ok(EpisodeLogWriter {
            path: path.into(),
            file,
            len,
        })
    }

    /// Appends one record as one line. On failure the partial line is cut off again (see the type's
    /// doc); the error is the write's.
    pub fn write(&mut self, record: &LogRecord) -> Result<(), HeadsError> {
        let mut line = serde_json::to_vec(record).map_err(|source| HeadsError::Json {
            path: self.path.clone(),
            line: 0,
            source,
        })?;
        line.push(b'\n');
        match self.file.write_all(&line).and_then(|()| self.file.flush()) {
            Ok(()) => {
                self.len += line.len() as u64;
                Ok(())
            }
            Err(e) => {
                // Best effort: if even the cut fails, the reader names the broken line.
                let _ = self
                    .file
                    .set_len(self.len)
                    .and_then(|()| self.file.seek(SeekFrom::Start(self.len)).map(drop));
                Err(HeadsError::io(&self.path, e))
            }
        }
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}
