//! Model predictive path integral control (`evaluate_classical.py:517-641`): 256 noisy control
//! sequences of 20 steps around the shifted previous optimum, exponentially weighted by cost.
//! The paper code samples from an unseeded generator; ours is a seeded ChaCha8.

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{MAX_V, MAX_W, Planner, occupancy, wrap};

const K: usize = 256;
const T: usize = 20;
const DT: f64 = 0.1;
const LAMBDA: f64 = 10.0;
const SIGMA_V: f64 = 0.3;
const SIGMA_W: f64 = 0.5;
const W_GOAL: f64 = 5.0;
const W_OBS: f64 = 50.0;
const W_SPEED: f64 = 0.5;

/// The MPPI planner with its nominal sequence.
#[derive(Debug, Clone)]
pub struct Mppi {
    rng: ChaCha8Rng,
    nominal: Vec<[f64; 2]>,
    samples: Vec<[f64; 2]>,
    costs: Vec<f64>,
}

impl Mppi {
    /// A planner whose noise comes from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut m = Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            nominal: Vec::new(),
            samples: vec![[0.0; 2]; K * T],
            costs: vec![0.0; K],
        };
        m.reset();
        m
    }

    fn normal(&mut self) -> f64 {
        // Box–Muller: one standard normal from two uniforms.
        let u1: f64 = 1.0 - self.rng.random::<f64>();
        let u2: f64 = self.rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

impl Planner for Mppi {
    fn reset(&mut self) {
        self.nominal = vec![[0.5, 0.0]; T];
    }

    fn act(&mut self, costmap: &[f32], goal: Vector2<f64>) -> [f32; 2] {
        for k in 0..K {
            for t in 0..T {
                let v = (self.nominal[t][0] + SIGMA_V * self.normal()).clamp(0.0, 1.0);
                let w = (self.nominal[t][1] + SIGMA_W * self.normal()).clamp(-1.0, 1.0);
                self.samples[k * T + t] = [v, w];
            }
            let (mut x, mut y, mut th, mut cost) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
            for t in 0..T {
                let [v, w] = self.samples[k * T + t];
                x += v * MAX_V * th.cos() * DT;
                y += v * MAX_V * th.sin() * DT;
                th += w * MAX_W * DT;
                match occupancy(costmap, x, y) {
                    None => {
                        cost += 250.0;
                        break;
                    }
                    Some(occ) if occ > 0.5 => {
                        cost += 500.0;
                        break;
                    }
                    Some(occ) => cost += W_OBS * occ - W_SPEED * v,
                }
            }
            cost += W_GOAL * (goal - Vector2::new(x, y)).norm()
                + 2.0 * wrap((goal.y - y).atan2(goal.x - x) - th).abs();
            self.costs[k] = cost;
        }
        let min = self.costs.iter().copied().fold(f64::INFINITY, f64::min);
        let mut weights: Vec<f64> = self
            .costs
            .iter()
            .map(|c| (-(c - min) / LAMBDA).exp())
            .collect();
        let sum: f64 = weights.iter().sum();
        if sum < 1e-10 {
            weights.fill(1.0 / K as f64);
        } else {
            weights.iter_mut().for_each(|w| *w /= sum);
        }
        let mut optimum = vec![[0.0f64; 2]; T];
        for (k, w) in weights.iter().enumerate() {
            for (o, s) in optimum.iter_mut().zip(&self.samples[k * T..(k + 1) * T]) {
                o[0] += w * s[0];
                o[1] += w * s[1];
            }
        }
        let first = optimum[0];
        // The next nominal: shifted by one, the last element repeated.
        self.nominal = optimum[1..]
            .iter()
            .copied()
            .chain(std::iter::once(optimum[T - 1]))
            .collect();
        [
            first[0].clamp(0.0, 1.0) as f32,
            first[1].clamp(-1.0, 1.0) as f32,
        ]
    }
}
