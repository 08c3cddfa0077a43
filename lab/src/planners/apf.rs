//! Artificial potential fields (`evaluate_classical.py:146-222`): unit attraction to the goal,
//! repulsion from every costmap cell above 0.3 within 1.5 m, steer along the resulting force.

use std::f64::consts::FRAC_PI_2;

use nalgebra::Vector2;

use super::{CENTER, Planner, grid_to_local};
use navheads_controller::costmap::GRID;

/// Attraction gain.
const K_ATT: f64 = 1.0;
/// Repulsion gain.
const K_REP: f64 = 0.8;
/// Repulsion radius: 1.5 m = 30 cells.
const REP_CELLS: usize = 30;
const REP_RADIUS_M: f64 = 1.5;

/// The APF planner (stateless).
#[derive(Debug, Clone, Default)]
pub struct Apf;

impl Planner for Apf {
    fn reset(&mut self) {}

    fn act(&mut self, costmap: &[f32], goal: Vector2<f64>) -> [f32; 2] {
        let dist = goal.norm();
        let mut force = if dist < 0.01 {
            Vector2::zeros()
        } else {
            goal / dist * K_ATT
        };
        for row in CENTER - REP_CELLS..=CENTER + REP_CELLS {
            for col in CENTER - REP_CELLS..=CENTER + REP_CELLS {
                let occ = f64::from(costmap[row * GRID + col]);
                if occ < 0.3 {
                    continue;
                }
                let obs = grid_to_local(col, row);
                let d = obs.norm().max(0.05);
                let mut m = K_REP * occ * (1.0 / d - 1.0 / REP_RADIUS_M);
                if m < 0.0 {
                    continue;
                }
                m /= d;
                force += m * (-obs / d);
            }
        }
        let phi = force.y.atan2(force.x);
        let w = (phi / FRAC_PI_2).clamp(-1.0, 1.0);
        let mut v = 0.8 * phi.cos().max(0.0);
        let near = (59..69)
            .flat_map(|r| (59..69).map(move |c| (r, c)))
            .map(|(r, c)| costmap[r * GRID + c])
            .fold(0.0f32, f32::max);
        if near > 0.5 {
            v *= 0.3;
        }
        [v as f32, w as f32]
    }
}
