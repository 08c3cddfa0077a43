//! The TrueType font every navheads figure draws its text with, loaded at run time so no C font
//! library is linked: `$NAVHEADS_FONT` if set, else DejaVu Sans from Debian's `fonts-dejavu-core`.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use plotters::style::FontStyle;

/// The family name figures pass to plotters once [`register_font`] succeeded.
pub const FONT_FAMILY: &str = "sans-serif";

const FONT_CANDIDATES: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Why no font could be registered. `Clone` because the outcome is kept for the whole process.
#[derive(Debug, Clone, thiserror::Error)]
pub enum FontError {
    /// None of the paths tried is a file.
    #[error(
        "no TrueType font found (tried {}); install Debian's fonts-dejavu-core or set NAVHEADS_FONT",
        tried.join(", ")
    )]
    NotFound { tried: Vec<String> },
    /// The font file could not be read.
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: Arc<std::io::Error>,
    },
    /// The file is not a TrueType font plotters can use (plotters gives no reason).
    #[error("{path}: not a usable TrueType font")]
    NotAFont { path: String },
}

/// Registers the font once per process; the error says which paths were tried. The bytes are
/// leaked on purpose: plotters keeps `&'static` font data in a global registry.
pub fn register_font() -> Result<(), FontError> {
    static FONT: OnceLock<Result<(), FontError>> = OnceLock::new();
    FONT.get_or_init(|| {
        let env = std::env::var("NAVHEADS_FONT").ok();
        let candidates: Vec<String> = env
            .into_iter()
            .chain(FONT_CANDIDATES.iter().map(|s| s.to_string()))
            .collect();
        let Some(path) = candidates.iter().find(|p| Path::new(p).is_file()) else {
            return Err(FontError::NotFound { tried: candidates });
        };
        let bytes = std::fs::read(path).map_err(|e| FontError::Read {
            path: path.clone(),
            source: Arc::new(e),
        })?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, bytes)
            .map_err(|_| FontError::NotAFont { path: path.clone() })
    })
    .clone()
}
