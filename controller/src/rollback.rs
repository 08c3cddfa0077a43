//! The rollback state machine (`docs/conventions.md#rollback-on-the-robot`): on `anomaly.fired` the robot goes
//! Navigating → Recovering (the policy drives to the checkpoint position, within 0.10 m) →
//! Aligning (rotate to its heading, within 0.05 rad) → Restoring (the server's rollback call
//! restores frame history and entropy buffer) → Navigating.

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::geometry::{Pose2, to_robot_frame, yaw};
use crate::motion::{Directive, MotionConfig, Rotation};
use crate::recorder::TrajectoryRecorder;

/// Which way the robot drives back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RollbackPath {
    /// Straight at the checkpoint, the policy avoiding what is in between (the paper).
    Direct,
    /// Back along the recorded path, which is known to be free.
    Retrace,
}

/// Rollback parameters; the tolerances are the paper's executor (`run.py` ROLLBACK_THRESHOLD
/// etc.), the path and the turns in place are ours ([rollback on the
/// robot](../../docs/conventions.md#rollback-on-the-robot)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RollbackConfig {
    /// How the robot drives back. Default `retrace`.
    pub path: RollbackPath,
    /// The checkpoint position is reached within this (m). Default 0.10.
    pub position_tolerance_m: f64,
    /// Alignment ends within this heading error (rad). Default 0.05.
    pub heading_tolerance_rad: f64,
    /// `retrace`: spacing of the waypoints taken from the recorded path (m). Default 0.5.
    pub retrace_spacing_m: f64,
    /// `retrace`: an intermediate waypoint is passed within this (m). Default 0.15.
    pub retrace_tolerance_m: f64,
    /// A waypoint farther off the heading than this (rad) is first turned to in place, until it
    /// lies within `MotionConfig.turn_tolerance_rad`; only then does the policy drive. Default
    /// 0.8 (46°). The policy alone turns round on a 1 m radius at its top speeds, which is what
    /// made rollbacks loop around the checkpoint.
    pub turn_in_place_rad: f64,
}

impl Default for RollbackConfig {
    fn default() -> Self {
        Self {
            path: RollbackPath::Retrace,
            position_tolerance_m: 0.10,
            heading_tolerance_rad: 0.05,
            retrace_spacing_m: 0.5,
            retrace_tolerance_m: 0.15,
            turn_in_place_rad: 0.8,
        }
    }
}

impl RollbackConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("RollbackConfig");
        c.positive("position_tolerance_m", self.position_tolerance_m)?;
        c.positive("heading_tolerance_rad", self.heading_tolerance_rad)?;
        c.positive("retrace_spacing_m", self.retrace_spacing_m)?;
        c.positive("retrace_tolerance_m", self.retrace_tolerance_m)?;
        c.positive("turn_in_place_rad", self.turn_in_place_rad)?;
        if self.turn_in_place_rad > std::f64::consts::PI {
            return Err(ConfigError::new(
                "RollbackConfig",
                "turn_in_place_rad",
                self.turn_in_place_rad,
                "must be at most π (a larger bearing never occurs)",
            ));
        }
        Ok(())
    }
}

/// Where the state machine is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RollbackPhase {
    /// Normal operation.
    Navigating,
    /// Driving back to the checkpoint position.
    Recovering,
    /// Rotating to the checkpoint heading.
    Aligning,
    /// At the checkpoint pose, waiting for the server to restore its state.
    Restoring,
}

/// What the control loop should do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RollbackStep {
    /// Not rolling back: navigate as usual.
    Idle,
    /// Rolling back: do this.
    Act(Directive),
    /// At the checkpoint pose: call the server's rollback now (given once per attempt), and
    /// hold still until [`Rollback::server_restored`] or [`Rollback::server_failed`].
    CallServer,
}

/// A transition the state machine refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RollbackError {
    /// `begin` while a rollback is under way.
    #[error("a rollback is already under way ({0:?})")]
    Busy(RollbackPhase),
    /// A server answer while not waiting for one.
    #[error("no server rollback is pending (phase {0:?})")]
    NotRestoring(RollbackPhase),
}

enum Phase {
    Navigating,
    Recovering {
        checkpoint: Pose2,
        waypoints: Vec<Point2<f64>>,
        next: usize,
        keep: usize,
        /// Turning in place toward the waypoint before driving to it.
        turning: bool,
    },
    Aligning {
        rotation: Rotation,
        keep: usize,
    },
    Restoring {
        called: bool,
        keep: usize,
    },
}

/// The state machine.
pub struct Rollback {
    cfg: RollbackConfig,
    motion: MotionConfig,
    phase: Phase,
}

impl Rollback {
    /// Idle; rotation speeds come from `motion`. Fails if either config does not validate.
    pub fn new(cfg: RollbackConfig, motion: MotionConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        motion.validate()?;
        Ok(Self {
            cfg,
            motion,
            phase: Phase::Navigating,
        })
    }

