//! Procedural obstacle tiles (`docs/conventions.md#terrain`, `terrain_eval.py`): 60 × 60 m tiles with 80
//! "cylinders" (IsaacLab builds them as 4- or 5-sided prisms) and 60 wall-shaped boxes, placed
//! by rejection sampling with a centre-distance clearance and a free platform at each centre.

use std::f64::consts::TAU;

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::grid::SpatialGrid;
use super::shapes::Polygon;
use navheads_controller::config::{Check, ConfigError};

/// Side of the spatial-grid cells (m): about one obstacle per cell at these densities.
const GRID_CELL_M: f64 = 2.0;

/// Terrain generator parameters; defaults are the evaluation tile (`nav_env_eval.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TerrainConfig {
    /// Seed of the ChaCha8 stream that places every obstacle. Default 10 (evaluation).
    pub seed: u64,
    /// Tile rows (along +y). Default 1 (training: 5).
    pub rows: usize,
    /// Tile columns (along +x). Default 1 (training: 4).
    pub cols: usize,
    /// Side of one square tile (m). Default 60.
    pub tile_size_m: f64,
    /// Cylinders per tile. Default 80.
    pub cylinders: usize,
    /// Cylinder circumradius (m). Default 0.25.
    pub cylinder_radius_m: f64,
    /// Boxes per tile. Default 60.
    pub boxes: usize,
    /// Box length (m). Default 1.5.
    pub box_length_m: f64,
    /// Box width (m). Default 0.75.
    pub box_width_m: f64,
    /// Obstacle height above the ground (m): 2.0 m tall, centred at z = 0. Default 1.0.
    pub obstacle_top_m: f64,
    /// Clearance added to 2·max(cylinder radius, box width) = 1.5 m to give the minimum centre
    /// distance (m). Default 2.0 (training: 1.8).
    pub min_clearance_m: f64,
    /// Side of the free platform at each tile centre (m). Default 3.0.
    pub platform_width_m: f64,
    /// Extra free margin around the platform half-width (m). Default 0.5 (training: 1.0).
    pub platform_margin_m: f64,
    /// Placement attempts per obstacle before it is dropped. Default 1000.
    pub max_tries: usize,
}

impl Default for TerrainConfig {
    fn default() -> Self {
        Self::evaluation()
    }
}

impl TerrainConfig {
    /// The single evaluation tile: seed 10, clearance 2.0, margin 0.5.
    pub fn evaluation() -> Self {
        Self {
            seed: 10,
            rows: 1,
            cols: 1,
            tile_size_m: 60.0,
            cylinders: 80,
            cylinder_radius_m: 0.25,
            boxes: 60,
            box_length_m: 1.5,
            box_width_m: 0.75,
            obstacle_top_m: 1.0,
            min_clearance_m: 2.0,
            platform_width_m: 3.0,
            platform_margin_m: 0.5,
            max_tries: 1000,
        }
    }

    /// The training terrain: seed 42, 5 × 4 tiles, clearance 1.8, margin 1.0.
    pub fn training() -> Self {
        Self {
            seed: 42,
            rows: 5,
            cols: 4,
            min_clearance_m: 1.8,
            platform_margin_m: 1.0,
            ..Self::evaluation()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("TerrainConfig");
        c.positive("rows", self.rows as f64)?;
        c.positive("cols", self.cols as f64)?;
        c.positive("tile_size_m", self.tile_size_m)?;
        c.positive("cylinder_radius_m", self.cylinder_radius_m)?;
        c.positive("box_length_m", self.box_length_m)?;
        c.positive("box_width_m", self.box_width_m)?;
        c.positive("obstacle_top_m", self.obstacle_top_m)?;
        c.non_negative("min_clearance_m", self.min_clearance_m)?;
        c.non_negative("platform_width_m", self.platform_width_m)?;
        c.non_negative("platform_margin_m", self.platform_margin_m)?;
        c.positive("max_tries", self.max_tries as f64)?;
        c.less(
            "platform_width_m",
            self.platform_width_m / 2.0 + self.platform_margin_m,
            "tile_size_m / 2",
            self.tile_size_m / 2.0,
        )?;
        Ok(())
    }

    /// Minimum distance between two obstacle centres (m).
    pub fn min_center_distance(&self) -> f64 {
        self.min_clearance_m + 2.0 * self.cylinder_radius_m.max(self.box_width_m)
    }
}

/// Which generator made an obstacle (the camera colours them apart).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ObstacleKind {
    /// A 4- or 5-sided prism of radius 0.25 m.
    Cylinder,
    /// A 1.5 × 0.75 m wall segment.
    Box,
}

/// One vertical prism standing on the ground.
#[derive(Debug, Clone, PartialEq)]
pub struct Obstacle {
    /// Footprint in the world plane.
    pub shape: Polygon,
    /// Which generator placed it.
    pub kind: ObstacleKind,
    /// Height of the top face above the ground (m).
    pub top: f64,
}

