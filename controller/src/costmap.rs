//! The ego-centric LiDAR costmap of the paper (Appendix B.2; HiVLA `costmap.py`, `docs/conventions.md#costmap`).
//!
//! Two orientations, stated once here and tested below:
//! - **raw** (`stored`, `inflated`): `R[v][u]`, row `v` grows with +y (robot-left), column `u` grows
//!   with +x (forward). A point (x, y) lands at `u = trunc(x/res + 64)`, `v = trunc(y/res + 64)`.
//! - **policy input** (`docs/conventions.md#costmap`): `O[i][j] = R[127−j][127−i]`, so row 0 is the farthest ahead (x max)
//!   and column 0 is the leftmost (y max). The robot origin cell (64, 64) lands at (63, 63).
//!
//! One update is: warp the stored map by the motion since the last update (nearest sampling, zero
//! fill, the `align_corners=False` pixel-centre convention), multiply by the decay, mark the new
//! hits with 1.0; then a max-pool inflation and the re-orientation go to copies only. All buffers
//! are allocated at construction.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::geometry::{Pose2, motion_delta, yaw};

/// Cells per side of the map (`GRID_RES`, `docs/conventions.md#costmap`); the policy network is built for this size.
pub const GRID: usize = 128;
/// Cells in one map.
pub const CELLS: usize = GRID * GRID;

/// Costmap parameters; defaults are the paper's training values (Appendix B.2, `docs/conventions.md#costmap`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostmapConfig {
    /// Cell size (m). Default 0.05 (so the map spans 6.4 m).
    pub resolution_m: f32,
    /// Lowest point height kept, inclusive (m above the ground). Default 0.10.
    pub z_min_m: f32,
    /// Highest point height kept, inclusive (m above the ground). Default 1.00.
    pub z_max_m: f32,
    /// Length along x of the self-mask box centred on the robot; points strictly inside are
    /// dropped (m). Default 1.10 (training; the Jetson uses 1.06).
    pub self_mask_length_m: f32,
    /// Width along y of the self-mask box (m). Default 0.80 (training; the Jetson uses 0.90).
    pub self_mask_width_m: f32,
    /// Factor applied to the stored map every update (γ, unitless, in (0, 1]). Default 0.9.
    pub decay: f32,
    /// Half-width of the max-pool inflation window (cells; 1 gives the paper's 3×3 kernel,
    /// 0 turns inflation off). Default 1.
    pub inflation_cells: usize,
}

impl Default for CostmapConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            z_min_m: 0.10,
            z_max_m: 1.00,
            self_mask_length_m: 1.10,
            self_mask_width_m: 0.80,
            decay: 0.9,
            inflation_cells: 1,
        }
    }
}

impl CostmapConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("CostmapConfig");
        c.positive("resolution_m", self.resolution_m.into())?;
        if !self.z_min_m.is_finite() {
            return Err(ConfigError::new(
                "CostmapConfig",
                "z_min_m",
                self.z_min_m,
                "must be finite",
            ));
        }
        c.less(
            "z_min_m",
            self.z_min_m.into(),
            "z_max_m",
            self.z_max_m.into(),
        )?;
        if !self.z_max_m.is_finite() {
            return Err(ConfigError::new(
                "CostmapConfig",
                "z_max_m",
                self.z_max_m,
                "must be finite",
            ));
        }
        c.non_negative("self_mask_length_m", self.self_mask_length_m.into())?;
        c.non_negative("self_mask_width_m", self.self_mask_width_m.into())?;
        c.fraction("decay", self.decay.into())?;
        if self.inflation_cells >= GRID / 2 {
            return Err(ConfigError::new(
                "CostmapConfig",
                "inflation_cells",
                self.inflation_cells,
                "must be below half the grid (64)",
            ));
        }
        Ok(())
    }
}

/// The rolling ego-centric map with its preallocated buffers.
pub struct Costmap {
    cfg: CostmapConfig,
    inv_resolution: f32,
    stored: Box<[f32]>,
    scratch: Box<[f32]>,
    inflated: Box<[f32]>,
    policy_input: Box<[f32]>,
    last_pose: Option<Pose2>,
}