    /// The current phase.
    pub fn phase(&self) -> RollbackPhase {
        match self.phase {
            Phase::Navigating => RollbackPhase::Navigating,
            Phase::Recovering { .. } => RollbackPhase::Recovering,
            Phase::Aligning { .. } => RollbackPhase::Aligning,
            Phase::Restoring { .. } => RollbackPhase::Restoring,
        }
    }

    /// Starts driving back to `checkpoint` (odometry frame), the path chosen by the config.
    pub fn begin(
        &mut self,
        checkpoint: Pose2,
        recorder: &TrajectoryRecorder,
    ) -> Result<(), RollbackError> {
        if !matches!(self.phase, Phase::Navigating) {
            return Err(RollbackError::Busy(self.phase()));
        }
        let target = Point2::from(checkpoint.translation.vector);
        let waypoints = match self.cfg.path {
            RollbackPath::Direct => vec![target],
            RollbackPath::Retrace => recorder.retrace(&checkpoint, self.cfg.retrace_spacing_m),
        };
        let keep = recorder.nearest(&target).map_or(0, |k| k + 1);
        self.phase = Phase::Recovering {
            checkpoint,
            waypoints,
            next: 0,
            keep,
            turning: false,
        };
        Ok(())
    }

    /// One tick at odometry pose `pose`.
    pub fn step(&mut self, pose: &Pose2) -> RollbackStep {
        loop {
            match &mut self.phase {
                Phase::Navigating => return RollbackStep::Idle,
                Phase::Recovering {
                    checkpoint,
                    waypoints,
                    next,
                    keep,
                    turning,
                } => {
                    let last = *next + 1 == waypoints.len();
                    let tolerance = if last {
                        self.cfg.position_tolerance_m
                    } else {
                        self.cfg.retrace_tolerance_m
                    };
                    let goal = to_robot_frame(pose, &waypoints[*next]);
                    if goal.norm() >= tolerance {
                        let bearing = goal.y.atan2(goal.x);
                        if bearing.abs() > self.cfg.turn_in_place_rad {
                            *turning = true;
                        } else if bearing.abs() < self.motion.turn_tolerance_rad {
                            *turning = false;
                        }
                        return RollbackStep::Act(if *turning {
                            Directive::Rotate(self.motion.rotation_speed(bearing))
                        } else {
                            Directive::Goal(goal)
                        });
                    }
                    *turning = false;
                    if !last {
                        *next += 1;
                        continue;
                    }
                    self.phase = Phase::Aligning {
                        rotation: Rotation::to(yaw(pose), yaw(checkpoint)),
                        keep: *keep,
                    };
                }
                Phase::Aligning { rotation, keep } => {
                    let remaining = rotation.remaining(yaw(pose));
                    if remaining.abs() >= self.cfg.heading_tolerance_rad {
                        return RollbackStep::Act(Directive::Rotate(
                            self.motion.rotation_speed(remaining),
                        ));
                    }
                    self.phase = Phase::Restoring {
                        called: false,
                        keep: *keep,
                    };
                }
                Phase::Restoring { called, .. } => {
                    if *called {
                        return RollbackStep::Act(Directive::Hold);
                    }
                    *called = true;
                    return RollbackStep::CallServer;
                }
            }
        }
    }

    /// The server restored its state: back to navigating, and the recorder forgets the branch
    /// driven after the checkpoint.
    pub fn server_restored(
        &mut self,
        recorder: &mut TrajectoryRecorder,
    ) -> Result<(), RollbackError> {
        match self.phase {
            Phase::Restoring { keep, .. } => {
                recorder.truncate(keep);
                self.phase = Phase::Navigating;
                Ok(())
            }
            _ => Err(RollbackError::NotRestoring(self.phase())),
        }
    }

