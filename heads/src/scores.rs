//! Spatio-temporal alignment scores of one head on one step (Eq. 1–3; `docs/conventions.md#alignment-scores-where-code-and-paper-differ`): S_uniform, per-frame
//! focus, S_peak, S_diag, S_shift and I_diag.
//!
//! Where the paper and its code differ we follow the code (`head_extraction.py`), as the reference
//! notes require:
//! - S_diag averages only over *valid* frames (frame energy ≥ 1e-10), the paper over all T frames.
//! - S_shift runs over consecutive *valid* frames, its ideal step is the mean |Δi*| over those pairs,
//!   and it is 0 when fewer than two frames are valid; the paper uses Δi*_k per pair of all frames.
//! - σ carries +1e-10 under the root and `1 − σ/σ_max` is clamped at 0.
//! - A head is skipped for a step (`None`) when N < 2, when every frame's energy is < 1e-10, or when
//!   fewer than max(2, ⌊T/2⌋) frames are valid.

use serde::{Deserialize, Serialize};

use crate::FrameInstructionMatrix;

/// Frames whose total attention is below this are treated as empty (`docs/conventions.md#alignment-scores-where-code-and-paper-differ`).
pub const ENERGY_FLOOR: f64 = 1e-10;
/// Half-width of the focus window as a fraction of N: ±⌊0.2·N⌋ tokens, at least 1 (`docs/conventions.md#alignment-scores-where-code-and-paper-differ`).
pub const FOCUS_WINDOW_FRACTION: f64 = 0.2;
/// λ of Eq. 3, the weight of S_diag against S_shift (0.60 in the paper's code).
pub const LAMBDA: f64 = 0.6;

/// The four components and their product for one head on one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlignmentScores {
    /// S_uniform (Eq. 1): mean of frame energy over the peak frame energy, in [0, 1].
    pub s_uniform: f64,
    /// S_peak (Eq. 1): mean per-frame focus over all T frames (empty frames count 0), in [0, 1].
    pub s_peak: f64,
    /// S_diag (Eq. 2): closeness of the centres of mass to the ideal diagonal, in [0, 1].
    pub s_diag: f64,
    /// S_shift (Eq. 2): forward, evenly sized moves of the centre of mass, in [0, 1].
    pub s_shift: f64,
    /// I_diag (Eq. 3) for this step: S_peak · S_uniform · (λ·S_diag + (1−λ)·S_shift).
    pub i_diag: f64,
}

/// Centre of mass and focus of one frame's normalised attention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameFocus {
    /// c_k = Σ j·P_kj, in token units.
    pub com: f64,
    /// ½·max(0, 1 − σ_k/σ_max) + ½·m_k (Eq. 1, the summand of S_peak).
    pub focus: f64,
}

/// S_uniform (Eq. 1): `None` when every frame's energy is below [`ENERGY_FLOOR`].
pub fn s_uniform(m: &FrameInstructionMatrix) -> Option<f64> {
    let energies: Vec<f64> = m.rows().map(row_sum).collect();
    let max = energies.iter().copied().fold(0.0_f64, f64::max);
    if max < ENERGY_FLOOR {
        return None;
    }
    Some(energies.iter().map(|e| e / max).sum::<f64>() / energies.len() as f64)
}

/// Focus of one frame (Eq. 1 summand): `None` for an empty frame (energy < 1e-10) or N < 2.
///
/// σ_max = (N−1)/√12 is the std of a uniform distribution over the token positions; the window mass
/// m_k sums P over [c−w, c+w] with c = c_k rounded half-to-even (as Python's `round`) and w = max(1, ⌊0.2N⌋).
pub fn frame_focus(row: &[f32]) -> Option<FrameFocus> {
    let n = row.len();
    let sum = row_sum(row);
    if n < 2 || sum < ENERGY_FLOOR {
        return None;
    }
    let p = |j: usize| f64::from(row[j]) / sum;
    let com: f64 = (0..n).map(|j| j as f64 * p(j)).sum();
    let var: f64 = (0..n).map(|j| (j as f64 - com).powi(2) * p(j)).sum();
    let std = (var + 1e-10).sqrt();
    let sigma_max = (n - 1) as f64 / 12f64.sqrt();
    let s_narrow = (1.0 - std / sigma_max).max(0.0);
    let window = ((n as f64 * FOCUS_WINDOW_FRACTION) as usize).max(1) as i64;
    let c = com.round_ties_even() as i64;
    let lo = (c - window).max(0) as usize;
    let hi = ((c + window + 1).max(0) as usize).min(n);
    let mass: f64 = (lo..hi).map(p).sum();
    Some(FrameFocus {
        com,
        focus: 0.5 * s_narrow + 0.5 * mass,
    })
}

