//! The simulated world of the tests: the evaluation tile and a robot on its free centre platform,
//! facing the way with the longest clear corridor.

use std::f64::consts::TAU;
use std::sync::Arc;

use nalgebra::Vector2;
use navheads_controller::geometry::{Pose2, pose2};
use navheads_controller::sim::{
    Camera, CameraConfig, Lidar, LidarConfig, SimRobot, Terrain, TerrainConfig,
};

use crate::HarnessError;

/// Clearance the robot's 1.06 × 0.90 m footprint needs around its centre line (m): half its
/// diagonal, 0.70, plus margin.
const CORRIDOR_HALF_WIDTH_M: f64 = 0.8;
/// Headings tried for the start pose.
const HEADINGS: usize = 72;
/// Spacing of the clearance probes along a heading (m).
const PROBE_STEP_M: f64 = 0.1;

/// The evaluation tile (seed 10) and the start pose at its centre.
pub fn world() -> Result<(Arc<Terrain>, Pose2), HarnessError> {
    let terrain = Arc::new(Terrain::generate(TerrainConfig::evaluation())?);
    let centre = terrain.origins()[0];
    let yaw = clear_heading(&terrain, centre, 10.0);
    Ok((terrain, pose2(centre.x, centre.y, yaw)))
}

/// The heading from `from` whose straight corridor stays clear the longest (up to `max_m`).
pub fn clear_heading(terrain: &Terrain, from: Vector2<f64>, max_m: f64) -> f64 {
    let clear_length = |yaw: f64| {
        let dir = Vector2::new(yaw.cos(), yaw.sin());
        let probes = (max_m / PROBE_STEP_M) as usize;
        (0..=probes)
            .map(|k| k as f64 * PROBE_STEP_M)
            .take_while(|&s| {
                terrain.clearance(from + dir * s, CORRIDOR_HALF_WIDTH_M) >= CORRIDOR_HALF_WIDTH_M
            })
            .last()
            .unwrap_or(0.0)
    };
    (0..HEADINGS)
        .map(|k| k as f64 * TAU / HEADINGS as f64)
        .map(|yaw| (yaw, clear_length(yaw)))
        .fold((0.0, -1.0), |best, c| if c.1 > best.1 { c } else { best })
        .0
}

/// The simulated robot at `start`: the 384 × 384 camera (NaVILA's input) and the reduced 1° LiDAR
/// scan (361 × 32 rays instead of 57,632: the tests need the loop, not the full scan).
pub fn sim_robot(terrain: Arc<Terrain>, start: Pose2) -> Result<SimRobot, HarnessError> {
    Ok(SimRobot::new(
        terrain,
        Lidar::new(LidarConfig::reduced(1.0))?,
        Camera::new(CameraConfig::default())?,
        start,
    ))
}
