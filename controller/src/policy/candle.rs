//! The policy networks in candle (feature `candle`): the same actor and critic as
//! [`NetworkWeights`] describes, built from differentiable ops (gather, matmul, relu, tanh, cat) so
//! the lab trains them on a `VarMap`, and so the actor runs batched on a GPU (feature `cuda`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder, VarMap};

use super::{ACTION_DIM, CNN_FEATURES, CNN_SIDE, NetworkWeights, PolicyError, STATE_DIM};
use crate::costmap::GRID;

fn ctx(context: &'static str) -> impl FnOnce(candle_core::Error) -> PolicyError {
    move |source| PolicyError::Candle { context, source }
}

/// Seeded weights for one network as candle tensors ([`NetworkWeights::seeded`]); `out_dim` as in
/// [`super::parameter_shapes`].
pub fn seeded_parameters(
    out_dim: usize,
    seed: u64,
    device: &Device,
) -> Result<HashMap<String, Tensor>, PolicyError> {
    NetworkWeights::seeded(out_dim, seed)
        .iter()
        .map(|(name, shape, values)| {
            Tensor::from_slice(values, shape.as_slice(), device)
                .map(|t| (name, t))
                .map_err(ctx("seeded init"))
        })
        .collect()
}

/// Puts seeded weights into `varmap` under `prefix` (e.g. `"policy"`, `"value"`, or `""`), so a
/// network built with `VarBuilder::from_varmap` starts from them and its gradients reach the vars.
pub fn seed_varmap(
    varmap: &VarMap,
    prefix: &str,
    out_dim: usize,
    seed: u64,
    device: &Device,
) -> Result<(), PolicyError> {
    let tensors = seeded_parameters(out_dim, seed, device)?;
    let mut data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    for (name, t) in tensors {
        let full = if prefix.is_empty() {
            name
        } else {
            format!("{prefix}.{name}")
        };
        data.insert(full, Var::from_tensor(&t).map_err(ctx("seeded varmap"))?);
    }
    Ok(())
}

/// The part shared in shape (never in weights) by actor and critic.
struct Trunk {
    cnn: [Conv2d; 3],
    /// Patch gathers of the three convolutions (see [`Patches`]).
    patches: [Patches; 3],
    state: [Linear; 2],
    fusion: [Linear; 3],
}

/// One convolution as a gather and a matmul. candle's conv2d backward computes the input
/// gradient with a naive transposed convolution (even for the costmap, which needs none) and made
/// a behaviour-cloning step 12× slower than its forward; a gather (`index_select`, whose backward
/// is an `index_add`) and a matmul (gemm both ways) give the same values with fast gradients.
///
/// Activations between convolutions are channels-last, `[B, side·side·channels]`; `index[p·cols
/// + (ci·K + ky)·K + kx]` is the input element under kernel tap (ci, ky, kx) of output pixel p, so
/// the gathered patches multiply the weights in torch's `[co, ci, ky, kx]` layout as they are.
struct Patches {
    index: Tensor,
    pixels: usize,
    cols: usize,
}

impl Patches {
    fn new(
        side: usize,
        channels: usize,
        kernel: usize,
        stride: usize,
        device: &Device,
    ) -> candle_core::Result<Self> {
        let side_out = (side - kernel) / stride + 1;
        let cols = channels * kernel * kernel;
        let mut index = Vec::with_capacity(side_out * side_out * cols);
        for oy in 0..side_out {
            for ox in 0..side_out {
                for ci in 0..channels {
                    for ky in 0..kernel {
                        for kx in 0..kernel {
                            let (y, x) = (oy * stride + ky, ox * stride + kx);
                            index.push(((y * side + x) * channels + ci) as u32);
                        }
                    }
                }
            }
        }
        Ok(Self {
            index: Tensor::from_vec(index, side_out * side_out * cols, device)?,
            pixels: side_out * side_out,
            cols,
        })
    }