/// S_peak (Eq. 1): mean focus over all frames, empty frames contributing 0.
pub fn s_peak(foci: &[Option<FrameFocus>]) -> f64 {
    if foci.is_empty() {
        return 0.0;
    }
    foci.iter().map(|f| f.map_or(0.0, |f| f.focus)).sum::<f64>() / foci.len() as f64
}

/// Ideal centre of mass of frame k (Eq. 2): i*_k = k/(T−1)·(N−1), frame 0 the oldest.
pub fn ideal_peak(k: usize, frames: usize, tokens: usize) -> f64 {
    k as f64 / (frames.max(2) - 1) as f64 * (tokens.max(2) - 1) as f64
}

/// S_diag (Eq. 2, code form): 1 − mean over valid frames of |c_k − i*_k|/(N−1), clamped at 0.
pub fn s_diag(foci: &[Option<FrameFocus>], tokens: usize) -> f64 {
    let span = (tokens.max(2) - 1) as f64;
    let errors: Vec<f64> = valid(foci)
        .map(|(k, f)| (f.com - ideal_peak(k, foci.len(), tokens)).abs() / span)
        .collect();
    if errors.is_empty() {
        return 0.0;
    }
    (1.0 - errors.iter().sum::<f64>() / errors.len() as f64).max(0.0)
}

/// S_shift (Eq. 2, code form): ½·(share of forward moves) + ½·mean exp(−½(Δc/ideal_step − 1)²) over
/// consecutive valid frames, ideal_step = max(mean |Δi*|, 1e-10); 0 with fewer than two valid frames.
pub fn s_shift(foci: &[Option<FrameFocus>], tokens: usize) -> f64 {
    let pts: Vec<(f64, f64)> = valid(foci)
        .map(|(k, f)| (f.com, ideal_peak(k, foci.len(), tokens)))
        .collect();
    if pts.len() < 2 {
        return 0.0;
    }
    let pairs = pts.windows(2).map(|w| (w[1].0 - w[0].0, w[1].1 - w[0].1));
    let n = (pts.len() - 1) as f64;
    let ideal_step = (pairs.clone().map(|(_, di)| di.abs()).sum::<f64>() / n).max(1e-10);
    let mono = pairs.clone().filter(|(dc, _)| *dc > 0.0).count() as f64 / n;
    let smooth = pairs
        .map(|(dc, _)| (-0.5 * (dc / ideal_step - 1.0).powi(2)).exp())
        .sum::<f64>()
        / n;
    0.5 * mono + 0.5 * smooth
}

/// I_diag of one step (the bracket of Eq. 3): S_peak · S_uniform · (λ·S_diag + (1−λ)·S_shift).
pub fn i_diag(s_uniform: f64, s_peak: f64, s_diag: f64, s_shift: f64) -> f64 {
    s_peak * s_uniform * (LAMBDA * s_diag + (1.0 - LAMBDA) * s_shift)
}

/// All scores of one head on one step, or `None` when the validity gates skip the head (module doc).
pub fn alignment_scores(m: &FrameInstructionMatrix) -> Option<AlignmentScores> {
    if m.tokens < 2 {
        return None;
    }
    let s_uniform = s_uniform(m)?;
    let foci: Vec<Option<FrameFocus>> = m.rows().map(frame_focus).collect();
    let n_valid = foci.iter().flatten().count();
    if n_valid < (m.frames / 2).max(2) {
        return None;
    }
    let s_peak = s_peak(&foci);
    let s_diag = s_diag(&foci, m.tokens);
    let s_shift = s_shift(&foci, m.tokens);
    Some(AlignmentScores {
        s_uniform,
        s_peak,
        s_diag,
        s_shift,
        i_diag: i_diag(s_uniform, s_peak, s_diag, s_shift),
    })
}

fn row_sum(row: &[f32]) -> f64 {
    row.iter().map(|v| f64::from(*v)).sum()
}

fn valid(foci: &[Option<FrameFocus>]) -> impl Iterator<Item = (usize, FrameFocus)> + Clone + '_ {
    foci.iter()
        .enumerate()
        .filter_map(|(k, f)| f.map(|f| (k, f)))
}