impl Costmap {
    /// An empty map; fails if `cfg` does not validate.
    pub fn new(cfg: CostmapConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let zeros = || vec![0.0f32; CELLS].into_boxed_slice();
        Ok(Self {
            inv_resolution: (1.0 / f64::from(cfg.resolution_m)) as f32,
            cfg,
            stored: zeros(),
            scratch: zeros(),
            inflated: zeros(),
            policy_input: zeros(),
            last_pose: None,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &CostmapConfig {
        &self.cfg
    }

    /// Forgets the map and the last pose (a new episode).
    pub fn reset(&mut self) {
        self.stored.fill(0.0);
        self.inflated.fill(0.0);
        self.policy_input.fill(0.0);
        self.last_pose = None;
    }

    /// One update from the odometry pose and a scan in the robot frame (z above the ground).
    /// The first update after construction or `reset` has no motion to compensate.
    pub fn update(&mut self, pose: &Pose2, points: &[Point3<f32>]) {
        if let Some(previous) = self.last_pose {
            let delta = motion_delta(&previous, pose);
            self.warp(
                delta.translation.x as f32,
                delta.translation.y as f32,
                yaw(&delta) as f32,
            );
        }
        self.last_pose = Some(*pose);
        let decay = self.cfg.decay;
        self.stored.iter_mut().for_each(|c| *c *= decay);
        self.mark(points);
        self.inflate();
        self.orient();
    }

    /// The stored map in raw orientation, before inflation: what the next update warps.
    pub fn stored(&self) -> &[f32] {
        &self.stored
    }

    /// The inflated map in raw orientation.
    pub fn inflated(&self) -> &[f32] {
        &self.inflated
    }

    /// The inflated map in policy orientation (top row ahead, left column robot-left), values in
    /// [0, 1]: the network's `visual_obs`.
    pub fn policy_input(&self) -> &[f32] {
        &self.policy_input
    }

    /// The raw cell `(row v, column u)` of a robot-frame point, or `None` outside the map.
    /// Truncation toward zero as in the paper code, so a sliver of one cell beyond the low edges
    /// still maps to row/column 0.
    pub fn raw_cell(&self, x: f32, y: f32) -> Option<(usize, usize)> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let half = (GRID / 2) as f32;
        let u = (x * self.inv_resolution + half) as i64;
        let v = (y * self.inv_resolution + half) as i64;
        let inside = |i: i64| (0..GRID as i64).contains(&i);
        (inside(u) && inside(v)).then_some((v as usize, u as usize))
    }

    /// Resamples the stored map so that a cell at new-frame position p reads the old map at
    /// R(Δθ)p + Δ, like `affine_grid` + `grid_sample(nearest, zeros, align_corners=False)`.
    fn warp(&mut self, dx: f32, dy: f32, dtheta: f32) {
        let (sin, cos) = dtheta.sin_cos();
        let half = (GRID / 2) as f32;
        // Pixel centres relative to the map centre, in cells: c = index + 0.5 − 64.
        let shift_u = dx * self.inv_resolution + half - 0.5;
        let shift_v = dy * self.inv_resolution + half - 0.5;
        for i in 0..GRID {
            let ci = i as f32 + 0.5 - half;
            let row = &mut self.scratch[i * GRID..(i + 1) * GRID];
            for (j, out) in row.iter_mut().enumerate() {
                let cj = j as f32 + 0.5 - half;
                let su = (cos * cj - sin * ci + shift_u).round_ties_even();
                let sv = (sin * cj + cos * ci + shift_v).round_ties_even();
                *out = if (0.0..GRID as f32).contains(&su) && (0.0..GRID as f32).contains(&sv) {
                    self.stored[sv as usize * GRID + su as usize]
                } else {
                    0.0
                };
            }
        }
        std::mem::swap(&mut self.stored, &mut self.scratch);
    }

    fn mark(&mut self, points: &[Point3<f32>]) {
        let (z_min, z_max) = (self.cfg.z_min_m, self.cfg.z_max_m);
        let half_len = self.cfg.self_mask_length_m / 2.0;
        let half_wid = self.cfg.self_mask_width_m / 2.0;
        for p in points {
            if !(p.z >= z_min && p.z <= z_max) {
                continue;
            }
            if p.x.abs() < half_len && p.y.abs() < half_wid {
                continue;
            }
            if let Some((v, u)) = self.raw_cell(p.x, p.y) {
                self.stored[v * GRID + u] = 1.0;
            }
        }
    }

    /// Separable max-pool with an implicit −∞ border, written to `inflated` through `scratch`.
    fn inflate(&mut self) {
        let r = self.cfg.inflation_cells;
        if r == 0 {
            self.inflated.copy_from_slice(&self.stored);
            return;
        }
        for i in 0..GRID {
            let src = &self.stored[i * GRID..(i + 1) * GRID];
            let dst = &mut self.scratch[i * GRID..(i + 1) * GRID];
            for (j, out) in dst.iter_mut().enumerate() {
                let lo = j.saturating_sub(r);
                let hi = (j + r).min(GRID - 1);
                *out = src[lo..=hi].iter().copied().fold(0.0, f32::max);
            }
        }
        for i in 0..GRID {
            let lo = i.saturating_sub(r);
            let hi = (i + r).min(GRID - 1);
            let out = &mut self.inflated[i * GRID..(i + 1) * GRID];
            out.copy_from_slice(&self.scratch[lo * GRID..(lo + 1) * GRID]);
            for k in lo + 1..=hi {
                let row = &self.scratch[k * GRID..(k + 1) * GRID];
                out.iter_mut().zip(row).for_each(|(o, &v)| *o = o.max(v));
            }
        }
    }

    /// `O[i][j] = R[127−j][127−i]` (permute H/W, then flip both axes), clamped to [0, 1].
    fn orient(&mut self) {
        for i in 0..GRID {
            for j in 0..GRID {
                self.policy_input[i * GRID + j] =
                    self.inflated[(GRID - 1 - j) * GRID + (GRID - 1 - i)].clamp(0.0, 1.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use std::f64::consts::FRAC_PI_2;

    fn map() -> Costmap {
        Costmap::new(CostmapConfig::default()).unwrap()
    }

    fn at(buf: &[f32], row: usize, col: usize) -> f32 {
        buf[row * GRID + col]
    }

    fn hot_cells(buf: &[f32]) -> Vec<(usize, usize)> {
        (0..CELLS)
            .filter(|&k| buf[k] > 0.0)
            .map(|k| (k / GRID, k % GRID))
            .collect()
    }

    #[test]
    fn point_ahead_left_lands_in_the_convention_cell() {
        let mut m = map();
        m.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(1.0, 0.5, 0.5)]);
        // Raw: row = y → 64 + 10, column = x → 64 + 20.
        assert_eq!(hot_cells(m.stored()), vec![(74, 84)]);
        // Policy input: row 127 − 84 = 43 counts down from the far edge ahead, column
        // 127 − 74 = 53 counts right from the left edge; the 3×3 inflation surrounds it.
        assert_eq!(at(m.policy_input(), 43, 53), 1.0);
        let hot = hot_cells(m.policy_input());
        assert_eq!(hot.len(), 9);
        assert!(
            hot.iter()
                .all(|&(i, j)| i.abs_diff(43) <= 1 && j.abs_diff(53) <= 1)
        );
        // Ahead is up: a point further ahead has a smaller row; further left, a smaller column.
        let mut m2 = map();
        m2.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(2.0, 1.0, 0.5)]);
        assert_eq!(hot_cells(m2.stored()), vec![(84, 104)]);
        assert_eq!(at(m2.policy_input(), 23, 43), 1.0);
    }

    #[test]
    fn filters_height_self_mask_and_non_finite_points() {
        let mut m = map();
        let points = [
            Point3::new(1.0, 0.0, 0.05),     // below the band
            Point3::new(1.0, 0.0, 1.2),      // above the band
            Point3::new(0.5, 0.3, 0.5),      // inside the 1.10 × 0.80 box
            Point3::new(f32::NAN, 0.0, 0.5), // garbage
            Point3::new(10.0, 0.0, 0.5),     // off the map
            Point3::new(0.56, 0.0, 0.10),    // just outside the box, on the band edge
        ];
        m.update(&pose2(0.0, 0.0, 0.0), &points);
        assert_eq!(hot_cells(m.stored()), vec![(64, 75)]);
    }

    #[test]
    fn decay_sequence_and_refresh() {
        let mut m = map();
        let pose = pose2(0.0, 0.0, 0.0);
        m.update(&pose, &[Point3::new(1.0, 0.5, 0.5)]);
        let mut expected = 1.0f32;
        for _ in 0..5 {
            m.update(&pose, &[]);
            expected *= 0.9;
            assert!((at(m.stored(), 74, 84) - expected).abs() < 1e-6);
        }
        m.update(&pose, &[Point3::new(1.0, 0.5, 0.5)]);
        assert_eq!(at(m.stored(), 74, 84), 1.0);
    }

    #[test]
    fn inflation_only_on_the_copy() {
        let mut m = map();
        m.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(1.0, 0.5, 0.5)]);
        assert_eq!(hot_cells(m.stored()).len(), 1);
        assert_eq!(hot_cells(m.inflated()).len(), 9);
        // The next update warps and decays the un-inflated map: still a single cell.
        m.update(&pose2(0.0, 0.0, 0.0), &[]);
        assert_eq!(hot_cells(m.stored()).len(), 1);
        assert_eq!(hot_cells(m.inflated()).len(), 9);
        assert!((at(m.inflated(), 73, 83) - 0.9).abs() < 1e-6);
    }

