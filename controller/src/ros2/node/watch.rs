//! One goal's watch over the ticks of its episode (the runner's watch, `runner::drive_with`): the
//! feedback at the episode's start, at each VLA step, at each rollback phase and when a hold
//! starts or ends; the driven path and the path a rollback would retrace; and the limits that give
//! the goal up ([`NodeConfig`]'s `max_stale_s`, `max_server_lost_s`, `rollback_timeout_s`).

use std::ops::ControlFlow;
use std::time::Duration;

use navheads_api::{Action, ActionKind};
use ros2_client::action::GoalId;
use serde::Serialize;

use super::{Abort, NodeStation};
use crate::client::planar_pose;
use crate::geometry::{Pose2, planar, wrap_angle, yaw};
use crate::navigator::Navigator;
use crate::rollback::{RollbackPath, RollbackPhase};
use crate::ros2::config::{DriveConfig, NodeConfig};
use crate::ros2::navigate::Feedback;
use crate::runner::{Hold, Status, Tick};
use crate::station::Station;

/// VLA steps acted on: actions executed and alarms that started a rollback.
pub(super) fn steps(actions: u64, rollbacks: u64) -> u32 {
    u32::try_from(actions + rollbacks).unwrap_or(u32::MAX)
}

/// An action as the feedback spells it: `forward 0.75 m`, `turn_left 30 deg`, `stop`.
pub fn action_text(action: &Action) -> String {
    match action.kind {
        ActionKind::Forward => format!("forward {:.2} m", action.distance_or_primitive()),
        ActionKind::TurnLeft => format!("turn_left {:.0} deg", action.angle_or_primitive()),
        ActionKind::TurnRight => format!("turn_right {:.0} deg", action.angle_or_primitive()),
        ActionKind::Stop => "stop".into(),
    }
}

fn spelled(value: impl Serialize) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::new(),
    }
}

/// One goal's watch over its ticks: feedback, paths, and the limits that give it up.
pub(super) struct GoalRun<'a> {
    id: GoalId,
    cfg: &'a NodeConfig,
    rollback_path: RollbackPath,
    retrace_spacing_m: f64,
    min_spacing_m: f64,
    min_turn_rad: f64,
    path_period: Duration,
    next_path: Duration,
    last_pose: Option<Pose2>,
    pub(super) path_length_m: f64,
    driven: Vec<Pose2>,
    retrace: Vec<Pose2>,
    feedback_key: Option<(u32, RollbackPhase, bool)>,
    stale_since: Option<Duration>,
    server_since: Option<Duration>,
    rollback_since: Option<Duration>,
    pub(super) episode_id: String,
    pub(super) steps: u32,
    pub(super) rollbacks: u32,
}

impl<'a> GoalRun<'a> {
    pub(super) fn new(id: GoalId, cfg: &'a DriveConfig) -> Self {
        Self {
            id,
            cfg: &cfg.node,
            rollback_path: cfg.rollback.path,
            retrace_spacing_m: cfg.rollback.retrace_spacing_m,
            min_spacing_m: cfg.recorder.min_spacing_m,
            min_turn_rad: cfg.recorder.min_turn_rad,
            path_period: Duration::from_secs_f64(1.0 / cfg.node.path_rate_hz),
            next_path: Duration::ZERO,
            last_pose: None,
            path_length_m: 0.0,
            driven: Vec::new(),
            retrace: Vec::new(),
            feedback_key: None,
            stale_since: None,
            server_since: None,
            rollback_since: None,
            episode_id: String::new(),
            steps: 0,
            rollbacks: 0,
        }
    }

