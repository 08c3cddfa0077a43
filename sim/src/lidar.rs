//! The simulated 32-channel LiDAR (Helios RS-32 as configured in `nav_env.py`, `docs/conventions.md#simulated-robot-and-lidar`):
//! elevations −55°…+15°, a full turn at 0.2°, 10 m, mounted 0.63 m above the ground, against the
//! ground plane and the vertical obstacle prisms.
//!
//! Because every obstacle is a vertical prism, a ray's horizontal track does not depend on its
//! elevation. The `Columns` mode therefore walks each azimuth once through the spatial grid,
//! collects the obstacle intervals along it, and resolves all 32 elevations analytically; it
//! gives the same points as casting each of the 57,632 rays on its own (`Full`, kept as the
//! reference and tested against it).

use nalgebra::{Point3, Vector2};
use serde::{Deserialize, Serialize};

use super::terrain::Terrain;
use navheads_controller::config::{Check, ConfigError};
use navheads_controller::geometry::Pose2;

/// How the scan is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScanMode {
    /// Every ray traverses the grid by itself.
    Full,
    /// One grid walk per azimuth, elevations resolved on the collected intervals (same points).
    Columns,
}

/// LiDAR parameters; defaults are the paper's sensor (Table 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarConfig {
    /// Vertical channels, evenly from `elevation_min_deg` to `elevation_max_deg`. Default 32.
    pub channels: usize,
    /// Lowest channel elevation (degrees). Default −55.
    pub elevation_min_deg: f64,
    /// Highest channel elevation (degrees). Default +15.
    pub elevation_max_deg: f64,
    /// Horizontal step (degrees); azimuths are linspace(−180°, 180°, 360/step + 1), so 0.2°
    /// gives 1801 azimuths and 57,632 rays. Default 0.2.
    pub azimuth_step_deg: f64,
    /// Maximum 3-D range (m). Default 10.0.
    pub max_range_m: f64,
    /// Sensor height above the ground (m). Default 0.63.
    pub mount_height_m: f64,
    /// Report ground returns (z = 0). The costmap (z ≥ 0.10) and the reward (z ≥ 0.15) drop
    /// them, so training skips them. Default true.
    pub ground_returns: bool,
    /// Computation mode. Default `Columns`.
    pub mode: ScanMode,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            channels: 32,
            elevation_min_deg: -55.0,
            elevation_max_deg: 15.0,
            azimuth_step_deg: 0.2,
            max_range_m: 10.0,
            mount_height_m: 0.63,
            ground_returns: true,
            mode: ScanMode::Columns,
        }
    }
}

