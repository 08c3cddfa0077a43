//! The paper's RL policy (§3.5, hivla.md §A.1–A.3): a CNN over the costmap and an MLP over the
//! goal, fused into an actor (tanh mean of (v, ω)) and a separate critic of the same shape.
//!
//! Tensor names follow the paper code's `state_dict` (`net_cnn.{0,2,4}`, `net_state.{0,2}`,
//! `net_fusion.{0,2,4}`), so the authors' checkpoint, converted to safetensors, loads as it is.
//! Everything is built from differentiable candle ops (conv2d, matmul, relu, tanh, cat), so the
//! same modules built on a `VarMap` train. The robot's batch-1 forward on the CPU runs the same
//! weights through [`CpuActor`] instead, packed for that one case.

mod cpu;
mod kernels;

pub use cpu::{CpuActor, FusionPrecision};

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder, VarMap};
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::costmap::{CELLS, GRID};
use crate::init::uniform_fan_in;
use crate::kinematics::Twist;

/// Width of the goal input (x, y in the robot frame, encoded).
pub const STATE_DIM: usize = 2;
/// Width of the actor output (a₀ → v, a₁ → ω).
pub const ACTION_DIM: usize = 2;
/// Side of the last CNN feature map: 128 → 31 → 14 → 12 (hivla.md §A.1).
const CNN_SIDE: usize = 12;
/// Flattened CNN features, 64·12·12 = 9216.
const CNN_FEATURES: usize = 64 * CNN_SIDE * CNN_SIDE;
/// Parameters of the actor: 4,893,986 (hivla.md finding 3).
pub const ACTOR_PARAMETERS: usize = 4_893_986;
/// Parameters of the critic: 4,893,857.
pub const CRITIC_PARAMETERS: usize = 4_893_857;

/// Errors of loading and running the networks.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The weights file could not be read.
    #[error("reading policy weights {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A tensor is missing or mis-shaped in the weights (the message names it).
    #[error("loading policy weights {path}: {source}")]
    Load {
        path: PathBuf,
        source: candle_core::Error,
    },
    /// Inputs whose shapes do not fit the network.
    #[error("policy input {name}: expected {expected}, got {got:?}")]
    InputShape {
        name: &'static str,
        expected: String,
        got: Vec<usize>,
    },
    /// A configuration that does not validate.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A tensor operation failed.
    #[error("policy {context}: {source}")]
    Candle {
        context: &'static str,
        source: candle_core::Error,
    },
}

fn ctx(context: &'static str) -> impl FnOnce(candle_core::Error) -> PolicyError {
    move |source| PolicyError::Candle { context, source }
}

/// Names and shapes of one network's tensors, in a fixed order (the seeded init numbers them in
/// this order). `out_dim` is 2 for the actor and 1 for the critic.
pub fn parameter_shapes(out_dim: usize) -> Vec<(String, Vec<usize>)> {
    let conv = |name: &str, o: usize, i: usize, k: usize| {
        [
            (format!("{name}.weight"), vec![o, i, k, k]),
            (format!("{name}.bias"), vec![o]),
        ]
    };
    let linear = |name: &str, o: usize, i: usize| {
        [
            (format!("{name}.weight"), vec![o, i]),
            (format!("{name}.bias"), vec![o]),
        ]
    };
    [
        conv("net_cnn.0", 32, 1, 8),
        conv("net_cnn.2", 64, 32, 4),
        conv("net_cnn.4", 64, 64, 3),
        linear("net_state.0", 64, STATE_DIM),
        linear("net_state.2", 64, 64),
        linear("net_fusion.0", 512, CNN_FEATURES + 64),
        linear("net_fusion.2", 128, 512),
        linear("net_fusion.4", out_dim, 128),
    ]
    .into_iter()
    .flatten()
    .collect()
}

