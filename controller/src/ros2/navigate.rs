//! The action `navheads_msgs/action/NavigateWithInstruction` (`ros/navheads_msgs/action/`): its
//! goal, result and feedback as serde structs in the field order of the `.action` file, so the CDR
//! that DDS carries maps onto them one to one (`controller/tests/ros2_action_file.rs` compares
//! them with the file), and what a goal asks of the episode: its request to the server, with the
//! detector overrides laid over the server's defaults.

use navheads_api::{CreateEpisodeRequest, DetectorConfig, Direction, FieldError};
use ros2_client::{ActionTypeName, Message};
use serde::{Deserialize, Serialize};

use crate::client::episode_request;

/// The package and name of the action type.
pub const PACKAGE: &str = "navheads_msgs";
/// See [`PACKAGE`].
pub const NAME: &str = "NavigateWithInstruction";

/// `navheads_msgs/action/NavigateWithInstruction`.
pub fn action_type() -> ActionTypeName {
    ActionTypeName::new(PACKAGE, NAME)
}

/// `NavigateWithInstruction_Goal`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub instruction: String,
    /// `[layer, head]` pairs, flattened; empty keeps the server's heads.
    pub heads: Vec<u16>,
    /// 0 keeps the server's W.
    pub window: u32,
    /// 0 keeps the server's P.
    pub patience: u32,
    /// 0 keeps the server's τ.
    pub threshold: f64,
    /// `above`, `below`, or empty for the server's.
    pub direction: String,
    /// 0: no time limit.
    pub max_duration_s: f64,
}
impl Message for Goal {}

/// `NavigateWithInstruction_Result`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct NavResult {
    /// [`Outcome::as_str`].
    pub outcome: String,
    pub reason: String,
    pub episode_id: String,
    pub steps: u32,
    pub rollbacks: u32,
    pub path_length_m: f64,
    pub duration_s: f64,
}
impl Message for NavResult {}

/// `NavigateWithInstruction_Feedback`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Feedback {
    pub episode_id: String,
    pub step: u32,
    pub action: String,
    pub r_t: f64,
    pub anomaly_state: String,
    pub anomaly_fired: bool,
    pub rollback_phase: String,
    pub rollback_remaining_m: f64,
    pub rollbacks: u32,
    pub path_length_m: f64,
    pub hold: String,
}
impl Message for Feedback {}

/// How a goal ended, the result's `outcome` (the `.action` file's `OUTCOME_*` constants).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The model said stop and the robot stopped: SUCCEEDED.
    Stopped,
    /// A cancel request ended it: CANCELED.
    Canceled,
    /// A newer goal replaced it, as Nav2's navigators do: ABORTED.
    Preempted,
    /// It could not go on (the reason says why): ABORTED.
    Aborted,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Stopped => "stopped",
            Outcome::Canceled => "canceled",
            Outcome::Preempted => "preempted",
            Outcome::Aborted => "aborted",
        }
    }
}

/// Why a goal is refused at once (its `send_goal` answer is `accepted: false`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("goal field `{field}`: {message}")]
pub struct GoalError {
    pub field: &'static str,
    pub message: String,
}

impl From<FieldError> for GoalError {
    fn from(e: FieldError) -> Self {
        Self {
            field: e.field,
            message: e.message,
        }
    }
}

fn refuse(field: &'static str, message: impl Into<String>) -> GoalError {
    GoalError {
        field,
        message: message.into(),
    }
}

impl Goal {
    /// Checks everything that needs no server: the instruction, the shape of the overrides and
    /// the time limit. The overrides' values are checked with the server's defaults, at the start
    /// of the episode ([`Goal::request`]).
    pub fn validate(&self) -> Result<(), GoalError> {
        episode_request(self.instruction.clone(), None).validate()?;
        if !self.heads.len().is_multiple_of(2) {
            return Err(refuse(
                "heads",
                format!(
                    "{} numbers do not make [layer, head] pairs",
                    self.heads.len()
                ),
            ));
        }
        self.parsed_direction()?;
        for (field, v) in [
            ("threshold", self.threshold),
            ("max_duration_s", self.max_duration_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(refuse(
                    field,
                    format!("must be a finite number ≥ 0, got {v}"),
                ));
            }
        }
        Ok(())
    }