/// The generated world: obstacles, tile centres and the spatial index.
#[derive(Debug, Clone)]
pub struct Terrain {
    cfg: TerrainConfig,
    obstacles: Vec<Obstacle>,
    shapes: Vec<Polygon>,
    grid: SpatialGrid,
    origins: Vec<Vector2<f64>>,
    /// Per-obstacle colour overrides for the camera (empty: the palette by kind).
    colours: Vec<Option<[u8; 3]>>,
}

impl Terrain {
    /// Generates the terrain; the same config gives the same obstacles bit for bit.
    pub fn generate(cfg: TerrainConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut obstacles = Vec::new();
        let mut origins = Vec::new();
        let size = cfg.tile_size_m;
        for row in 0..cfg.rows {
            for col in 0..cfg.cols {
                let offset = Vector2::new(col as f64 * size, row as f64 * size);
                origins.push(offset + Vector2::repeat(size / 2.0));
                place_tile(&cfg, &mut rng, offset, &mut obstacles);
            }
        }
        Ok(Self::from_obstacles(cfg, obstacles, origins))
    }

    /// A terrain from given obstacles (tests, hand-built scenes); `origins` are the spawn
    /// points.
    pub fn from_obstacles(
        cfg: TerrainConfig,
        obstacles: Vec<Obstacle>,
        origins: Vec<Vector2<f64>>,
    ) -> Self {
        let shapes: Vec<Polygon> = obstacles.iter().map(|o| o.shape.clone()).collect();
        let (lo, hi) = (
            Vector2::zeros(),
            Vector2::new(
                cfg.cols as f64 * cfg.tile_size_m,
                cfg.rows as f64 * cfg.tile_size_m,
            ),
        );
        let grid = SpatialGrid::new(&shapes, lo, hi, GRID_CELL_M);
        Self {
            cfg,
            obstacles,
            shapes,
            grid,
            origins,
            colours: Vec::new(),
        }
    }

    /// The same terrain with obstacle `k` rendered in `colours[k]` where it is `Some` (a landmark's
    /// own colour); obstacles past the end of the list keep the palette by kind.
    pub fn with_colours(mut self, colours: Vec<Option<[u8; 3]>>) -> Self {
        self.colours = colours;
        self
    }

    /// The colour override of obstacle `k`, if any.
    pub fn colour(&self, k: usize) -> Option<[u8; 3]> {
        self.colours.get(k).copied().flatten()
    }

    /// The configuration it was generated from.
    pub fn config(&self) -> &TerrainConfig {
        &self.cfg
    }

    /// All obstacles.
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// The centre of every tile (spawn points), row-major.
    pub fn origins(&self) -> &[Vector2<f64>] {
        &self.origins
    }

    /// The world-plane extent `[0, cols·size] × [0, rows·size]` (m).
    pub fn extent(&self) -> Vector2<f64> {
        Vector2::new(self.cfg.cols as f64, self.cfg.rows as f64) * self.cfg.tile_size_m
    }

    pub(crate) fn grid(&self) -> &SpatialGrid {
        &self.grid
    }

    /// True when `shape` overlaps any obstacle.
    pub fn overlaps(&self, shape: &Polygon) -> bool {
        let mut hit = false;
        self.grid.near(shape.center(), shape.radius(), |k| {
            hit = hit || self.shapes[k as usize].overlaps(shape);
        });
        hit
    }

    /// True when `p` lies inside an obstacle.
    pub fn occupied(&self, p: Vector2<f64>) -> bool {
        let mut hit = false;
        self.grid
            .near(p, 0.0, |k| hit = hit || self.shapes[k as usize].contains(p));
        hit
    }

    /// Distance from `p` to the nearest obstacle, searched within `radius` (returns `radius`
    /// when nothing is closer).
    pub fn clearance(&self, p: Vector2<f64>, radius: f64) -> f64 {
        let mut best = radius;
        self.grid.near(p, radius, |k| {
            best = best.min(self.shapes[k as usize].distance(p))
        });
        best
    }

    /// The heading (rad, one of `headings` evenly spaced) whose straight corridor of half-width
    /// `half_width` from `from` stays clear the longest, probed every 0.1 m up to `max_m`: where a
    /// demo or test can start a robot driving straight ahead.
    pub fn clearest_heading(
        &self,
        from: Vector2<f64>,
        half_width: f64,
        max_m: f64,
        headings: usize,
    ) -> f64 {
        const PROBE_M: f64 = 0.1;
        let clear_length = |yaw: f64| {
            let dir = Vector2::new(yaw.cos(), yaw.sin());
            (0..=(max_m / PROBE_M) as usize)
                .map(|k| k as f64 * PROBE_M)
                .take_while(|&s| self.clearance(from + dir * s, half_width) >= half_width)
                .last()
                .unwrap_or(-1.0)
        };
        (0..headings.max(1))
            .map(|k| k as f64 * TAU / headings.max(1) as f64)
            .map(|yaw| (yaw, clear_length(yaw)))
            .fold((0.0, f64::NEG_INFINITY), |best, c| {
                if c.1 > best.1 { c } else { best }
            })
            .0
    }

