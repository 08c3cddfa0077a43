//! Scaled dot-product attention on the CPU in one pass per (batch, head, block of query rows): the
//! block's scores against the keys it can see, their softmax, the tapped heads' pooling and the
//! product with V, all in one score buffer per thread that stays in cache.
//!
//! The eager form (scores for every head and row, then softmax, then the product, as HF's eager
//! attention does) allocates `heads × rows × keys` floats twice a layer (68 MB for a 1,718-token
//! prefill), and each fresh buffer costs page faults and a trip through memory; the inputs also had to
//! be copied heads-first and the output copied back. Here Q, K and V are read where the projections
//! wrote them (`[batch, tokens, heads, head_dim]` with any row stride, so views into a fused QKV
//! product need no copy), and the output lands in the `[batch, tokens, heads · head_dim]` layout the
//! output projection reads. The arithmetic is the eager form's: f32 scores, a max-subtracted
//! softmax over the whole row, then P·V, so the probabilities a tap pools are exactly the ones that
//! make the layer's output. Other devices and dtypes keep the eager candle path (see the callers).

use std::cell::RefCell;
use std::ops::Range;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use gemm::{Parallelism, gemm};
use rayon::prelude::*;

/// Query rows per task: at most 256, and fewer where the `rows × keys` f32 score block would pass
/// 1 MiB (half of a core's L2 here).
fn block_rows(keys: usize) -> usize {
    (SCORE_BUDGET / keys.max(1)).clamp(16, 256) / 16 * 16
}

const SCORE_BUDGET: usize = (1 << 20) / std::mem::size_of::<f32>();

/// Heads whose instruction-to-frame attention is pooled during the pass.
pub(crate) struct TapRequest<'a> {
    /// (query head, slot the matrix is returned under).
    pub heads: &'a [(usize, usize)],
    /// Absolute positions of the instruction queries.
    pub query: Range<usize>,
    /// Absolute key positions of each frame.
    pub frames: &'a [Range<usize>],
}

/// For each tapped head of the pass: its slot, the absolute query positions covered, and the
/// `[frames, covered]` matrix of frame-mean probabilities.
pub(crate) type TapPieces = Vec<(usize, Range<usize>, Vec<f32>)>;

pub(crate) struct CpuAttention<'a> {
    scale: f32,
    /// Absolute position of the first query row when causal (row `i` sees keys `0..=from + i`).
    causal_from: Option<usize>,
    taps: Option<TapRequest<'a>>,
    /// Query rows before this one are attended by the tapped heads only (the caller uses the other
    /// heads' output from here on; theirs above stays zero).
    untapped_from: usize,
    tapped: Mutex<(TapPieces, Duration)>,
}

impl<'a> CpuAttention<'a> {
    pub fn new(scale: f32, causal_from: Option<usize>, taps: Option<TapRequest<'a>>) -> Self {
        Self {
            scale,
            causal_from,
            taps,
            untapped_from: 0,
            tapped: Mutex::new((Vec::new(), Duration::ZERO)),
        }
    }

    /// Attend the rows before `row` with the tapped heads only: a tapped last layer needs the
    /// instruction's rows of its tapped heads but the output of the last rows alone.
    pub fn untapped_from(mut self, row: usize) -> Self {
        self.untapped_from = row;
        self
    }

    /// `q`: `[B, T, Hq, D]`, `k`, `v`: `[B, S, Hkv, D]` (last dimension contiguous, any other
    /// strides); returns `[B, T, Hq·D]`, the tapped pieces and the time spent pooling them (summed
    /// over threads).
    pub fn run(
        self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
    ) -> candle_core::Result<(Tensor, TapPieces, Duration)> {
        let out = q.apply_op3_no_bwd(k, v, &self)?;
        let (pieces, spent) = self.tapped.into_inner().unwrap_or_else(|e| e.into_inner());
        Ok((out, pieces, spent))
    }
}