    /// `relu(conv(x) + b)`, channels-last in and out.
    fn conv_relu(&self, x: &Tensor, conv: &Conv2d) -> candle_core::Result<Tensor> {
        let b = x.dim(0)?;
        let out_channels = conv.weight().dim(0)?;
        let patches = x
            .index_select(&self.index, 1)?
            .reshape((b * self.pixels, self.cols))?;
        let weight = conv.weight().reshape((out_channels, self.cols))?;
        let mut y = patches.matmul(&weight.t()?)?;
        if let Some(bias) = conv.bias() {
            y = y.broadcast_add(bias)?;
        }
        y.relu()?.reshape((b, self.pixels * out_channels))
    }
}

impl Trunk {
    fn new(vb: &VarBuilder, out_dim: usize) -> candle_core::Result<Self> {
        let conv = |name: &str, i, o, k, stride| {
            let cfg = Conv2dConfig {
                stride,
                ..Conv2dConfig::default()
            };
            candle_nn::conv2d(i, o, k, cfg, vb.pp(name))
        };
        let linear = |name: &str, i, o| candle_nn::linear(i, o, vb.pp(name));
        let dev = vb.device();
        Ok(Self {
            cnn: [
                conv("net_cnn.0", 1, 32, 8, 4)?,
                conv("net_cnn.2", 32, 64, 4, 2)?,
                conv("net_cnn.4", 64, 64, 3, 1)?,
            ],
            patches: [
                Patches::new(GRID, 1, 8, 4, dev)?,
                Patches::new(31, 32, 4, 2, dev)?,
                Patches::new(14, 64, 3, 1, dev)?,
            ],
            state: [
                linear("net_state.0", STATE_DIM, 64)?,
                linear("net_state.2", 64, 64)?,
            ],
            fusion: [
                linear("net_fusion.0", CNN_FEATURES + 64, 512)?,
                linear("net_fusion.2", 512, 128)?,
                linear("net_fusion.4", 128, out_dim)?,
            ],
        })
    }

    /// The last linear layer's output, before any head activation.
    fn forward(&self, costmap: &Tensor, goal: &Tensor) -> Result<Tensor, PolicyError> {
        check_inputs(costmap, goal)?;
        let run = || -> candle_core::Result<Tensor> {
            let b = costmap.dim(0)?;
            // One input channel: the costmap is already channels-last.
            let mut x = costmap.reshape((b, GRID * GRID))?;
            for (patches, conv) in self.patches.iter().zip(&self.cnn) {
                x = patches.conv_relu(&x, conv)?;
            }
            // Channels-last to torch's NCHW flatten: feature index c·144 + h·12 + w.
            let x = x
                .reshape((b, CNN_SIDE * CNN_SIDE, 64))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b, CNN_FEATURES))?;
            let mut s = goal.clone();
            for layer in &self.state {
                s = layer.forward(&s)?.relu()?;
            }
            let mut h = Tensor::cat(&[&x, &s], 1)?;
            for layer in &self.fusion[..2] {
                h = layer.forward(&h)?.relu()?;
            }
            self.fusion[2].forward(&h)
        };
        run().map_err(ctx("forward"))
    }

    /// From framework-free weights (copied onto `device`).
    fn from_weights(weights: &NetworkWeights, device: &Device) -> Result<Self, PolicyError> {
        let tensors = weights
            .iter()
            .map(|(name, shape, values)| {
                Tensor::from_slice(values, shape.as_slice(), device).map(|t| (name, t))
            })
            .collect::<candle_core::Result<HashMap<_, _>>>()
            .map_err(ctx("weights to tensors"))?;
        Self::new(
            &VarBuilder::from_tensors(tensors, DType::F32, device),
            weights.out_dim(),
        )
        .map_err(ctx("building the network"))
    }

    /// The weights back as framework-free values.
    fn weights(&self) -> Result<NetworkWeights, PolicyError> {
        let tensors = self
            .named_tensors()
            .into_iter()
            .map(|(name, t)| {
                t.to_dtype(DType::F32)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                    .map(|v| (name, v))
            })
            .collect::<candle_core::Result<_>>()
            .map_err(ctx("reading weights back"))?;
        Ok(NetworkWeights::from_parts(
            self.fusion[2].weight().dim(0).map_err(ctx("out dim"))?,
            tensors,
        ))
    }

    /// Weights and biases under their checkpoint names.
    fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let convs = ["net_cnn.0", "net_cnn.2", "net_cnn.4"]
            .into_iter()
            .zip(&self.cnn)
            .map(|(name, c)| (name, c.weight(), c.bias()));
        let linears = ["net_state.0", "net_state.2"]
            .into_iter()
            .zip(&self.state)
            .chain(
                ["net_fusion.0", "net_fusion.2", "net_fusion.4"]
                    .into_iter()
                    .zip(&self.fusion),
            )
            .map(|(name, l)| (name, l.weight(), l.bias()));
        convs
            .chain(linears)
            .flat_map(|(name, weight, bias)| {
                std::iter::once((format!("{name}.weight"), weight.clone()))
                    .chain(bias.map(|b| (format!("{name}.bias"), b.clone())))
            })
            .collect()
    }

    fn num_parameters(&self) -> usize {
        let convs = self
            .cnn
            .iter()
            .map(|c| c.weight().elem_count() + c.bias().map_or(0, Tensor::elem_count));
        let linears = self
            .state
            .iter()
            .chain(&self.fusion)
            .map(|l| l.weight().elem_count() + l.bias().map_or(0, Tensor::elem_count));
        convs.chain(linears).sum()
    }
}

