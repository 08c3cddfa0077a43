//! Why a recording failed.

/// Why a recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("creating {path}: {source}")]
    Create {
        path: String,
        source: std::io::Error,
    },
    #[error("writing the MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("encoding a {topic} message: {source}")]
    Encode {
        topic: &'static str,
        source: serde_json::Error,
    },
    #[error("a costmap of {cells} cells is not {columns} columns × {rows} rows")]
    GridShape {
        cells: usize,
        columns: u32,
        rows: u32,
    },
}
