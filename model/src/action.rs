//! NaVILA's answer sentences and how its evaluation code turns text into an action
//! (`docs/conventions.md#the-answer-set`, `docs/conventions.md#parsing-and-snapping`): the first class pattern that matches wins, in the order stop,
//! forward, left, right; distances and angles default to one primitive and are snapped to the trained
//! values when they are not a multiple of the primitive.

use std::sync::LazyLock;

use navheads_api::{ActionKind, FORWARD_STEP_CM, FORWARD_STEP_M, TURN_STEP_DEG};
use regex::Regex;
use serde::{Deserialize, Serialize};

/// A mid-level action: metres for `forward`, degrees for turns (as NaVILA's text has them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Action {
    pub kind: ActionKind,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub angle_deg: Option<f32>,
}

/// The ten answers NaVILA was trained to give (R2R annotation vocabulary; note the singular "degree").
pub const ANSWERS: [&str; 10] = [
    "The next action is move forward 25 cm.",
    "The next action is move forward 50 cm.",
    "The next action is move forward 75 cm.",
    "The next action is turn left 15 degree.",
    "The next action is turn left 30 degree.",
    "The next action is turn left 45 degree.",
    "The next action is turn right 15 degree.",
    "The next action is turn right 30 degree.",
    "The next action is turn right 45 degree.",
    "I think I should stop because I have finished the instruction.",
];

/// Free text that names no action.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no action in model output {text:?}")]
pub struct ParseError {
    pub text: String,
}

static CLASSES: LazyLock<[(ActionKind, Regex); 4]> = LazyLock::new(|| {
    let re = |p: &str| Regex::new(p).expect("static pattern");
    [
        (ActionKind::Stop, re(r"(?i)\bstop\b")),
        (ActionKind::Forward, re(r"(?i)\bis move forward\b")),
        (ActionKind::TurnLeft, re(r"(?i)\bis turn left\b")),
        (ActionKind::TurnRight, re(r"(?i)\bis turn right\b")),
    ]
});
static DISTANCE: LazyLock<Regex> =
    LazyLock::new(|| Regex::new(r"(?i)move forward (\d+) cm").expect("static pattern"));
static LEFT: LazyLock<Regex> =
    LazyLock::new(|| Regex::new(r"(?i)turn left (\d+) degree").expect("static pattern"));
static RIGHT: LazyLock<Regex> =
    LazyLock::new(|| Regex::new(r"(?i)turn right (\d+) degree").expect("static pattern"));

fn number(re: &Regex, text: &str) -> Option<u64> {
    re.captures(text)?.get(1)?.as_str().parse().ok()
}

/// Values that are not a multiple of the primitive snap to the nearest trained value (ties go to the
/// smaller one, as `min(…, key=abs diff)` does).
fn snap(value: u64, step: u32, trained: [u32; 3]) -> u32 {
    if value.is_multiple_of(u64::from(step)) && value > 0 {
        return u32::try_from(value).unwrap_or(u32::MAX);
    }
    *trained
        .iter()
        .min_by_key(|&&t| (i128::from(t) - i128::from(value)).unsigned_abs())
        .expect("non-empty")
}

/// Parses an answer as NaVILA's evaluation loop does.
pub fn parse_action(text: &str) -> Result<Action, ParseError> {
    let kind = CLASSES
        .iter()
        .find(|(_, re)| re.is_match(text))
        .map(|(kind, _)| *kind)
        .ok_or_else(|| ParseError { text: text.into() })?;
    let turn = |re: &Regex| {
        let deg = number(re, text).unwrap_or(u64::from(TURN_STEP_DEG));
        snap(deg, TURN_STEP_DEG, [15, 30, 45]) as f32
    };
    Ok(match kind {
        ActionKind::Stop => Action {
            kind,
            distance_m: None,
            angle_deg: None,
        },
        ActionKind::Forward => {
            let cm = number(&DISTANCE, text).unwrap_or(u64::from(FORWARD_STEP_CM));
            Action {
                kind,
                distance_m: Some(snap(cm, FORWARD_STEP_CM, [25, 50, 75]) as f32 / 100.0),
                angle_deg: None,
            }
        }
        ActionKind::TurnLeft => Action {
            kind,
            distance_m: None,
            angle_deg: Some(turn(&LEFT)),
        },
        ActionKind::TurnRight => Action {
            kind,
            distance_m: None,
            angle_deg: Some(turn(&RIGHT)),
        },
    })
}

impl Action {
    /// The forward distance in metres, one primitive when absent.
    fn distance_or_primitive(&self) -> f32 {
        self.distance_m.unwrap_or(FORWARD_STEP_M as f32)
    }

    /// The turn angle in degrees, one primitive when absent.
    fn angle_or_primitive(&self) -> f32 {
        self.angle_deg.unwrap_or(TURN_STEP_DEG as f32)
    }

    /// NaVILA's answer sentence for this action (the form constrained decoding produces).
    pub fn sentence(&self) -> String {
        match self.kind {
            ActionKind::Stop => ANSWERS[9].to_string(),
            ActionKind::Forward => format!(
                "The next action is move forward {} cm.",
                (self.distance_or_primitive() * 100.0).round() as i64
            ),
            ActionKind::TurnLeft => format!(
                "The next action is turn left {} degree.",
                self.angle_or_primitive().round() as i64
            ),
            ActionKind::TurnRight => format!(
                "The next action is turn right {} degree.",
                self.angle_or_primitive().round() as i64
            ),
        }
    }

    /// Number of VLN-CE primitives (25 cm / 15°) the action expands to; 1 for stop.
    pub fn primitives(&self) -> u32 {
        match self.kind {
            ActionKind::Stop => 1,
            ActionKind::Forward => {
                ((self.distance_or_primitive() * 100.0).round() as u32 / FORWARD_STEP_CM).max(1)
            }
            ActionKind::TurnLeft | ActionKind::TurnRight => {
                (self.angle_or_primitive().round() as u32 / TURN_STEP_DEG).max(1)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_trained_answer_round_trips() {
        for answer in ANSWERS {
            let action = parse_action(answer).unwrap();
            assert_eq!(action.sentence(), answer);
        }
    }

    #[test]
    fn class_order_snapping_and_defaults() {
        // "stop" wins even when a move is named too.
        assert_eq!(
            parse_action("The next action is move forward 50 cm, then stop")
                .unwrap()
                .kind,
            ActionKind::Stop
        );
        let a = parse_action("The next action is move forward 60 cm.").unwrap();
        assert_eq!(a.distance_m, Some(0.5));
        let a = parse_action("the next action IS MOVE FORWARD 100 cm.").unwrap();
        assert_eq!((a.distance_m, a.primitives()), (Some(1.0), 4));
        let a = parse_action("The next action is move forward.").unwrap();
        assert_eq!(a.distance_m, Some(0.25));
        let a = parse_action("The next action is turn left 20 degree.").unwrap();
        assert_eq!(a.angle_deg, Some(15.0));
        let a = parse_action("The next action is turn right 40 degree.").unwrap();
        assert_eq!(
            (a.kind, a.angle_deg, a.primitives()),
            (ActionKind::TurnRight, Some(45.0), 3)
        );
        // "stopped" is not the word "stop".
        assert!(parse_action("I stopped and looked around").is_err());
        assert!(parse_action("").is_err());
    }
}
