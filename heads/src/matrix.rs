//! The frame-by-instruction attention matrix that every score in this crate reads.

use serde::{Deserialize, Serialize};

use crate::HeadsError;

/// One head's instruction-to-frame attention for one VLA step: `frames` × `tokens`, row-major.
///
/// `values[k * tokens + j]` = A\[k\]\[j\] = mean attention of instruction token j over frame k's image
/// tokens (`docs/conventions.md#attention-capture-and-frame-pooling`: the 196 image tokens of a frame are averaged). Frame 0 is the oldest
/// sampled frame, the last row is the current frame. Values are raw softmax weights, not normalised.
/// The model returns one matrix per tapped head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameInstructionMatrix {
    /// Number of frames T (8 for NaVILA: 7 history + current).
    pub frames: usize,
    /// Number of instruction tokens N.
    pub tokens: usize,
    /// Row-major values, length `frames * tokens`.
    pub values: Vec<f32>,
}

impl FrameInstructionMatrix {
    /// Builds a matrix and checks it (see [`FrameInstructionMatrix::validate`]).
    pub fn new(frames: usize, tokens: usize, values: Vec<f32>) -> Result<Self, HeadsError> {
        let m = FrameInstructionMatrix {
            frames,
            tokens,
            values,
        };
        m.validate()?;
        Ok(m)
    }

    /// At least one frame and one token, `values.len() == frames * tokens`, every value finite and ≥ 0
    /// (attention weights are softmax outputs, so anything else means a bug upstream).
    pub fn validate(&self) -> Result<(), HeadsError> {
        let what = "frame-instruction matrix";
        if self.frames == 0 || self.tokens == 0 {
            return Err(HeadsError::shape(
                what,
                format!(
                    "needs at least one frame and one token, got {}x{}",
                    self.frames, self.tokens
                ),
            ));
        }
        let expected = self.frames.checked_mul(self.tokens).ok_or_else(|| {
            HeadsError::shape(what, format!("{}x{} overflows", self.frames, self.tokens))
        })?;
        if self.values.len() != expected {
            return Err(HeadsError::shape(
                what,
                format!(
                    "{} values for {} frames x {} tokens (expected {expected})",
                    self.values.len(),
                    self.frames,
                    self.tokens
                ),
            ));
        }
        if let Some(i) = self.values.iter().position(|v| !v.is_finite() || *v < 0.0) {
            return Err(HeadsError::shape(
                what,
                format!(
                    "value at frame {} token {} is {} (must be finite and >= 0)",
                    i / self.tokens,
                    i % self.tokens,
                    self.values[i]
                ),
            ));
        }
        Ok(())
    }

    /// Row k (frame k). Panics only if `k >= frames`, which callers inside the crate never do.
    pub fn row(&self, k: usize) -> &[f32] {
        &self.values[k * self.tokens..(k + 1) * self.tokens]
    }

    /// The rows, oldest frame first.
    pub fn rows(&self) -> impl ExactSizeIterator<Item = &[f32]> {
        self.values.chunks_exact(self.tokens.max(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_shapes_and_values() {
        assert!(FrameInstructionMatrix::new(2, 3, vec![0.0; 6]).is_ok());
        assert!(FrameInstructionMatrix::new(2, 3, vec![0.0; 5]).is_err());
        assert!(FrameInstructionMatrix::new(0, 3, vec![]).is_err());
        let err = FrameInstructionMatrix::new(2, 2, vec![0.1, 0.2, f32::NAN, 0.0]).unwrap_err();
        assert!(err.to_string().contains("frame 1 token 0"), "{err}");
        assert!(FrameInstructionMatrix::new(1, 2, vec![0.1, -0.2]).is_err());
    }

    #[test]
    fn rows_are_frames() {
        let m = FrameInstructionMatrix::new(2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(m.row(1), &[3.0, 4.0]);
        assert_eq!(m.rows().count(), 2);
    }
}
