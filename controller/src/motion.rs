//! VLA actions turned into motion (`docs/conventions.md#actions-to-motion`): `forward d` becomes a subgoal d ahead on the
//! current heading that the policy drives to; `turn θ` an in-place rotation closed on odometry
//! yaw (the paper's robot turns open loop for θ/0.5 s); `stop` zero and done.

use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::geometry::{Pose2, ahead, to_robot_frame, wrap_angle, yaw};

/// Motion parameters; defaults follow the paper's executor (`run.py`) and Nav2's Spin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    /// A forward subgoal is reached within this distance (m). Default 0.15.
    pub arrival_tolerance_m: f64,
    /// A rotation is done when the remaining yaw is below this (rad). Default 0.05.
    pub turn_tolerance_rad: f64,
    /// Top in-place rotation speed (rad/s). Default 0.5 (the paper's turn speed).
    pub turn_max_speed: f64,
    /// Rotation speed floor while the tolerance is not met (rad/s). Default 0.1.
    pub turn_min_speed: f64,
    /// Deceleration of the rotation profile ω = √(2·α·|remaining|) (rad/s²). Default 1.0.
    pub turn_decel: f64,
    /// A motion not finished after this long is abandoned (s). Default 30.
    pub timeout_s: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            arrival_tolerance_m: 0.15,
            turn_tolerance_rad: 0.05,
            turn_max_speed: 0.5,
            turn_min_speed: 0.1,
            turn_decel: 1.0,
            timeout_s: 30.0,
        }
    }
}

impl MotionConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("MotionConfig");
        c.positive("arrival_tolerance_m", self.arrival_tolerance_m)?;
        c.positive("turn_tolerance_rad", self.turn_tolerance_rad)?;
        c.positive("turn_max_speed", self.turn_max_speed)?;
        c.positive("turn_min_speed", self.turn_min_speed)?;
        c.less(
            "turn_min_speed",
            self.turn_min_speed,
            "turn_max_speed",
            self.turn_max_speed + f64::EPSILON,
        )?;
        c.positive("turn_decel", self.turn_decel)?;
        c.positive("timeout_s", self.timeout_s)?;
        Ok(())
    }

    /// The signed in-place rotation speed for `remaining` radians to go.
    pub fn rotation_speed(&self, remaining: f64) -> f64 {
        let speed = (2.0 * self.turn_decel * remaining.abs())
            .sqrt()
            .clamp(self.turn_min_speed, self.turn_max_speed);
        speed.copysign(remaining)
    }
}

/// What the planner asked for, in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotionCommand {
    /// Drive this far ahead on the current heading (m).
    Forward { distance_m: f64 },
    /// Rotate in place by this angle, counter-clockwise positive (rad).
    Turn { angle_rad: f64 },
    /// Stop and finish.
    Stop,
}

/// What the control loop should do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Directive {
    /// Let the policy drive toward this goal, given in the robot frame (m).
    Goal(Vector2<f64>),
    /// Rotate in place at this angular speed (rad/s).
    Rotate(f64),
    /// Command zero.
    Hold,
}

/// How a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The subgoal or heading was reached.
    Arrived,
    /// A `stop` command.
    Stopped,
    /// Not finished within `timeout_s`.
    TimedOut,
}

/// One tick of a motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress {
    /// Still going; do this.
    Active(Directive),
    /// Done.
    Finished(Outcome),
}

/// A rotation tracked on unwrapped odometry yaw, so turns beyond ±π work.
#[derive(Debug, Clone)]
pub struct Rotation {
    target: f64,
    unwrapped: f64,
    last_yaw: f64,
}

impl Rotation {
    /// Turn by `angle` (rad, counter-clockwise positive) from heading `current_yaw`.
    pub fn by(current_yaw: f64, angle: f64) -> Self {
        Self {
            target: current_yaw + angle,
            unwrapped: current_yaw,
            last_yaw: current_yaw,
        }
    }

    /// Turn the shorter way from `current_yaw` to `heading`.
    pub fn to(current_yaw: f64, heading: f64) -> Self {
        Self::by(current_yaw, wrap_angle(heading - current_yaw))
    }

    /// Feeds a new odometry yaw and returns the signed angle still to turn.
    pub fn remaining(&mut self, yaw: f64) -> f64 {
        self.unwrapped += wrap_angle(yaw - self.last_yaw);
        self.last_yaw = yaw;
        self.target - self.unwrapped
    }
}

enum Kind {
    Forward { goal: Point2<f64> },
    Turn(Rotation),
    Stop,
}

/// One command being executed.
pub struct Motion {
    kind: Kind,
    cfg: MotionConfig,
    elapsed_s: f64,
}

impl Motion {
    /// Starts `command` from `pose`; fails if `cfg` does not validate.
    pub fn start(
        command: MotionCommand,
        pose: &Pose2,
        cfg: &MotionConfig,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let kind = match command {
            MotionCommand::Forward { distance_m } => Kind::Forward {
                goal: ahead(pose, distance_m),
            },
            MotionCommand::Turn { angle_rad } => Kind::Turn(Rotation::by(yaw(pose), angle_rad)),
            MotionCommand::Stop => Kind::Stop,
        };
        Ok(Self {
            kind,
            cfg: cfg.clone(),
            elapsed_s: 0.0,
        })
    }

