//! `y = x Wᵀ + b (+ residual)` over the last dimension, with the weights kept in the model's
//! precision.
//!
//! On the CPU the activations are f32 in every precision and the product is one call into gemm
//! (the kernels candle uses) writing into a buffer that already holds the bias, and the residual
//! when there is one, so neither needs a pass and a buffer of its own; for a handful of rows
//! (decoding) the weights are streamed once through a dot product per output instead, since that
//! shape is bound by reading W and gemm reaches half the bandwidth there. A bf16 or f16 weight
//! stays stored in its precision (half the memory of f32, what lets an 8B-shaped model fit a
//! 24 GiB machine) and is widened to f32 inside the product: 8 MiB tiles of rows for gemm, 16 rows
//! at a time in each thread's dot products, so no f32 copy of a whole layer is ever made. A Q8_0
//! weight (`--dtype q8_0`) runs candle's quantised kernel. Other devices use candle's matmul and
//! quantised matmul.

use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::{CpuStorage, DType, Device, Module, Storage, Tensor};
use rayon::prelude::*;

#[derive(Debug, Clone)]
pub(crate) struct Linear {
    weight: Weight,
    bias: Option<Tensor>,
}

/// A layer's `[out, in]` weight, as checkpoints store it.
#[derive(Clone)]
enum Weight {
    Dense(Tensor),
    /// GGUF's Q8_0: blocks of 32 consecutive inputs of one output, each 32 signed bytes and one
    /// f16 scale (34 bytes for 32 values, 8.5 bits a weight).
    Q8_0(Arc<QTensor>),
}

impl std::fmt::Debug for Weight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Dense(w) => write!(f, "Dense({:?}, {:?})", w.dims(), w.dtype()),
            Self::Q8_0(q) => write!(f, "Q8_0({:?})", q.shape().dims()),
        }
    }
}

/// The values per Q8_0 block: a quantised layer's inputs must be a multiple of it.
pub(crate) const Q8_0_BLOCK: usize = 32;

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight: Weight::Dense(weight),
            bias,
        }
    }

    /// The layer with its weight block-quantised to Q8_0 (the bias, if any, kept as it is). The
    /// input size must be a multiple of 32; the caller names the layer in its error.
    pub fn to_q8_0(&self) -> std::result::Result<Self, Q8_0Error> {
        let Weight::Dense(w) = &self.weight else {
            return Ok(self.clone());
        };
        let (_, k) = w.dims2()?;
        if k % Q8_0_BLOCK != 0 {
            return Err(Q8_0Error::Inputs(k));
        }
        Ok(Self {
            weight: Weight::Q8_0(Arc::new(QTensor::quantize(w, GgmlDType::Q8_0)?)),
            bias: self.bias.clone(),
        })
    }
}

/// Why a layer cannot be quantised to Q8_0.
#[derive(Debug, thiserror::Error)]
pub(crate) enum Q8_0Error {
    #[error("{0} inputs are not a multiple of Q8_0's 32-value blocks")]
    Inputs(usize),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The activations' dtype for weights stored in `weights`: f32 on the CPU for bf16 and f16 (the
/// CPU has no arithmetic in either; the weights stay stored in it and are widened inside each
/// product, so rounding the activations too would only lose accuracy and time), else the weights'.
pub(crate) fn activation_dtype(weights: DType, device: &Device) -> DType {
    match weights {
        DType::BF16 | DType::F16 if device.is_cpu() => DType::F32,
        other => other,
    }
}

/// The dtype a product of tensors like `t` runs in: f32 for bf16 on the CPU (no kernel), else its own.
pub(crate) fn matmul_dtype(t: &Tensor) -> DType {
    if t.dtype() == DType::BF16 && t.device().is_cpu() {
        DType::F32
    } else {
        t.dtype()
    }
}

impl Linear {
    /// One layer whose outputs are those of `parts` side by side (fused Q, K, V projections: one
    /// product reads the input once).
    /// The parts must be dense (fuse first, then quantise).
    pub fn concat(parts: &[Linear]) -> candle_core::Result<Self> {
        let weights = parts
            .iter()
            .map(|p| match &p.weight {
                Weight::Dense(w) => Ok(w),
                Weight::Q8_0(_) => candle_core::bail!("linear: quantised layers cannot be fused"),
            })
            .collect::<candle_core::Result<Vec<&Tensor>>>()?;
        let biases: Option<Vec<&Tensor>> = parts.iter().map(|p| p.bias.as_ref()).collect();
        Ok(Self {
            weight: Weight::Dense(Tensor::cat(&weights, 0)?),
            bias: biases.map(|b| Tensor::cat(&b, 0)).transpose()?,
        })
    }