/// Seeded weights for one network (see [`crate::init`]); `out_dim` as in [`parameter_shapes`].
pub fn seeded_parameters(
    out_dim: usize,
    seed: u64,
    device: &Device,
) -> Result<HashMap<String, Tensor>, PolicyError> {
    let shapes = parameter_shapes(out_dim);
    shapes
        .iter()
        .enumerate()
        .map(|(index, (name, shape))| {
            let len: usize = shape.iter().product();
            // Weights and biases alternate; a bias shares the fan-in of the weight before it.
            let fan_in = shapes[index & !1].1[1..].iter().product::<usize>();
            let values = uniform_fan_in(seed, index as u64, len, fan_in);
            let t =
                Tensor::from_vec(values, shape.as_slice(), device).map_err(ctx("seeded init"))?;
            Ok((name.clone(), t))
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

    /// From a safetensors file (`prefix` as for [`Actor::load`]).
    fn load(
        path: &Path,
        prefix: &str,
        device: &Device,
        out_dim: usize,
    ) -> Result<Self, PolicyError> {
        let vb = read_weights(path, prefix, device)?;
        Self::new(&vb, out_dim).map_err(|source| PolicyError::Load {
            path: path.to_path_buf(),
            source,
        })
    }

    /// With seeded untrained weights.
    fn seeded(seed: u64, device: &Device, out_dim: usize) -> Result<Self, PolicyError> {
        let tensors = seeded_parameters(out_dim, seed, device)?;
        Self::new(
            &VarBuilder::from_tensors(tensors, DType::F32, device),
            out_dim,
        )
        .map_err(ctx("seeded"))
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

fn read_weights(
    path: &Path,
    prefix: &str,
    device: &Device,
) -> Result<VarBuilder<'static>, PolicyError> {
    let bytes = std::fs::read(path).map_err(|source| PolicyError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let vb =
        VarBuilder::from_buffered_safetensors(bytes, DType::F32, device).map_err(|source| {
            PolicyError::Load {
                path: path.to_path_buf(),
                source,
            }
        })?;
    Ok(if prefix.is_empty() { vb } else { vb.pp(prefix) })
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

    /// Loads the actor from a safetensors file; `prefix` selects a sub-tree (e.g. `"policy"`
    /// for a converted skrl checkpoint; `""` for a bare one). Extra tensors are ignored, as the
    /// paper's `load_state_dict(strict=False)` ignores `log_std_parameter`.
    pub fn load(path: &Path, prefix: &str, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::load(path, prefix, device, ACTION_DIM)?,
        })
    }

    /// The seeded untrained actor.
    pub fn seeded(seed: u64, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::seeded(seed, device, ACTION_DIM)?,
        })
    }

    /// A hand-set actor in the trained network's shape: a = tanh(`gain` · s) on the encoded goal
    /// s (a₀ from its x, a₁ from its y), the costmap ignored. It drives straight at the goal,
    /// reversing when the goal is behind, and avoids nothing; end-to-end tests and the demo use it
    /// where trained weights are not shipped, so the real pilot path runs with known behaviour.
    pub fn pursuit(gain: f32, device: &Device) -> Result<Self, PolicyError> {
        let mut tensors = HashMap::new();
        for (name, shape) in parameter_shapes(ACTION_DIM) {
            let len: usize = shape.iter().product();
            let cols = shape.get(1).copied().unwrap_or(1);
            let mut values = vec![0f32; len];
            let mut set = |row: usize, col: usize, v: f32| values[row * cols + col] = v;
            // ReLU layers carry ±x and ±y in units 0..4; the last layer recombines them.
            match name.as_str() {
                "net_state.0.weight" => {
                    for (unit, (axis, sign)) in [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)]
                        .into_iter()
                        .enumerate()
                    {
                        set(unit, axis, sign);
                    }
                }
                "net_state.2.weight" | "net_fusion.2.weight" => (0..4).for_each(|u| set(u, u, 1.0)),
                "net_fusion.0.weight" => (0..4).for_each(|u| set(u, CNN_FEATURES + u, 1.0)),
                "net_fusion.4.weight" => {
                    for (row, unit, sign) in [(0, 0, 1.0), (0, 1, -1.0), (1, 2, 1.0), (1, 3, -1.0)]
                    {
                        set(row, unit, sign * gain);
                    }
                }
                _ => {}
            }
            let t = Tensor::from_vec(values, shape.as_slice(), device).map_err(ctx("pursuit"))?;
            tensors.insert(name, t);
        }
        Self::new(VarBuilder::from_tensors(tensors, DType::F32, device)).map_err(ctx("pursuit"))
    }

    /// Mean actions `[B, 2]` in [−1, 1] for costmaps `[B, 1, 128, 128]` (policy orientation) and
    /// encoded goals `[B, 2]`.
    pub fn forward(&self, costmap: &Tensor, goal: &Tensor) -> Result<Tensor, PolicyError> {
        self.trunk
            .forward(costmap, goal)?
            .tanh()
            .map_err(ctx("tanh"))
    }

    /// Weights and biases in the network.
    pub fn num_parameters(&self) -> usize {
        self.trunk.num_parameters()
    }

    /// Weights and biases under their checkpoint names (`net_cnn.0.weight`, …).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.trunk.named_tensors()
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

    /// Loads the critic from a safetensors file (`prefix` as for [`Actor::load`], e.g. `"value"`).
    pub fn load(path: &Path, prefix: &str, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::load(path, prefix, device, 1)?,
        })
    }

    /// The seeded untrained critic.
    pub fn seeded(seed: u64, device: &Device) -> Result<Self, PolicyError> {
        Ok(Self {
            trunk: Trunk::seeded(seed, device, 1)?,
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

/// Observation encoding and action scaling around the actor. Defaults are the robot's
/// deployment values (hivla.md §A.2–A.3, `run.py`); [`PolicyConfig::simulation`] gives the
/// training ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Robot-frame goal coordinates are divided by this, then clamped to [−1, 1] (m).
    /// Default 20.0.
    pub goal_scale_m: f64,
    /// If set, an encoded goal with 1e−6 < ‖s‖ below this is rescaled to it, direction kept
    /// (unitless; training goals are 5–20 m, so near goals would look like "arrived").
    /// Default Some(0.25) (robot); None in simulation.
    pub min_goal_norm: Option<f64>,
    /// v = this · a₀ (m/s). Default 0.5.
    pub max_linear_velocity: f64,
    /// ω = this · a₁ (rad/s). Default 0.5 (robot); 1.0 in simulation.
    pub max_angular_velocity: f64,
    /// If set, |a₁| below this gives ω = 0 (unitless). Default Some(0.15) (robot); None in
    /// simulation.
    pub angular_dead_zone: Option<f64>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            goal_scale_m: 20.0,
            min_goal_norm: Some(0.25),
            max_linear_velocity: 0.5,
            max_angular_velocity: 0.5,
            angular_dead_zone: Some(0.15),
        }
    }
}

