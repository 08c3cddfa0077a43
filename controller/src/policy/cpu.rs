//! The actor's forward at batch 1 without candle: what the robot runs every control tick.
//!
//! candle's conv2d (im2col, then a GEMM sized for batches) and its matmul cost 3.4 ms for one
//! sample on one core, over the 2 ms the control loop allows next to the costmap. Here the
//! activations are channels-last, so each convolution is one vectorized loop over output pixels
//! (`kernels::conv_relu`), and the weights are packed for that layout once, at construction:
//! conv weights from OIHW to `[ky][kx][ci][co]`, and the first fusion layer's columns from torch's
//! NCHW flatten (`c·144 + h·12 + w`) to channels-last order (`(h·12 + w)·64 + c`).
//!
//! That fusion layer holds 4.75 M of the 4.89 M weights and reads each once per forward, so it is
//! memory-bound: its weights are kept in f16 whenever that is lossless (every one exactly
//! representable, as in the shipped f16 actor), halving the bytes read, and in f32 otherwise.
//! Results equal the lab's candle forward up to summation order.

use super::kernels::{self, Isa, conv_out};
use super::{ACTION_DIM, CNN_FEATURES, CNN_SIDE, NetworkWeights, PolicyError};
use crate::costmap::{CELLS, GRID};

const C1: usize = 32;
const C2: usize = 64;
const C3: usize = 64;
const SIDE1: usize = conv_out(GRID, 8, 4);
const SIDE2: usize = conv_out(SIDE1, 4, 2);
const _: () =
    assert!(conv_out(SIDE2, 3, 1) == CNN_SIDE && C3 * CNN_SIDE * CNN_SIDE == CNN_FEATURES);
const STATE_WIDTH: usize = 64;
const FUSION_IN: usize = CNN_FEATURES + STATE_WIDTH;
const HIDDEN1: usize = 512;
const HIDDEN2: usize = 128;

/// How the first fusion layer's weights are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FusionPrecision {
    /// Every weight was exactly representable in f16 (an f16 checkpoint, such as the shipped one).
    F16,
    /// The weights as given, in f32.
    F32,
}

enum FusionWeights {
    F16(Vec<u16>),
    F32(Vec<f32>),
}

struct Dense {
    weights: Vec<f32>,
    bias: Vec<f32>,
}

/// Activations, allocated once: a forward allocates nothing.
struct Scratch {
    conv1: Vec<f32>,
    conv2: Vec<f32>,
    /// The fusion layer's input: CNN features (channels-last), then the goal features.
    features: Vec<f32>,
    state: Vec<f32>,
    hidden1: Vec<f32>,
    hidden2: Vec<f32>,
}

/// The actor packed for batch-1 inference on the CPU (see the module docs).
pub struct CpuActor {
    isa: Isa,
    conv1: (Vec<f32>, [f32; C1]),
    conv2: (Vec<f32>, [f32; C2]),
    conv3: (Vec<f32>, [f32; C3]),
    state: [Dense; 2],
    fusion0: (FusionWeights, Vec<f32>),
    fusion1: Dense,
    fusion2: Dense,
    scratch: Scratch,
}

/// A tensor's values; [`NetworkWeights`] checked every shape when it was loaded.
fn read(weights: &NetworkWeights, name: &str) -> Result<Vec<f32>, PolicyError> {
    weights
        .get(name)
        .map(<[f32]>::to_vec)
        .ok_or_else(|| PolicyError::NotAnActor {
            tensor: name.to_string(),
        })
}

/// OIHW → `[ky][kx][ci][co]`, with the bias as an array of `CO`.
fn conv<const CI: usize, const CO: usize, const K: usize>(
    weights: &NetworkWeights,
    name: &str,
) -> Result<(Vec<f32>, [f32; CO]), PolicyError> {
    let oihw = read(weights, &format!("{name}.weight"))?;
    let mut packed = vec![0f32; oihw.len()];
    for o in 0..CO {
        for i in 0..CI {
            for tap in 0..K * K {
                packed[(tap * CI + i) * CO + o] = oihw[(o * CI + i) * K * K + tap];
            }
        }
    }
    let bias = read(weights, &format!("{name}.bias"))?;
    Ok((packed, bias.try_into().expect("shape checked when loaded")))
}

