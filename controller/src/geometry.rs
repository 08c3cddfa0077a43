//! Planar poses on nalgebra: the robot frame is x forward, y left, yaw counter-clockwise (`docs/conventions.md#units-and-frames`).

use nalgebra::{Isometry2, Isometry3, Point2, Vector2};

/// A planar pose in the odometry frame (metres, radians).
pub type Pose2 = Isometry2<f64>;

/// The pose at `(x, y)` with heading `yaw`.
pub fn pose2(x: f64, y: f64, yaw: f64) -> Pose2 {
    Isometry2::new(Vector2::new(x, y), yaw)
}

/// Heading of a planar pose in (-π, π].
pub fn yaw(pose: &Pose2) -> f64 {
    pose.rotation.angle()
}

/// Wraps an angle to [-π, π), as the paper code's `((a + π) mod 2π) − π`.
pub fn wrap_angle(angle: f64) -> f64 {
    (angle + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Projects a 3-D odometry pose onto the ground plane: (x, y) and the yaw about +z.
pub fn planar(pose: &Isometry3<f64>) -> Pose2 {
    let (_, _, yaw) = pose.rotation.euler_angles();
    pose2(pose.translation.x, pose.translation.y, yaw)
}

/// The motion from `previous` to `current` expressed in the `previous` robot frame: the
/// (Δx, Δy, Δθ) that the costmap warp and the paper code use.
pub fn motion_delta(previous: &Pose2, current: &Pose2) -> Pose2 {
    previous.inv_mul(current)
}

/// A point of the odometry frame seen from the robot at `pose`.
pub fn to_robot_frame(pose: &Pose2, point: &Point2<f64>) -> Vector2<f64> {
    pose.inverse_transform_point(point).coords
}

/// The point `distance` metres straight ahead of `pose`.
pub fn ahead(pose: &Pose2, distance: f64) -> Point2<f64> {
    pose.transform_point(&Point2::new(distance, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn delta_is_expressed_in_the_previous_frame() {
        // Facing +y, then one metre further along +y and turned a quarter left.
        let prev = pose2(1.0, 2.0, FRAC_PI_2);
        let cur = pose2(1.0, 3.0, PI);
        let d = motion_delta(&prev, &cur);
        assert!((d.translation.x - 1.0).abs() < 1e-12);
        assert!(d.translation.y.abs() < 1e-12);
        assert!((yaw(&d) - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn wrap_matches_the_paper_convention() {
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(PI) + PI).abs() < 1e-12);
        assert!((wrap_angle(-0.25) + 0.25).abs() < 1e-12);
    }

    #[test]
    fn robot_frame_goal() {
        let pose = pose2(0.0, 0.0, FRAC_PI_2);
        let g = to_robot_frame(&pose, &Point2::new(0.0, 2.0));
        assert!((g.x - 2.0).abs() < 1e-12 && g.y.abs() < 1e-12);
        let a = ahead(&pose, 0.5);
        assert!(a.x.abs() < 1e-12 && (a.y - 0.5).abs() < 1e-12);
    }

    #[test]
    fn planar_projection_keeps_yaw() {
        let p3 = Isometry3::new(
            nalgebra::Vector3::new(1.0, -2.0, 0.3),
            nalgebra::Vector3::new(0.0, 0.0, 0.7),
        );
        let p = planar(&p3);
        assert!((yaw(&p) - 0.7).abs() < 1e-12);
        assert!((p.translation.x - 1.0).abs() < 1e-12);
    }
}
