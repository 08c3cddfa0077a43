//! Dynamic window approach (`evaluate_classical.py:419-511`): every (v, ω) of a 9 × 21 grid is
//! rolled out for 1.5 s; live rollouts are scored on heading, clearance, speed and progress.

use nalgebra::Vector2;

use super::{MAX_V, MAX_W, Planner, occupancy, wrap};

const N_V: usize = 9;
const N_W: usize = 21;
const STEPS: usize = 15;
const DT: f64 = 0.1;

/// The DWA planner (stateless).
#[derive(Debug, Clone, Default)]
pub struct Dwa;

/// Rolls `(v, w)` (normalised) forward with the planners' forward Euler model; calls
/// `visit(x, y, θ)` after each step and stops when it returns false. Returns the last pose.
pub(crate) fn rollout(
    v: f64,
    w: f64,
    steps: usize,
    dt: f64,
    mut visit: impl FnMut(f64, f64, f64) -> bool,
) -> (f64, f64, f64) {
    let (mut x, mut y, mut th) = (0.0f64, 0.0f64, 0.0f64);
    for _ in 0..steps {
        x += v * MAX_V * th.cos() * dt;
        y += v * MAX_V * th.sin() * dt;
        th += w * MAX_W * dt;
        if !visit(x, y, th) {
            break;
        }
    }
    (x, y, th)
}

impl Planner for Dwa {
    fn reset(&mut self) {}

    fn act(&mut self, costmap: &[f32], goal: Vector2<f64>) -> [f32; 2] {
        let d0 = goal.norm();
        let mut best: Option<(f64, f64, f64)> = None;
        for i in 0..N_V {
            let v = i as f64 / (N_V - 1) as f64;
            for j in 0..N_W {
                let w = -1.0 + 2.0 * j as f64 / (N_W - 1) as f64;
                let (mut alive, mut min_clear) = (true, 1.0f64);
                let (x, y, th) =
                    rollout(v, w, STEPS, DT, |x, y, _| match occupancy(costmap, x, y) {
                        Some(occ) if occ <= 0.5 => {
                            min_clear = min_clear.min(1.0 - occ);
                            true
                        }
                        _ => {
                            alive = false;
                            false
                        }
                    });
                if !alive {
                    continue;
                }
                let heading =
                    1.0 - wrap((goal.y - y).atan2(goal.x - x) - th).abs() / std::f64::consts::PI;
                let d_end = (goal - Vector2::new(x, y)).norm();
                let score =
                    3.0 * heading + 2.0 * min_clear + 0.5 * v + 1.5 * (d0 - d_end) / d0.max(0.1);
                if best.is_none_or(|(s, _, _)| score > s) {
                    best = Some((score, v, w));
                }
            }
        }
        best.map_or([0.1, 0.0], |(_, v, w)| [v as f32, w as f32])
    }
}
