//! The simulator behind the [`Robot`] trait, so the same control loop that drives the real robot
//! drives a simulated one (odometry is ground truth, LiDAR and camera are rendered).

use std::convert::Infallible;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Vector3};

use super::camera::Camera;
use super::lidar::Lidar;
use super::shapes::Polygon;
use super::terrain::Terrain;
use navheads_controller::geometry::{Pose2, pose2};
use navheads_controller::kinematics::Twist;
use navheads_controller::robot::{CameraFrame, Robot};

/// Footprint of the robot (m), Table 5.
const FOOTPRINT: (f64, f64) = (1.06, 0.90);
/// Physics rate the commands are integrated at (Hz).
const PHYSICS_HZ: f64 = 60.0;

/// A simulated robot in a terrain.
pub struct SimRobot {
    terrain: Arc<Terrain>,
    lidar: Lidar,
    camera: Camera,
    pose: Pose2,
    collided: bool,
}

impl SimRobot {
    /// A robot at `pose`.
    pub fn new(terrain: Arc<Terrain>, lidar: Lidar, camera: Camera, pose: Pose2) -> Self {
        Self {
            terrain,
            lidar,
            camera,
            pose,
            collided: false,
        }
    }

    /// The planar pose (m, rad).
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// True once the footprint has touched an obstacle.
    pub fn collided(&self) -> bool {
        self.collided
    }
}

impl Robot for SimRobot {
    type Error = Infallible;

    fn odometry(&mut self) -> Result<Isometry3<f64>, Infallible> {
        let t = self.pose.translation.vector;
        Ok(Isometry3::new(
            Vector3::new(t.x, t.y, 0.0),
            Vector3::new(0.0, 0.0, self.pose.rotation.angle()),
        ))
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Infallible> {
        self.lidar.scan(&self.terrain, &self.pose, points);
        Ok(())
    }

    fn camera(&mut self) -> Result<CameraFrame, Infallible> {
        Ok(self.camera.render(&self.terrain, &self.pose))
    }

    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Infallible> {
        let steps = (dt * PHYSICS_HZ).round().max(1.0) as usize;
        let sub = dt / steps as f64;
        let (mut x, mut y, mut th) = (
            self.pose.translation.x,
            self.pose.translation.y,
            self.pose.rotation.angle(),
        );
        for _ in 0..steps {
            x += cmd.v * th.cos() * sub;
            y += cmd.v * th.sin() * sub;
            th += cmd.omega * sub;
        }
        self.pose = pose2(x, y, th);
        let body = Polygon::rectangle(self.pose.translation.vector, th, FOOTPRINT.0, FOOTPRINT.1);
        self.collided |= self.terrain.overlaps(&body);
        Ok(())
    }
}
