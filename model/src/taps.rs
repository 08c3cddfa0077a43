//! Attention taps: the instruction-to-frame attention of chosen (layer, head) pairs, taken from the
//! softmax probabilities of the normal prefill pass.
//!
//! For a tapped head the probabilities of the instruction queries (normalised over the whole causal
//! row, in f32) are pooled over each frame's keys: `A[k][j] = mean over frame k's keys of p(query j
//! → key)`. On the CPU the attention kernel does that as it goes (`crate::attention`) and the plan
//! joins its pieces ([`TapPlan::take_pieces`]); elsewhere one small matmul against a pooling matrix
//! does it ([`TapPlan::reduce_layer`]). Layers without tapped heads, and passes without taps, do no
//! extra work at all.

use std::cell::Cell;
use std::ops::Range;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use serde::Serialize;

use crate::attention::TapPieces;
use crate::error::{ModelError, Result};

/// The tapped matrices of one forward pass.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TappedAttention {
    /// (layer, head) in the order requested.
    pub heads: Vec<(usize, usize)>,
    /// T: frames (0 = oldest, T−1 = current).
    pub frames: usize,
    /// N: instruction tokens.
    pub tokens: usize,
    /// `[head][frame][token]`, row-major.
    pub values: Vec<f32>,
}

impl TappedAttention {
    pub fn empty(frames: usize, tokens: usize) -> Self {
        Self {
            heads: Vec::new(),
            frames,
            tokens,
            values: Vec::new(),
        }
    }

    /// The `[frame][token]` matrix of the i-th requested head.
    pub fn head(&self, i: usize) -> &[f32] {
        let n = self.frames * self.tokens;
        &self.values[i * n..(i + 1) * n]
    }
}

/// What to tap during one prefill, prepared once before the pass. [`crate::Navila::step`] builds
/// one from its `StepOptions`; it is public so the cost of a tap can be measured on its own.
pub struct TapPlan {
    heads: Vec<(usize, usize)>,
    /// Per layer: (head, position in `heads`).
    per_layer: Vec<Vec<(usize, usize)>>,
    query: Range<usize>,
    frame_spans: Vec<Range<usize>>,
    /// `[keys, frames]`: 1/len(span) at each frame's key positions, zero elsewhere.
    pool: Tensor,
    frames: usize,
    /// Time spent building the plan, reducing and collecting: the taps' whole cost inside a step.
    /// On a GPU it counts the launches, not the kernels, which run asynchronously.
    spent: Cell<Duration>,
}

impl TapPlan {
    /// Validates the request against the model's shape; `keys` is the prefill length.
    pub fn new(
        heads: &[(usize, usize)],
        (layers, heads_per_layer): (usize, usize),
        query: Range<usize>,
        frame_spans: &[Range<usize>],
        keys: usize,
        device: &Device,
    ) -> Result<Self> {
        let started = Instant::now();
        let mut per_layer = vec![Vec::new(); layers];
        for (order, &(layer, head)) in heads.iter().enumerate() {
            if layer >= layers || head >= heads_per_layer {
                return Err(ModelError::InvalidRequest(format!(
                    "tap ({layer}, {head}) is outside the model's {layers} layers × {heads_per_layer} heads"
                )));
            }
            per_layer[layer].push((head, order));
        }
        if query.is_empty() || query.end > keys {
            return Err(ModelError::InvalidRequest(format!(
                "query span {query:?} is empty or outside the {keys}-token sequence"
            )));
        }
        let frames = frame_spans.len();
        let mut pool = vec![0f32; keys * frames];
        for (k, span) in frame_spans.iter().enumerate() {
            if span.is_empty() || span.end > keys {
                return Err(ModelError::InvalidRequest(format!(
                    "frame span {span:?} is empty or outside the {keys}-token sequence"
                )));
            }
            let w = 1.0 / span.len() as f32;
            for key in span.clone() {
                pool[key * frames + k] = w;
            }
        }
        Ok(Self {
            heads: heads.to_vec(),
            per_layer,
            query,
            frame_spans: frame_spans.to_vec(),
            pool: Tensor::from_vec(pool, (keys, frames), device)?,
            frames,
            spent: Cell::new(started.elapsed()),
        })
    }

    /// Wall time spent in this plan so far (build, every layer's reduction, collection).
    pub fn time_spent(&self) -> Duration {
        self.spent.get()
    }

    fn timed<T>(&self, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let started = Instant::now();
        let out = f();
        self.spent.set(self.spent.get() + started.elapsed());
        out
    }

    /// The query span (instruction tokens) in the expanded sequence.
    pub fn query(&self) -> &Range<usize> {
        &self.query
    }

    /// This layer's tapped heads as (head, position in the request).
    pub(crate) fn heads_in(&self, layer: usize) -> &[(usize, usize)] {
        self.per_layer.get(layer).map_or(&[], Vec::as_slice)
    }

    /// Each frame's key positions.
    pub(crate) fn frame_spans(&self) -> &[Range<usize>] {
        &self.frame_spans
    }