    /// `x Wᵀ + b + residual`, the residual shaped like the output (a block's skip connection).
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> candle_core::Result<Tensor> {
        match self.cpu_f32(x, Some(residual))? {
            Some(y) => Ok(y),
            None => self.forward(x)? + residual,
        }
    }

    /// `gelu_tanh(x Wᵀ + b)`, the activation applied in place on the CPU.
    pub fn forward_gelu_tanh(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // The bias joins the GELU's pass instead of being written into the output first.
        match self.product(x, None, false)? {
            Some((mut y, dims)) => {
                match &self.bias {
                    Some(b) => crate::fast::add_gelu_tanh_in_place(
                        &mut y,
                        &b.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                    ),
                    None => crate::fast::gelu_tanh_in_place(&mut y),
                }
                Tensor::from_vec(y, dims, &Device::Cpu)
            }
            None => crate::fast::gelu_tanh(&self.forward(x)?),
        }
    }

    /// SwiGLU with `self` as the gate: `silu(x W_gᵀ) · (x W_uᵀ)`, in place on the CPU.
    pub fn forward_swiglu(&self, up: &Linear, x: &Tensor) -> candle_core::Result<Tensor> {
        match (self.cpu_product(x, None)?, up.cpu_product(x, None)?) {
            (Some((mut gate, dims)), Some((up, _))) => {
                crate::fast::silu_mul_in_place(&mut gate, &up);
                Tensor::from_vec(gate, dims, &Device::Cpu)
            }
            _ => self.forward(x)?.silu()? * up.forward(x)?,
        }
    }

    fn cpu_f32(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
    ) -> candle_core::Result<Option<Tensor>> {
        self.cpu_product(x, residual)?
            .map(|(y, dims)| Tensor::from_vec(y, dims, &Device::Cpu))
            .transpose()
    }

    /// The fused CPU f32 product as values and dimensions, or `None` where it does not apply.
    pub(crate) fn cpu_product(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
    ) -> candle_core::Result<Option<(Vec<f32>, Vec<usize>)>> {
        self.product(x, residual, true)
    }

