//! The messages as they go on the wire: JSON in the shape of each channel's schema
//! (`schemas.rs`), Foxglove's field names for its well-known types.

use navheads_api::{Action, Checkpoint, Pose};
use serde::Serialize;

use crate::recorder::Nanos;

/// `foxglove.NumericType` UINT8.
pub(crate) const UINT8: u8 = 1;
/// The odometry frame every pose and grid is placed in.
pub(crate) const ODOM: &str = "odom";

#[derive(Serialize)]
pub(crate) struct Time {
    sec: u64,
    nsec: u32,
}

pub(crate) fn time(t: Nanos) -> Time {
    Time {
        sec: t / 1_000_000_000,
        nsec: (t % 1_000_000_000) as u32,
    }
}

#[derive(Serialize)]
pub(crate) struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
pub(crate) struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
pub(crate) struct FoxglovePose {
    position: Vector3,
    orientation: Quaternion,
}

/// A planar pose (yaw about +z) as Foxglove's position and quaternion.
pub(crate) fn foxglove_pose(x: f64, y: f64, z: f64, yaw: f64) -> FoxglovePose {
    let (s, c) = (yaw / 2.0).sin_cos();
    FoxglovePose {
        position: Vector3 { x, y, z },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        },
    }
}

#[derive(Serialize)]
pub(crate) struct PoseInFrame<'a> {
    pub timestamp: Time,
    pub frame_id: &'a str,
    pub pose: FoxglovePose,
}

#[derive(Serialize)]
pub(crate) struct CompressedImage<'a> {
    pub timestamp: Time,
    pub frame_id: &'a str,
    pub data: String,
    pub format: &'a str,
}

#[derive(Serialize)]
pub(crate) struct CellSize {
    pub x: f64,
    pub y: f64,
}

#[derive(Serialize)]
pub(crate) struct PackedElementField<'a> {
    pub name: &'a str,
    pub offset: u32,
    #[serde(rename = "type")]
    pub kind: u8,
}

#[derive(Serialize)]
pub(crate) struct GridMessage<'a> {
    pub timestamp: Time,
    pub frame_id: &'a str,
    pub pose: FoxglovePose,
    pub column_count: u32,
    pub cell_size: CellSize,
    pub row_stride: u32,
    pub cell_stride: u32,
    pub fields: [PackedElementField<'a>; 1],
    pub data: String,
}

#[derive(Serialize)]
pub(crate) struct ActionMessage<'a> {
    pub timestamp: Time,
    pub step: u64,
    #[serde(flatten)]
    pub action: &'a Action,
}

#[derive(Serialize)]
pub(crate) struct DetectorMessage {
    pub timestamp: Time,
    pub step: u64,
    pub r_t: Option<f64>,
    pub e_t: f64,
    pub threshold: Option<f64>,
    pub consecutive: usize,
    pub anomaly: bool,
    pub fired: bool,
}

#[derive(Serialize)]
pub(crate) struct AnomalyMessage<'a> {
    pub timestamp: Time,
    pub step: u64,
    pub r_t: Option<f64>,
    pub consecutive: usize,
    pub checkpoint: Option<&'a Checkpoint>,
}

#[derive(Serialize)]
pub(crate) struct RollbackMessage<'a> {
    pub timestamp: Time,
    /// The step rolled back to; the steps after it were undone.
    pub to_step: u64,
    /// Where the robot drove back to.
    pub pose: &'a Pose,
    /// The history length restored, when known (an episode log does not say).
    pub frames: Option<usize>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_yaw_is_a_rotation_about_z() {
        let p = foxglove_pose(1.0, 2.0, 0.0, std::f64::consts::FRAC_PI_2);
        let q = p.orientation;
        assert!((q.z - 0.5f64.sqrt()).abs() < 1e-12 && (q.w - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!((q.x, q.y), (0.0, 0.0));
    }

    #[test]
    fn a_time_splits_into_seconds_and_nanoseconds() {
        let t = time(3_000_000_007);
        assert_eq!((t.sec, t.nsec), (3, 7));
    }
}
