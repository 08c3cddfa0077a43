//! Per-head detection metrics of one step (`docs/method.md#normalised-entropy`): normalised entropy per frame, `e_system` (their
//! mean, the H(A) of Eq. 5) and the current frame's `s_peak` (the statistic of Cohen's d, Eq. 4).

use serde::{Deserialize, Serialize};

use crate::FrameInstructionMatrix;

/// Added inside the logarithm and used as the floor of a frame's sum (`docs/method.md#normalised-entropy`).
pub const ENTROPY_EPS: f64 = 1e-10;

/// The three numbers the paper's logger keeps per head and step (`metrics_per_head` in its JSONL).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadMetrics {
    /// Mean of `entropy_list`: H(A_t^(h)) of Eq. 5, in [0, 1].
    pub e_system: f64,
    /// Peak of the current (last) frame's normalised attention, in [0, 1]. Not the S_peak of Eq. 1.
    pub s_peak: f64,
    /// Normalised entropy of each frame, oldest first, each in [0, 1].
    pub entropy_list: Vec<f64>,
}

impl HeadMetrics {
    /// Computes all three from a matrix.
    pub fn from_matrix(m: &FrameInstructionMatrix) -> Self {
        let entropy_list: Vec<f64> = m.rows().map(normalized_entropy).collect();
        HeadMetrics {
            e_system: mean(&entropy_list),
            s_peak: s_peak_current(m),
            entropy_list,
        }
    }
}

/// Normalised Shannon entropy of one frame (`docs/method.md#normalised-entropy`): −Σ a·ln(a + 1e-10) / ln(max(N, 2)) with
/// a = row / max(Σ row, 1e-10).
///
/// Clamped to [0, 1]: the +1e-10 inside the log makes a one-hot row come out at about −1e-10, and a
/// tiny negative entropy would only confuse callers.
pub fn normalized_entropy(row: &[f32]) -> f64 {
    let sum = row
        .iter()
        .map(|v| f64::from(*v))
        .sum::<f64>()
        .max(ENTROPY_EPS);
    let h: f64 = row
        .iter()
        .map(|v| {
            let a = f64::from(*v) / sum;
            -a * (a + ENTROPY_EPS).ln()
        })
        .sum();
    (h / (row.len().max(2) as f64).ln()).clamp(0.0, 1.0)
}

/// `e_system` (`docs/method.md#normalised-entropy`): the mean normalised entropy over all frames of the matrix.
pub fn e_system(m: &FrameInstructionMatrix) -> f64 {
    m.rows().map(normalized_entropy).sum::<f64>() / m.frames.max(1) as f64
}

/// Current-frame `s_peak` (`docs/method.md#normalised-entropy`): max of the last row divided by max(Σ last row, 1e-10).
pub fn s_peak_current(m: &FrameInstructionMatrix) -> f64 {
    let Some(row) = m.rows().last() else {
        return 0.0;
    };
    let sum = row
        .iter()
        .map(|v| f64::from(*v))
        .sum::<f64>()
        .max(ENTROPY_EPS);
    row.iter().map(|v| f64::from(*v) / sum).fold(0.0, f64::max)
}

fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}
