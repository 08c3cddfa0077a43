//! NaVILA's mid-level actions: the one action type of every crate, and the primitive sizes.

use serde::{Deserialize, Serialize};

/// VLN-CE's forward primitive: one `MOVE_FORWARD` is 25 cm (NaVILA's answers are 1–3 of them).
pub const FORWARD_STEP_CM: u32 = 25;
/// [`FORWARD_STEP_CM`] in metres.
pub const FORWARD_STEP_M: f64 = FORWARD_STEP_CM as f64 / 100.0;
/// VLN-CE's turn primitive, degrees: one `TURN_LEFT` / `TURN_RIGHT` is 15°.
pub const TURN_STEP_DEG: u32 = 15;

/// A NaVILA mid-level action. The wire and our logs spell it `forward`, `turn_left`, `turn_right`,
/// `stop`; the paper's logs and VLN-CE's Habitat names (`MOVE_FORWARD`, …) are accepted on input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    #[serde(alias = "MOVE_FORWARD")]
    Forward,
    #[serde(alias = "TURN_LEFT")]
    TurnLeft,
    #[serde(alias = "TURN_RIGHT")]
    TurnRight,
    #[serde(alias = "STOP")]
    Stop,
}

impl ActionKind {
    /// Every kind, in declaration order: the list the record schemas and the dashboard's test
    /// take, so neither keeps a copy of its own.
    pub const ALL: [ActionKind; 4] = [
        ActionKind::Forward,
        ActionKind::TurnLeft,
        ActionKind::TurnRight,
        ActionKind::Stop,
    ];

    /// A rotation in the sense of the phase labeler (`docs/method.md#phase-labels`).
    pub fn is_rotation(self) -> bool {
        matches!(self, ActionKind::TurnLeft | ActionKind::TurnRight)
    }

    /// The action of a VLN-CE action id in an R2R `_gt.json` file: 0 STOP, 1 MOVE_FORWARD,
    /// 2 TURN_LEFT, 3 TURN_RIGHT. VLN-CE also numbers LOOK_UP (4) and LOOK_DOWN (5), which are
    /// outside NaVILA's action space and never occur in the R2R reference paths: `None`, like any
    /// other id.
    pub fn from_vlnce_id(id: u8) -> Option<Self> {
        Some(match id {
            0 => ActionKind::Stop,
            1 => ActionKind::Forward,
            2 => ActionKind::TurnLeft,
            3 => ActionKind::TurnRight,
            _ => return None,
        })
    }

    /// The wire spelling, e.g. `"turn_left"`.
    pub fn as_str(self) -> &'static str {
        match self {
            ActionKind::Forward => "forward",
            ActionKind::TurnLeft => "turn_left",
            ActionKind::TurnRight => "turn_right",
            ActionKind::Stop => "stop",
        }
    }
}

/// The parsed action of a step answer and the text it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Action {
    pub kind: ActionKind,
    /// Metres, for `forward`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f64>,
    /// Degrees, positive, for `turn_left` / `turn_right`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_deg: Option<f64>,
    /// The model's answer as decoded.
    pub raw_text: String,
    /// true when `raw_text` named no action and `kind` is the fallback (forward 0.25 m, as HiVLA
    /// maps an unparsed answer); only possible with `decoding: free`.
    #[serde(default)]
    pub fallback: bool,
}

impl Action {
    /// The forward distance, metres; one primitive when absent.
    pub fn distance_or_primitive(&self) -> f64 {
        self.distance_m.unwrap_or(FORWARD_STEP_M)
    }

    /// The turn angle, degrees; one primitive when absent.
    pub fn angle_or_primitive(&self) -> f64 {
        self.angle_deg.unwrap_or(f64::from(TURN_STEP_DEG))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_spell_as_serde_does_and_accept_habitat_names() {
        for kind in ActionKind::ALL {
            assert_eq!(
                serde_json::to_value(kind).unwrap(),
                serde_json::Value::String(kind.as_str().into())
            );
        }
        let habitat: Vec<ActionKind> =
            serde_json::from_str(r#"["MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "STOP"]"#).unwrap();
        assert_eq!(
            habitat,
            [
                ActionKind::Forward,
                ActionKind::TurnLeft,
                ActionKind::TurnRight,
                ActionKind::Stop
            ]
        );
        assert!(serde_json::from_str::<ActionKind>(r#""LOOK_UP""#).is_err());
    }

    #[test]
    fn all_holds_every_kind_once() {
        // A new variant stops this match compiling: add it here and to `ALL`.
        let position = |k: ActionKind| match k {
            ActionKind::Forward => 0,
            ActionKind::TurnLeft => 1,
            ActionKind::TurnRight => 2,
            ActionKind::Stop => 3,
        };
        for (i, kind) in ActionKind::ALL.into_iter().enumerate() {
            assert_eq!(position(kind), i, "{kind:?}");
        }
    }

    #[test]
    fn vlnce_ids() {
        assert_eq!(ActionKind::from_vlnce_id(0), Some(ActionKind::Stop));
        assert_eq!(ActionKind::from_vlnce_id(3), Some(ActionKind::TurnRight));
        assert_eq!(ActionKind::from_vlnce_id(4), None);
        assert!(ActionKind::TurnLeft.is_rotation() && !ActionKind::Forward.is_rotation());
    }

    #[test]
    fn primitives() {
        assert_eq!(FORWARD_STEP_M, 0.25);
        let a = Action {
            kind: ActionKind::TurnLeft,
            distance_m: None,
            angle_deg: None,
            raw_text: String::new(),
            fallback: false,
        };
        assert_eq!(a.angle_or_primitive(), 15.0);
        assert_eq!(a.distance_or_primitive(), 0.25);
    }
}
