//! NaVILA's answer sentences and how its evaluation code turns text into an action
//! (`docs/conventions.md#the-answer-set`, `docs/conventions.md#parsing-and-snapping`): the first class pattern that matches wins, in the order stop,
//! forward, left, right; distances and angles default to one primitive and are snapped to the trained
//! values when they are not a multiple of the primitive. The action is the wire's
//! [`navheads_api::Action`]; [`answer_action`] is the one rule from an answer to it.

use std::sync::LazyLock;

use navheads_api::{Action, ActionKind, FORWARD_STEP_CM, FORWARD_STEP_M, TURN_STEP_DEG};
use regex::Regex;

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

/// Parses an answer as NaVILA's evaluation loop does; `raw_text` is the answer.
pub fn parse_action(text: &str) -> Result<Action, ParseError> {
    let kind = CLASSES
        .iter()
        .find(|(_, re)| re.is_match(text))
        .map(|(kind, _)| *kind)
        .ok_or_else(|| ParseError { text: text.into() })?;
    let turn = |re: &Regex| {
        let deg = number(re, text).unwrap_or(u64::from(TURN_STEP_DEG));
        f64::from(snap(deg, TURN_STEP_DEG, [15, 30, 45]))
    };
    let (distance_m, angle_deg) = match kind {
        ActionKind::Stop => (None, None),
        ActionKind::Forward => {
            let cm = number(&DISTANCE, text).unwrap_or(u64::from(FORWARD_STEP_CM));
            let cm = snap(cm, FORWARD_STEP_CM, [25, 50, 75]);
            (Some(f64::from(cm) / 100.0), None)
        }
        ActionKind::TurnLeft => (None, Some(turn(&LEFT))),
        ActionKind::TurnRight => (None, Some(turn(&RIGHT))),
    };
    Ok(Action {
        kind,
        distance_m,
        angle_deg,
        raw_text: text.into(),
        fallback: false,
    })
}

/// The action a step answers: [`parse_action`], or, for text that names no action, HiVLA's
/// fallback of one forward primitive, marked `fallback`
/// (`docs/conventions.md#parsing-an-answer`).
pub fn answer_action(text: &str) -> Action {
    parse_action(text).unwrap_or_else(|_| Action {
        kind: ActionKind::Forward,
        distance_m: Some(FORWARD_STEP_M),
        angle_deg: None,
        raw_text: text.into(),
        fallback: true,
    })
}

/// NaVILA's answer sentence for `action` (the form constrained decoding produces); a missing
/// distance or angle is one primitive.
pub fn answer_sentence(action: &Action) -> String {
    match action.kind {
        ActionKind::Stop => ANSWERS[9].to_string(),
        ActionKind::Forward => format!(
            "The next action is move forward {} cm.",
            (action.distance_or_primitive() * 100.0).round() as i64
        ),
        ActionKind::TurnLeft => format!(
            "The next action is turn left {} degree.",
            action.angle_or_primitive().round() as i64
        ),
        ActionKind::TurnRight => format!(
            "The next action is turn right {} degree.",
            action.angle_or_primitive().round() as i64
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_trained_answer_round_trips() {
        for answer in ANSWERS {
            let action = parse_action(answer).unwrap();
            assert_eq!(answer_sentence(&action), answer);
            assert_eq!((action.raw_text.as_str(), action.fallback), (answer, false));
            assert_eq!(answer_action(answer), action);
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
        assert_eq!(a.distance_m, Some(1.0));
        let a = parse_action("The next action is move forward.").unwrap();
        assert_eq!(a.distance_m, Some(0.25));
        let a = parse_action("The next action is turn left 20 degree.").unwrap();
        assert_eq!(a.angle_deg, Some(15.0));
        let a = parse_action("The next action is turn right 40 degree.").unwrap();
        assert_eq!((a.kind, a.angle_deg), (ActionKind::TurnRight, Some(45.0)));
        // "stopped" is not the word "stop".
        assert!(parse_action("I stopped and looked around").is_err());
        assert!(parse_action("").is_err());
    }

    #[test]
    fn an_answer_that_names_no_action_is_one_forward_primitive() {
        let a = answer_action("I stopped and looked around");
        assert_eq!(
            (a.kind, a.distance_m, a.angle_deg, a.fallback),
            (ActionKind::Forward, Some(FORWARD_STEP_M), None, true)
        );
        assert_eq!(a.raw_text, "I stopped and looked around");
        assert_eq!(answer_sentence(&a), ANSWERS[0]);
    }
}