impl LidarConfig {
    /// The reduced training scan: `azimuth_step_deg` wide steps, 4.6 m range (the costmap's
    /// far corner is √2·3.2 = 4.53 m away), no ground returns. `tests/lidar.rs` measures how far
    /// its costmaps are from the full scan's.
    pub fn reduced(azimuth_step_deg: f64) -> Self {
        Self {
            azimuth_step_deg,
            max_range_m: 4.6,
            ground_returns: false,
            ..Self::default()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("LidarConfig");
        c.positive("channels", self.channels as f64)?;
        c.less(
            "elevation_min_deg",
            self.elevation_min_deg,
            "elevation_max_deg",
            self.elevation_max_deg + 1e-9,
        )?;
        if self.elevation_min_deg <= -90.0 || self.elevation_max_deg >= 90.0 {
            return Err(ConfigError::new(
                "LidarConfig",
                "elevation_min_deg",
                self.elevation_min_deg,
                "elevations must lie in (−90°, 90°)",
            ));
        }
        c.positive("azimuth_step_deg", self.azimuth_step_deg)?;
        c.less("azimuth_step_deg", self.azimuth_step_deg, "360", 360.0)?;
        c.positive("max_range_m", self.max_range_m)?;
        c.positive("mount_height_m", self.mount_height_m)?;
        Ok(())
    }

    /// Number of azimuths per turn.
    pub fn azimuths(&self) -> usize {
        (360.0 / self.azimuth_step_deg).round() as usize + 1
    }

    /// Rays per scan (57,632 with the defaults).
    pub fn rays(&self) -> usize {
        self.azimuths() * self.channels
    }
}

/// A LiDAR with its precomputed ray directions.
#[derive(Debug, Clone)]
pub struct Lidar {
    cfg: LidarConfig,
    /// (cos, sin) of each azimuth in the sensor frame.
    azimuths: Vec<(f64, f64)>,
    /// tan of each elevation.
    tans: Vec<f64>,
    /// cos of each elevation.
    coss: Vec<f64>,
}

impl Lidar {
    /// Fails if `cfg` does not validate.
    pub fn new(cfg: LidarConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let n = cfg.azimuths();
        let azimuths = (0..n)
            .map(|k| {
                let a = (-180.0 + 360.0 * k as f64 / (n - 1) as f64).to_radians();
                (a.cos(), a.sin())
            })
            .collect();
        let elev = |k: usize| {
            let span = cfg.elevation_max_deg - cfg.elevation_min_deg;
            let frac = if cfg.channels == 1 {
                0.0
            } else {
                k as f64 / (cfg.channels - 1) as f64
            };
            (cfg.elevation_min_deg + span * frac).to_radians()
        };
        let tans = (0..cfg.channels).map(|k| elev(k).tan()).collect();
        let coss = (0..cfg.channels).map(|k| elev(k).cos()).collect();
        Ok(Self {
            cfg,
            azimuths,
            tans,
            coss,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &LidarConfig {
        &self.cfg
    }

    /// Replaces `points` with the returns seen from `pose`, in the robot frame (x forward, y
    /// left, z above the ground).
    pub fn scan(&self, terrain: &Terrain, pose: &Pose2, points: &mut Vec<Point3<f32>>) {
        points.clear();
        let origin = pose.translation.vector;
        let (sy, cy) = pose.rotation.angle().sin_cos();
        let mut intervals = Vec::new();
        for &(ca, sa) in &self.azimuths {
            let dir = Vector2::new(cy * ca - sy * sa, sy * ca + cy * sa);
            if self.cfg.mode == ScanMode::Columns {
                terrain.cast_all(origin, dir, self.cfg.max_range_m, &mut intervals);
            }
            for k in 0..self.cfg.channels {
                let (tan, s_max) = (self.tans[k], self.cfg.max_range_m * self.coss[k]);
                let hit = match self.cfg.mode {
                    ScanMode::Columns => self.resolve(terrain, &intervals, tan, s_max),
                    ScanMode::Full => self.cast_ray(terrain, origin, dir, tan, s_max),
                };
                if let Some((s, ground)) = hit
                    && (!ground || self.cfg.ground_returns)
                {
                    let z = if ground {
                        0.0
                    } else {
                        self.cfg.mount_height_m + s * tan
                    };
                    points.push(Point3::new((s * ca) as f32, (s * sa) as f32, z as f32));
                }
            }
        }
    }

    /// The ground distance of a descending ray, if within `s_max`.
    fn ground(&self, tan: f64, s_max: f64) -> Option<f64> {
        (tan < 0.0)
            .then(|| self.cfg.mount_height_m / -tan)
            .filter(|&s| s <= s_max)
    }

    fn resolve(
        &self,
        terrain: &Terrain,
        intervals: &[(f64, f64, usize)],
        tan: f64,
        s_max: f64,
    ) -> Option<(f64, bool)> {
        let ground = self.ground(tan, s_max);
        let limit = ground.unwrap_or(s_max);
        let obstacles = terrain.obstacles();
        let mut best: Option<f64> = None;
        for &(s_in, s_out, k) in intervals {
            if s_in > limit || best.is_some_and(|b| s_in >= b) {
                break;
            }
            if let Some(s) =
                prism_entry(self.cfg.mount_height_m, s_in, s_out, obstacles[k].top, tan)
                    .filter(|&s| s <= limit)
            {
                best = Some(best.map_or(s, |b: f64| b.min(s)));
            }
        }
        best.map(|s| (s, false)).or(ground.map(|s| (s, true)))
    }

    fn cast_ray(
        &self,
        terrain: &Terrain,
        origin: Vector2<f64>,
        dir: Vector2<f64>,
        tan: f64,
        s_max: f64,
    ) -> Option<(f64, bool)> {
        let ground = self.ground(tan, s_max);
        let limit = ground.unwrap_or(s_max);
        let obstacles = terrain.obstacles();
        let mut best: Option<f64> = None;
        terrain.grid().traverse(origin, dir, limit, |cell, t_exit| {
            for &k in cell {
                let o = &obstacles[k as usize];
                if let Some((s_in, s_out)) = o.shape.ray_interval(origin, dir)
                    && let Some(s) = prism_entry(self.cfg.mount_height_m, s_in, s_out, o.top, tan)
                        .filter(|&s| s <= limit)
                {
                    best = Some(best.map_or(s, |b: f64| b.min(s)));
                }
            }
            best.is_some_and(|b| b <= t_exit)
        });
        best.map(|s| (s, false)).or(ground.map(|s| (s, true)))
    }
}

/// Where along a horizontal track (within `[s_in, s_out]`, the part inside the prism's
/// footprint) a ray from height `h` with slope `tan` first lies inside a prism of height `top`.
pub(crate) fn prism_entry(h: f64, s_in: f64, s_out: f64, top: f64, tan: f64) -> Option<f64> {
    // z(s) = h + s·tan must lie in [0, top].
    let (lo, hi) = if tan > 0.0 {
        ((-h) / tan, (top - h) / tan)
    } else if tan < 0.0 {
        ((top - h) / tan, (-h) / tan)
    } else if (0.0..=top).contains(&h) {
        (f64::NEG_INFINITY, f64::INFINITY)
    } else {
        return None;
    };
    let s = s_in.max(lo).max(0.0);
    (s <= s_out.min(hi)).then_some(s)
}
