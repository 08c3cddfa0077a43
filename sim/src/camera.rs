//! A first-person ray-cast RGB camera (384 × 384 by default) so the VLA loop gets real frames:
//! a pinhole looking along the robot's heading, obstacles in distinct colours (or each in its own
//! colour, [`Terrain::with_colours`]) shaded by distance, a checkered floor and a sky gradient.
//! Each image column walks the spatial grid once; its pixels resolve against the collected
//! obstacle intervals.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::lidar::prism_entry;
use super::terrain::{ObstacleKind, Terrain};
use navheads_controller::config::{Check, ConfigError};
use navheads_controller::geometry::Pose2;
use navheads_controller::robot::CameraFrame;

/// Camera parameters. The paper gives the frame size (384 × 384, NaVILA's input); mount height
/// and field of view are this simulator's choice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width (pixels). Default 384.
    pub width: u32,
    /// Image height (pixels). Default 384.
    pub height: u32,
    /// Horizontal field of view (degrees). Default 90.
    pub hfov_deg: f64,
    /// Camera height above the ground (m). Default 1.2 (above the 1 m obstacle tops).
    pub height_m: f64,
    /// Farthest rendered distance along the ground (m). Default 40.
    pub max_range_m: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 384,
            height: 384,
            hfov_deg: 90.0,
            height_m: 1.2,
            max_range_m: 40.0,
        }
    }
}

impl CameraConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("CameraConfig");
        c.positive("width", f64::from(self.width))?;
        c.positive("height", f64::from(self.height))?;
        c.positive("hfov_deg", self.hfov_deg)?;
        c.less("hfov_deg", self.hfov_deg, "180", 180.0)?;
        c.positive("height_m", self.height_m)?;
        c.positive("max_range_m", self.max_range_m)
    }
}

/// Renders frames of a terrain.
#[derive(Debug, Clone)]
pub struct Camera {
    cfg: CameraConfig,
}

const SKY_TOP: [f32; 3] = [90.0, 140.0, 220.0];
const SKY_HORIZON: [f32; 3] = [200.0, 220.0, 240.0];
const FLOOR: [[f32; 3]; 2] = [[150.0, 140.0, 120.0], [120.0, 112.0, 96.0]];
/// Cylinders take the warm half of the palette, boxes the cool half.
const CYLINDER_COLOURS: [[f32; 3]; 3] = [
    [220.0, 60.0, 50.0],
    [230.0, 150.0, 40.0],
    [200.0, 60.0, 160.0],
];
const BOX_COLOURS: [[f32; 3]; 3] = [
    [40.0, 150.0, 70.0],
    [50.0, 90.0, 200.0],
    [40.0, 170.0, 170.0],
];

impl Camera {
    /// Fails if `cfg` does not validate.
    pub fn new(cfg: CameraConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Self { cfg })
    }

    /// The frame seen from `pose`.
    pub fn render(&self, terrain: &Terrain, pose: &Pose2) -> CameraFrame {
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        let f = (w as f64 / 2.0) / (self.cfg.hfov_deg.to_radians() / 2.0).tan();
        let yaw = pose.rotation.angle();
        let forward = Vector2::new(yaw.cos(), yaw.sin());
        let left = Vector2::new(-forward.y, forward.x);
        let origin = pose.translation.vector;
        let mut rgb = vec![0u8; w * h * 3];
        let mut intervals = Vec::new();
        let obstacles = terrain.obstacles();
        for u in 0..w {
            // Image x grows to the right, which is −y (robot-right) in the robot frame.
            let x_u = (u as f64 + 0.5 - w as f64 / 2.0) / f;
            let track = forward - x_u * left;
            let len = track.norm();
            let dir = track / len;
            terrain.cast_all(origin, dir, self.cfg.max_range_m, &mut intervals);
            for v in 0..h {
                let y_v = (h as f64 / 2.0 - v as f64 - 0.5) / f;
                let tan = y_v / len;
                let hit = intervals.iter().find_map(|&(s_in, s_out, k)| {
                    prism_entry(self.cfg.height_m, s_in, s_out, obstacles[k].top, tan)
                        .map(|s| (s, k))
                });
                let ground = (tan < 0.0)
                    .then(|| self.cfg.height_m / -tan)
                    .filter(|&s| s <= self.cfg.max_range_m);
                let colour = match (hit, ground) {
                    (Some((s, k)), g) if g.is_none_or(|g| s <= g) => {
                        let base = match (terrain.colour(k), obstacles[k].kind) {
                            (Some(c), _) => c.map(f32::from),
                            (None, ObstacleKind::Cylinder) => CYLINDER_COLOURS[k % 3],
                            (None, ObstacleKind::Box) => BOX_COLOURS[k % 3],
                        };
                        shade(base, s, self.cfg.max_range_m)
                    }
                    (_, Some(s)) => {
                        let p = origin + dir * s;
                        let checker =
                            (p.x.floor() as i64 + p.y.floor() as i64).rem_euclid(2) as usize;
                        shade(FLOOR[checker], s, self.cfg.max_range_m)
                    }
                    _ => {
                        let t = (tan.atan() / std::f64::consts::FRAC_PI_2).clamp(0.0, 1.0) as f32;
                        std::array::from_fn(|c| SKY_HORIZON[c] + (SKY_TOP[c] - SKY_HORIZON[c]) * t)
                    }
                };
                let px = &mut rgb[(v * w + u) * 3..(v * w + u) * 3 + 3];
                px.iter_mut()
                    .zip(colour)
                    .for_each(|(o, c)| *o = c.round().clamp(0.0, 255.0) as u8);
            }
        }
        CameraFrame {
            width: self.cfg.width,
            height: self.cfg.height,
            rgb,
        }
    }
}

/// Fades toward the horizon haze with distance, so depth reads in the image.
fn shade(base: [f32; 3], distance: f64, max: f64) -> [f32; 3] {
    let t = (distance / max).clamp(0.0, 1.0) as f32 * 0.7;
    std::array::from_fn(|c| base[c] * (1.0 - t) + SKY_HORIZON[c] * t)
}