fn dense(weights: &NetworkWeights, name: &str) -> Result<Dense, PolicyError> {
    Ok(Dense {
        weights: read(weights, &format!("{name}.weight"))?,
        bias: read(weights, &format!("{name}.bias"))?,
    })
}

impl CpuActor {
    /// Packs an actor's weights (an error if `weights` are a critic's).
    pub fn new(weights: &NetworkWeights) -> Result<Self, PolicyError> {
        if weights.out_dim() != ACTION_DIM {
            return Err(PolicyError::NotAnActor {
                tensor: "net_fusion.4.weight".into(),
            });
        }
        let t = weights;
        let nchw = read(t, "net_fusion.0.weight")?;
        let plane = CNN_SIDE * CNN_SIDE;
        let mut fusion = vec![0f32; nchw.len()];
        for (row_out, row_in) in fusion
            .chunks_exact_mut(FUSION_IN)
            .zip(nchw.chunks_exact(FUSION_IN))
        {
            for c in 0..C3 {
                for p in 0..plane {
                    row_out[p * C3 + c] = row_in[c * plane + p];
                }
            }
            row_out[CNN_FEATURES..].copy_from_slice(&row_in[CNN_FEATURES..]);
        }
        let halves: Vec<half::f16> = fusion.iter().map(|&w| half::f16::from_f32(w)).collect();
        let lossless = halves.iter().zip(&fusion).all(|(h, &w)| h.to_f32() == w);
        let fusion = if lossless {
            FusionWeights::F16(halves.into_iter().map(half::f16::to_bits).collect())
        } else {
            FusionWeights::F32(fusion)
        };
        Ok(CpuActor {
            isa: Isa::detect(),
            conv1: conv::<1, C1, 8>(t, "net_cnn.0")?,
            conv2: conv::<C1, C2, 4>(t, "net_cnn.2")?,
            conv3: conv::<C2, C3, 3>(t, "net_cnn.4")?,
            state: [dense(t, "net_state.0")?, dense(t, "net_state.2")?],
            fusion0: (fusion, read(t, "net_fusion.0.bias")?),
            fusion1: dense(t, "net_fusion.2")?,
            fusion2: dense(t, "net_fusion.4")?,
            scratch: Scratch {
                conv1: vec![0.0; SIDE1 * SIDE1 * C1],
                conv2: vec![0.0; SIDE2 * SIDE2 * C2],
                features: vec![0.0; FUSION_IN],
                state: vec![0.0; STATE_WIDTH],
                hidden1: vec![0.0; HIDDEN1],
                hidden2: vec![0.0; HIDDEN2],
            },
        })
    }

    /// How the first fusion layer is stored.
    pub fn fusion_precision(&self) -> FusionPrecision {
        match self.fusion0.0 {
            FusionWeights::F16(_) => FusionPrecision::F16,
            FusionWeights::F32(_) => FusionPrecision::F32,
        }
    }

    /// The loops in use: `"avx2+fma"` or `"portable"`.
    pub fn instruction_set(&self) -> &'static str {
        self.isa.name()
    }

    /// The mean action in [−1, 1]² for one policy-orientation costmap (`GRID²` cells, row-major)
    /// and one encoded goal.
    pub fn forward(&mut self, costmap: &[f32], goal: [f32; 2]) -> Result<[f32; 2], PolicyError> {
        if costmap.len() != CELLS {
            return Err(PolicyError::InputShape {
                name: "costmap",
                expected: format!("{CELLS} cells"),
                got: vec![costmap.len()],
            });
        }
        let (isa, s) = (self.isa, &mut self.scratch);
        // One input channel: the row-major costmap is already channels-last.
        kernels::conv_relu::<1, C1, 8, 4>(
            isa,
            costmap,
            GRID,
            &self.conv1.0,
            &self.conv1.1,
            &mut s.conv1,
        );
        kernels::conv_relu::<C1, C2, 4, 2>(
            isa,
            &s.conv1,
            SIDE1,
            &self.conv2.0,
            &self.conv2.1,
            &mut s.conv2,
        );
        let (cnn, goal_features) = s.features.split_at_mut(CNN_FEATURES);
        kernels::conv_relu::<C2, C3, 3, 1>(isa, &s.conv2, SIDE2, &self.conv3.0, &self.conv3.1, cnn);
        let [s0, s1] = &self.state;
        kernels::dense(isa, &s0.weights, &s0.bias, &goal, &mut s.state, true);
        kernels::dense(isa, &s1.weights, &s1.bias, &s.state, goal_features, true);
        let (weights, bias) = &self.fusion0;
        match weights {
            FusionWeights::F16(w) => {
                kernels::dense_f16(isa, w, bias, &s.features, &mut s.hidden1, true)
            }
            FusionWeights::F32(w) => {
                kernels::dense(isa, w, bias, &s.features, &mut s.hidden1, true)
            }
        }
        let (f1, f2) = (&self.fusion1, &self.fusion2);
        kernels::dense(isa, &f1.weights, &f1.bias, &s.hidden1, &mut s.hidden2, true);
        let mut out = [0f32; ACTION_DIM];
        kernels::dense(isa, &f2.weights, &f2.bias, &s.hidden2, &mut out, false);
        Ok(out.map(f32::tanh))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wrong_costmap_size_is_an_error() {
        let mut cpu = CpuActor::new(&NetworkWeights::seeded(ACTION_DIM, 0)).unwrap();
        assert!(matches!(
            cpu.forward(&[0.0; 10], [0.0, 0.0]),
            Err(PolicyError::InputShape {
                name: "costmap",
                ..
            })
        ));
    }

    #[test]
    fn a_critic_is_not_an_actor() {
        assert!(matches!(
            CpuActor::new(&NetworkWeights::seeded(1, 0)),
            Err(PolicyError::NotAnActor { .. })
        ));
    }
}

