//! The demo's printout of the server's trace: one line per VLA step, one per rollback, as the
//! episode runs.

use std::f64::consts::PI;

use navheads_api::{Action, ActionKind, AnomalyState, TraceEvent};
use navheads_controller::geometry::{Pose2, pose2, wrap_angle, yaw};

use super::Tick;

/// Prints the trace events not printed yet.
#[derive(Default)]
pub(super) struct Reporter {
    pub(super) printed: usize,
    /// Step events seen.
    pub(super) steps: usize,
    /// P, for the consecutive-suspicious column.
    pub(super) patience: usize,
    /// The tick the current rollback began at.
    pub(super) rollback_from: usize,
    /// The path driven from the checkpoint to the alarm (m), what the rollback undoes.
    pub(super) recorded_m: f64,
}

impl Reporter {
    pub(super) fn catch_up(&mut self, trace: &[TraceEvent], clock_s: f64, ticks: &[Tick]) {
        let robot = &ticks[ticks.len() - 1].pose;
        for event in trace.iter().skip(self.printed) {
            match event {
                TraceEvent::Step {
                    step,
                    pose,
                    action,
                    anomaly,
                    ..
                } => {
                    self.steps += 1;
                    let state = match (anomaly.state, anomaly.fired) {
                        (_, true) => "FIRED",
                        (AnomalyState::Anomaly, false) => "anomaly",
                        (AnomalyState::Normal, _) => "normal",
                    };
                    println!(
                        "{step:>4} {clock_s:>6.1}s  {}  {:<18} {:>8} {:>7.4}  {state:<8} {:>5}",
                        fmt_pose(&pose2(pose.x, pose.y, pose.yaw)),
                        fmt_action(action),
                        anomaly.r_t.map_or("warm-up".into(), |r| format!("{r:.4}")),
                        anomaly.e_t,
                        format!("{}/{}", anomaly.consecutive, self.patience),
                    );
                }
                TraceEvent::Rollback { checkpoint } => {
                    let cp = &checkpoint.pose;
                    let off_m = ((robot.translation.x - cp.x).powi(2)
                        + (robot.translation.y - cp.y).powi(2))
                    .sqrt();
                    let off_rad = wrap_angle(yaw(robot) - cp.yaw).abs();
                    let back_m: f64 = ticks[self.rollback_from.min(ticks.len() - 1)..]
                        .windows(2)
                        .map(|w| {
                            (w[1].pose.translation.vector - w[0].pose.translation.vector).norm()
                        })
                        .sum();
                    println!(
                        "{:>4} {clock_s:>6.1}s  {}  ROLLBACK: drove {back_m:.2} m back to step {}'s pose \
                         ({off_m:.3} m / {off_rad:.3} rad off), {:.2}× the {:.2} m driven from it to \
                         the alarm; the server restored its {} frames",
                        "",
                        fmt_pose(robot),
                        checkpoint.step,
                        back_m / self.recorded_m.max(1e-9),
                        self.recorded_m,
                        checkpoint.frames
                    );
                }
                TraceEvent::Frame { .. } | TraceEvent::Finish { .. } => {}
            }
        }
        self.printed = trace.len();
    }
}

/// The length of the path driven since the robot was last at `checkpoint`'s position (the tick
/// nearest to it, the latest of equals): what a rollback from the last tick has to undo.
pub(super) fn recorded_since(ticks: &[Tick], checkpoint: &Pose2) -> f64 {
    let cp = checkpoint.translation.vector;
    let dist = |t: &Tick| (t.pose.translation.vector - cp).norm();
    let from = (0..ticks.len())
        .rev()
        .min_by(|&a, &b| dist(&ticks[a]).total_cmp(&dist(&ticks[b])))
        .unwrap_or(0);
    ticks[from..]
        .windows(2)
        .map(|w| (w[1].pose.translation.vector - w[0].pose.translation.vector).norm())
        .sum()
}

fn fmt_pose(p: &Pose2) -> String {
    format!(
        "({:>7.2}, {:>7.2}, {:>5.0}°)",
        p.translation.x,
        p.translation.y,
        yaw(p) * 180.0 / PI
    )
}

fn fmt_action(a: &Action) -> String {
    match a.kind {
        ActionKind::Forward => format!("forward {:.2} m", a.distance_or_primitive()),
        ActionKind::TurnLeft => format!("left {:.0}°", a.angle_or_primitive()),
        ActionKind::TurnRight => format!("right {:.0}°", a.angle_or_primitive()),
        ActionKind::Stop => "stop".into(),
    }
}
