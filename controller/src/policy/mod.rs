//! The paper's RL policy (arXiv 2603.13782 §3.5; `docs/conventions.md#policy-network-and-tensor-names`):
//! a CNN over the costmap and an MLP over the goal, fused into an actor (tanh mean of (v, ω)) and
//! a separate critic of the same shape.
//!
//! Tensor names follow the paper code's `state_dict` (`net_cnn.{0,2,4}`, `net_state.{0,2}`,
//! `net_fusion.{0,2,4}`), so the authors' checkpoint, converted to safetensors, loads as it is.
//! The robot runs the actor at batch 1 on the CPU through [`CpuActor`], with no ML framework;
//! the feature `candle` adds the differentiable candle networks the lab trains ([`Actor`],
//! [`Critic`]) and `cuda` runs the actor on a GPU.

#[cfg(feature = "candle")]
mod candle;
mod cpu;
mod kernels;
mod weights;

#[cfg(feature = "candle")]
pub use candle::{Actor, Critic, seed_varmap, seeded_parameters};
pub use cpu::{CpuActor, FusionPrecision};
pub use weights::{NetworkWeights, PURSUIT_GAIN, SHIPPED_ACTOR};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::costmap::CELLS;
use crate::kinematics::Twist;
use crate::tensors::TensorError;

/// Width of the goal input (x, y in the robot frame, encoded).
pub const STATE_DIM: usize = 2;
/// Width of the actor output (a₀ → v, a₁ → ω).
pub const ACTION_DIM: usize = 2;
/// Side of the last CNN feature map: 128 → 31 → 14 → 12.
const CNN_SIDE: usize = 12;
/// Flattened CNN features, 64·12·12 = 9216.
const CNN_FEATURES: usize = 64 * CNN_SIDE * CNN_SIDE;
/// Parameters of the actor: 4,893,986, as the paper code's network has.
pub const ACTOR_PARAMETERS: usize = 4_893_986;
/// Parameters of the critic: 4,893,857.
pub const CRITIC_PARAMETERS: usize = 4_893_857;

/// Errors of loading and running the networks.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The weights file could not be read, or a tensor is missing or mis-shaped (named).
    #[error("policy weights: {0}")]
    Weights(#[from] TensorError),
    /// The weights are not an actor's (e.g. a critic's one-wide last layer).
    #[error("the weights are not an actor's: `{tensor}` is missing or has the wrong shape")]
    NotAnActor { tensor: String },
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
    /// A candle tensor operation failed.
    #[cfg(feature = "candle")]
    #[error("policy {context}: {source}")]
    Candle {
        context: &'static str,
        source: candle_core::Error,
    },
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

/// Observation encoding and action scaling around the actor. Defaults are the robot's
/// deployment values (`docs/conventions.md#action-scaling-and-the-angular-dead-zone`, the paper
/// code's `run.py`); [`PolicyConfig::simulation`] gives the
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

    /// The network's `state_obs` for a goal in the robot frame
    /// (`docs/conventions.md#goal-encoding-and-its-025-floor`).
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

    /// The velocity command for a mean action
    /// (`docs/conventions.md#action-scaling-and-the-angular-dead-zone`).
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
    #[cfg(feature = "candle")]
    Device {
        actor: Box<Actor>,
        device: candle_core::Device,
    },
}

impl Policy {
    /// The actor of `weights` on the CPU. Fails if `cfg` does not validate or the weights are
    /// not an actor's.
    pub fn new(weights: &NetworkWeights, cfg: PolicyConfig) -> Result<Self, PolicyError> {
        cfg.validate()?;
        Ok(Self {
            backend: Backend::Cpu(Box::new(CpuActor::new(weights)?)),
            cfg,
        })
    }

    /// The shipped actor on the CPU with the robot's encoding and scaling.
    pub fn shipped() -> Self {
        Self::new(&NetworkWeights::shipped_actor(), PolicyConfig::default())
            .expect("the shipped actor and the default config are valid (tested)")
    }

    /// The actor on `device`: packed for the CPU path when `device` is the CPU, run by candle
    /// otherwise.
    #[cfg(feature = "candle")]
    pub fn on_device(
        actor: Actor,
        cfg: PolicyConfig,
        device: candle_core::Device,
    ) -> Result<Self, PolicyError> {
        if device.is_cpu() {
            return Self::new(&actor.weights()?, cfg);
        }
        cfg.validate()?;
        Ok(Self {
            backend: Backend::Device {
                actor: Box::new(actor),
                device,
            },
            cfg,
        })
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
        if policy_input.len() != CELLS {
            return Err(PolicyError::InputShape {
                name: "costmap",
                expected: format!("{CELLS} cells"),
                got: vec![policy_input.len()],
            });
        }
        let goal = self.cfg.encode_goal(goal_in_robot);
        let a = match &mut self.backend {
            Backend::Cpu(actor) => actor.forward(policy_input, goal)?,
            #[cfg(feature = "candle")]
            Backend::Device { actor, device } => actor.act_one(policy_input, goal, device)?,
        };
        Ok(self.cfg.scale_action(a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_shapes_count_the_paper_networks() {
        let count = |out| {
            parameter_shapes(out)
                .iter()
                .map(|(_, s)| s.iter().product::<usize>())
                .sum::<usize>()
        };
        assert_eq!(count(ACTION_DIM), ACTOR_PARAMETERS);
        assert_eq!(count(1), CRITIC_PARAMETERS);
    }

    #[test]
    fn the_shipped_policy_drives_toward_an_open_goal() {
        let mut policy = Policy::shipped();
        let twist = policy
            .act(&vec![0.0; CELLS], Vector2::new(8.0, 0.0))
            .unwrap();
        assert!(twist.v > 0.1, "{twist:?}");
        assert!(policy.act(&[0.0; 3], Vector2::new(8.0, 0.0)).is_err());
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
