//! Landmark worlds for instruction following: a walled arena (14 × 14 m by default) with a few
//! landmarks the camera can tell apart, each a (colour, shape) pair that occurs once in its world,
//! so "the red pillar" names one object. The world is an ordinary [`Terrain`] (the camera, ray
//! casts, the footprint test and any planner on `Terrain` work unchanged), each landmark rendered
//! in its own colour. ChaCha8, reproducible bit for bit for a seed.

use std::f64::consts::TAU;
use std::fmt;

use nalgebra::Vector2;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::camera::CameraConfig;
use super::shapes::Polygon;
use super::terrain::{Obstacle, ObstacleKind, Terrain, TerrainConfig};
use navheads_controller::config::{Check, ConfigError};

/// A landmark's colour: seven hues far apart in RGB and from the floor, sky and arena walls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Colour {
    Red,
    Green,
    Blue,
    Yellow,
    Purple,
    Orange,
    White,
}

impl Colour {
    /// Every colour, in a fixed order.
    pub const ALL: [Colour; 7] = [
        Colour::Red,
        Colour::Green,
        Colour::Blue,
        Colour::Yellow,
        Colour::Purple,
        Colour::Orange,
        Colour::White,
    ];

    /// The word used in instructions.
    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
            Colour::Yellow => "yellow",
            Colour::Purple => "purple",
            Colour::Orange => "orange",
            Colour::White => "white",
        }
    }

    /// The rendered colour (before distance haze).
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Colour::Red => [215, 25, 25],
            Colour::Green => [20, 165, 40],
            Colour::Blue => [25, 55, 225],
            Colour::Yellow => [245, 215, 0],
            Colour::Purple => [135, 30, 175],
            Colour::Orange => [250, 120, 0],
            Colour::White => [255, 255, 255],
        }
    }
}

/// A landmark's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    /// A tall 4- or 5-sided prism.
    Pillar,
    /// A long, thin, waist-high slab.
    Wall,
    /// A low cube.
    Box,
}

impl Shape {
    /// Every shape, in a fixed order.
    pub const ALL: [Shape; 3] = [Shape::Pillar, Shape::Wall, Shape::Box];

    /// The word used in instructions.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Pillar => "pillar",
            Shape::Wall => "wall",
            Shape::Box => "box",
        }
    }
}

/// One landmark of a world.
#[derive(Debug, Clone, PartialEq)]
pub struct Landmark {
    pub colour: Colour,
    pub shape: Shape,
    /// Its index in [`LandmarkWorld::terrain`]'s obstacles.
    pub obstacle: usize,
    /// Its footprint.
    pub footprint: Polygon,
}

impl Landmark {
    /// "red pillar".
    pub fn name(&self) -> String {
        format!("{} {}", self.colour.name(), self.shape.name())
    }

    /// Distance from `p` to the landmark's surface (m; 0 inside).
    pub fn distance(&self, p: Vector2<f64>) -> f64 {
        self.footprint.distance(p)
    }

    /// Its footprint's centre.
    pub fn center(&self) -> Vector2<f64> {
        self.footprint.center()
    }
}

impl fmt::Display for Landmark {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}", self.colour.name(), self.shape.name())
    }
}

/// Landmark world parameters (this project's choices: a room a 64-pixel camera sees across).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LandmarkConfig {
    /// Seed of the ChaCha8 stream that picks and places the landmarks. Default 0.
    pub seed: u64,
    /// Side of the square arena, walls included (m). Default 14.
    pub size_m: f64,
    /// Fewest landmarks. Default 6.
    pub min_landmarks: usize,
    /// Most landmarks. Default 9.
    pub max_landmarks: usize,
    /// Landmark centres keep at least this far from the arena's edge (m). Default 2.0.
    pub edge_margin_m: f64,
    /// Minimum distance between two landmark centres (m). Default 3.0 (a wall's half-length
    /// 0.8 on each side leaves a 1.4 m gap, wider than the robot's 0.9 m).
    pub min_spacing_m: f64,
    /// Placement attempts per landmark before the world makes do with fewer. Default 1000.
    pub max_tries: usize,
}

impl Default for LandmarkConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            size_m: 14.0,
            min_landmarks: 6,
            max_landmarks: 9,
            edge_margin_m: 2.0,
            min_spacing_m: 3.0,
            max_tries: 1000,
        }
    }
}

