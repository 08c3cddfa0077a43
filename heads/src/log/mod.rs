//! Episode logs: the JSONL the server writes and the study reads, the paper's public JSONL, and the
//! safetensors sidecar that holds every head's matrices when a run records all heads.

mod hivla;
mod reader;
mod records;
mod sidecar;
mod writer;

use std::io::{BufRead, BufReader};
use std::path::Path;

pub use hivla::HivlaRow;
pub use reader::{
    HeadObservation, LogFormat, LogItem, LogIter, LoggedEpisode, LoggedStep, ReadOptions,
    log_files, read_logs,
};
pub use records::{EpisodeHeader, EpisodeSummary, LogRecord, RollbackRecord, StepRecord};
pub use sidecar::{Sidecar, SidecarWriter, read_sidecar};
pub use writer::EpisodeLogWriter;

use crate::HeadsError;

/// Opens a file for reading, decompressing when its name ends in `.gz`.
pub fn open_maybe_gz(path: &Path) -> Result<Box<dyn BufRead + Send>, HeadsError> {
    let file = std::fs::File::open(path).map_err(|e| HeadsError::io(path, e))?;
    let gz = path.extension().is_some_and(|e| e == "gz");
    Ok(if gz {
        Box::new(BufReader::new(flate2::read::MultiGzDecoder::new(
            BufReader::new(file),
        )))
    } else {
        Box::new(BufReader::with_capacity(1 << 16, file))
    })
}