fn check_inputs(costmap: &Tensor, goal: &Tensor) -> Result<(), PolicyError> {
    let c = costmap.dims();
    if c.len() != 4 || c[1] != 1 || c[2] != GRID || c[3] != GRID {
        return Err(PolicyError::InputShape {
            name: "costmap",
            expected: format!("[B, 1, {GRID}, {GRID}]"),
            got: c.to_vec(),
        });
    }
    let g = goal.dims();
    if g.len() != 2 || g[0] != c[0] || g[1] != STATE_DIM {
        return Err(PolicyError::InputShape {
            name: "goal",
            expected: format!("[{}, {STATE_DIM}]", c[0]),
            got: g.to_vec(),
        });
    }
    Ok(())
}

/// The actor `NavigationPolicy`: outputs the tanh mean of the action Gaussian.
pub struct Actor {
    trunk: Trunk,
}

impl Actor {
    /// Builds the actor from a var builder whose root holds `net_cnn.0.weight` etc.
    pub fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            trunk: Trunk::new(&vb, ACTION_DIM)?,
        })
    }

    /// The actor of `weights` on `device`.
    pub fn from_weights(weights: &NetworkWeights, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::from_weights(weights, device)?,
        })
    }

    /// Loads the actor from a safetensors file (`prefix` as for [`NetworkWeights::load`]).
    pub fn load(path: &Path, prefix: &str, device: &Device) -> Result<Self, PolicyError> {
        Self::from_weights(&NetworkWeights::load(path, prefix, ACTION_DIM)?, device)
    }

    /// The seeded untrained actor.
    pub fn seeded(seed: u64, device: &Device) -> Result<Self, PolicyError> {
        Self::from_weights(&NetworkWeights::seeded(ACTION_DIM, seed), device)
    }

    /// The hand-set pursuit actor ([`NetworkWeights::pursuit`]).
    pub fn pursuit(gain: f32, device: &Device) -> Result<Self, PolicyError> {
        Self::from_weights(&NetworkWeights::pursuit(gain), device)
    }

    /// Mean actions `[B, 2]` in [−1, 1] for costmaps `[B, 1, 128, 128]` (policy orientation) and
    /// encoded goals `[B, 2]`.
    pub fn forward(&self, costmap: &Tensor, goal: &Tensor) -> Result<Tensor, PolicyError> {
        self.trunk
            .forward(costmap, goal)?
            .tanh()
            .map_err(ctx("tanh"))
    }

    /// The mean action for one policy-orientation costmap (`GRID²` cells) and encoded goal, on
    /// `device`.
    pub(crate) fn act_one(
        &self,
        costmap: &[f32],
        goal: [f32; 2],
        device: &Device,
    ) -> Result<[f32; 2], PolicyError> {
        let costmap = Tensor::from_slice(costmap, (1, 1, GRID, GRID), device)
            .map_err(ctx("costmap tensor"))?;
        let goal = Tensor::from_slice(&goal, (1, 2), device).map_err(ctx("goal tensor"))?;
        let a = self
            .forward(&costmap, &goal)?
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(ctx("action readback"))?;
        Ok([a[0], a[1]])
    }

    /// Weights and biases in the network.
    pub fn num_parameters(&self) -> usize {
        self.trunk.num_parameters()
    }

    /// Weights and biases under their checkpoint names (`net_cnn.0.weight`, …).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.trunk.named_tensors()
    }

    /// The weights as framework-free values (what [`super::CpuActor::new`] packs).
    pub fn weights(&self) -> Result<NetworkWeights, PolicyError> {
        self.trunk.weights()
    }
}

