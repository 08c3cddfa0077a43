//! The robot pose of the contract and of every log.

use serde::{Deserialize, Serialize};

/// A robot pose in the world frame of the episode: x forward, y left at the start, yaw
/// counter-clockwise.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Pose {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Metres; 0 when omitted (ground robots).
    #[serde(default)]
    pub z: f64,
    /// Radians, counter-clockwise.
    pub yaw: f64,
}

impl Pose {
    /// Every component finite (what the server requires of a posted pose).
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.yaw.is_finite()
    }
}
