//! PPO as skrl 1.4 runs it with the paper's settings (`docs/conventions.md#ppo`, the paper's Table 7): GAE, the clipped
//! surrogate, a value loss on standardised returns, an entropy bonus, gradient-norm clipping and
//! the KL-adaptive learning rate.

use candle_core::{D, Tensor, Var};
use candle_nn::Optimizer;
use serde::{Deserialize, Serialize};

use navheads_controller::config::{Check, ConfigError};

/// PPO hyper-parameters; defaults are the paper code's (`train_single.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Steps per environment per rollout. Default 96.
    pub rollouts: usize,
    /// Passes over each rollout. Default 5.
    pub learning_epochs: usize,
    /// Mini-batches per pass. Default 4.
    pub mini_batches: usize,
    /// γ. Default 0.99 (the paper code; Table 7 says 0.96).
    pub discount: f64,
    /// GAE λ. Default 0.95.
    pub lambda: f64,
    /// Initial learning rate. Default 3e-4.
    pub learning_rate: f64,
    /// KL target of the adaptive learning rate. Default 0.008.
    pub kl_threshold: f64,
    /// Ratio clip ε. Default 0.2.
    pub ratio_clip: f64,
    /// Entropy loss scale. Default 0.01.
    pub entropy_scale: f64,
    /// Value loss scale. Default 1.0.
    pub value_scale: f64,
    /// Global gradient-norm clip. Default 1.0.
    pub grad_norm_clip: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            rollouts: 96,
            learning_epochs: 5,
            mini_batches: 4,
            discount: 0.99,
            lambda: 0.95,
            learning_rate: 3e-4,
            kl_threshold: 0.008,
            ratio_clip: 0.2,
            entropy_scale: 0.01,
            value_scale: 1.0,
            grad_norm_clip: 1.0,
        }
    }
}

impl PpoConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("PpoConfig");
        c.positive("rollouts", self.rollouts as f64)?;
        c.positive("learning_epochs", self.learning_epochs as f64)?;
        c.positive("mini_batches", self.mini_batches as f64)?;
        c.fraction("discount", self.discount)?;
        c.fraction("lambda", self.lambda)?;
        c.positive("learning_rate", self.learning_rate)?;
        c.positive("kl_threshold", self.kl_threshold)?;
        c.positive("ratio_clip", self.ratio_clip)?;
        c.non_negative("entropy_scale", self.entropy_scale)?;
        c.non_negative("value_scale", self.value_scale)?;
        c.positive("grad_norm_clip", self.grad_norm_clip)
    }
}

/// GAE over a rollout laid out `[t][env]` (skrl's `compute_gae`): returns `(returns,
/// advantages)`, the advantages standardised over the whole rollout.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_values: &[f32],
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n = last_values.len();
    let t_len = rewards.len() / n.max(1);
    let mut adv = vec![0.0f32; rewards.len()];
    let (gamma, lambda) = (gamma as f32, lambda as f32);
    for (e, &last) in last_values.iter().enumerate() {
        let mut next_adv = 0.0f32;
        for t in (0..t_len).rev() {
            let i = t * n + e;
            let next_value = if t + 1 < t_len { values[i + n] } else { last };
            let not_done = if dones[i] { 0.0 } else { 1.0 };
            next_adv = rewards[i] - values[i] + gamma * not_done * (next_value + lambda * next_adv);
            adv[i] = next_adv;
        }
    }
    let returns: Vec<f32> = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    let mean = adv.iter().sum::<f32>() / adv.len().max(1) as f32;
    // torch.std: the unbiased estimate.
    let var = adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (adv.len().max(2) - 1) as f32;
    let std = var.sqrt();
    adv.iter_mut().for_each(|a| *a = (*a - mean) / (std + 1e-8));
    (returns, adv)
}

/// skrl's `RunningStandardScaler` for the value targets: running mean and variance, values
/// standardised and clipped to ±5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningScaler {
    /// Running mean.
    pub mean: f64,
    /// Running (population) variance.
    pub variance: f64,
    /// Samples seen (starts at 1e-4 as in skrl).
    pub count: f64,
}

impl Default for RunningScaler {
    fn default() -> Self {
        Self {
            mean: 0.0,
            variance: 1.0,
            count: 1e-4,
        }
    }
}

const SCALER_EPS: f64 = 1e-8;
const SCALER_CLIP: f64 = 5.0;

impl RunningScaler {
    /// Folds a batch into the running moments (parallel-variance update).
    pub fn update(&mut self, xs: &[f32]) {
        let n = xs.len() as f64;
        if n == 0.0 {
            return;
        }
        let mean = xs.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        // skrl uses the unbiased batch variance here.
        let var = xs
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / (n - 1.0).max(1.0);
        let delta = mean - self.mean;
        let total = self.count + n;
        let m2 = self.variance * self.count + var * n + delta * delta * self.count * n / total;
        self.mean += delta * n / total;
        self.variance = m2 / total;
        self.count = total;
    }

    /// Standardised and clipped.
    pub fn normalize(&self, x: f32) -> f32 {
        ((f64::from(x) - self.mean) / (self.variance.sqrt() + SCALER_EPS))
            .clamp(-SCALER_CLIP, SCALER_CLIP) as f32
    }

    /// Back to the reward scale.
    pub fn denormalize(&self, x: f32) -> f32 {
        (self.variance.sqrt() * f64::from(x).clamp(-SCALER_CLIP, SCALER_CLIP) + self.mean) as f32
    }
}

