//! The VLA action of a logged step, named as in our logs and accepted as in the paper's.

use serde::{Deserialize, Serialize};

/// The action the VLA chose on a step. Our logs write the HTTP action kinds (`"forward"`, …);
/// the paper's Habitat names (`"MOVE_FORWARD"`, …) are accepted on input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ActionName {
    #[serde(rename = "stop", alias = "STOP")]
    Stop,
    #[serde(rename = "forward", alias = "MOVE_FORWARD")]
    Forward,
    #[serde(rename = "turn_left", alias = "TURN_LEFT")]
    TurnLeft,
    #[serde(rename = "turn_right", alias = "TURN_RIGHT")]
    TurnRight,
    #[serde(rename = "look_up", alias = "LOOK_UP")]
    LookUp,
    #[serde(rename = "look_down", alias = "LOOK_DOWN")]
    LookDown,
}

impl ActionName {
    /// Rotations in the sense of the labeler (§C.3: TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN).
    pub fn is_rotation(self) -> bool {
        matches!(
            self,
            ActionName::TurnLeft
                | ActionName::TurnRight
                | ActionName::LookUp
                | ActionName::LookDown
        )
    }

    /// The VLN-CE action id of a `_gt.json` file (0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT,
    /// 4 LOOK_UP, 5 LOOK_DOWN).
    pub fn from_vlnce_id(id: u8) -> Option<Self> {
        Some(match id {
            0 => ActionName::Stop,
            1 => ActionName::Forward,
            2 => ActionName::TurnLeft,
            3 => ActionName::TurnRight,
            4 => ActionName::LookUp,
            5 => ActionName::LookDown,
            _ => return None,
        })
    }
}
