//! The channels of a recording: one topic per kind of message, each with its schema.

use crate::schemas;

/// One kind of message: its topic and schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Topic {
    Pose,
    Camera,
    Costmap,
    Action,
    Detector,
    Anomaly,
    Rollback,
}

impl Topic {
    pub const ALL: [Topic; 7] = [
        Topic::Pose,
        Topic::Camera,
        Topic::Costmap,
        Topic::Action,
        Topic::Detector,
        Topic::Anomaly,
        Topic::Rollback,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Topic::Pose => "/navheads/pose",
            Topic::Camera => "/navheads/camera",
            Topic::Costmap => "/navheads/costmap",
            Topic::Action => "/navheads/action",
            Topic::Detector => "/navheads/detector",
            Topic::Anomaly => "/navheads/anomaly",
            Topic::Rollback => "/navheads/rollback",
        }
    }

    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Pose => "foxglove.PoseInFrame",
            Topic::Camera => "foxglove.CompressedImage",
            Topic::Costmap => "foxglove.Grid",
            Topic::Action => "navheads.Action",
            Topic::Detector => "navheads.Detector",
            Topic::Anomaly => "navheads.Anomaly",
            Topic::Rollback => "navheads.Rollback",
        }
    }

    /// The JSON Schema its channel carries.
    pub(crate) fn schema(self) -> String {
        match self {
            Topic::Pose => schemas::pose_in_frame(),
            Topic::Camera => schemas::compressed_image(),
            Topic::Costmap => schemas::grid(),
            Topic::Action => schemas::action(),
            Topic::Detector => schemas::detector(),
            Topic::Anomaly => schemas::anomaly(),
            Topic::Rollback => schemas::rollback(),
        }
    }
}
