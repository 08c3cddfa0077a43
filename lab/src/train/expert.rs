//! The behaviour-cloning teacher: A* on the known map (a clearance grid of the true obstacles),
//! followed with a lookahead point. It sees what the policy cannot (the whole map), which is
//! what makes it a useful teacher for DAgger: from any state the learner reaches, it answers
//! the action that leads around the obstacles to the goal.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use navheads_controller::config::{Check, ConfigError};
use navheads_controller::geometry::{Pose2, wrap_angle};
use navheads_sim::Terrain;

/// Expert parameters (this project's choices, tuned on the training terrain).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExpertConfig {
    /// Planning grid cell (m). Default 0.1.
    pub resolution_m: f64,
    /// Cells closer than this to an obstacle are not entered (m): the robot's half-width 0.45
    /// plus a margin. Default 0.6.
    pub min_clearance_m: f64,
    /// Below this clearance a cell costs extra, growing quadratically (m). Default 1.4.
    pub comfort_clearance_m: f64,
    /// Weight of the clearance penalty (unitless). Default 6.
    pub clearance_weight: f64,
    /// Margin of the search window around start and goal (m). Default 8.
    pub window_margin_m: f64,
    /// Distance along the path to the steering target (m). Default 0.8.
    pub lookahead_m: f64,
    /// Control steps between replans. Default 10.
    pub replan_steps: usize,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.1,
            min_clearance_m: 0.6,
            comfort_clearance_m: 1.4,
            clearance_weight: 6.0,
            window_margin_m: 8.0,
            lookahead_m: 0.8,
            replan_steps: 10,
        }
    }
}

impl ExpertConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("ExpertConfig");
        c.positive("resolution_m", self.resolution_m)?;
        c.non_negative("min_clearance_m", self.min_clearance_m)?;
        c.less(
            "min_clearance_m",
            self.min_clearance_m,
            "comfort_clearance_m",
            self.comfort_clearance_m,
        )?;
        c.non_negative("clearance_weight", self.clearance_weight)?;
        c.positive("window_margin_m", self.window_margin_m)?;
        c.positive("lookahead_m", self.lookahead_m)?;
        c.positive("replan_steps", self.replan_steps as f64)
    }
}

/// Distance to the nearest obstacle on a grid over the terrain (capped).
#[derive(Debug, Clone)]
pub struct ClearanceMap {
    cfg: ExpertConfig,
    cols: usize,
    rows: usize,
    clearance: Vec<f32>,
}