    /// [`Self::cpu_product`], leaving the bias out when `with_bias` is false (the caller adds it).
    fn product(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        with_bias: bool,
    ) -> candle_core::Result<Option<(Vec<f32>, Vec<usize>)>> {
        // f32 activations; the weight f32 or half precision (widened in the product) or Q8_0, the
        // bias in any precision (read as f32 once).
        let f32_cpu = |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu();
        if !(f32_cpu(x) && residual.is_none_or(f32_cpu)) {
            return Ok(None);
        }
        let weight = match &self.weight {
            Weight::Dense(w)
                if w.device().is_cpu()
                    && matches!(w.dtype(), DType::F32 | DType::BF16 | DType::F16) =>
            {
                w
            }
            Weight::Q8_0(q) if q.device().is_cpu() => {
                return self.q8_0_product(q, x, residual, with_bias).map(Some);
            }
            _ => return Ok(None),
        };
        let (n, k) = weight.dims2()?;
        let dims = x.dims().to_vec();
        if dims.last() != Some(&k) {
            candle_core::bail!("linear: input {dims:?} does not end in the weight's {k} inputs");
        }
        let m: usize = dims[..dims.len() - 1].iter().product();
        let mut out_dims = dims.clone();
        *out_dims.last_mut().expect("checked above") = n;
        if m == 0 {
            return Ok(Some((Vec::new(), out_dims)));
        }
        // The output starts as residual + bias, bias, or nothing at all (the product then writes
        // every value without reading), and the product is added to it.
        let bias = match &self.bias {
            Some(b) if with_bias => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            _ => None,
        };
        let mut read_dst = true;
        let mut y = match (residual, &bias) {
            (Some(r), bias) => {
                if r.dims() != out_dims {
                    candle_core::bail!(
                        "linear: residual {:?} is not the output's {out_dims:?}",
                        r.dims()
                    );
                }
                with_f32(&r.contiguous()?, |r| Ok(rows_plus(r, n, bias.as_deref())))?
            }
            (None, Some(b)) => rows_of(m, b),
            (None, None) if m > FEW_ROWS && k > 0 => {
                read_dst = false;
                Vec::with_capacity(m * n)
            }
            (None, None) => vec![0f32; m * n],
        };
        let x = x.contiguous()?;
        let weight = weight.contiguous()?;
        let (storage, layout) = weight.storage_and_layout();
        let w = WeightValues::of(&storage, layout)?;
        with_f32(&x, |xs| {
            if m <= FEW_ROWS {
                few_rows(xs, &w, k, &mut y);
                return Ok(());
            }
            // A half-precision weight is widened a tile of rows at a time into one buffer, each
            // tile's product written into its columns of the output: the widening is a pass over
            // the weight, small next to the product's m·n·k, and the f32 copy never exceeds a tile
            // (an 8B-shaped layer cannot be widened whole on a 24 GiB machine and stay cheap).
            let tile = match &w {
                WeightValues::F32(_) => n,
                _ => (WIDENED_TILE / k.max(1)).clamp(1, n),
            };
            let mut widened = Vec::new();
            for start in (0..n).step_by(tile.max(1)) {
                let cols = tile.min(n - start);
                let w_tile: &[f32] = match &w {
                    WeightValues::F32(w) => &w[start * k..(start + cols) * k],
                    half => {
                        widened.resize(cols * k, 0f32);
                        half.widen_rows(start, k, &mut widened);
                        &widened
                    }
                };
                // SAFETY: `xs` is `[m, k]`, `w_tile` is `[cols, k]` and `y` is `[m, n]`, all
                // row-major and contiguous; the product reads the tile as its transpose through
                // its strides and writes columns `start..start + cols` of `y`, inside the buffer
                // reserved for all m·n values.
                unsafe {
                    gemm::gemm(
                        m,
                        cols,
                        k,
                        y.as_mut_ptr().add(start),
                        1,
                        n as isize,
                        read_dst,
                        xs.as_ptr(),
                        1,
                        k as isize,
                        w_tile.as_ptr(),
                        k as isize,
                        1,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::Rayon(rayon::current_num_threads()),
                    );
                }
            }
            if !read_dst {
                // SAFETY: with k > 0 the tiles' products have written all m·n values.
                unsafe { y.set_len(m * n) };
            }
            Ok(())
        })?;
        Ok(Some((y, out_dims)))
    }
}

impl Linear {
    /// The CPU product with a Q8_0 weight: candle's kernel (it rounds each input row to Q8_0 too
    /// and takes integer dot products per block), then bias and residual added in one pass.
    fn q8_0_product(
        &self,
        q: &QTensor,
        x: &Tensor,
        residual: Option<&Tensor>,
        with_bias: bool,
    ) -> candle_core::Result<(Vec<f32>, Vec<usize>)> {
        let (n, k) = q.shape().dims2()?;
        let dims = x.dims().to_vec();
        if dims.last() != Some(&k) {
            candle_core::bail!("linear: input {dims:?} does not end in the weight's {k} inputs");
        }
        let m: usize = dims[..dims.len() - 1].iter().product();
        let mut out_dims = dims;
        *out_dims.last_mut().expect("checked above") = n;
        let mut y: Vec<f32> = x
            .contiguous()?
            .reshape((m, k))?
            .apply_op1_no_bwd(q)?
            .flatten_all()?
            .to_vec1()?;
        let bias = match &self.bias {
            Some(b) if with_bias => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            _ => None,
        };
        let residual = residual
            .map(|r| {
                if r.dims() != out_dims {
                    candle_core::bail!(
                        "linear: residual {:?} is not the output's {out_dims:?}",
                        r.dims()
                    );
                }
                r.contiguous()
            })
            .transpose()?;
        if bias.is_some() || residual.is_some() {
            let mut add = |r: Option<&[f32]>| {
                y.par_chunks_mut(n.max(1)).enumerate().for_each(|(i, row)| {
                    if let Some(b) = &bias {
                        row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
                    }
                    if let Some(r) = r {
                        let r = &r[i * n..(i + 1) * n];
                        row.iter_mut().zip(r).for_each(|(v, r)| *v += r);
                    }
                })
            };
            match &residual {
                Some(r) => with_f32(r, |r| {
                    add(Some(r));
                    Ok(())
                })?,
                None => add(None),
            }
        }
        Ok((y, out_dims))
    }
}

/// `m` copies of `row`, written once (no zeroing first).
fn rows_of(m: usize, row: &[f32]) -> Vec<f32> {
    let n = row.len();
    let mut y = Vec::with_capacity(m * n);
    y.spare_capacity_mut()
        .par_chunks_mut(n.max(1))
        .for_each(|out| {
            for (o, v) in out.iter_mut().zip(row) {
                o.write(*v);
            }
        });
    // SAFETY: each of the m chunks of n values was written just above.
    unsafe { y.set_len(m * n) };
    y
}

/// `rows` (of `n` values each) plus `bias` on every row, written once into a new buffer by all
/// threads (the residual of a product, copied; `to_vec` would copy on one thread).
fn rows_plus(rows: &[f32], n: usize, bias: Option<&[f32]>) -> Vec<f32> {
    let n = n.max(1);
    let per_task = n * (16_384 / n).max(1);
    let mut y = Vec::with_capacity(rows.len());
    y.spare_capacity_mut()[..rows.len()]
        .par_chunks_mut(per_task)
        .zip(rows.par_chunks(per_task))
        .for_each(|(out, rows)| {
            for (out, row) in out.chunks_mut(n).zip(rows.chunks(n)) {
                match bias {
                    Some(b) => {
                        for ((o, r), b) in out.iter_mut().zip(row).zip(b) {
                            o.write(r + b);
                        }
                    }
                    None => {
                        for (o, r) in out.iter_mut().zip(row) {
                            o.write(*r);
                        }
                    }
                }
            }
        });
    // SAFETY: every one of the `rows.len()` values was written just above.
    unsafe { y.set_len(rows.len()) };
    y
}

/// Up to this many rows the weights are streamed through dot products instead of gemm.
const FEW_ROWS: usize = 4;

/// Values of a half-precision weight widened to f32 per product tile: 8 MiB of f32.
const WIDENED_TILE: usize = 1 << 21;

/// A contiguous CPU weight's values in its stored precision.
enum WeightValues<'a> {
    F32(&'a [f32]),
    Bf16(&'a [half::bf16]),
    F16(&'a [half::f16]),
}

impl<'a> WeightValues<'a> {
    fn of(storage: &'a Storage, layout: &candle_core::Layout) -> candle_core::Result<Self> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("linear: a contiguous weight was expected")
        };
        Ok(match storage {
            Storage::Cpu(CpuStorage::F32(w)) => Self::F32(&w[start..end]),
            Storage::Cpu(CpuStorage::BF16(w)) => Self::Bf16(&w[start..end]),
            Storage::Cpu(CpuStorage::F16(w)) => Self::F16(&w[start..end]),
            _ => candle_core::bail!("linear: an f32, bf16 or f16 CPU weight was expected"),
        })
    }

    /// Writes rows `first..first + out.len() / k` widened to f32 into `out`, on all threads.
    fn widen_rows(&self, first: usize, k: usize, out: &mut [f32]) {
        let (at, len) = (first * k, out.len());
        let per_task = k * (16_384 / k.max(1)).max(1);
        match self {
            Self::F32(w) => out.copy_from_slice(&w[at..at + len]),
            Self::Bf16(w) => out
                .par_chunks_mut(per_task)
                .zip(w[at..at + len].par_chunks(per_task))
                .for_each(|(o, w)| widen_bf16(w, o)),
            Self::F16(w) => out
                .par_chunks_mut(per_task)
                .zip(w[at..at + len].par_chunks(per_task))
                .for_each(|(o, w)| {
                    use half::slice::HalfFloatSliceExt;
                    w.convert_to_f32_slice(o)
                }),
        }
    }

    /// [`Self::widen_rows`] on the calling thread only (inside a task of its own).
    fn widen_rows_here(&self, first: usize, k: usize, out: &mut [f32]) {
        let at = first * k;
        match self {
            Self::F32(w) => out.copy_from_slice(&w[at..at + out.len()]),
            Self::Bf16(w) => widen_bf16(&w[at..at + out.len()], out),
            Self::F16(w) => {
                use half::slice::HalfFloatSliceExt;
                w[at..at + out.len()].convert_to_f32_slice(out)
            }
        }
    }
}

/// bf16 is the top half of an f32: widening is a shift, which the compiler vectorises.
fn widen_bf16(w: &[half::bf16], out: &mut [f32]) {
    for (o, v) in out.iter_mut().zip(w) {
        *o = f32::from_bits((v.to_bits() as u32) << 16);
    }
}

/// The contiguous f32 values of a CPU tensor, lent to `f`.
pub(crate) fn with_f32<T>(
    t: &Tensor,
    f: impl FnOnce(&[f32]) -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    let (storage, layout) = t.storage_and_layout();
    match (&*storage, layout.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(data)), Some((start, end))) => f(&data[start..end]),
        _ => candle_core::bail!("linear: a contiguous f32 CPU tensor was expected"),
    }
}

