//! Element-wise hot spots of the CPU forward pass, vectorised: the softmax of every attention row and
//! SigLIP's tanh GELU.
//!
//! candle's CPU kernels call libm's scalar `expf` / `tanhf` once per element; on the `small` step
//! those two were about a fifth of the CPU time (`perf record` over `navheads-bench step`), for about
//! 270 M exponentials and 70 M tanh per step. Here both go through one branch-free exponential
//! (Cody–Waite range reduction, a degree-6 polynomial, relative error below 3e-7 over the range the
//! softmax and GELU use) that the compiler turns into SIMD, with rows spread over threads. Other
//! dtypes and devices use candle's own kernels.
//!
//! The crate is built for baseline x86-64 (SSE2, 4 lanes) so one binary runs anywhere; the loops are
//! therefore compiled a second and third time with AVX-512 and AVX2+FMA enabled and chosen at run
//! time (`simd` below), as gemm does for its kernels.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

/// `a·b + c`, fused where the copy being compiled has FMA (a single rounding, and half the
/// instructions); the baseline copy would call libm's `fmaf` instead, so it multiplies and adds.
#[inline(always)]
pub(crate) fn mul_add<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// e^x for x ≤ 88 (larger overflows to +∞ as expf does); below −87.3, 0.
#[inline(always)]
fn exp<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in a part with few mantissa bits and the rest (Cody–Waite), so n·LN2_HI is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.3, 88.0);
    // Round to nearest by adding 1.5·2²³: the integer then sits in the low mantissa bits of `t`,
    // read back with integer operations (a float-to-int cast would not vectorise: Rust's saturates).
    const SHIFT: f32 = 12_582_912.0;
    let t = mul_add::<FMA>(x, LOG2E, SHIFT);
    let n = t - SHIFT;
    let r = mul_add::<FMA>(-n, LN2_LO, mul_add::<FMA>(-n, LN2_HI, x));
    // Taylor coefficients to r⁶/6!: |r| ≤ ln2/2, so the truncation error is below 1.5e-7 relative.
    let mut p = 1.0 / 720.0;
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = mul_add::<FMA>(p, r, c);
    }
    // 2^n through the exponent bits; n ∈ [−126, 127] after the clamp.
    let n_int = t.to_bits().wrapping_sub(SHIFT.to_bits()) as i32;
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    let y = p * scale;
    if x <= -87.3 { 0.0 } else { y }
}

/// Sixteen independent lanes (one AVX-512 register), so the loops vectorise without reassociating
/// a float reduction.
const LANES: usize = 16;

#[inline(always)]
fn row_max(row: &[f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            m[i] = if c[i] > m[i] { c[i] } else { m[i] };
        }
    }
    tail.iter()
        .chain(&m)
        .copied()
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Σ x over lanes (a vectorisable order), for callers' own `#[inline(always)]` loops.
#[inline(always)]
pub(crate) fn lane_sum(row: &[f32]) -> f32 {
    row_sum(row)
}

/// Σ (x − mean)² over lanes.
#[inline(always)]
pub(crate) fn lane_sum_squares_about(row: &[f32], mean: f32) -> f32 {
    let mut s = [0f32; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            let d = c[i] - mean;
            s[i] += d * d;
        }
    }
    s.iter().sum::<f32>() + tail.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>()
}

#[inline(always)]
fn row_sum(row: &[f32]) -> f32 {
    let mut s = [0f32; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            s[i] += c[i];
        }
    }
    s.iter().sum::<f32>() + tail.iter().sum::<f32>()
}

/// In place: each row of `width` values becomes its softmax.
fn softmax_rows(data: &mut [f32], width: usize) {
    let rows_per_task = (16_384 / width.max(1)).max(1);
    data.par_chunks_mut(width * rows_per_task).for_each(|rows| {
        rows.chunks_mut(width).for_each(softmax_in_place);
    });
}

/// In place: `row` becomes its softmax. A fully masked row (max = −∞) comes out NaN, as from
/// candle's kernel.
pub(crate) fn softmax_in_place(row: &mut [f32]) {
    simd::softmax(row)
}

/// In place: each value x of `row` becomes e^(x − max(row)); returns their sum. The softmax is
/// this divided by the sum, which a caller can apply later to fewer values.
pub(crate) fn exp_shifted_in_place(row: &mut [f32]) -> f32 {
    simd::exp_shifted(row)
}