    /// The first obstacle the 2-D ray `origin + t·dir` (unit `dir`) enters with
    /// `0 ≤ t ≤ max_t`: `(t, obstacle index)`.
    pub fn cast(
        &self,
        origin: Vector2<f64>,
        dir: Vector2<f64>,
        max_t: f64,
    ) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        self.grid.traverse(origin, dir, max_t, |cell, t_exit| {
            for &k in cell {
                if let Some((t_in, _)) = self.shapes[k as usize].ray_interval(origin, dir) {
                    let t = t_in.max(0.0);
                    if t <= max_t && best.is_none_or(|(b, _)| t < b) {
                        best = Some((t, k as usize));
                    }
                }
            }
            best.is_some_and(|(b, _)| b <= t_exit)
        });
        best
    }

    /// Every obstacle the 2-D ray crosses within `max_t`, as `(t_in, t_out, index)` sorted by
    /// `t_in` (written into `out`).
    pub fn cast_all(
        &self,
        origin: Vector2<f64>,
        dir: Vector2<f64>,
        max_t: f64,
        out: &mut Vec<(f64, f64, usize)>,
    ) {
        out.clear();
        self.grid.traverse(origin, dir, max_t, |cell, _| {
            for &k in cell {
                let k = k as usize;
                if out.iter().any(|&(_, _, j)| j == k) {
                    continue;
                }
                if let Some((t_in, t_out)) = self.shapes[k].ray_interval(origin, dir)
                    && t_in <= max_t
                {
                    out.push((t_in, t_out, k));
                }
            }
            false
        });
        out.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
}

fn place_tile(
    cfg: &TerrainConfig,
    rng: &mut ChaCha8Rng,
    offset: Vector2<f64>,
    out: &mut Vec<Obstacle>,
) {
    let size = cfg.tile_size_m;
    let free = cfg.platform_width_m / 2.0 + cfg.platform_margin_m;
    let min_d2 = cfg.min_center_distance().powi(2);
    let first = out.len();
    let kinds = std::iter::repeat_n(ObstacleKind::Cylinder, cfg.cylinders)
        .chain(std::iter::repeat_n(ObstacleKind::Box, cfg.boxes));
    let mut centers: Vec<Vector2<f64>> = Vec::new();
    for kind in kinds {
        for _ in 0..cfg.max_tries {
            let p = Vector2::new(rng.random::<f64>() * size, rng.random::<f64>() * size);
            if (p.x - size / 2.0).abs() <= free && (p.y - size / 2.0).abs() <= free {
                continue;
            }
            if centers.iter().any(|c| (c - p).norm_squared() < min_d2) {
                continue;
            }
            centers.push(p);
            let center = offset + p;
            let shape = match kind {
                ObstacleKind::Cylinder => {
                    let sides = rng.random_range(4..6usize);
                    Polygon::regular(
                        center,
                        rng.random::<f64>() * TAU,
                        cfg.cylinder_radius_m,
                        sides,
                    )
                }
                ObstacleKind::Box => Polygon::rectangle(
                    center,
                    rng.random::<f64>() * TAU,
                    cfg.box_length_m,
                    cfg.box_width_m,
                ),
            };
            out.push(Obstacle {
                shape,
                kind,
                top: cfg.obstacle_top_m,
            });
            break;
        }
    }
    debug_assert!(out.len() >= first);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_a_platform_wider_than_the_tile() {
        let cfg = TerrainConfig {
            platform_margin_m: 40.0,
            ..TerrainConfig::evaluation()
        };
        assert_eq!(
            Terrain::generate(cfg).unwrap_err().parameter,
            "platform_width_m"
        );
    }

    #[test]
    fn cast_finds_the_nearest_of_two() {
        let cfg = TerrainConfig::evaluation();
        let obs = |x: f64| Obstacle {
            shape: Polygon::rectangle(Vector2::new(x, 30.0), 0.0, 1.0, 1.0),
            kind: ObstacleKind::Box,
            top: 1.0,
        };
        let t = Terrain::from_obstacles(
            cfg,
            vec![obs(40.0), obs(35.0)],
            vec![Vector2::new(30.0, 30.0)],
        );
        let (d, k) = t
            .cast(Vector2::new(30.0, 30.0), Vector2::new(1.0, 0.0), 20.0)
            .unwrap();
        assert!((d - 4.5).abs() < 1e-12 && k == 1);
        let mut all = Vec::new();
        t.cast_all(
            Vector2::new(30.0, 30.0),
            Vector2::new(1.0, 0.0),
            20.0,
            &mut all,
        );
        assert_eq!(all.iter().map(|h| h.2).collect::<Vec<_>>(), vec![1, 0]);
        assert!(
            t.cast(Vector2::new(30.0, 30.0), Vector2::new(1.0, 0.0), 4.0)
                .is_none()
        );
        assert!(t.occupied(Vector2::new(35.2, 30.3)) && !t.occupied(Vector2::new(36.0, 30.0)));
        assert!((t.clearance(Vector2::new(37.0, 30.0), 5.0) - 1.5).abs() < 1e-12);
    }
}