/// Element offsets of a `[B, T, H, D]` view with a unit last stride.
#[derive(Clone, Copy)]
struct View<'s> {
    data: &'s [f32],
    batch: usize,
    row: usize,
    head: usize,
}

impl<'s> View<'s> {
    fn new(
        storage: &'s CpuStorage,
        layout: &Layout,
        name: &str,
    ) -> candle_core::Result<(Self, [usize; 4])> {
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("attention: {name} must be f32");
        };
        let dims: [usize; 4] = layout
            .dims()
            .try_into()
            .map_err(|_| candle_core::Error::Msg(format!("attention: {name} must be 4-D")))?;
        let s = layout.stride();
        if s[3] != 1 && dims[3] > 1 {
            candle_core::bail!("attention: {name}'s last dimension must be contiguous");
        }
        let start = layout.start_offset();
        Ok((
            Self {
                data: &data[start..],
                batch: s[0],
                row: s[1],
                head: s[2],
            },
            dims,
        ))
    }

    fn at(&self, b: usize, t: usize, h: usize) -> *const f32 {
        self.data[b * self.batch + t * self.row + h * self.head..].as_ptr()
    }
}

/// The output pointer shared by the tasks, each of which writes its own (batch, rows, head) block.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: tasks write disjoint blocks of one buffer that outlives the parallel loop.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// A method, so closures capture the whole `Send` wrapper rather than its raw field.
    fn add(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

thread_local! {
    static SCORES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

impl CustomOp3 for CpuAttention<'_> {
    fn name(&self) -> &'static str {
        "navheads-cpu-attention"
    }

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        ks: &CpuStorage,
        kl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (q, [b, t, hq, d]) = View::new(qs, ql, "q")?;
        let (k, [kb, s, hkv, kd]) = View::new(ks, kl, "k")?;
        let (v, vdims) = View::new(vs, vl, "v")?;
        if kb != b || kd != d || vdims != [kb, s, hkv, kd] || hkv == 0 || hq % hkv != 0 {
            candle_core::bail!(
                "attention: q {:?}, k {:?}, v {:?} do not fit together",
                ql.dims(),
                kl.dims(),
                vl.dims()
            );
        }
        if let Some(from) = self.causal_from
            && from + t != s
        {
            candle_core::bail!(
                "attention: {t} causal queries from position {from} need {} keys, got {s}",
                from + t
            );
        }
        let n_rep = hq / hkv;
        let len = b * t * hq * d;
        if s == 0 {
            // No keys: nothing to attend (only a bidirectional call can get here).
            return Ok((CpuStorage::F32(vec![0.0; len]), Shape::from((b, t, hq * d))));
        }
        // Every value is written by its task unless rows are skipped, so the buffer is zeroed
        // only then.
        let zeroed = self.untapped_from > 0;
        let mut out = if zeroed {
            vec![0f32; len]
        } else {
            Vec::with_capacity(len)
        };
        let out_ptr = OutPtr(out.as_mut_ptr());
        let block = block_rows(s);
        let tapped_head = |h: usize| {
            self.taps
                .as_ref()
                .is_some_and(|taps| taps.heads.iter().any(|&(head, _)| head == h))
        };
        let tasks: Vec<(usize, usize, Range<usize>)> = (0..b)
            .flat_map(|bi| {
                (0..hq).flat_map(move |h| {
                    let start = if tapped_head(h) {
                        0
                    } else {
                        self.untapped_from.min(t)
                    };
                    (start..t)
                        .step_by(block)
                        .map(move |r| (bi, h, r..(r + block).min(t)))
                })
            })
            .collect();
        let pieces: Vec<(usize, Range<usize>, Vec<f32>, Duration)> = tasks
            .into_par_iter()
            .flat_map_iter(|(bi, h, rows)| {
                let g = h / n_rep;
                SCORES.with_borrow_mut(|scores| {
                    // Keys this block sees: all, or up to its last query's position.
                    let keys = match self.causal_from {
                        Some(from) => from + rows.end,
                        None => s,
                    };
                    let (m, width) = (rows.len(), keys);
                    scores.resize(m * width, 0.0);
                    // SAFETY: every pointer addresses a `[rows, D]` / `[keys, D]` / `[m, keys]`
                    // matrix inside its buffer, with the strides given (checked shapes above).
                    unsafe {
                        gemm(
                            m,
                            width,
                            d,
                            scores.as_mut_ptr(),
                            1,
                            width as isize,
                            false,
                            q.at(bi, rows.start, h),
                            1,
                            q.row as isize,
                            k.at(bi, 0, g),
                            k.row as isize,
                            1,
                            0.0,
                            self.scale,
                            false,
                            false,
                            false,
                            Parallelism::None,
                        );
                    }
                    // Exponentials only; each row's 1/Σ is applied to its 64 outputs after P·V
                    // (and to the few tapped rows) instead of to its `keys` probabilities.
                    let inv_sums: Vec<f32> = scores
                        .chunks_exact_mut(width)
                        .enumerate()
                        .map(|(i, row)| {
                            let visible = match self.causal_from {
                                Some(from) => from + rows.start + i + 1,
                                None => width,
                            };
                            row[visible..].fill(0.0);
                            1.0 / crate::fast::exp_shifted_in_place(&mut row[..visible])
                        })
                        .collect();
                    let tapped = self.pool(h, rows.clone(), scores, &inv_sums, width);
                    let out_block = out_ptr.add((bi * t + rows.start) * hq * d + h * d);
                    // SAFETY: as above; this task alone writes rows `rows` of head `h` in batch `bi`.
                    unsafe {
                        gemm(
                            m,
                            d,
                            width,
                            out_block,
                            1,
                            (hq * d) as isize,
                            false,
                            scores.as_ptr(),
                            1,
                            width as isize,
                            v.at(bi, 0, g),
                            1,
                            v.row as isize,
                            0.0,
                            1.0,
                            false,
                            false,
                            false,
                            Parallelism::None,
                        );
                    }
                    for (i, inv) in inv_sums.iter().enumerate() {
                        // SAFETY: row i of this task's output block, `d` values, written above.
                        let out =
                            unsafe { std::slice::from_raw_parts_mut(out_block.add(i * hq * d), d) };
                        out.iter_mut().for_each(|o| *o *= inv);
                    }
                    tapped
                })
            })
            .collect();
        if !pieces.is_empty() {
            let mut tapped = self.tapped.lock().unwrap_or_else(|e| e.into_inner());
            for (slot, covered, values, spent) in pieces {
                tapped.1 += spent;
                tapped.0.push((slot, covered, values));
            }
        }
        if !zeroed {
            // SAFETY: the tasks covered every (batch, head, row) and each wrote its `d` values.
            unsafe { out.set_len(len) };
        }
        Ok((CpuStorage::F32(out), Shape::from((b, t, hq * d))))
    }
}