impl ClearanceMap {
    /// Builds the grid over the terrain's extent.
    pub fn new(terrain: &Terrain, cfg: ExpertConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let res = cfg.resolution_m;
        let ext = terrain.extent();
        let (cols, rows) = ((ext.x / res).ceil() as usize, (ext.y / res).ceil() as usize);
        let cap = cfg.comfort_clearance_m;
        let mut clearance = vec![cap as f32; cols * rows];
        for o in terrain.obstacles() {
            let (c, r) = (o.shape.center(), o.shape.radius() + cap);
            let lo = ((c - Vector2::repeat(r)) / res).map(|v| v.floor().max(0.0) as usize);
            let hi = ((c + Vector2::repeat(r)) / res).map(|v| v.ceil() as usize);
            for row in lo.y..hi.y.min(rows) {
                for col in lo.x..hi.x.min(cols) {
                    let p = Vector2::new((col as f64 + 0.5) * res, (row as f64 + 0.5) * res);
                    let d = o.shape.distance(p) as f32;
                    let cell = &mut clearance[row * cols + col];
                    *cell = cell.min(d);
                }
            }
        }
        Ok(Self {
            cfg,
            cols,
            rows,
            clearance,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &ExpertConfig {
        &self.cfg
    }

    fn cell(&self, p: Vector2<f64>) -> Option<(usize, usize)> {
        let (c, r) = (
            (p.x / self.cfg.resolution_m).floor(),
            (p.y / self.cfg.resolution_m).floor(),
        );
        (c >= 0.0 && r >= 0.0 && (c as usize) < self.cols && (r as usize) < self.rows)
            .then_some((c as usize, r as usize))
    }

    /// Clearance at a world point (m); outside the grid the world is open.
    pub fn at(&self, p: Vector2<f64>) -> f64 {
        self.cell(p).map_or(self.cfg.comfort_clearance_m, |(c, r)| {
            f64::from(self.clearance[r * self.cols + c])
        })
    }

    /// An A* path of cell centres from `start` to `goal` (world, m), or `None` when the goal
    /// cannot be reached inside the search window.
    pub fn plan(&self, start: Vector2<f64>, goal: Vector2<f64>) -> Option<Vec<Vector2<f64>>> {
        let res = self.cfg.resolution_m;
        let margin = self.cfg.window_margin_m;
        let lo = (start.inf(&goal) - Vector2::repeat(margin)).map(|v| v.max(0.0));
        let hi = start.sup(&goal) + Vector2::repeat(margin);
        let (c0, r0) = ((lo.x / res) as usize, (lo.y / res) as usize);
        let c1 = ((hi.x / res).ceil() as usize).min(self.cols);
        let r1 = ((hi.y / res).ceil() as usize).min(self.rows);
        if c1 <= c0 || r1 <= r0 {
            return None;
        }
        let (w, h) = (c1 - c0, r1 - r0);
        let local = |p: Vector2<f64>| -> Option<usize> {
            let (c, r) = self.cell(p)?;
            (c >= c0 && c < c1 && r >= r0 && r < r1).then(|| (r - r0) * w + (c - c0))
        };
        let (s, g) = (local(start)?, local(goal)?);
        let comfort = self.cfg.comfort_clearance_m;
        let cost_of = |k: usize| -> Option<f64> {
            let (c, r) = (k % w + c0, k / w + r0);
            let clear = f64::from(self.clearance[r * self.cols + c]);
            if clear < self.cfg.min_clearance_m && k != s && k != g {
                return None;
            }
            let short = ((comfort - clear) / comfort).max(0.0);
            Some(1.0 + self.cfg.clearance_weight * short * short)
        };
        let heuristic = |k: usize| {
            let (dc, dr) = (
                (k % w) as f64 - (g % w) as f64,
                (k / w) as f64 - (g / w) as f64,
            );
            dc.hypot(dr)
        };
        let mut dist = vec![f64::INFINITY; w * h];
        let mut parent = vec![u32::MAX; w * h];
        let mut open = BinaryHeap::new();
        dist[s] = 0.0;
        open.push(Reverse((ordered(heuristic(s)), s)));
        while let Some(Reverse((_, k))) = open.pop() {
            if k == g {
                break;
            }
            let (kc, kr) = ((k % w) as i64, (k / w) as i64);
            for (dc, dr) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (nc, nr) = (kc + dc, kr + dr);
                if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                    continue;
                }
                let n = nr as usize * w + nc as usize;
                let Some(cost) = cost_of(n) else { continue };
                let step = if dc != 0 && dr != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                let nd = dist[k] + step * cost;
                if nd < dist[n] {
                    dist[n] = nd;
                    parent[n] = k as u32;
                    open.push(Reverse((ordered(nd + heuristic(n)), n)));
                }
            }
        }
        if !dist[g].is_finite() {
            return None;
        }
        let mut path = vec![goal];
        let mut k = parent[g];
        while k != u32::MAX && k as usize != s {
            let k_us = k as usize;
            path.push(Vector2::new(
                ((k_us % w + c0) as f64 + 0.5) * res,
                ((k_us / w + r0) as f64 + 0.5) * res,
            ));
            k = parent[k_us];
        }
        path.push(start);
        path.reverse();
        Some(path)
    }
}

/// A non-negative f64 as an integer key that orders the same way.
fn ordered(x: f64) -> u64 {
    x.max(0.0).to_bits()
}

/// One robot's expert: its current plan and when to replan.
#[derive(Debug, Clone, Default)]
pub struct Expert {
    path: Vec<Vector2<f64>>,
    progress: usize,
    since_plan: usize,
}

impl Expert {
    /// Drops the plan (a new episode).
    pub fn reset(&mut self) {
        self.path.clear();
        self.progress = 0;
        self.since_plan = 0;
    }

    /// The expert's normalised action at `pose` for `goal` (world frame).
    pub fn act(&mut self, map: &ClearanceMap, pose: &Pose2, goal: Vector2<f64>) -> [f32; 2] {
        let p = pose.translation.vector;
        let cfg = map.config();
        if self.path.is_empty() || self.since_plan >= cfg.replan_steps || self.off_path(p) {
            self.path = map.plan(p, goal).unwrap_or_else(|| vec![p, goal]);
            self.progress = 0;
            self.since_plan = 0;
        }
        self.since_plan += 1;
        // Advance along the path to the nearest point, then to the lookahead.
        let near = (self.progress..self.path.len().min(self.progress + 30))
            .min_by(|&a, &b| {
                (self.path[a] - p)
                    .norm()
                    .total_cmp(&(self.path[b] - p).norm())
            })
            .unwrap_or(self.progress);
        self.progress = near;
        let target = self.path[near..]
            .iter()
            .find(|q| (*q - p).norm() >= cfg.lookahead_m)
            .copied()
            .unwrap_or(goal);
        let d = target - p;
        let err = wrap_angle(d.y.atan2(d.x) - pose.rotation.angle());
        let a1 = (1.5 * err).clamp(-1.0, 1.0);
        // Turning on the spot toward a goal behind takes up to π s, close to the 3 s stall
        // limit: creep forward while turning wherever there is room.
        let creep = if map.at(p) > 1.0 { 0.3 } else { 0.0 };
        let a0 = (1.0 - err.abs() / 0.8).clamp(creep, 1.0);
        [a0 as f32, a1 as f32]
    }

    fn off_path(&self, p: Vector2<f64>) -> bool {
        let window = &self.path[self.progress..self.path.len().min(self.progress + 30)];
        window
            .iter()
            .map(|q| (q - p).norm())
            .fold(f64::INFINITY, f64::min)
            > 0.5
    }
}