    #[test]
    fn pure_translation_shifts_by_whole_cells() {
        let mut m = map();
        m.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(1.0, 0.5, 0.5)]);
        // Drive 0.25 m forward and 0.10 m left: the obstacle is now 5 cells nearer, 2 cells right.
        m.update(&pose2(0.25, 0.10, 0.0), &[]);
        assert_eq!(hot_cells(m.stored()), vec![(72, 79)]);
        // Cells that come in from outside the old map are zero, not wrapped.
        let mut m = map();
        m.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(-3.125, 0.0, 0.5)]);
        assert_eq!(hot_cells(m.stored()), vec![(64, 1)]);
        m.update(&pose2(0.10, 0.0, 0.0), &[]);
        assert!(hot_cells(m.stored()).is_empty());
    }

    #[test]
    fn pure_rotation_turns_the_map() {
        let mut m = map();
        m.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(1.0, 0.0, 0.5)]);
        // A quarter turn left: the obstacle that was ahead is now on the right (−y).
        m.update(&pose2(0.0, 0.0, FRAC_PI_2), &[]);
        let expected = m.raw_cell(0.025, -1.025).unwrap();
        assert_eq!(expected, (43, 64));
        assert_eq!(hot_cells(m.stored()), vec![expected]);
        // In world terms the obstacle has not moved: a scan of it after the turn hits the same
        // cell.
        let mut fresh = map();
        fresh.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(0.025, -1.025, 0.5)]);
        assert_eq!(hot_cells(fresh.stored()), vec![expected]);
    }

    #[test]
    fn reset_clears_memory_and_motion() {
        let mut m = map();
        m.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(1.0, 0.5, 0.5)]);
        m.reset();
        m.update(&pose2(5.0, 5.0, 1.0), &[]);
        assert!(hot_cells(m.stored()).is_empty());
        assert!(hot_cells(m.policy_input()).is_empty());
    }

    #[test]
    fn rejects_bad_config_by_name() {
        let cfg = CostmapConfig {
            decay: 1.5,
            ..CostmapConfig::default()
        };
        let err = Costmap::new(cfg).err().unwrap();
        assert_eq!(err.parameter, "decay");
        let cfg = CostmapConfig {
            z_min_m: 2.0,
            ..CostmapConfig::default()
        };
        assert_eq!(Costmap::new(cfg).err().unwrap().parameter, "z_min_m");
    }
}