impl PolicyConfig {
    /// The values the policy was trained with in IsaacLab (`nav_env.py`).
    pub fn simulation() -> Self {
        Self {
            min_goal_norm: None,
            max_angular_velocity: 1.0,
            angular_dead_zone: None,
            ..Self::default()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("PolicyConfig");
        c.positive("goal_scale_m", self.goal_scale_m)?;
        if let Some(n) = self.min_goal_norm {
            c.fraction("min_goal_norm", n)?;
        }
        c.positive("max_linear_velocity", self.max_linear_velocity)?;
        c.positive("max_angular_velocity", self.max_angular_velocity)?;
        if let Some(d) = self.angular_dead_zone {
            c.non_negative("angular_dead_zone", d)?;
            c.less("angular_dead_zone", d, "1.0", 1.0)?;
        }
        Ok(())
    }

    /// The network's `state_obs` for a goal in the robot frame (hivla.md §A.2).
    pub fn encode_goal(&self, goal_in_robot: Vector2<f64>) -> [f32; 2] {
        let mut s = (goal_in_robot / self.goal_scale_m).map(|c| c.clamp(-1.0, 1.0));
        if let Some(min) = self.min_goal_norm {
            let norm = s.norm();
            if norm > 1e-6 && norm < min {
                s = (s * (min / norm)).map(|c| c.clamp(-1.0, 1.0));
            }
        }
        [s.x as f32, s.y as f32]
    }

    /// The velocity command for a mean action (hivla.md §A.3).
    pub fn scale_action(&self, action: [f32; 2]) -> Twist {
        let a0 = f64::from(action[0]).clamp(-1.0, 1.0);
        let mut a1 = f64::from(action[1]).clamp(-1.0, 1.0);
        if self.angular_dead_zone.is_some_and(|d| a1.abs() < d) {
            a1 = 0.0;
        }
        Twist::new(
            a0 * self.max_linear_velocity,
            a1 * self.max_angular_velocity,
        )
    }
}

/// The actor with its encoding, for one robot (batch 1).
pub struct Policy {
    backend: Backend,
    cfg: PolicyConfig,
}

enum Backend {
    /// The batch-1 CPU path.
    Cpu(Box<CpuActor>),
    /// candle on another device (CUDA, Metal).
    Device { actor: Box<Actor>, device: Device },
}

impl Policy {
    /// On the CPU the actor's weights are packed into a [`CpuActor`]. Fails if `cfg` does not
    /// validate.
    pub fn new(actor: Actor, cfg: PolicyConfig, device: Device) -> Result<Self, PolicyError> {
        cfg.validate()?;
        let backend = if device.is_cpu() {
            Backend::Cpu(Box::new(CpuActor::new(&actor)?))
        } else {
            Backend::Device {
                actor: Box::new(actor),
                device,
            }
        };
        Ok(Self { backend, cfg })
    }