    fn parsed_direction(&self) -> Result<Option<Direction>, GoalError> {
        match self.direction.as_str() {
            "" => Ok(None),
            "above" => Ok(Some(Direction::Above)),
            "below" => Ok(Some(Direction::Below)),
            other => Err(refuse(
                "direction",
                format!("must be \"above\", \"below\" or empty, got {other:?}"),
            )),
        }
    }

    /// Whether any detector field is set (the server's defaults are then needed).
    pub fn overrides_detector(&self) -> bool {
        !self.heads.is_empty()
            || self.window != 0
            || self.patience != 0
            || self.threshold != 0.0
            || !self.direction.is_empty()
    }

    /// The episode request: the instruction, and the detector when the goal overrides any of its
    /// fields, laid over `defaults` (the server's, from `GET /v1/model`) and validated.
    pub fn request(
        &self,
        defaults: Option<&DetectorConfig>,
    ) -> Result<CreateEpisodeRequest, GoalError> {
        self.validate()?;
        let detector = match defaults {
            Some(d) if self.overrides_detector() => {
                let mut d = d.clone();
                if !self.heads.is_empty() {
                    d.heads = self
                        .heads
                        .chunks_exact(2)
                        .map(|p| (usize::from(p[0]), usize::from(p[1])))
                        .collect();
                }
                if self.window != 0 {
                    d.window = self.window as usize;
                }
                if self.patience != 0 {
                    d.patience = self.patience as usize;
                }
                if self.threshold != 0.0 {
                    d.threshold = self.threshold;
                }
                if let Some(direction) = self.parsed_direction()? {
                    d.direction = direction;
                }
                d.validate()?;
                Some(d)
            }
            _ => None,
        };
        Ok(episode_request(self.instruction.clone(), detector))
    }

    /// The time limit, if any.
    pub fn max_duration(&self) -> Option<std::time::Duration> {
        (self.max_duration_s > 0.0)
            .then(|| std::time::Duration::try_from_secs_f64(self.max_duration_s).ok())
            .flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn goal(instruction: &str) -> Goal {
        Goal {
            instruction: instruction.into(),
            ..Goal::default()
        }
    }

    #[test]
    fn a_plain_goal_keeps_the_servers_detector() {
        let g = goal("Go to the door.");
        g.validate().unwrap();
        assert!(!g.overrides_detector());
        let req = g.request(Some(&DetectorConfig::default())).unwrap();
        assert_eq!(req.instruction, "Go to the door.");
        assert!(req.detector.is_none());
        assert_eq!(g.max_duration(), None);
    }

    #[test]
    fn overrides_lie_over_the_servers_defaults() {
        let g = Goal {
            heads: vec![3, 1, 2, 0],
            threshold: 1.2,
            direction: "below".into(),
            max_duration_s: 4.5,
            ..goal("Go.")
        };
        let d = g
            .request(Some(&DetectorConfig::default()))
            .unwrap()
            .detector
            .unwrap();
        assert_eq!(d.heads, vec![(3, 1), (2, 0)]);
        assert_eq!((d.window, d.patience), (10, 9), "the server's W and P stay");
        assert_eq!((d.threshold, d.direction), (1.2, Direction::Below));
        assert_eq!(
            g.max_duration(),
            Some(std::time::Duration::from_millis(4500))
        );
    }

    #[test]
    fn bad_goals_name_their_field() {
        let field = |g: Goal| g.validate().unwrap_err().field;
        assert_eq!(field(goal("   ")), "instruction");
        assert_eq!(
            field(Goal {
                heads: vec![1, 2, 3],
                ..goal("Go.")
            }),
            "heads"
        );
        assert_eq!(
            field(Goal {
                direction: "up".into(),
                ..goal("Go.")
            }),
            "direction"
        );
        assert_eq!(
            field(Goal {
                threshold: f64::NAN,
                ..goal("Go.")
            }),
            "threshold"
        );
        assert_eq!(
            field(Goal {
                max_duration_s: -1.0,
                ..goal("Go.")
            }),
            "max_duration_s"
        );
        // A value only the detector's own check refuses (W beyond its limit), at the start.
        let big = Goal {
            window: 1_000_000,
            ..goal("Go.")
        };
        big.validate().unwrap();
        assert_eq!(
            big.request(Some(&DetectorConfig::default()))
                .unwrap_err()
                .field,
            "window"
        );
    }
}