/// The critic `NavigationValue`: the state value, no output activation.
pub struct Critic {
    trunk: Trunk,
}

impl Critic {
    /// Builds the critic from a var builder whose root holds `net_cnn.0.weight` etc.
    pub fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            trunk: Trunk::new(&vb, 1)?,
        })
    }

    /// Loads the critic from a safetensors file (`prefix` as for [`NetworkWeights::load`], e.g.
    /// `"value"`).
    pub fn load(path: &Path, prefix: &str, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::from_weights(&NetworkWeights::load(path, prefix, 1)?, device)?,
        })
    }

    /// The seeded untrained critic.
    pub fn seeded(seed: u64, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::from_weights(&NetworkWeights::seeded(1, seed), device)?,
        })
    }

    /// Values `[B, 1]`.
    pub fn forward(&self, costmap: &Tensor, goal: &Tensor) -> Result<Tensor, PolicyError> {
        self.trunk.forward(costmap, goal)
    }

    /// Weights and biases in the network.
    pub fn num_parameters(&self) -> usize {
        self.trunk.num_parameters()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::costmap::CELLS;
    use crate::policy::{ACTOR_PARAMETERS, CRITIC_PARAMETERS, parameter_shapes};

    #[test]
    fn parameter_counts_match_the_paper_code() {
        let dev = Device::Cpu;
        assert_eq!(
            Actor::seeded(0, &dev).unwrap().num_parameters(),
            ACTOR_PARAMETERS
        );
        assert_eq!(
            Critic::seeded(0, &dev).unwrap().num_parameters(),
            CRITIC_PARAMETERS
        );
        let listed: usize = parameter_shapes(2)
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        assert_eq!(listed, ACTOR_PARAMETERS);
    }

    #[test]
    fn batch_forward_is_bounded_and_per_sample() {
        let dev = Device::Cpu;
        let actor = Actor::seeded(3, &dev).unwrap();
        let mut maps = vec![0.0f32; 3 * CELLS];
        maps[CELLS + 40 * GRID + 60] = 1.0;
        maps[2 * CELLS..].iter_mut().for_each(|v| *v = 0.5);
        let costmap = Tensor::from_vec(maps, (3, 1, GRID, GRID), &dev).unwrap();
        let goal = Tensor::from_vec(vec![0.5f32, 0.0, 0.5, 0.0, -0.3, 0.8], (3, 2), &dev).unwrap();
        let a = actor
            .forward(&costmap, &goal)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(a.len(), 3);
        assert!(a.iter().flatten().all(|v| v.abs() < 1.0));
        assert_ne!(a[0], a[1]);
        // Batch rows are independent: sample 2 alone gives the same answer.
        let one = actor
            .forward(
                &costmap.narrow(0, 2, 1).unwrap(),
                &goal.narrow(0, 2, 1).unwrap(),
            )
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!((one[0][0] - a[2][0]).abs() < 1e-5 && (one[0][1] - a[2][1]).abs() < 1e-5);
    }

    /// The trunk through candle's own conv2d, as it was before the gather form.
    fn conv2d_forward(t: &Trunk, costmap: &Tensor, goal: &Tensor) -> Tensor {
        let mut x = costmap.clone();
        for conv in &t.cnn {
            x = conv.forward(&x).unwrap().relu().unwrap();
        }
        let mut s = goal.clone();
        for layer in &t.state {
            s = layer.forward(&s).unwrap().relu().unwrap();
        }
        let mut h = Tensor::cat(&[&x.flatten_from(1).unwrap(), &s], 1).unwrap();
        for layer in &t.fusion[..2] {
            h = layer.forward(&h).unwrap().relu().unwrap();
        }
        t.fusion[2].forward(&h).unwrap()
    }

    /// Two deterministic costmaps with `levels` grey levels.
    fn pattern_costmap(levels: usize, dev: &Device) -> Tensor {
        let values = (0..2 * CELLS)
            .map(|k| ((k * 7919) % levels) as f32 / levels as f32)
            .collect();
        Tensor::from_vec(values, (2, 1, GRID, GRID), dev).unwrap()
    }

    fn max_abs(t: &Tensor) -> f32 {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn gather_convolutions_match_candle_conv2d_in_values_and_gradients() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        seed_varmap(&varmap, "", ACTION_DIM, 5, &dev).unwrap();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let trunk = Trunk::new(&vb, ACTION_DIM).unwrap();
        let costmap = pattern_costmap(17, &dev);
        let goal = Tensor::from_vec(vec![0.4f32, -0.2, -0.7, 0.9], (2, 2), &dev).unwrap();
        let ours = trunk.forward(&costmap, &goal).unwrap();
        let reference = conv2d_forward(&trunk, &costmap, &goal);
        assert!(max_abs(&(&ours - &reference).unwrap()) < 1e-5);
        let loss = |y: &Tensor| y.sqr().unwrap().sum_all().unwrap();
        let g_ours = loss(&ours).backward().unwrap();
        let g_ref = loss(&reference).backward().unwrap();
        let data = varmap.data().lock().unwrap();
        for (name, var) in data.iter() {
            let a = g_ours.get(var.as_tensor()).unwrap();
            let b = g_ref.get(var.as_tensor()).unwrap();
            let scale = max_abs(b);
            let err = max_abs(&(a - b).unwrap());
            assert!(
                err <= 1e-4 * scale.max(1e-6),
                "{name}: |Δgrad| {err} vs max |grad| {scale}"
            );
        }
    }

    #[test]
    fn bad_input_shapes_are_errors() {
        let dev = Device::Cpu;
        let actor = Actor::seeded(0, &dev).unwrap();
        let costmap = Tensor::zeros((2, 1, 64, 64), DType::F32, &dev).unwrap();
        let goal = Tensor::zeros((2, 2), DType::F32, &dev).unwrap();
        assert!(matches!(
            actor.forward(&costmap, &goal),
            Err(PolicyError::InputShape {
                name: "costmap",
                ..
            })
        ));
        let costmap = Tensor::zeros((2, 1, GRID, GRID), DType::F32, &dev).unwrap();
        let goal = Tensor::zeros((3, 2), DType::F32, &dev).unwrap();
        assert!(matches!(
            actor.forward(&costmap, &goal),
            Err(PolicyError::InputShape { name: "goal", .. })
        ));
    }

    #[test]
    fn gradients_reach_every_actor_and_critic_weight() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        seed_varmap(&varmap, "policy", ACTION_DIM, 1, &dev).unwrap();
        seed_varmap(&varmap, "value", 1, 2, &dev).unwrap();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let actor = Actor::new(vb.pp("policy")).unwrap();
        let critic = Critic::new(vb.pp("value")).unwrap();
        assert_eq!(
            varmap.all_vars().len(),
            32,
            "no vars were created beyond the seeded ones"
        );
        let costmap = pattern_costmap(13, &dev);
        let goal = Tensor::from_vec(vec![0.4f32, -0.2, 0.1, 0.9], (2, 2), &dev).unwrap();
        let a = actor.forward(&costmap, &goal).unwrap();
        let v = critic.forward(&costmap, &goal).unwrap();
        let loss =
            (a.sqr().unwrap().sum_all().unwrap() + v.sqr().unwrap().sum_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let data = varmap.data().lock().unwrap();
        for (name, var) in data.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{name}: |grad|² = {norm}");
        }
    }
}