    /// The configuration in use.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The command toward `goal_in_robot` (m, robot frame) on a policy-orientation costmap.
    pub fn act(
        &mut self,
        policy_input: &[f32],
        goal_in_robot: Vector2<f64>,
    ) -> Result<Twist, PolicyError> {
        let goal = self.cfg.encode_goal(goal_in_robot);
        let a = match &mut self.backend {
            Backend::Cpu(actor) => actor.forward(policy_input, goal)?,
            Backend::Device { actor, device } => {
                if policy_input.len() != CELLS {
                    return Err(PolicyError::InputShape {
                        name: "costmap",
                        expected: format!("{CELLS} cells"),
                        got: vec![policy_input.len()],
                    });
                }
                let costmap = Tensor::from_slice(policy_input, (1, 1, GRID, GRID), device)
                    .map_err(ctx("costmap tensor"))?;
                let goal = Tensor::from_slice(&goal, (1, 2), device).map_err(ctx("goal tensor"))?;
                let a = actor
                    .forward(&costmap, &goal)?
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(ctx("action readback"))?;
                [a[0], a[1]]
            }
        };
        Ok(self.cfg.scale_action(a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn goal_encoding_scale_clamp_and_minimum() {
        let cfg = PolicyConfig::default();
        assert_eq!(cfg.encode_goal(Vector2::new(10.0, -30.0)), [0.5, -1.0]);
        // 1 m ahead is 0.05 after scaling, raised to the 0.25 minimum norm.
        let s = cfg.encode_goal(Vector2::new(0.6, 0.8));
        assert!((s[0] - 0.15).abs() < 1e-6 && (s[1] - 0.2).abs() < 1e-6);
        assert_eq!(cfg.encode_goal(Vector2::zeros()), [0.0, 0.0]);
        let sim = PolicyConfig::simulation();
        let s = sim.encode_goal(Vector2::new(0.6, 0.8));
        assert!((s[0] - 0.03).abs() < 1e-6 && (s[1] - 0.04).abs() < 1e-6);
    }

    #[test]
    fn action_scaling_and_dead_zone() {
        let close = |t: Twist, v: f64, omega: f64| {
            assert!(
                (t.v - v).abs() < 1e-7 && (t.omega - omega).abs() < 1e-7,
                "{t:?}"
            );
        };
        let robot = PolicyConfig::default();
        close(robot.scale_action([0.8, 0.1]), 0.4, 0.0);
        close(robot.scale_action([-2.0, 0.6]), -0.5, 0.3);
        close(robot.scale_action([0.0, -0.2]), 0.0, -0.1);
        let sim = PolicyConfig::simulation();
        close(sim.scale_action([0.8, 0.1]), 0.4, 0.1);
        let bad = PolicyConfig {
            goal_scale_m: 0.0,
            ..PolicyConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().parameter, "goal_scale_m");
    }
}