/// `y[r] += W · x[r]` for the few rows of `xs`, reading each weight row once for all of them; a
/// half-precision weight is read in its own precision (half the bytes of f32, which is what a
/// decoding step waits for) and widened 16 rows at a time in the task's own buffer.
fn few_rows(xs: &[f32], w: &WeightValues<'_>, k: usize, y: &mut [f32]) {
    let m = xs.len() / k;
    let n = y.len() / m;
    // Outputs per task: 256 weight rows (384 KB at k = 384) are worth a hand-off between threads.
    const OUTPUTS: usize = 256;
    const WIDENED: usize = 16;
    let mut transposed = vec![0f32; n * m];
    transposed
        .par_chunks_mut(OUTPUTS * m)
        .enumerate()
        .for_each(|(c, out)| match w {
            WeightValues::F32(w) => dot_rows(&w[c * OUTPUTS * k..], k, xs, out),
            half => {
                let mut rows = vec![0f32; WIDENED * k];
                for (i, out) in out.chunks_mut(WIDENED * m).enumerate() {
                    let count = out.len() / m;
                    let rows = &mut rows[..count * k];
                    half.widen_rows_here(c * OUTPUTS + i * WIDENED, k, rows);
                    dot_rows(rows, k, xs, out);
                }
            }
        });
    for (j, outs) in transposed.chunks_exact(m).enumerate() {
        for (r, v) in outs.iter().enumerate() {
            y[r * n + j] += v;
        }
    }
}

