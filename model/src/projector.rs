//! VILA's `mlp_downsample` projector as NaVILA's own copy has it (`docs/conventions.md#projector-token-order`):
//! zero-pad the patch grid to even sides, merge 2×2 neighbourhoods into one token in the copy's
//! column-major token order, then LayerNorm → Linear → GELU (exact erf) → Linear.

use crate::norm::Norm;
use candle_core::{Module, Tensor};

use crate::linear::Linear;

use crate::checkpoint::Weights;
use crate::error::Result;

pub struct Projector {
    norm: Norm,
    fc1: Linear,
    fc2: Linear,
}

impl Projector {
    /// Tensor names are the `nn.Sequential` indices: 1 = LayerNorm, 2 and 4 = Linear (0 = the
    /// parameter-free downsample block, 3 = GELU).
    pub(crate) fn load(w: &Weights, vision_hidden: usize, llm_hidden: usize) -> Result<Self> {
        let merged = 4 * vision_hidden;
        let w = w.pp("layers");
        Ok(Self {
            norm: w.pp(1).layer_norm(merged, 1e-5)?,
            fc1: w.pp(2).linear(merged, llm_hidden, true)?,
            fc2: w.pp(4).linear(llm_hidden, llm_hidden, true)?,
        })
    }

    /// `[B, g·g, c]` vision tokens (row-major grid) → `[B, ⌈g/2⌉², llm_hidden]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = downsample(x)?;
        let x = self.norm.forward(&x)?;
        let x = self.fc1.forward(&x)?.gelu_erf()?;
        Ok(self.fc2.forward(&x)?)
    }
}

/// `DownSampleBlock`: token t = k·(g/2) + m holds the 2×2 block at column pair k, row pair m,
/// features concatenated as (r, c), (r, c+1), (r+1, c), (r+1, c+1).
pub fn downsample(x: &Tensor) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    let g = (n as f64).sqrt() as usize;
    let mut grid = x.reshape((b, g, g, c))?;
    if g % 2 == 1 {
        let row = Tensor::zeros((b, 1, g, c), x.dtype(), x.device())?;
        grid = Tensor::cat(&[&grid, &row], 1)?;
        let col = Tensor::zeros((b, g + 1, 1, c), x.dtype(), x.device())?;
        grid = Tensor::cat(&[&grid, &col], 2)?;
    }
    let side = grid.dim(1)?;
    let half = side / 2;
    // view(b, side, half, 2c) merges column pairs; permute swaps rows and column-pairs;
    // view(b, half, half, 4c) then merges row pairs.
    let merged = grid
        .reshape((b, side, half, 2 * c))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, half * half, 4 * c))?;
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A 3×3 grid of 1-channel tokens numbered row-major 1..=9, padded to 4×4 with zeros.
    #[test]
    fn downsample_order_is_column_major_with_zero_padding() {
        let dev = Device::Cpu;
        let x = Tensor::arange(1f32, 10., &dev)
            .unwrap()
            .reshape((1, 9, 1))
            .unwrap();
        let y: Vec<Vec<f32>> = downsample(&x)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec2()
            .unwrap();
        // Grid rows: [1 2 3 0] [4 5 6 0] [7 8 9 0] [0 0 0 0].
        // Token 0 = column pair 0, row pair 0: (1, 2, 4, 5).
        // Token 1 = column pair 0, row pair 1: (7, 8, 0, 0).
        // Token 2 = column pair 1, row pair 0: (3, 0, 6, 0).
        // Token 3 = column pair 1, row pair 1: (9, 0, 0, 0).
        assert_eq!(
            y,
            vec![
                vec![1., 2., 4., 5.],
                vec![7., 8., 0., 0.],
                vec![3., 0., 6., 0.],
                vec![9., 0., 0., 0.],
            ]
        );
    }
}