impl CpuAttention<'_> {
    /// The tapped pieces of head `h` in the block `rows` (`[m, width]` exponentials, each row's
    /// probabilities once times its `inv_sums` entry): for each slot, the query positions the block
    /// covers and their `[frames, covered]` frame means.
    fn pool(
        &self,
        h: usize,
        rows: Range<usize>,
        exps: &[f32],
        inv_sums: &[f32],
        width: usize,
    ) -> Vec<(usize, Range<usize>, Vec<f32>, Duration)> {
        let Some(taps) = &self.taps else {
            return Vec::new();
        };
        let from = self.causal_from.unwrap_or(0);
        let lo = taps.query.start.max(from + rows.start);
        let hi = taps.query.end.min(from + rows.end);
        if lo >= hi {
            return Vec::new();
        }
        taps.heads
            .iter()
            .filter(|(head, _)| *head == h)
            .map(|&(_, slot)| {
                let started = Instant::now();
                let n = hi - lo;
                let mut values = vec![0f32; taps.frames.len() * n];
                for (j, pos) in (lo..hi).enumerate() {
                    let i = pos - from - rows.start;
                    let row = &exps[i * width..][..width];
                    for (f, span) in taps.frames.iter().enumerate() {
                        // Frames precede the instruction, so their keys are all visible; a span
                        // past the row would only be zeros.
                        let keys = span.start.min(width)..span.end.min(width);
                        let sum: f32 = row[keys].iter().sum();
                        values[f * n + j] = sum * inv_sums[i] / span.len() as f32;
                    }
                }
                (slot, lo..hi, values, started.elapsed())
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};

    /// Softmax(q·kᵀ·scale)·v row by row in f64, with the causal rule and GQA spelled out.
    fn naive(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        scale: f64,
        causal_from: Option<usize>,
    ) -> (Vec<f32>, Vec<Vec<Vec<f64>>>) {
        let (b, t, hq, d) = q.dims4().unwrap();
        let (_, s, hkv, _) = k.dims4().unwrap();
        let get = |x: &Tensor| -> Vec<Vec<Vec<Vec<f32>>>> {
            (0..x.dim(0).unwrap())
                .map(|i| x.i(i).unwrap().to_vec3().unwrap())
                .collect()
        };
        let (q, k, v) = (get(q), get(k), get(v));
        let mut out = vec![0f32; b * t * hq * d];
        // probs[b·hq + h][row][key]
        let mut probs = vec![vec![vec![0f64; s]; t]; b * hq];
        for bi in 0..b {
            for h in 0..hq {
                let g = h / (hq / hkv);
                for i in 0..t {
                    let visible = causal_from.map_or(s, |from| from + i + 1);
                    let scores: Vec<f64> = (0..visible)
                        .map(|j| {
                            (0..d)
                                .map(|c| f64::from(q[bi][i][h][c]) * f64::from(k[bi][j][g][c]))
                                .sum::<f64>()
                                * scale
                        })
                        .collect();
                    let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = scores.iter().map(|x| (x - max).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for (j, e) in e.iter().enumerate() {
                        probs[bi * hq + h][i][j] = e / z;
                    }
                    for c in 0..d {
                        let o: f64 = (0..visible)
                            .map(|j| probs[bi * hq + h][i][j] * f64::from(v[bi][j][g][c]))
                            .sum();
                        out[((bi * t + i) * hq + h) * d + c] = o as f32;
                    }
                }
            }
        }
        (out, probs)
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn bidirectional_attention_matches_the_definition_over_several_blocks() {
        let dev = Device::Cpu;
        // 2 frames of 600 tokens (two row blocks, the second partial), 3 heads of 16.
        assert!(block_rows(600) < 600);
        let x = || Tensor::randn(0f32, 1.0, (2, 600, 3, 16), &dev).unwrap();
        let (q, k, v) = (x(), x(), x());
        let scale = 0.25;
        let (out, pieces, _) = CpuAttention::new(scale as f32, None, None)
            .run(&q, &k, &v)
            .unwrap();
        assert!(pieces.is_empty());
        assert_eq!(out.dims(), &[2, 600, 48]);
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let (want, _) = naive(&q, &k, &v, scale, None);
        assert!(max_diff(&got, &want) < 2e-6, "{}", max_diff(&got, &want));
    }

    #[test]
    fn causal_gqa_attention_on_strided_views_with_taps_matches_the_definition() {
        let dev = Device::Cpu;
        // A cache of 40 earlier positions plus 1,200 new queries; 4 query heads over 2 kv heads.
        // The queries are a view into a wider fused buffer (row stride 96, not 64).
        let (from, t, s) = (40, 1200, 1240);
        let fused = Tensor::randn(0f32, 1.0, (1, t, 6, 16), &dev).unwrap();
        let q = fused.narrow(2, 1, 4).unwrap();
        assert!(!q.is_contiguous());
        let k = Tensor::randn(0f32, 1.0, (1, s, 2, 16), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (1, s, 2, 16), &dev).unwrap();
        let frames = [3..13, 20..35];
        let heads = [(3, 1), (0, 0)];
        // The instruction spans positions 1,000..1,100: rows 960..1,060, across two blocks.
        let block = block_rows(s);
        let cut = from + (960 / block + 1) * block;
        assert!((1000..1100).contains(&cut));
        let request = TapRequest {
            heads: &heads,
            query: 1000..1100,
            frames: &frames,
        };
        let scale = 0.25;
        let (out, mut pieces, _) = CpuAttention::new(scale as f32, Some(from), Some(request))
            .run(&q, &k, &v)
            .unwrap();
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let (want, probs) = naive(&q.contiguous().unwrap(), &k, &v, scale, Some(from));
        assert!(max_diff(&got, &want) < 2e-6, "{}", max_diff(&got, &want));
        // Untapped heads from row 700 only: the same output there, zeros above; tapped heads whole.
        let request = TapRequest {
            heads: &heads,
            query: 1000..1100,
            frames: &frames,
        };
        let (part, _, _) = CpuAttention::new(scale as f32, Some(from), Some(request))
            .untapped_from(700)
            .run(&q, &k, &v)
            .unwrap();
        let part: Vec<f32> = part.flatten_all().unwrap().to_vec1().unwrap();
        for (i, (p, g)) in part.iter().zip(&got).enumerate() {
            let (row, head) = (i / 64, i % 64 / 16);
            if head == 0 || head == 3 || row >= 700 {
                // Other block edges, so gemm may round differently.
                assert!((p - g).abs() < 1e-6, "row {row} head {head}");
            } else {
                assert_eq!(*p, 0.0, "row {row} head {head}");
            }
        }
        pieces.sort_by_key(|(slot, covered, _)| (*slot, covered.start));
        // Two pieces per tapped head, split where the blocks meet.
        let covered: Vec<(usize, Range<usize>)> =
            pieces.iter().map(|(s, c, _)| (*s, c.clone())).collect();
        assert_eq!(
            covered,
            vec![
                (0, 1000..cut),
                (0, cut..1100),
                (1, 1000..cut),
                (1, cut..1100)
            ]
        );
        for (slot, covered, values) in &pieces {
            let head = heads.iter().find(|(_, s)| s == slot).unwrap().0;
            let n = covered.len();
            for (j, pos) in covered.clone().enumerate() {
                for (f, span) in frames.iter().enumerate() {
                    let row = &probs[head][pos - from];
                    let mean = span.clone().map(|key| row[key]).sum::<f64>() / span.len() as f64;
                    let got = f64::from(values[f * n + j]);
                    assert!((got - mean).abs() < 1e-6, "head {head} pos {pos} frame {f}");
                }
            }
        }
    }

    #[test]
    fn mismatched_shapes_are_errors_not_panics() {
        let dev = Device::Cpu;
        let q = Tensor::zeros((1, 4, 2, 8), candle_core::DType::F32, &dev).unwrap();
        let k = Tensor::zeros((1, 4, 3, 8), candle_core::DType::F32, &dev).unwrap();
        assert!(CpuAttention::new(1.0, None, None).run(&q, &k, &k).is_err());
        let k = Tensor::zeros((1, 5, 2, 8), candle_core::DType::F32, &dev).unwrap();
        // Causal from 0 with 4 queries needs exactly 4 keys.
        assert!(
            CpuAttention::new(1.0, Some(0), None)
                .run(&q, &k, &k)
                .is_err()
        );
        // No keys at all: zeros, not a panic.
        let none = Tensor::zeros((1, 0, 2, 8), candle_core::DType::F32, &dev).unwrap();
        let out = CpuAttention::new(1.0, None, None)
            .run(&q, &none, &none)
            .unwrap();
        assert_eq!(out.0.dims(), &[1, 4, 16]);
        let k16 = k.to_dtype(candle_core::DType::F16).unwrap();
        assert!(
            CpuAttention::new(1.0, None, None)
                .run(&q, &k16, &k16)
                .is_err()
        );
    }
}
