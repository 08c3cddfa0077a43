//! What the control loop needs from a robot, real or simulated: odometry, LiDAR points and camera
//! frames in; (v, ω) out. The simulator (a later `sim` module) and a real driver implement the
//! same trait, so one loop drives both.

use nalgebra::{Isometry3, Point3};

use crate::kinematics::Twist;

/// One RGB frame, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `width · height · 3` bytes, R G B.
    pub rgb: Vec<u8>,
}

/// A robot the controller can drive.
pub trait Robot {
    /// The driver's own failure (a dropped connection, a simulator error).
    type Error: std::error::Error + Send + Sync + 'static;

    /// The pose of the robot base in the odometry frame (m, rad). Only x, y and the yaw about
    /// +z are used for control; the full pose goes to the planner.
    fn odometry(&mut self) -> Result<Isometry3<f64>, Self::Error>;

    /// Replaces `points` with the latest scan in the robot frame: x forward, y left, z the height
    /// above the ground (m). A driver whose sensor frame differs applies its extrinsic first
    /// (see [`to_robot_frame`]).
    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Self::Error>;

    /// The latest camera frame.
    fn camera(&mut self) -> Result<CameraFrame, Self::Error>;

    /// Commands (v, ω) for the next `dt` seconds and returns when the next control tick is due:
    /// a simulator integrates `dt`, a real robot publishes and waits for its clock.
    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Self::Error>;
}

/// A borrowed robot drives like the robot itself, so a wrapper (such as the recorder) can hold a
/// driver that its owner still reaches for driver-specific calls.
impl<R: Robot + ?Sized> Robot for &mut R {
    type Error = R::Error;

    fn odometry(&mut self) -> Result<Isometry3<f64>, Self::Error> {
        (**self).odometry()
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Self::Error> {
        (**self).lidar(points)
    }

    fn camera(&mut self) -> Result<CameraFrame, Self::Error> {
        (**self).camera()
    }

    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Self::Error> {
        (**self).apply(cmd, dt)
    }
}

/// Moves sensor-frame points into the robot frame in place, with the sensor's mounting pose
/// (`extrinsic`: sensor → robot base; its z carries the mounting height above the ground).
pub fn to_robot_frame(extrinsic: &Isometry3<f32>, points: &mut [Point3<f32>]) {
    for p in points {
        *p = extrinsic.transform_point(p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn extrinsic_lifts_and_turns_points() {
        // A LiDAR 0.63 m up, mounted turned a quarter left.
        let extrinsic = Isometry3::from_parts(
            Translation3::new(0.1, 0.0, 0.63),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f32::consts::FRAC_PI_2),
        );
        let mut pts = vec![Point3::new(1.0, 0.0, -0.5)];
        to_robot_frame(&extrinsic, &mut pts);
        assert!((pts[0] - Point3::new(0.1, 1.0, 0.13)).norm() < 1e-6);
    }
}