    /// The subgoal in the odometry frame, for forward motions.
    pub fn subgoal(&self) -> Option<Point2<f64>> {
        match self.kind {
            Kind::Forward { goal } => Some(goal),
            _ => None,
        }
    }

    /// Advances by `dt` seconds at odometry pose `pose`.
    pub fn step(&mut self, pose: &Pose2, dt: f64) -> Progress {
        if matches!(self.kind, Kind::Stop) {
            return Progress::Finished(Outcome::Stopped);
        }
        let cfg = &self.cfg;
        let directive = match &mut self.kind {
            Kind::Forward { goal } => {
                let g = to_robot_frame(pose, goal);
                if g.norm() < cfg.arrival_tolerance_m {
                    return Progress::Finished(Outcome::Arrived);
                }
                Directive::Goal(g)
            }
            Kind::Turn(rotation) => {
                let remaining = rotation.remaining(yaw(pose));
                if remaining.abs() < cfg.turn_tolerance_rad {
                    return Progress::Finished(Outcome::Arrived);
                }
                Directive::Rotate(cfg.rotation_speed(remaining))
            }
            Kind::Stop => Directive::Hold,
        };
        self.elapsed_s += dt.max(0.0);
        if self.elapsed_s > cfg.timeout_s {
            return Progress::Finished(Outcome::TimedOut);
        }
        Progress::Active(directive)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn start(cmd: MotionCommand, pose: &Pose2) -> Motion {
        Motion::start(cmd, pose, &MotionConfig::default()).unwrap()
    }

    #[test]
    fn forward_subgoal_on_the_current_heading() {
        let pose = pose2(1.0, 1.0, FRAC_PI_2);
        let mut m = start(MotionCommand::Forward { distance_m: 0.75 }, &pose);
        let g = m.subgoal().unwrap();
        assert!((g.x - 1.0).abs() < 1e-12 && (g.y - 1.75).abs() < 1e-12);
        match m.step(&pose, 0.1) {
            Progress::Active(Directive::Goal(v)) => {
                assert!((v.x - 0.75).abs() < 1e-12 && v.y.abs() < 1e-12)
            }
            other => panic!("{other:?}"),
        }
        // 0.14 m short of the subgoal counts as arrived; 0.16 does not.
        assert!(matches!(
            m.step(&pose2(1.0, 1.59, 0.0), 0.1),
            Progress::Active(_)
        ));
        assert_eq!(
            m.step(&pose2(1.0, 1.61, 0.0), 0.1),
            Progress::Finished(Outcome::Arrived)
        );
    }

    #[test]
    fn turn_closes_on_odometry_yaw_across_the_wrap() {
        // Turning left by 90° from 150°: the target lies beyond +π.
        let start_yaw = 150f64.to_radians();
        let mut m = start(
            MotionCommand::Turn {
                angle_rad: FRAC_PI_2,
            },
            &pose2(0.0, 0.0, start_yaw),
        );
        let mut yaw = start_yaw;
        let mut steps = 0;
        loop {
            match m.step(&pose2(0.0, 0.0, wrap_angle(yaw)), 0.1) {
                Progress::Active(Directive::Rotate(w)) => {
                    assert!(w > 0.0 && w <= 0.5);
                    yaw += w * 0.1;
                }
                Progress::Finished(o) => {
                    assert_eq!(o, Outcome::Arrived);
                    break;
                }
                other => panic!("{other:?}"),
            }
            steps += 1;
            assert!(steps < 100);
        }
        assert!((yaw - (start_yaw + FRAC_PI_2)).abs() < 0.05);
        // Right turns rotate clockwise.
        let mut r = start(
            MotionCommand::Turn {
                angle_rad: -PI / 6.0,
            },
            &pose2(0.0, 0.0, 0.0),
        );
        assert!(
            matches!(r.step(&pose2(0.0, 0.0, 0.0), 0.1), Progress::Active(Directive::Rotate(w)) if w < 0.0)
        );
    }

    #[test]
    fn stop_finishes_at_once_and_motions_time_out() {
        let pose = pose2(0.0, 0.0, 0.0);
        let mut s = start(MotionCommand::Stop, &pose);
        assert_eq!(s.step(&pose, 0.1), Progress::Finished(Outcome::Stopped));
        let mut f = start(MotionCommand::Forward { distance_m: 1.0 }, &pose);
        let mut last = Progress::Active(Directive::Hold);
        for _ in 0..400 {
            last = f.step(&pose, 0.1);
            if matches!(last, Progress::Finished(_)) {
                break;
            }
        }
        assert_eq!(last, Progress::Finished(Outcome::TimedOut));
    }

    #[test]
    fn rotation_profile_slows_near_the_target() {
        let cfg = MotionConfig::default();
        assert_eq!(cfg.rotation_speed(1.0), 0.5);
        assert!((cfg.rotation_speed(-0.08) + 0.4).abs() < 1e-12);
        assert_eq!(cfg.rotation_speed(0.001), 0.1);
        let bad = MotionConfig {
            turn_min_speed: 0.9,
            ..MotionConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().parameter, "turn_min_speed");
    }
}