impl LandmarkConfig {
    /// The default world for `seed`.
    pub fn seeded(seed: u64) -> Self {
        Self {
            seed,
            ..Self::default()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("LandmarkConfig");
        c.positive("size_m", self.size_m)?;
        c.positive("min_landmarks", self.min_landmarks as f64)?;
        c.less(
            "max_landmarks",
            self.max_landmarks as f64,
            "21 (colour × shape pairs) + 1",
            (Colour::ALL.len() * Shape::ALL.len() + 1) as f64,
        )?;
        c.less(
            "min_landmarks",
            self.min_landmarks as f64,
            "max_landmarks + 1",
            self.max_landmarks as f64 + 1.0,
        )?;
        c.positive("edge_margin_m", self.edge_margin_m)?;
        c.less(
            "edge_margin_m",
            self.edge_margin_m,
            "size_m / 2",
            self.size_m / 2.0,
        )?;
        c.non_negative("min_spacing_m", self.min_spacing_m)?;
        c.positive("max_tries", self.max_tries as f64)
    }
}

/// Pillar circumradius (m).
pub const PILLAR_RADIUS_M: f64 = 0.3;
/// Pillar top (m): above the 1.2 m camera, so it stands out against the sky.
pub const PILLAR_TOP_M: f64 = 2.2;
/// Wall length × thickness (m).
pub const WALL_SIZE_M: (f64, f64) = (1.6, 0.3);
/// Wall top (m).
pub const WALL_TOP_M: f64 = 1.4;
/// Box side and top (m).
pub const BOX_SIDE_M: f64 = 0.7;
/// Arena wall thickness (m).
pub const ARENA_WALL_M: f64 = 0.2;
/// Arena wall top (m): low, so landmarks across the room stand above it.
pub const ARENA_WALL_TOP_M: f64 = 0.6;
/// Arena wall colour: a neutral grey, far from every landmark colour.
pub const ARENA_WALL_RGB: [u8; 3] = [95, 95, 105];
/// The camera resolution the VLA sees by default (px, square).
pub const DEFAULT_IMAGE_SIZE: u32 = 64;

/// A generated landmark world.
#[derive(Debug, Clone)]
pub struct LandmarkWorld {
    cfg: LandmarkConfig,
    terrain: Terrain,
    landmarks: Vec<Landmark>,
}

impl LandmarkWorld {
    /// Generates the world; the same config gives the same world bit for bit.
    pub fn generate(cfg: LandmarkConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let size = cfg.size_m;
        let count = rng.random_range(cfg.min_landmarks..=cfg.max_landmarks);
        let mut kinds: Vec<(Colour, Shape)> = Colour::ALL
            .iter()
            .flat_map(|&c| Shape::ALL.iter().map(move |&s| (c, s)))
            .collect();
        kinds.shuffle(&mut rng);
        let mut obstacles = Vec::new();
        let mut colours = Vec::new();
        let mut landmarks: Vec<Landmark> = Vec::new();
        let span = size - 2.0 * cfg.edge_margin_m;
        for &(colour, shape) in kinds.iter().take(count) {
            for _ in 0..cfg.max_tries {
                let center = Vector2::new(
                    cfg.edge_margin_m + rng.random::<f64>() * span,
                    cfg.edge_margin_m + rng.random::<f64>() * span,
                );
                if landmarks
                    .iter()
                    .any(|l| (l.center() - center).norm() < cfg.min_spacing_m)
                {
                    continue;
                }
                let yaw = rng.random::<f64>() * TAU;
                let (footprint, kind, top) = match shape {
                    Shape::Pillar => {
                        let sides = rng.random_range(4..6usize);
                        (
                            Polygon::regular(center, yaw, PILLAR_RADIUS_M, sides),
                            ObstacleKind::Cylinder,
                            PILLAR_TOP_M,
                        )
                    }
                    Shape::Wall => (
                        Polygon::rectangle(center, yaw, WALL_SIZE_M.0, WALL_SIZE_M.1),
                        ObstacleKind::Box,
                        WALL_TOP_M,
                    ),
                    Shape::Box => (
                        Polygon::rectangle(center, yaw, BOX_SIDE_M, BOX_SIDE_M),
                        ObstacleKind::Box,
                        BOX_SIDE_M,
                    ),
                };
                landmarks.push(Landmark {
                    colour,
                    shape,
                    obstacle: obstacles.len(),
                    footprint: footprint.clone(),
                });
                obstacles.push(Obstacle {
                    shape: footprint,
                    kind,
                    top,
                });
                colours.push(Some(colour.rgb()));
                break;
            }
        }
        // The four arena walls, inside [0, size]², after the landmarks.
        let (mid, t) = (size / 2.0, ARENA_WALL_M);
        for (center, yaw) in [
            (Vector2::new(mid, t / 2.0), 0.0),
            (Vector2::new(mid, size - t / 2.0), 0.0),
            (Vector2::new(t / 2.0, mid), TAU / 4.0),
            (Vector2::new(size - t / 2.0, mid), TAU / 4.0),
        ] {
            obstacles.push(Obstacle {
                shape: Polygon::rectangle(center, yaw, size, t),
                kind: ObstacleKind::Box,
                top: ARENA_WALL_TOP_M,
            });
            colours.push(Some(ARENA_WALL_RGB));
        }
        let terrain_cfg = TerrainConfig {
            seed: cfg.seed,
            rows: 1,
            cols: 1,
            tile_size_m: size,
            cylinders: 0,
            boxes: 0,
            ..TerrainConfig::evaluation()
        };
        let terrain = Terrain::from_obstacles(terrain_cfg, obstacles, vec![Vector2::repeat(mid)])
            .with_colours(colours);
        Ok(Self {
            cfg,
            terrain,
            landmarks,
        })
    }

    /// The configuration it was generated from.
    pub fn config(&self) -> &LandmarkConfig {
        &self.cfg
    }

    /// The world as a terrain (landmarks first, then the four arena walls).
    pub fn terrain(&self) -> &Terrain {
        &self.terrain
    }

    /// The landmarks.
    pub fn landmarks(&self) -> &[Landmark] {
        &self.landmarks
    }

    /// The landmark called `name` ("red pillar"), if the world has it.
    pub fn find(&self, name: &str) -> Option<&Landmark> {
        self.landmarks.iter().find(|l| l.name() == name)
    }

    /// The VLA camera: square `size` px ([`DEFAULT_IMAGE_SIZE`] for the model), the default field
    /// of view, mount and haze.
    pub fn camera_config(size: u32) -> CameraConfig {
        CameraConfig {
            width: size,
            height: size,
            ..CameraConfig::default()
        }
    }
}
