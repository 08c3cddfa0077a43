//! The simulated world of the tests: the evaluation tile and a robot on its free centre platform,
//! facing the way with the longest clear corridor.

use std::sync::Arc;

use navheads_controller::geometry::{Pose2, pose2};
use navheads_sim::{Camera, CameraConfig, Lidar, LidarConfig, SimRobot, Terrain, TerrainConfig};

use crate::HarnessError;

/// Clearance the robot's 1.06 × 0.90 m footprint needs around its centre line (m): half its
/// diagonal, 0.70, plus margin.
const CORRIDOR_HALF_WIDTH_M: f64 = 0.8;
/// Headings tried for the start pose (5° apart).
const HEADINGS: usize = 72;

/// The evaluation tile (seed 10) and the start pose at its centre.
pub fn world() -> Result<(Arc<Terrain>, Pose2), HarnessError> {
    let terrain = Arc::new(Terrain::generate(TerrainConfig::evaluation())?);
    let centre = terrain.origins()[0];
    let yaw = terrain.clearest_heading(centre, CORRIDOR_HALF_WIDTH_M, 10.0, HEADINGS);
    Ok((terrain, pose2(centre.x, centre.y, yaw)))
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
