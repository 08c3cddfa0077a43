//! LayerNorm (SigLIP, the projector) and RMSNorm (LLaMA) over the last dimension.
//!
//! On the CPU in f32 each row is normalised by one vectorised loop (`crate::fast`'s dispatch), rows
//! spread over threads; candle's CPU kernel runs one scalar loop per row, baseline SSE2, and was
//! about 2 % of the `small` step. Both compute in f32 as HF does: LayerNorm from the mean and the
//! mean squared deviation, RMSNorm from the mean square. Elsewhere candle's kernels run.

use std::mem::MaybeUninit;

use candle_core::{DType, Device, Module, Tensor};
use rayon::prelude::*;

use crate::linear::with_f32;

#[derive(Debug, Clone)]
pub(crate) struct Norm {
    weight: Tensor,
    /// LayerNorm's shift; `None` with `remove_mean` false is RMSNorm.
    bias: Option<Tensor>,
    remove_mean: bool,
    eps: f32,
}

impl Norm {
    pub fn layer_norm(weight: Tensor, bias: Tensor, eps: f64) -> Self {
        Self {
            weight,
            bias: Some(bias),
            remove_mean: true,
            eps: eps as f32,
        }
    }

    pub fn rms_norm(weight: Tensor, eps: f64) -> Self {
        Self {
            weight,
            bias: None,
            remove_mean: false,
            eps: eps as f32,
        }
    }

    fn cpu_f32(&self, x: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let f32_cpu = |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu();
        if !(f32_cpu(x) && f32_cpu(&self.weight) && self.bias.as_ref().is_none_or(f32_cpu)) {
            return Ok(None);
        }
        let n = self.weight.dim(0)?;
        if x.dims().last() != Some(&n) {
            candle_core::bail!("norm: input {:?} does not end in {n} values", x.dims());
        }
        if n == 0 {
            return Ok(Some(x.clone()));
        }
        let weight = self.weight.to_vec1::<f32>()?;
        let bias = match &self.bias {
            Some(b) => b.to_vec1::<f32>()?,
            None => Vec::new(),
        };
        let row = Row {
            weight: &weight,
            bias: &bias,
            remove_mean: self.remove_mean,
            eps: self.eps,
        };
        let len = x.elem_count();
        let mut out = Vec::with_capacity(len);
        with_f32(&x.contiguous()?, |xs| {
            out.spare_capacity_mut()[..len]
                .par_chunks_mut(n)
                .zip(xs.par_chunks(n))
                .for_each(|(y, x)| normalise(x, &row, y));
            Ok(())
        })?;
        // SAFETY: `normalise` wrote every value of every row.
        unsafe { out.set_len(len) };
        Ok(Some(Tensor::from_vec(out, x.dims(), &Device::Cpu)?))
    }
}

impl Module for Norm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(y) = self.cpu_f32(x)? {
            return Ok(y);
        }
        let x = x.contiguous()?;
        match (&self.bias, self.remove_mean) {
            (Some(b), true) => candle_nn::ops::layer_norm(&x, &self.weight, b, self.eps),
            _ => candle_nn::ops::rms_norm(&x, &self.weight, self.eps),
        }
    }
}

/// What one row is normalised with.
struct Row<'a> {
    weight: &'a [f32],
    /// Empty for RMSNorm.
    bias: &'a [f32],
    remove_mean: bool,
    eps: f32,
}

crate::fast::simd_dispatch!(fn normalise(x: &[f32], p: &Row, y: &mut [MaybeUninit<f32>]) => normalise_portable);

/// One row: `y = (x − mean) / √(var + ε) · w + b`, or `x / √(mean(x²) + ε) · w`, with `y`
/// written once (it is a fresh buffer) and `x` read three times while it is in cache.
#[inline(always)]
fn normalise_portable<const FMA: bool>(x: &[f32], p: &Row, y: &mut [MaybeUninit<f32>]) {
    let Row {
        weight,
        bias,
        remove_mean,
        eps,
    } = *p;
    let n = x.len() as f32;
    let mean = if remove_mean {
        crate::fast::lane_sum(x) / n
    } else {
        0.0
    };
    let inv = 1.0 / (crate::fast::lane_sum_squares_about(x, mean) / n + eps).sqrt();
    if bias.is_empty() {
        for ((y, x), w) in y.iter_mut().zip(x).zip(weight) {
            y.write((x - mean) * inv * w);
        }
    } else {
        for (((y, x), w), b) in y.iter_mut().zip(x).zip(weight).zip(bias) {
            y.write((x - mean) * inv * w + b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_norms_match_candles_kernels() {
        let dev = Device::Cpu;
        let x = Tensor::randn(1f32, 3.0, (2, 5, 300), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, 300, &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 300, &dev).unwrap();
        let diff = |a: Tensor, b: Tensor| crate::testing::max_abs_diff(&a, &b);
        let ln = Norm::layer_norm(w.clone(), b.clone(), 1e-6);
        let want = candle_nn::ops::layer_norm(&x, &w, &b, 1e-6).unwrap();
        assert!(diff(ln.forward(&x).unwrap(), want) < 1e-5);
        let rms = Norm::rms_norm(w.clone(), 1e-5);
        let want = candle_nn::ops::rms_norm(&x, &w, 1e-5).unwrap();
        assert!(diff(rms.forward(&x).unwrap(), want) < 1e-5);
        // The wrong width is an error.
        let bad = Tensor::zeros((2, 299), DType::F32, &dev).unwrap();
        assert!(ln.forward(&bad).is_err());
    }
}