crate::fast::simd_dispatch!(fn dot_rows(w: &[f32], k: usize, xs: &[f32], out: &mut [f32]) => dot_rows_portable);

/// `out[j·m + r] = W[j] · x[r]` for the `out.len() / m` weight rows at the start of `w`.
#[inline(always)]
fn dot_rows_portable<const FMA: bool>(w: &[f32], k: usize, xs: &[f32], out: &mut [f32]) {
    const LANES: usize = 16;
    let m = xs.len() / k;
    for (j, outs) in out.chunks_exact_mut(m).enumerate() {
        let row = &w[j * k..(j + 1) * k];
        for (r, o) in outs.iter_mut().enumerate() {
            let x = &xs[r * k..(r + 1) * k];
            let mut acc = [0f32; LANES];
            let (rc, xc) = (row.chunks_exact(LANES), x.chunks_exact(LANES));
            let tail: f32 = rc
                .remainder()
                .iter()
                .zip(xc.remainder())
                .map(|(a, b)| a * b)
                .sum();
            for (a, b) in rc.zip(xc) {
                for i in 0..LANES {
                    acc[i] = crate::fast::mul_add::<FMA>(a[i], b[i], acc[i]);
                }
            }
            *o = acc.iter().sum::<f32>() + tail;
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(y) = self.cpu_f32(x, None)? {
            return Ok(y);
        }
        let dims = x.dims().to_vec();
        let (&k, lead) = dims
            .split_last()
            .expect("a linear layer's input has a last dimension");
        // One 2-D product over all leading positions: a broadcast batched matmul is much slower.
        let rows: usize = lead.iter().product();
        let x2 = x.contiguous()?.reshape((rows, k))?;
        let weight = match &self.weight {
            Weight::Dense(w) => w,
            Weight::Q8_0(q) => {
                // The quantised kernels take f32 input on every device.
                let y = x2.to_dtype(DType::F32)?.apply_op1_no_bwd(q.as_ref())?;
                let y = match &self.bias {
                    Some(b) => y.broadcast_add(&b.to_dtype(DType::F32)?)?,
                    None => y,
                };
                let mut out = lead.to_vec();
                out.push(q.shape().dims2()?.0);
                return y.to_dtype(x.dtype())?.reshape(out);
            }
        };
        let y = if matmul_dtype(weight) != weight.dtype() {
            let y = x2
                .to_dtype(DType::F32)?
                .matmul(&weight.to_dtype(DType::F32)?.t()?)?;
            let y = match &self.bias {
                Some(b) => y.broadcast_add(&b.to_dtype(DType::F32)?)?,
                None => y,
            };
            y.to_dtype(x.dtype())?
        } else {
            let y = x2.matmul(&weight.t()?)?;
            match &self.bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            }
        };
        let mut out = lead.to_vec();
        out.push(weight.dim(0)?);
        y.reshape(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused CPU paths (gemm with bias and residual in the output, dot products for few rows)
    /// against candle's matmul and adds.
    #[test]
    fn fused_cpu_products_match_candles_matmul() {
        let dev = Device::Cpu;
        let (n, k) = (300, 70);
        let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let layer = Linear::new(w.clone(), Some(b.clone()));
        let plain = Linear::new(w.clone(), None);
        for rows in [1, 3, 4, 5, 130] {
            let x = Tensor::randn(0f32, 1.0, (2, rows, k), &dev).unwrap();
            let r = Tensor::randn(0f32, 1.0, (2, rows, n), &dev).unwrap();
            let want = x
                .broadcast_matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            let max_diff = crate::testing::max_abs_diff;
            let got = layer.forward(&x).unwrap();
            assert_eq!(got.dims(), &[2, rows, n]);
            assert!(max_diff(&got, &want) < 1e-4, "{rows} rows");
            let got = layer.forward_residual(&x, &r).unwrap();
            assert!(max_diff(&got, &(&want + &r).unwrap()) < 1e-4, "{rows} rows");
            let want_plain = want.broadcast_sub(&b).unwrap();
            assert!(max_diff(&plain.forward(&x).unwrap(), &want_plain) < 1e-4);
        }
        // No rows: an empty output.
        let empty = Tensor::zeros((0, k), DType::F32, &dev).unwrap();
        assert_eq!(layer.forward(&empty).unwrap().dims(), &[0, n]);
        // A residual of the wrong shape is an error, not a panic.
        let x = Tensor::zeros((3, k), DType::F32, &dev).unwrap();
        let r = Tensor::zeros((3, n + 1), DType::F32, &dev).unwrap();
        assert!(layer.forward_residual(&x, &r).is_err());
    }

    #[test]
    fn bf16_on_the_cpu_matches_f32_to_bf16_rounding() {
        let dev = Device::Cpu;
        let w = Tensor::arange(0f32, 12., &dev)
            .unwrap()
            .affine(0.125, -0.5)
            .unwrap()
            .reshape((3, 4))
            .unwrap();
        let b = Tensor::new(&[0.5f32, -1.0, 2.0], &dev).unwrap();
        let x = Tensor::arange(0f32, 8., &dev)
            .unwrap()
            .affine(0.25, -1.0)
            .unwrap()
            .reshape((1, 2, 4))
            .unwrap();
        let f32_out = Linear::new(w.clone(), Some(b.clone())).forward(&x).unwrap();
        assert_eq!(f32_out.dims(), &[1, 2, 3]);
        let bf = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
        let layer = Linear::new(bf(&w), Some(bf(&b)));
        let out = layer.forward(&bf(&x)).unwrap();
        assert_eq!(out.dtype(), DType::BF16);
        let a: Vec<f32> = out
            .to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let e: Vec<f32> = f32_out.flatten_all().unwrap().to_vec1().unwrap();
        for (a, e) in a.iter().zip(&e) {
            // These inputs are exact in bf16, so only the output rounding (8 bits) differs.
            assert!((a - e).abs() <= e.abs() / 128.0 + 1e-6, "{a} vs {e}");
        }
    }

    /// Half-precision weights with f32 activations (the CPU's bf16 and f16): every path (few rows,
    /// gemm in one tile and across several tiles, with bias, residual and the fused activations)
    /// gives what f32 gives on the same weights widened, to the products' summation order.
    #[test]
    fn half_weights_with_f32_activations_match_the_widened_f32_layer() {
        let dev = Device::Cpu;
        // n·k above WIDENED_TILE: the gemm path runs in three tiles, the last one partial.
        let (n, k) = (2 * (WIDENED_TILE / 1024) + 100, 1024);
        for dtype in [DType::BF16, DType::F16] {
            let w = Tensor::randn(0f32, 0.05, (n, k), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let wide = w.to_dtype(DType::F32).unwrap();
            let half = Linear::new(w, Some(b.to_dtype(dtype).unwrap()));
            let f32_layer = Linear::new(
                wide,
                Some(b.to_dtype(dtype).unwrap().to_dtype(DType::F32).unwrap()),
            );
            for rows in [1, 4, 5, 40] {
                let x = Tensor::randn(0f32, 1.0, (1, rows, k), &dev).unwrap();
                let r = Tensor::randn(0f32, 1.0, (1, rows, n), &dev).unwrap();
                let max_diff = crate::testing::max_abs_diff;
                let got = half.forward(&x).unwrap();
                assert_eq!(got.dtype(), DType::F32);
                let want = f32_layer.forward(&x).unwrap();
                assert!(max_diff(&got, &want) < 1e-4, "{dtype:?}, {rows} rows");
                let got = half.forward_residual(&x, &r).unwrap();
                let want = f32_layer.forward_residual(&x, &r).unwrap();
                assert!(
                    max_diff(&got, &want) < 1e-4,
                    "{dtype:?}, {rows} rows, residual"
                );
                let got = half.forward_gelu_tanh(&x).unwrap();
                let want = f32_layer.forward_gelu_tanh(&x).unwrap();
                assert!(max_diff(&got, &want) < 1e-4, "{dtype:?}, {rows} rows, GELU");
                let got = half.forward_swiglu(&half, &x).unwrap();
                let want = f32_layer.forward_swiglu(&f32_layer, &x).unwrap();
                assert!(
                    max_diff(&got, &want) < 1e-3,
                    "{dtype:?}, {rows} rows, SwiGLU"
                );
            }
        }
    }

    /// A Q8_0 layer against the f32 layer it was quantised from: each output within Q8_0's
    /// rounding of weights and inputs (measured up to 0.021 here, outputs of spread ≈ 1.3),
    /// on the few-row and the many-row shapes, with bias, residual and the fused activations; an
    /// input size off Q8_0's blocks is an error naming it.
    #[test]
    fn q8_0_layers_match_f32_to_the_blocks_rounding() {
        let dev = Device::Cpu;
        let (n, k) = (96, 320);
        let w = Tensor::randn(0f32, 0.05, (n, k), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let f32_layer = Linear::new(w, Some(b));
        let q = f32_layer.to_q8_0().unwrap();
        assert!(matches!(q.weight, Weight::Q8_0(_)));
        let max_diff = crate::testing::max_abs_diff;
        for rows in [1, 4, 5, 40] {
            let x = Tensor::randn(0f32, 1.0, (1, rows, k), &dev).unwrap();
            let r = Tensor::randn(0f32, 1.0, (1, rows, n), &dev).unwrap();
            let (got, want) = (q.forward(&x).unwrap(), f32_layer.forward(&x).unwrap());
            assert_eq!(got.dims(), want.dims());
            let diff = max_diff(&got, &want);
            assert!(diff < 0.05, "{rows} rows: {diff}");
            let got = q.forward_residual(&x, &r).unwrap();
            let want = f32_layer.forward_residual(&x, &r).unwrap();
            assert!(max_diff(&got, &want) < 0.05, "{rows} rows, residual");
            let got = q.forward_gelu_tanh(&x).unwrap();
            let want = f32_layer.forward_gelu_tanh(&x).unwrap();
            assert!(max_diff(&got, &want) < 0.05, "{rows} rows, GELU");
            let got = q.forward_swiglu(&q, &x).unwrap();
            let want = f32_layer.forward_swiglu(&f32_layer, &x).unwrap();
            // silu(g)·g squares the outputs' scale, and so their error: relative to the largest.
            let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            let scale = scale.to_scalar::<f32>().unwrap();
            let diff = max_diff(&got, &want);
            assert!(
                diff < 0.03 * scale,
                "{rows} rows, SwiGLU: {diff} of {scale}"
            );
        }
        let off = Linear::new(Tensor::zeros((4, 70), DType::F32, &dev).unwrap(), None);
        let err = off.to_q8_0().unwrap_err().to_string();
        assert!(err.contains("70 inputs"), "{err}");
        // Quantised layers are fused before quantising, never after.
        assert!(Linear::concat(&[q.clone(), q]).is_err());
    }
}