/// log π(a) of a diagonal Gaussian, summed over the action dimensions: `[B, 2]` → `[B]`.
pub fn log_prob(actions: &Tensor, mean: &Tensor, log_std: &Tensor) -> candle_core::Result<Tensor> {
    let log_std = log_std.clamp(-20.0, 2.0)?;
    let var = log_std.exp()?.sqr()?.broadcast_as(mean.shape())?;
    let z = actions.sub(mean)?.sqr()?.div(&(var * 2.0)?)?;
    let per_dim = z
        .neg()?
        .broadcast_sub(&log_std)?
        .affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln())?;
    per_dim.sum(D::Minus1)
}

/// Entropy of the diagonal Gaussian (a scalar, summed over dimensions).
pub fn entropy(log_std: &Tensor) -> candle_core::Result<Tensor> {
    log_std
        .clamp(-20.0, 2.0)?
        .affine(1.0, 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln())?
        .sum_all()
}

/// The three PPO losses and the KL estimate of one mini-batch.
pub struct Losses {
    /// −mean(min(r·A, clip(r)·A)).
    pub policy: Tensor,
    /// value_scale · mean((R − V)²).
    pub value: Tensor,
    /// −entropy_scale · H.
    pub entropy: Tensor,
    /// mean((r − 1) − log r): skrl's KL estimate.
    pub kl: f64,
}

/// PPO losses from new and old log-probabilities, advantages, predicted values and returns.
pub fn losses(
    cfg: &PpoConfig,
    new_logp: &Tensor,
    old_logp: &Tensor,
    advantages: &Tensor,
    values: &Tensor,
    returns: &Tensor,
    entropy: &Tensor,
) -> candle_core::Result<Losses> {
    let log_ratio = new_logp.sub(old_logp)?;
    let ratio = log_ratio.exp()?;
    let kl = ratio
        .affine(1.0, -1.0)?
        .sub(&log_ratio)?
        .mean_all()?
        .to_scalar::<f32>()?;
    let surrogate = advantages.mul(&ratio)?;
    let clipped = advantages.mul(&ratio.clamp(1.0 - cfg.ratio_clip, 1.0 + cfg.ratio_clip)?)?;
    let policy = surrogate.minimum(&clipped)?.mean_all()?.neg()?;
    let value = (returns.sub(values)?.sqr()?.mean_all()? * cfg.value_scale)?;
    let entropy = (entropy * -cfg.entropy_scale)?;
    Ok(Losses {
        policy,
        value,
        entropy,
        kl: f64::from(kl),
    })
}

/// skrl's `KLAdaptiveLR`: divide by 1.5 above twice the target, multiply below half of it.
pub fn kl_adapt(lr: f64, kl: f64, target: f64) -> f64 {
    if kl > target * 2.0 {
        (lr / 1.5).max(1e-6)
    } else if kl < target / 2.0 {
        (lr * 1.5).min(1e-2)
    } else {
        lr
    }
}

/// Backward, global-norm clip, optimizer step. Returns the norm before clipping.
pub fn clipped_step(
    opt: &mut candle_nn::AdamW,
    vars: &[Var],
    loss: &Tensor,
    max_norm: f64,
) -> candle_core::Result<f64> {
    let mut grads = loss.backward()?;
    let mut total = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = total.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    opt.step(&grads)?;
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn scaler_matches_the_batch_moments() {
        let mut s = RunningScaler::default();
        s.update(&[1.0, 2.0, 3.0, 4.0]);
        assert!((s.mean - 2.5).abs() < 1e-3);
        // Unbiased batch variance 1.6667, blended with the prior (count 1e-4, var 1).
        assert!((s.variance - 1.6667).abs() < 1e-3, "{}", s.variance);
        assert!((s.denormalize(s.normalize(3.0)) - 3.0).abs() < 1e-5);
        assert_eq!(s.normalize(1e6), 5.0);
    }

    #[test]
    fn gaussian_log_prob_and_entropy() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[0.5f32, -0.5]], &dev).unwrap();
        let m = Tensor::new(&[[0.0f32, 0.0]], &dev).unwrap();
        let ls = Tensor::new(&[0.0f32, (2.0f32).ln()], &dev).unwrap();
        let lp = log_prob(&a, &m, &ls).unwrap().to_vec1::<f32>().unwrap()[0];
        let c = -0.5 * (2.0 * std::f32::consts::PI).ln();
        let expect = (c - 0.125) + (c - 2.0f32.ln() - 0.25 / 8.0);
        assert!((lp - expect).abs() < 1e-5, "{lp} vs {expect}");
        let h = entropy(&ls).unwrap().to_scalar::<f32>().unwrap();
        let he = 2.0 * (0.5 - c) + 2.0f32.ln();
        assert!((h - he).abs() < 1e-5);
    }

    #[test]
    fn kl_schedule() {
        assert!((kl_adapt(3e-4, 0.02, 0.008) - 2e-4).abs() < 1e-12);
        assert!((kl_adapt(3e-4, 0.001, 0.008) - 4.5e-4).abs() < 1e-12);
        assert_eq!(kl_adapt(3e-4, 0.008, 0.008), 3e-4);
        assert_eq!(kl_adapt(1e-6, 1.0, 0.008), 1e-6);
    }
}