    /// Joins the pieces the fused CPU attention pooled (slot, absolute query positions, `[frames,
    /// covered]`) into one `[frames, covered]` matrix per slot, as [`Self::reduce_layer`] returns
    /// them, and books the pooling time.
    pub(crate) fn take_pieces(
        &self,
        mut pieces: TapPieces,
        spent: Duration,
    ) -> Result<Vec<(usize, Tensor)>> {
        self.spent.set(self.spent.get() + spent);
        self.timed(|| {
            pieces.sort_by_key(|(slot, covered, _)| (*slot, covered.start));
            let device = self.pool.device();
            pieces
                .chunk_by(|a, b| a.0 == b.0)
                .map(|parts| {
                    let slot = parts[0].0;
                    let (lo, hi) = (parts[0].1.start, parts[parts.len() - 1].1.end);
                    let n = hi - lo;
                    let mut matrix = vec![0f32; self.frames * n];
                    for (_, covered, values) in parts {
                        let w = covered.len();
                        for f in 0..self.frames {
                            matrix[f * n + covered.start - lo..][..w]
                                .copy_from_slice(&values[f * w..][..w]);
                        }
                    }
                    Ok((slot, Tensor::from_vec(matrix, (self.frames, n), device)?))
                })
                .collect()
        })
    }

    /// `probs`: `[1, heads, n, keys]` f32 softmax probabilities of `layer` for the query span's rows
    /// `rows` (relative to the span, so `0..N` is all of it), over the keys they can see (frames lie
    /// before the instruction, so every frame key is among them). Returns (request order,
    /// `[frames, n]`) for this layer's tapped heads; the caller joins a head's pieces along tokens.
    pub fn reduce_layer(
        &self,
        layer: usize,
        probs: &Tensor,
        rows: Range<usize>,
    ) -> Result<Vec<(usize, Tensor)>> {
        let Some(wanted) = self.per_layer.get(layer).filter(|w| !w.is_empty()) else {
            return Ok(Vec::new());
        };
        self.timed(|| self.reduce(wanted, probs, rows))
    }

    fn reduce(
        &self,
        wanted: &[(usize, usize)],
        probs: &Tensor,
        rows: Range<usize>,
    ) -> Result<Vec<(usize, Tensor)>> {
        let (_, _, n, keys) = probs.dims4()?;
        if n != rows.len() || rows.end > self.query.len() || keys > self.pool.dim(0)? {
            return Err(ModelError::InvalidRequest(format!(
                "tap rows {rows:?} ({n}×{keys}) do not fit the planned span {:?}",
                self.query
            )));
        }
        let pool = self.pool.narrow(0, 0, keys)?;
        wanted
            .iter()
            .map(|&(head, order)| {
                let rows = probs
                    .narrow(1, head, 1)?
                    .squeeze(0)?
                    .squeeze(0)?
                    .contiguous()?;
                // [n, keys] · [keys, T] → [n, T] → [T, n]
                let matrix = rows.matmul(&pool)?.t()?.contiguous()?;
                Ok((order, matrix))
            })
            .collect()
    }

    /// Gathers the per-head matrices (already in request order) into host memory, once per pass.
    pub fn collect(&self, matrices: Vec<Tensor>) -> Result<TappedAttention> {
        self.timed(|| self.gather(matrices))
    }

    fn gather(&self, matrices: Vec<Tensor>) -> Result<TappedAttention> {
        let n = self.query.len();
        let values = if matrices.is_empty() {
            Vec::new()
        } else {
            Tensor::stack(&matrices, 0)?
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1()?
        };
        Ok(TappedAttention {
            heads: self.heads.clone(),
            frames: self.frames,
            tokens: n,
            values,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One layer, two heads, 5 keys; frames at keys [0,2) and [3,5); query = position 4.
    #[test]
    fn pooled_matrix_is_the_mean_over_each_frames_keys() {
        let dev = Device::Cpu;
        let plan = TapPlan::new(&[(0, 1)], (1, 2), 4..5, &[0..2, 3..5], 5, &dev).unwrap();
        let mut p = vec![0f32; 2 * 5];
        // head 1, query row 4: probabilities 0.1 0.5 0.2 0.05 0.15
        p[5..10].copy_from_slice(&[0.1, 0.5, 0.2, 0.05, 0.15]);
        let probs = Tensor::from_vec(p, (1, 2, 1, 5), &dev).unwrap();
        let out = plan.reduce_layer(0, &probs, 0..1).unwrap();
        let tapped = plan
            .collect(out.into_iter().map(|(_, t)| t).collect())
            .unwrap();
        assert_eq!((tapped.frames, tapped.tokens), (2, 1));
        // frame 0: (0.1 + 0.5)/2 = 0.3; frame 1: (0.05 + 0.15)/2 = 0.1; key 2 belongs to no frame.
        assert!((tapped.values[0] - 0.3).abs() < 1e-7);
        assert!((tapped.values[1] - 0.1).abs() < 1e-7);
    }

    #[test]
    fn out_of_range_taps_are_refused() {
        let dev = Device::Cpu;
        let frame = vec![std::ops::Range { start: 0, end: 1 }];
        assert!(TapPlan::new(&[(2, 0)], (2, 4), 0..1, &frame, 3, &dev).is_err());
        assert!(TapPlan::new(&[(0, 4)], (2, 4), 0..1, &frame, 3, &dev).is_err());
        assert!(TapPlan::new(&[(0, 0)], (2, 4), 0..4, &frame, 3, &dev).is_err());
    }
}