#[inline(always)]
fn exp_shifted_portable<const FMA: bool>(row: &mut [f32]) -> f32 {
    let max = row_max(row);
    let mut s = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            c[i] = exp::<FMA>(c[i] - max);
            s[i] += c[i];
        }
    }
    let mut sum = 0.0;
    for v in chunks.into_remainder() {
        *v = exp::<FMA>(*v - max);
        sum += *v;
    }
    s.iter().sum::<f32>() + sum
}

#[inline(always)]
fn softmax_portable<const FMA: bool>(row: &mut [f32]) {
    let max = row_max(row);
    for v in row.iter_mut() {
        *v = exp::<FMA>(*v - max);
    }
    let inv = 1.0 / row_sum(row);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`, with tanh(u) = 1 − 2/(e^{2u} + 1).
pub(crate) fn gelu_tanh_in_place(data: &mut [f32]) {
    data.par_chunks_mut(16_384).for_each(simd::gelu_tanh);
}

/// In place: `gate[i] = silu(gate[i]) · up[i]`, LLaMA's SwiGLU.
pub(crate) fn silu_mul_in_place(gate: &mut [f32], up: &[f32]) {
    gate.par_chunks_mut(16_384)
        .zip(up.par_chunks(16_384))
        .for_each(|(g, u)| simd::silu_mul(g, u));
}

#[inline(always)]
fn silu_mul_portable<const FMA: bool>(gate: &mut [f32], up: &[f32]) {
    for (g, u) in gate.iter_mut().zip(up) {
        // x·σ(x) = x / (1 + e^−x); e^−x saturates at e^88 for very negative x, giving −0.
        *g = *g / (1.0 + exp::<FMA>(-*g)) * u;
    }
}

#[inline(always)]
fn gelu_tanh_portable<const FMA: bool>(chunk: &mut [f32]) {
    for v in chunk.iter_mut() {
        *v = gelu_tanh_one::<FMA>(*v);
    }
}

#[inline(always)]
fn gelu_tanh_one<const FMA: bool>(x: f32) -> f32 {
    const C: f32 = 0.797_884_6; // √(2/π)
    let u = (C * (x + 0.044_715 * x * x * x)).clamp(-10.0, 10.0);
    let tanh = 1.0 - 2.0 / (exp::<FMA>(2.0 * u) + 1.0);
    0.5 * x * (1.0 + tanh)
}

/// In place on rows of `bias.len()` values: `v = gelu_tanh(v + bias[j])`, the bias of the product
/// the GELU follows added in the same pass.
pub(crate) fn add_gelu_tanh_in_place(data: &mut [f32], bias: &[f32]) {
    let n = bias.len().max(1);
    data.par_chunks_mut(n * (16_384 / n).max(1))
        .for_each(|rows| {
            rows.chunks_mut(n)
                .for_each(|row| simd::add_gelu_tanh(row, bias))
        });
}

#[inline(always)]
fn add_gelu_tanh_portable<const FMA: bool>(row: &mut [f32], bias: &[f32]) {
    for (v, b) in row.iter_mut().zip(bias) {
        *v = gelu_tanh_one::<FMA>(*v + b);
    }
}

/// Defines `fn $name(args)` that runs `$portable(args)` compiled for the widest vector unit the CPU
/// has: AVX-512F, else AVX2 with FMA (`$portable::<true>` in both), else the baseline
/// (`$portable::<false>`). `$portable` must be `#[inline(always)]` (as must what it calls) so each
/// copy is compiled with those features, and generic over `const FMA: bool` for [`mul_add`].
macro_rules! simd_dispatch {
    ($vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? => $($portable:ident)::+) => {
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn avx512($($arg: $ty),*) $(-> $ret)? {
                    $($portable)::+::<true>($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    $($portable)::+::<true>($($arg),*)
                }
                // The detection macro caches its answer: one atomic load per call.
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F, checked just above.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has AVX2 and FMA, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $($portable)::+::<false>($($arg),*)
        }
    };
}
pub(crate) use simd_dispatch;

mod simd {
    super::simd_dispatch!(pub(super) fn softmax(row: &mut [f32]) => super::softmax_portable);
    super::simd_dispatch!(pub(super) fn gelu_tanh(chunk: &mut [f32]) => super::gelu_tanh_portable);
    super::simd_dispatch!(pub(super) fn add_gelu_tanh(row: &mut [f32], bias: &[f32]) => super::add_gelu_tanh_portable);
    super::simd_dispatch!(pub(super) fn silu_mul(gate: &mut [f32], up: &[f32]) => super::silu_mul_portable);
    super::simd_dispatch!(pub(super) fn exp_shifted(row: &mut [f32]) -> f32 => super::exp_shifted_portable);
}

/// A contiguous f32 CPU tensor's values, copied for an op to work on in place.
fn owned_f32(storage: &CpuStorage, layout: &Layout) -> Option<Vec<f32>> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Some(data[start..end].to_vec()),
        _ => None,
    }
}

