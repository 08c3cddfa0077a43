//! `y = x Wᵀ + b` over the last dimension, with the weights kept in the model's precision.
//!
//! candle's CPU matmul (the `gemm` crate) has kernels for f16, f32 and f64 but none for bf16, so on
//! the CPU a bf16 layer widens its input and weight to f32 for the product and rounds the result back
//! to bf16: the weights stay stored in bf16 (half the memory of f32, what lets an 8B-shaped model fit
//! a 24 GiB machine) and the arithmetic is f32, as a bf16 GPU kernel accumulates it.

use candle_core::{DType, Module, Tensor};

#[derive(Debug, Clone)]
pub(crate) struct Linear {
    /// `[out, in]`, as checkpoints store it.
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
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

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let (&k, lead) = dims
            .split_last()
            .expect("a linear layer's input has a last dimension");
        // One 2-D product over all leading positions: a broadcast batched matmul is much slower.
        let rows: usize = lead.iter().product();
        let x2 = x.contiguous()?.reshape((rows, k))?;
        let y = if matmul_dtype(&self.weight) != self.weight.dtype() {
            let y = x2
                .to_dtype(DType::F32)?
                .matmul(&self.weight.to_dtype(DType::F32)?.t()?)?;
            let y = match &self.bias {
                Some(b) => y.broadcast_add(&b.to_dtype(DType::F32)?)?,
                None => y,
            };
            y.to_dtype(x.dtype())?
        } else {
            let y = x2.matmul(&self.weight.t()?)?;
            match &self.bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            }
        };
        let mut out = lead.to_vec();
        out.push(self.weight.dim(0)?);
        y.reshape(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
}