/// Against the lab's candle forward, when the crate is built with it.
#[cfg(all(test, feature = "candle"))]
mod candle_tests {
    use candle_core::{Device, Tensor};

    use super::*;
    use crate::policy::Actor;

    fn inputs(batch: usize) -> (Vec<f32>, Vec<[f32; 2]>) {
        let maps = (0..batch * CELLS)
            .map(|k| {
                if (k * 7919) % 23 < 3 {
                    ((k % 7) as f32 + 1.0) / 7.0
                } else {
                    0.0
                }
            })
            .collect();
        let goals = (0..batch)
            .map(|b| [0.9 - 0.4 * b as f32, -0.3 + 0.25 * b as f32])
            .collect();
        (maps, goals)
    }

    fn candle_actions(actor: &Actor, maps: &[f32], goals: &[[f32; 2]]) -> Vec<Vec<f32>> {
        let dev = Device::Cpu;
        let b = goals.len();
        let costmap = Tensor::from_slice(maps, (b, 1, GRID, GRID), &dev).unwrap();
        let goal = Tensor::from_iter(goals.iter().flatten().copied(), &dev)
            .unwrap()
            .reshape((b, 2))
            .unwrap();
        actor.forward(&costmap, &goal).unwrap().to_vec2().unwrap()
    }

    fn assert_matches_candle(actor: &Actor, expect: FusionPrecision) {
        let (maps, goals) = inputs(3);
        let reference = candle_actions(actor, &maps, &goals);
        let mut cpu = CpuActor::new(&actor.weights().unwrap()).unwrap();
        assert_eq!(cpu.fusion_precision(), expect);
        let mut isas = vec![Isa::detect()];
        isas.push(Isa::portable());
        for isa in isas {
            cpu.isa = isa;
            for (k, want) in reference.iter().enumerate() {
                let got = cpu
                    .forward(&maps[k * CELLS..(k + 1) * CELLS], goals[k])
                    .unwrap();
                for (g, w) in got.iter().zip(want) {
                    assert!((g - w).abs() < 2e-6, "{}: {got:?} vs {want:?}", isa.name());
                }
            }
        }
        // Different inputs give different actions: the comparison is not vacuous.
        assert!(reference[0] != reference[1] && reference[1] != reference[2]);
    }

    #[test]
    fn f32_weights_match_the_candle_forward() {
        let actor = Actor::seeded(11, &Device::Cpu).unwrap();
        assert_matches_candle(&actor, FusionPrecision::F32);
    }

    #[test]
    fn f16_representable_weights_are_stored_in_f16_and_match_the_candle_forward() {
        let rounded =
            NetworkWeights::seeded(ACTION_DIM, 12).map_values(|v| half::f16::from_f32(v).to_f32());
        let actor = Actor::from_weights(&rounded, &Device::Cpu).unwrap();
        assert_matches_candle(&actor, FusionPrecision::F16);
    }
}
