//! The paper code's simplified timed elastic band (`evaluate_classical.py:647-754`): a 12-pose
//! band from the robot to a subgoal at most 2.72 m away, pushed off obstacles by the costmap's
//! central-difference gradient, then followed with a 0.4 m lookahead.
//!
//! **Sign fix.** The paper code adds the Laplacian b_{i−1} − 2b_i + b_{i+1} to the gradient and
//! then steps `band −= lr·grad`, which pulls poses *away* from their neighbours' midpoint
//! (anti-smoothing, `docs/conventions.md#classical-planners`). Here the path and smoothness terms enter the gradient
//! with the opposite sign, so the step moves each pose toward the midpoint. `paper_sign`
//! restores the original behaviour for comparison.

use std::f64::consts::FRAC_PI_3;

use nalgebra::Vector2;

use super::{Planner, RANGE_M, occupancy};

const POSES: usize = 12;
const ITERATIONS: usize = 30;
const LR: f64 = 0.03;
const W_OBSTACLE: f64 = 8.0;
const W_PATH: f64 = 1.0;
const W_SMOOTH: f64 = 2.0;
const DELTA: f64 = 0.05;
const LOOKAHEAD_M: f64 = 0.4;

/// The TEB planner.
#[derive(Debug, Clone, Default)]
pub struct Teb {
    /// Reproduce the paper code's anti-smoothing sign (default false: fixed).
    pub paper_sign: bool,
}

impl Teb {
    /// The optimised band for `goal` (robot frame, m).
    pub fn band(&self, costmap: &[f32], goal: Vector2<f64>) -> Vec<Vector2<f64>> {
        let reach = 0.85 * RANGE_M;
        let dist = goal.norm();
        let sub = if dist > reach {
            goal * (reach / dist)
        } else {
            goal
        };
        let mut band: Vec<Vector2<f64>> = (0..POSES)
            .map(|i| sub * (i as f64 / (POSES - 1) as f64))
            .collect();
        let occ = |p: Vector2<f64>| occupancy(costmap, p.x, p.y).unwrap_or(1.0);
        let smooth_sign = if self.paper_sign { 1.0 } else { -1.0 };
        let mut grad = [Vector2::zeros(); POSES];
        for _ in 0..ITERATIONS {
            grad.iter_mut().for_each(|g| *g = Vector2::zeros());
            for i in 1..POSES - 1 {
                let p = band[i];
                if occupancy(costmap, p.x, p.y).is_some_and(|o| o > 0.1) {
                    let dx = occ(p + Vector2::new(DELTA, 0.0)) - occ(p - Vector2::new(DELTA, 0.0));
                    let dy = occ(p + Vector2::new(0.0, DELTA)) - occ(p - Vector2::new(0.0, DELTA));
                    grad[i] += Vector2::new(dx, dy) * (W_OBSTACLE / DELTA);
                }
                let laplacian = band[i - 1] - 2.0 * band[i] + band[i + 1];
                grad[i] += smooth_sign * (W_PATH + W_SMOOTH) * laplacian;
            }
            for i in 1..POSES - 1 {
                band[i] -= LR * grad[i];
            }
        }
        band
    }
}

impl Planner for Teb {
    fn reset(&mut self) {}

    fn act(&mut self, costmap: &[f32], goal: Vector2<f64>) -> [f32; 2] {
        let band = self.band(costmap, goal);
        let mut length = 0.0;
        let mut target = band[POSES - 1];
        for i in 1..POSES {
            length += (band[i] - band[i - 1]).norm();
            if length >= LOOKAHEAD_M {
                target = band[i];
                break;
            }
        }
        let phi = target.y.atan2(target.x);
        let w = (phi / FRAC_PI_3).clamp(-1.0, 1.0);
        let mut v = 0.8 * phi.cos().max(0.0);
        if occupancy(costmap, band[1].x, band[1].y).is_some_and(|o| o > 0.4) {
            v *= 0.3;
        }
        [v as f32, w as f32]
    }
}