    /// The server call failed: the next [`Rollback::step`] asks for it again.
    pub fn server_failed(&mut self) -> Result<(), RollbackError> {
        match &mut self.phase {
            Phase::Restoring { called, .. } => {
                *called = false;
                Ok(())
            }
            _ => Err(RollbackError::NotRestoring(self.phase())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use crate::recorder::RecorderConfig;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn machine(path: RollbackPath) -> Rollback {
        Rollback::new(
            RollbackConfig {
                path,
                ..RollbackConfig::default()
            },
            MotionConfig::default(),
        )
        .unwrap()
    }

    #[test]
    fn scripted_direct_rollback_runs_every_phase() {
        let mut recorder = TrajectoryRecorder::new(RecorderConfig::default()).unwrap();
        for k in 0..=30 {
            recorder.record(&pose2(k as f64 / 10.0, 0.0, 0.0));
        }
        let mut rb = machine(RollbackPath::Direct);
        assert_eq!(rb.step(&pose2(3.0, 0.0, 0.0)), RollbackStep::Idle);
        let checkpoint = pose2(1.0, 0.0, 0.3);
        rb.begin(checkpoint, &recorder).unwrap();
        assert!(matches!(
            rb.begin(checkpoint, &recorder),
            Err(RollbackError::Busy(_))
        ));
        // Far away, facing away: the goal is behind the robot, so it first turns in place.
        match rb.step(&pose2(3.0, 0.0, 0.0)) {
            RollbackStep::Act(Directive::Rotate(w)) => assert!(w != 0.0),
            other => panic!("{other:?}"),
        }
        assert_eq!(rb.phase(), RollbackPhase::Recovering);
        // Halfway round, the goal 90° to its left: it keeps turning until the goal is ahead.
        match rb.step(&pose2(3.0, 0.0, FRAC_PI_2)) {
            RollbackStep::Act(Directive::Rotate(w)) => assert!(w > 0.0),
            other => panic!("{other:?}"),
        }
        // Facing it, the policy drives straight at it (+x in the robot frame).
        match rb.step(&pose2(3.0, 0.0, PI)) {
            RollbackStep::Act(Directive::Goal(g)) => {
                assert!((g.x - 2.0).abs() < 1e-9 && g.y.abs() < 1e-9, "{g}")
            }
            other => panic!("{other:?}"),
        }
        // A small bearing does not start another turn: the policy steers.
        assert!(matches!(
            rb.step(&pose2(2.5, 0.0, PI - 0.3)),
            RollbackStep::Act(Directive::Goal(_))
        ));
        // 0.12 m off is not yet there (0.10 m tolerance).
        assert!(matches!(
            rb.step(&pose2(1.12, 0.0, 3.1)),
            RollbackStep::Act(Directive::Goal(_))
        ));
        // Within 0.10 m: align, turning the short way from 3.1 rad to 0.3 rad (clockwise).
        match rb.step(&pose2(1.05, 0.0, 3.1)) {
            RollbackStep::Act(Directive::Rotate(w)) => assert!(w < 0.0),
            other => panic!("{other:?}"),
        }
        assert_eq!(rb.phase(), RollbackPhase::Aligning);
        assert!(matches!(
            rb.step(&pose2(1.05, 0.0, 0.4)),
            RollbackStep::Act(Directive::Rotate(_))
        ));
        assert_eq!(rb.step(&pose2(1.05, 0.0, 0.33)), RollbackStep::CallServer);
        assert_eq!(rb.phase(), RollbackPhase::Restoring);
        assert_eq!(
            rb.step(&pose2(1.05, 0.0, 0.33)),
            RollbackStep::Act(Directive::Hold)
        );
        // A failed call is retried once per failure.
        rb.server_failed().unwrap();
        assert_eq!(rb.step(&pose2(1.05, 0.0, 0.33)), RollbackStep::CallServer);
        rb.server_restored(&mut recorder).unwrap();
        assert_eq!(rb.phase(), RollbackPhase::Navigating);
        assert_eq!(rb.step(&pose2(1.05, 0.0, 0.33)), RollbackStep::Idle);
        // The branch beyond the checkpoint is forgotten.
        assert_eq!(recorder.len(), 11);
        assert!(rb.server_restored(&mut recorder).is_err());
    }

    #[test]
    fn retrace_visits_the_recorded_corner() {
        let mut recorder = TrajectoryRecorder::new(RecorderConfig::default()).unwrap();
        for k in 0..=20 {
            recorder.record(&pose2(k as f64 / 10.0, 0.0, 0.0));
        }
        for k in 1..=20 {
            recorder.record(&pose2(2.0, k as f64 / 10.0, 1.57));
        }
        let mut rb = machine(RollbackPath::Retrace);
        rb.begin(pose2(0.0, 0.0, 0.0), &recorder).unwrap();
        // A scripted robot, facing away from the way back: it turns as told and walks straight at
        // each waypoint it is given; it must pass the corner, and it is never given a waypoint
        // to drive to that lies far off its heading.
        let mut pose = pose2(2.0, 2.0, FRAC_PI_2);
        let mut visited_corner = false;
        for _ in 0..2000 {
            match rb.step(&pose) {
                RollbackStep::Act(Directive::Rotate(w)) => {
                    pose = pose2(pose.translation.x, pose.translation.y, yaw(&pose) + w * 0.1);
                }
                RollbackStep::Act(Directive::Goal(g)) => {
                    assert!(g.y.atan2(g.x).abs() <= 0.8 + 1e-9, "{g} at {pose}");
                    let world = pose.transform_vector(&g);
                    let step = world.normalize() * world.norm().min(0.05);
                    pose = pose2(
                        pose.translation.x + step.x,
                        pose.translation.y + step.y,
                        yaw(&pose),
                    );
                    visited_corner |=
                        (pose.translation.x - 2.0).abs() < 0.2 && pose.translation.y.abs() < 0.2;
                    // Retracing never cuts the corner through the unknown middle.
                    assert!(
                        pose.translation.x > 1.8 || pose.translation.y < 0.2,
                        "{pose}"
                    );
                }
                RollbackStep::CallServer => break,
                RollbackStep::Act(_) => {}
                RollbackStep::Idle => panic!("left the rollback early"),
            }
        }
        assert!(visited_corner);
        assert!(pose.translation.vector.norm() < 0.10);
    }
}