    pub(super) fn watch(
        &mut self,
        tick: &Tick,
        nav: &Navigator,
        station: &NodeStation,
    ) -> ControlFlow<Abort> {
        let now = tick.at;
        let pose = station.robot.pose().map(|p| planar(&p));
        if let Some(p) = pose {
            if let Some(last) = self.last_pose {
                self.path_length_m += (p.translation.vector - last.translation.vector).norm();
            }
            self.last_pose = Some(p);
            let keep = self.driven.last().is_none_or(|k| {
                (p.translation.vector - k.translation.vector).norm() >= self.min_spacing_m
                    || wrap_angle(yaw(&p) - yaw(k)).abs() >= self.min_turn_rad
            });
            if keep {
                self.driven.push(p);
            }
        }
        let stats = nav.stats();
        self.episode_id = nav.episode().to_string();
        self.steps = steps(stats.actions, stats.rollbacks);
        self.rollbacks = u32::try_from(stats.rollbacks).unwrap_or(u32::MAX);
        let status = Status::new(tick, nav, pose);

        let key = (self.steps, status.rollback_phase, tick.hold.is_some());
        if self.feedback_key != Some(key) {
            self.feedback_key = Some(key);
            let answer = nav.last_answer();
            let anomaly = answer.and_then(|a| a.anomaly.as_ref());
            station.control.action.feedback(
                self.id,
                Feedback {
                    episode_id: self.episode_id.clone(),
                    step: self.steps,
                    action: status.action.map(action_text).unwrap_or_default(),
                    r_t: anomaly.and_then(|a| a.r_t).unwrap_or(f64::NAN),
                    anomaly_state: anomaly.map(|a| spelled(a.state)).unwrap_or_default(),
                    anomaly_fired: anomaly.is_some_and(|a| a.fired),
                    rollback_phase: spelled(status.rollback_phase),
                    rollback_remaining_m: status.rollback_remaining_m.unwrap_or(f64::NAN),
                    rollbacks: self.rollbacks,
                    path_length_m: self.path_length_m,
                    hold: tick.hold.map(|h| h.to_string()).unwrap_or_default(),
                },
            );
        }

        if now >= self.next_path {
            self.next_path = now + self.path_period;
            if status.rollback_phase == RollbackPhase::Navigating {
                self.retrace = match (status.checkpoint, pose) {
                    (Some(c), Some(p)) => {
                        let checkpoint = planar_pose(&c.pose);
                        let mut way = vec![p];
                        match self.rollback_path {
                            RollbackPath::Retrace => way.extend(
                                nav.recorder()
                                    .retrace(&checkpoint, self.retrace_spacing_m)
                                    .into_iter()
                                    .map(|q| Pose2::new(q.coords, 0.0)),
                            ),
                            RollbackPath::Direct => way.push(checkpoint),
                        }
                        // The checkpoint's own heading at the end.
                        if let Some(last) = way.last_mut() {
                            *last = checkpoint;
                        }
                        way
                    }
                    _ => Vec::new(),
                };
            }
            let frame = station.robot.odom_frame().unwrap_or("odom");
            station.outputs.path(false, frame, &self.driven);
            station.outputs.path(true, frame, &self.retrace);
        }

        let cfg = self.cfg;
        match tick.hold {
            Some(Hold::Stale(input)) => {
                let since = *self.stale_since.get_or_insert(now);
                if now.saturating_sub(since).as_secs_f64() > cfg.max_stale_s {
                    let detail = station
                        .robot
                        .waiting_for()
                        .unwrap_or_else(|| format!("no {input}"));
                    return ControlFlow::Break(Abort(format!(
                        "input stale too long: {input} held the robot for more than {} s \
                         (NodeConfig.max_stale_s): {detail}",
                        cfg.max_stale_s
                    )));
                }
            }
            _ => self.stale_since = None,
        }
        match tick.hold {
            Some(Hold::Server) => {
                let since = *self.server_since.get_or_insert(now);
                if now.saturating_sub(since).as_secs_f64() > cfg.max_server_lost_s {
                    return ControlFlow::Break(Abort(format!(
                        "server lost: {} has not answered /healthz for more than {} s \
                         (NodeConfig.max_server_lost_s)",
                        station.server_url, cfg.max_server_lost_s
                    )));
                }
            }
            _ => self.server_since = None,
        }
        if status.rollback_phase == RollbackPhase::Navigating {
            self.rollback_since = None;
        } else {
            let since = *self.rollback_since.get_or_insert(now);
            if now.saturating_sub(since).as_secs_f64() > cfg.rollback_timeout_s {
                let left = status
                    .rollback_remaining_m
                    .map(|m| format!(", {m:.2} m from the checkpoint"))
                    .unwrap_or_default();
                return ControlFlow::Break(Abort(format!(
                    "rollback failed: not back to navigating within {} s \
                     (NodeConfig.rollback_timeout_s; phase {}{left})",
                    cfg.rollback_timeout_s,
                    spelled(status.rollback_phase)
                )));
            }
        }
        ControlFlow::Continue(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_are_spelled_for_the_feedback() {
        let action = |kind, distance_m, angle_deg| Action {
            kind,
            distance_m,
            angle_deg,
            raw_text: String::new(),
            fallback: false,
        };
        assert_eq!(
            action_text(&action(ActionKind::Forward, Some(0.75), None)),
            "forward 0.75 m"
        );
        assert_eq!(
            action_text(&action(ActionKind::TurnLeft, None, Some(30.0))),
            "turn_left 30 deg"
        );
        assert_eq!(action_text(&action(ActionKind::Stop, None, None)), "stop");
        assert_eq!(spelled(RollbackPhase::Recovering), "recovering");
    }
}