/// An op that rewrites a copy of a contiguous f32 tensor in place: `apply(values, last_dim)`.
struct InPlace {
    name: &'static str,
    apply: fn(&mut [f32], usize),
}

impl CustomOp1 for InPlace {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let mut data = owned_f32(storage, layout).ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: contiguous f32 expected", self.name))
        })?;
        (self.apply)(&mut data, *layout.dims().last().unwrap_or(&1));
        Ok((CpuStorage::F32(data), layout.shape().clone()))
    }
}

const SOFTMAX: InPlace = InPlace {
    name: "navheads-softmax-last-dim",
    apply: softmax_rows,
};

const GELU_TANH: InPlace = InPlace {
    name: "navheads-gelu-tanh",
    apply: |data, _| gelu_tanh_in_place(data),
};

fn vectorised(x: &Tensor) -> bool {
    x.dtype() == DType::F32 && x.device().is_cpu()
}

/// Softmax over the last dimension.
pub(crate) fn softmax_last_dim(x: &Tensor) -> candle_core::Result<Tensor> {
    if vectorised(x) {
        x.contiguous()?.apply_op1_no_bwd(&SOFTMAX)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// GELU, tanh approximation (`gelu_pytorch_tanh`).
pub(crate) fn gelu_tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    if vectorised(x) {
        x.contiguous()?.apply_op1_no_bwd(&GELU_TANH)
    } else {
        x.gelu()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_is_within_3e7_relative_of_libm_over_the_range_used() {
        let mut worst = 0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let want = f64::from(x).exp();
            for got in [exp::<true>(x), exp::<false>(x)] {
                if want > 1e-37 {
                    worst = worst.max((f64::from(got) - want).abs() / want);
                }
            }
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp::<true>(-100.0), 0.0);
        assert_eq!(exp::<false>(f32::NEG_INFINITY), 0.0);
    }

    #[test]
    fn softmax_and_gelu_match_candles_kernels() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 3.0, (7, 300), &dev).unwrap();
        let close = |a: &Tensor, b: &Tensor, tol: f32| {
            let d = crate::testing::max_abs_diff(a, b);
            assert!(d <= tol, "max difference {d}");
        };
        close(
            &softmax_last_dim(&x).unwrap(),
            &candle_nn::ops::softmax_last_dim(&x).unwrap(),
            5e-7,
        );
        close(&gelu_tanh(&x).unwrap(), &x.gelu().unwrap(), 2e-6);
        let b = Tensor::randn(0f32, 1.0, 300, &dev).unwrap();
        let mut v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        add_gelu_tanh_in_place(&mut v, &b.to_vec1::<f32>().unwrap());
        close(
            &Tensor::from_vec(v, (7, 300), &dev).unwrap(),
            &x.broadcast_add(&b).unwrap().gelu().unwrap(),
            2e-6,
        );
        let up = Tensor::randn(0f32, 1.0, (7, 300), &dev).unwrap();
        let mut gate: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        silu_mul_in_place(
            &mut gate,
            &up.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        close(
            &Tensor::from_vec(gate, (7, 300), &dev).unwrap(),
            &(x.silu().unwrap() * &up).unwrap(),
            2e-6,
        );
        let mut row: Vec<f32> = x.get(0).unwrap().to_vec1().unwrap();
        let sum = exp_shifted_in_place(&mut row);
        let p: Vec<f32> = row.iter().map(|e| e / sum).collect();
        close(
            &Tensor::new(p, &dev).unwrap(),
            &candle_nn::ops::softmax_last_dim(&x.get(0).unwrap()).unwrap(),
            5e-7,
        );
        // A masked key (−∞) gets exactly 0.
        let m = Tensor::new(&[[0f32, f32::NEG_INFINITY, 1.0]], &dev).unwrap();
        let p: Vec<Vec<f32>> = softmax_last_dim(&m).unwrap().to_vec2().unwrap();
        assert_eq!(p[0][1], 0.0);
    }
}
