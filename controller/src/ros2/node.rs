//! `navheads-robot node --ros2`: the robot as a long-lived ROS 2 node. Between goals it commands
//! zero every control period, says once a second what it waits for, and publishes its health on
//! `/diagnostics`. Instructions arrive as goals of the action
//! `navheads_msgs/action/NavigateWithInstruction` (`super::action`); each goal is one episode of
//! the runner (`crate::runner::drive_with`) on [`NodeStation`], which is the ROS 2 robot with
//! the action served inside its wait, so a cancel or a newer goal interrupts the episode between
//! two ticks: zero goes out at once, the episode is finished on the server, and the goal gets its
//! result (canceled; preempted, as Nav2's navigators abort a goal a newer one replaces). The
//! runner's watch (`watch`) publishes the feedback (the episode's start, each VLA step, each
//! rollback phase), the driven path and the path a rollback would retrace, and gives a goal up
//! when an input stays stale, the server stays silent or a rollback does not come back
//! (`NodeConfig`).

use std::cell::Cell;
use std::fmt;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use nalgebra::{Isometry3, Point3};
use navheads_api::FinishRequest;
use ros2_client::Publisher;
use ros2_client::action::{GoalId, GoalStatusEnum};
use ros2_client::builtin_interfaces::Time as RosTime;
use serde::Serialize;

use super::action::{ActionEndpoint, ActionEvent};
use super::config::{DriveConfig, QosConfig};
use super::convert::path_msg;
use super::diagnostics::{GoalHealth, Snapshot, diagnostic_array};
use super::drive::{Ros2Status, wall_s};
use super::inputs::InputCounts;
use super::msg::{DiagnosticArray, Header, Path as PathMsg, Time};
use super::navigate::{NavResult, Outcome};
use super::robot::{Ros2Error, Ros2Robot, advertise, setup};
use super::waiting::Waiting;
use crate::client::{ClientConfig, PlannerClient};
use crate::clock::Clock;
use crate::config::ConfigError;
use crate::costmap::Costmap;
use crate::geometry::{Pose2, planar};
use crate::heartbeat::{Heartbeat, HeartbeatConfig};
use crate::kinematics::Twist;
use crate::navigator::Navigator;
use crate::policy::NetworkWeights;
use crate::robot::{CameraFrame, Robot};
use crate::runner::{
    self, DriveError, DrivePlan, End, Hold, RunOptions, StartError, StartOptions, Status, Summary,
    Tick, final_zeros, finish_request,
};
use crate::station::Station;

mod watch;
use watch::{GoalRun, steps};

/// What the node needs besides the config file.
#[derive(Debug, Clone)]
pub struct NodeOptions {
    /// Where the server is, and its key.
    pub client: ClientConfig,
    /// A goal whose server is not ready, or whose inputs have not arrived, within this (s) is
    /// aborted, naming them.
    pub start_timeout_s: f64,
}

/// A failure that stops the node (zero has been published before it is returned).
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Ros2(#[from] Ros2Error),
    #[error("the node's heartbeat thread could not start: {0}")]
    Heartbeat(#[source] std::io::Error),
}

/// Why the running goal was interrupted between two ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Interrupt {
    /// Its cancel request was accepted.
    Canceled,
    /// This newer goal replaces it.
    Preempted(GoalId),
    /// SIGINT or SIGTERM: the node is stopping.
    Shutdown,
}

impl fmt::Display for Interrupt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Interrupt::Canceled => f.write_str("canceled"),
            Interrupt::Preempted(by) => write!(f, "preempted by goal {by:?}"),
            Interrupt::Shutdown => f.write_str("the node is shutting down"),
        }
    }
}

/// Why the node's watch gave a goal up.
#[derive(Debug, Clone, PartialEq)]
pub struct Abort(pub String);

impl fmt::Display for Abort {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// How a goal's episode came back from the runner.
#[derive(Debug, Clone, PartialEq)]
pub enum Ending {
    /// The episode ran and ended so.
    Ended(End<Abort>),
    /// The start was interrupted (a cancel, a newer goal, a signal).
    Interrupted,
    /// It failed: the start timed out, the server refused, the robot failed.
    Failed(String),
}

/// The goal's terminal status, its outcome and the reason, from how the episode ended and what
/// interrupted it.
pub fn conclude(
    ending: &Ending,
    interrupt: Option<Interrupt>,
    max_duration_s: f64,
) -> (GoalStatusEnum, Outcome, String) {
    let interrupted = |i: Option<Interrupt>| match i {
        Some(Interrupt::Canceled) => (
            GoalStatusEnum::Canceled,
            Outcome::Canceled,
            "canceled by the client".to_string(),
        ),
        Some(i @ Interrupt::Preempted(_)) => {
            (GoalStatusEnum::Aborted, Outcome::Preempted, i.to_string())
        }
        Some(Interrupt::Shutdown) | None => (
            GoalStatusEnum::Aborted,
            Outcome::Aborted,
            Interrupt::Shutdown.to_string(),
        ),
    };
    match ending {
        Ending::Ended(End::Stopped) => (
            GoalStatusEnum::Succeeded,
            Outcome::Stopped,
            "the model said stop".into(),
        ),
        Ending::Ended(End::Duration) => (
            GoalStatusEnum::Aborted,
            Outcome::Aborted,
            format!("the goal's max_duration_s ({max_duration_s} s) passed"),
        ),
        Ending::Ended(End::Watch(abort)) => {
            (GoalStatusEnum::Aborted, Outcome::Aborted, abort.to_string())
        }
        Ending::Ended(End::Signal) | Ending::Interrupted => interrupted(interrupt),
        Ending::Failed(reason) => (GoalStatusEnum::Aborted, Outcome::Aborted, reason.clone()),
    }
}

/// The action and what the node knows of the goal it runs; serviced inside every wait.
struct Control {
    action: ActionEndpoint,
    clock: Arc<dyn Clock>,
    current: Option<GoalId>,
    interrupt: Option<Interrupt>,
    /// The episode's stop flag (also set by the signals): set to interrupt the running goal, or
    /// to end the idle wait when a goal arrives.
    wake: Arc<AtomicBool>,
}

impl Control {
    fn service(&mut self) {
        for event in self.action.service(self.clock.now()) {
            match event {
                ActionEvent::Accepted(id) => {
                    let instruction = self
                        .action
                        .goal(&id)
                        .map(|e| e.goal.instruction.clone())
                        .unwrap_or_default();
                    eprintln!("navheads-robot: goal {id:?} accepted: {instruction:?}");
                    // Only the newest goal waits; an older one still queued is preempted now.
                    for older in self.action.accepted() {
                        if older != id {
                            self.end_unstarted(
                                older,
                                GoalStatusEnum::Aborted,
                                Outcome::Preempted,
                                Interrupt::Preempted(id).to_string(),
                            );
                        }
                    }
                    if self.current.is_some()
                        && !matches!(
                            self.interrupt,
                            Some(Interrupt::Canceled | Interrupt::Shutdown)
                        )
                    {
                        self.interrupt = Some(Interrupt::Preempted(id));
                    }
                    self.wake.store(true, Ordering::Relaxed);
                }
                ActionEvent::Rejected { id, reason } => {
                    eprintln!("navheads-robot: goal {id:?} refused: {reason}");
                }
                ActionEvent::Canceling(ids) => {
                    for id in ids {
                        if self.current == Some(id) {
                            if self.interrupt != Some(Interrupt::Shutdown) {
                                self.interrupt = Some(Interrupt::Canceled);
                            }
                            self.wake.store(true, Ordering::Relaxed);
                        } else {
                            self.end_unstarted(
                                id,
                                GoalStatusEnum::Canceled,
                                Outcome::Canceled,
                                "canceled before it started".into(),
                            );
                        }
                    }
                }
            }
        }
    }

    /// Ends a goal that never ran.
    fn end_unstarted(
        &mut self,
        id: GoalId,
        status: GoalStatusEnum,
        outcome: Outcome,
        reason: String,
    ) {
        let duration_s = self
            .action
            .goal(&id)
            .map_or(0.0, |e| seconds_since(e.stamp));
        eprintln!("navheads-robot: goal {id:?} {}: {reason}", outcome.as_str());
        let result = NavResult {
            outcome: outcome.as_str().into(),
            reason,
            duration_s,
            ..NavResult::default()
        };
        self.action.finish(&id, status, result, self.clock.now());
    }

    /// The newest goal waiting to run.
    fn next_goal(&self) -> Option<GoalId> {
        self.action.accepted().last().copied()
    }
}

/// Seconds of wall time since `stamp`.
fn seconds_since(stamp: RosTime) -> f64 {
    (RosTime::now().to_nanos() - stamp.to_nanos()).max(0) as f64 * 1e-9
}

/// The node's own topics besides the robot's.
struct Outputs {
    driven: Publisher<PathMsg>,
    retrace: Publisher<PathMsg>,
    diagnostics: Publisher<DiagnosticArray>,
    failures: Cell<u64>,
}

impl Outputs {
    fn path(&self, retrace: bool, frame: &str, poses: &[Pose2]) {
        let header = Header {
            stamp: Time::from_secs_f64(wall_s()),
            frame_id: frame.to_string(),
        };
        let publisher = if retrace { &self.retrace } else { &self.driven };
        if publisher.publish(path_msg(header, poses)).is_err() {
            self.failures.set(self.failures.get() + 1);
        }
    }
}

/// The station of the node's episodes: the ROS 2 robot, with the action served and the
/// diagnostics and a quiet-time status published while it waits.
pub struct NodeStation {
    // Field order is drop order: what was created on the robot's node goes first.
    control: Control,
    outputs: Outputs,
    robot: Ros2Robot,
    heartbeat: Heartbeat,
    clock: Arc<dyn Clock>,
    node_name: String,
    server_url: String,
    diagnostics_period: Duration,
    next_diagnostics: Duration,
    /// Input counters at the last diagnostics, for the rates.
    last_received: Vec<u64>,
    last_diagnostics_at: Duration,
    /// The status goes out every tick during an episode; without ticks, once a second.
    next_quiet_status: Duration,
    last_hold: Option<Hold>,
    goal: Option<GoalHealth>,
}

/// How often the status topic gets an object while no tick publishes one.
const QUIET_STATUS_PERIOD: Duration = Duration::from_secs(1);
/// The node's own pulse of the server, for the diagnostics between goals.
const NODE_PULSE: HeartbeatConfig = HeartbeatConfig {
    period: Duration::from_secs(1),
    timeout: Duration::from_secs(2),
};

/// The status object while no tick runs: idle, or a goal waiting for its start.
#[derive(Serialize)]
struct QuietStatus<'a> {
    state: &'static str,
    goal_id: Option<String>,
    queued: usize,
    server_alive: bool,
    inputs: InputCounts,
    waiting_for: &'a [Waiting],
}

/// The status object of a tick of a goal.
#[derive(Serialize)]
struct GoalStatusObject<'a> {
    state: &'static str,
    goal_id: String,
    #[serde(flatten)]
    episode: Ros2Status<'a>,
}

impl NodeStation {
    fn publish_diagnostics(&mut self, now: Duration) {
        let inputs = self.robot.input_health();
        let dt = now.saturating_sub(self.last_diagnostics_at).as_secs_f64();
        let rates: Vec<f64> = inputs
            .iter()
            .zip(&self.last_received)
            .map(|(i, &before)| {
                if dt > 0.0 {
                    i.counts.received.saturating_sub(before) as f64 / dt
                } else {
                    0.0
                }
            })
            .collect();
        self.last_received = inputs.iter().map(|i| i.counts.received).collect();
        self.last_diagnostics_at = now;
        let snapshot = Snapshot {
            node: &self.node_name,
            inputs: &inputs,
            rates_hz: &rates,
            server_url: &self.server_url,
            server_alive: self.heartbeat.alive(),
            hold: self.goal.as_ref().and(self.last_hold),
            goal: self.goal.clone(),
            queued: self.control.action.accepted().len(),
            refused_requests: self.control.action.refused,
            write_failures: self.control.action.write_failures()
                + self.outputs.failures.get()
                + self.robot.counts().publish_failures,
        };
        let array = diagnostic_array(&snapshot, Time::from_secs_f64(wall_s()));
        if self.outputs.diagnostics.publish(array).is_err() {
            self.outputs.failures.set(self.outputs.failures.get() + 1);
        }
    }

    fn publish_quiet_status(&mut self) {
        let status = QuietStatus {
            state: if self.control.current.is_some() {
                "starting"
            } else {
                "idle"
            },
            goal_id: self.control.current.map(|id| format!("{id:?}")),
            queued: self.control.action.accepted().len(),
            server_alive: self.heartbeat.alive(),
            inputs: self.robot.counts(),
            waiting_for: self.robot.waiting(),
        };
        let json = serde_json::to_string(&status).unwrap_or_default();
        self.robot.publish_status_text(json);
    }

    /// The finish request of the goal's episode: how it ended, in the node's words when a cancel,
    /// a newer goal or a signal ended it, and the goal's id.
    fn finish_request(&self, end: &End<Abort>) -> FinishRequest {
        let mut req = finish_request(end);
        if matches!(end, End::Signal) {
            let label = match self.control.interrupt {
                Some(Interrupt::Canceled) => "canceled",
                Some(Interrupt::Preempted(_)) => "preempted",
                Some(Interrupt::Shutdown) | None => "signal",
            };
            req.extra.insert("ended".into(), serde_json::json!(label));
        }
        if let Some(id) = self.control.current {
            req.extra
                .insert("goal_id".into(), serde_json::json!(format!("{id:?}")));
        }
        req
    }
}

impl Robot for NodeStation {
    type Error = Ros2Error;

    fn odometry(&mut self) -> Result<Isometry3<f64>, Ros2Error> {
        self.robot.odometry()
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Ros2Error> {
        self.robot.lidar(points)
    }

    fn camera(&mut self) -> Result<CameraFrame, Ros2Error> {
        self.robot.camera()
    }

    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Ros2Error> {
        self.robot.apply(cmd, dt)
    }
}

impl Station for NodeStation {
    fn watched(&self) -> Vec<&'static str> {
        self.robot.watched_inputs()
    }

    fn stale(&self) -> Option<&'static str> {
        self.robot.stale_input()
    }

    fn waiting_for(&self) -> Option<String> {
        self.robot.waiting_for()
    }

    fn command_zero(&mut self) {
        self.robot.publish_zero();
    }

    /// Pumps the inputs and serves the action until `deadline` or `stop`, with the diagnostics and
    /// the quiet-time status when they are due.
    fn wait_until(&mut self, deadline: Duration, _idle: bool, stop: &AtomicBool) {
        loop {
            let now = self.clock.now();
            if now >= self.next_diagnostics {
                self.next_diagnostics = now + self.diagnostics_period;
                self.publish_diagnostics(now);
            }
            if now >= self.next_quiet_status {
                self.next_quiet_status = now + QUIET_STATUS_PERIOD;
                self.publish_quiet_status();
            }
            let until = deadline
                .min(self.next_diagnostics)
                .min(self.next_quiet_status);
            let control = &mut self.control;
            self.robot
                .pump_until_with(until, stop, || control.service());
            if self.clock.now() >= deadline || stop.load(Ordering::Relaxed) {
                return;
            }
        }
    }

    fn publish(&mut self, tick: &Tick, nav: &Navigator) {
        self.last_hold = tick.hold;
        self.next_quiet_status = self.clock.now() + QUIET_STATUS_PERIOD;
        if let Some(g) = &mut self.goal {
            g.episode_id = nav.episode().to_string();
            let stats = nav.stats();
            g.step = steps(stats.actions, stats.rollbacks);
        }
        let status = GoalStatusObject {
            state: "executing",
            goal_id: self
                .control
                .current
                .map(|id| format!("{id:?}"))
                .unwrap_or_default(),
            episode: Ros2Status {
                status: Status::new(tick, nav, self.robot.pose().map(|p| planar(&p))),
                odom_stamp_s: self.robot.odometry_stamp().map(|t| t.as_secs_f64()),
                inputs: self.robot.counts(),
                waiting_for: self.robot.waiting(),
            },
        };
        let json = serde_json::to_string(&status).unwrap_or_default();
        self.robot.publish_status_text(json);
    }

    fn publish_costmap(&mut self, costmap: &Costmap) {
        Station::publish_costmap(&mut self.robot, costmap);
    }
}

/// Runs the node until `shutdown` (set by SIGINT/SIGTERM, which must also set `wake`, the
/// episodes' stop flag). `clock` is the robot's.
pub fn run_node(
    cfg: &DriveConfig,
    opts: &NodeOptions,
    actor: &NetworkWeights,
    shutdown: Arc<AtomicBool>,
    wake: Arc<AtomicBool>,
    clock: Arc<dyn Clock>,
) -> Result<(), NodeError> {
    cfg.validate()?;
    let secs = |parameter: &'static str, s: f64| {
        Duration::try_from_secs_f64(s).map_err(|_| {
            ConfigError::new(
                "NodeOptions",
                parameter,
                s,
                "must be a number of seconds a Duration holds",
            )
        })
    };
    let start_timeout = secs("start_timeout_s", opts.start_timeout_s)?;
    let run = RunOptions {
        heartbeat: Some(HeartbeatConfig {
            period: secs("heartbeat_period_s", cfg.ros2.heartbeat_period_s)?,
            timeout: secs("server_timeout_s", cfg.ros2.server_timeout_s)?,
        }),
        costmap_period: Some(secs("costmap_rate_hz", 1.0 / cfg.ros2.costmap_rate_hz)?),
        max_duration: None,
    };
    let period = secs("dt_s", cfg.pilot.dt_s)?;
    let domain = cfg
        .ros2
        .domain(std::env::var("ROS_DOMAIN_ID").ok().as_deref())?;
    let client = PlannerClient::new(&opts.client)?;
    let mut robot = Ros2Robot::new(&cfg.ros2, domain, clock.clone())?;
    let node = robot.node_mut();
    let mut action = ActionEndpoint::new(
        node,
        &cfg.node.action_name,
        cfg.node.service_mapping.mapping(),
    )?;
    let outputs = Outputs {
        driven: advertise(node, &cfg.node.driven_path_topic, &cfg.node.path_qos)?,
        retrace: advertise(node, &cfg.node.retrace_path_topic, &cfg.node.path_qos)?,
        diagnostics: advertise(
            node,
            &cfg.node.diagnostics_topic,
            &QosConfig::default_profile(),
        )?,
        failures: Cell::new(0),
    };
    action
        .register(robot.registry(), Ros2Robot::FIRST_FREE_TOKEN)
        .map_err(setup("poll registration of the action's services"))?;
    let heartbeat = Heartbeat::start(
        client.base_url(),
        NODE_PULSE.period,
        NODE_PULSE.timeout,
        clock.clone(),
    )
    .map_err(NodeError::Heartbeat)?;
    let now = clock.now();
    let mut station = NodeStation {
        control: Control {
            action,
            clock: clock.clone(),
            current: None,
            interrupt: None,
            wake: wake.clone(),
        },
        outputs,
        last_received: vec![0; cfg.ros2.inputs().len()],
        robot,
        heartbeat,
        clock: clock.clone(),
        node_name: cfg.ros2.node_name.clone(),
        server_url: client.base_url().to_string(),
        diagnostics_period: secs("diagnostics_period_s", cfg.node.diagnostics_period_s)?,
        next_diagnostics: now,
        last_diagnostics_at: now,
        next_quiet_status: now,
        last_hold: None,
        goal: None,
    };
    let navigator = cfg.navigator();
    while !shutdown.load(Ordering::Relaxed) {
        if let Some(id) = station.control.next_goal() {
            run_goal(
                &mut station,
                id,
                &GoalContext {
                    cfg,
                    client: &client,
                    actor,
                    navigator: &navigator,
                    start_timeout,
                    run: &run,
                    clock: &clock,
                    wake: &wake,
                    shutdown: &shutdown,
                },
            );
            continue;
        }
        station.command_zero();
        let deadline = clock.now() + period;
        station.wait_until(deadline, true, &wake);
        if !shutdown.load(Ordering::Relaxed) {
            wake.store(false, Ordering::Relaxed);
        }
    }
    // Whatever still waits will not run.
    for id in station.control.action.accepted() {
        station.control.end_unstarted(
            id,
            GoalStatusEnum::Aborted,
            Outcome::Aborted,
            Interrupt::Shutdown.to_string(),
        );
    }
    final_zeros(&mut station, clock.as_ref());
    Ok(())
}

/// What every goal's run shares.
struct GoalContext<'a> {
    cfg: &'a DriveConfig,
    client: &'a PlannerClient,
    actor: &'a NetworkWeights,
    navigator: &'a crate::navigator::NavigatorConfig,
    start_timeout: Duration,
    run: &'a RunOptions,
    clock: &'a Arc<dyn Clock>,
    wake: &'a Arc<AtomicBool>,
    shutdown: &'a Arc<AtomicBool>,
}

/// Runs goal `id` (ACCEPTED) as one episode and gives it its result.
fn run_goal(station: &mut NodeStation, id: GoalId, ctx: &GoalContext<'_>) {
    let Some(entry) = station.control.action.goal(&id).cloned() else {
        return;
    };
    if !station.control.action.start(&id) {
        return;
    }
    station.control.current = Some(id);
    station.control.interrupt = None;
    ctx.wake.store(false, Ordering::Relaxed);
    station.goal = Some(GoalHealth {
        goal_id: format!("{id:?}"),
        instruction: entry.goal.instruction.clone(),
        episode_id: String::new(),
        step: 0,
    });
    eprintln!("navheads-robot: goal {id:?} executing");
    let mut run = GoalRun::new(id, ctx.cfg);
    let ending = match episode_request(&entry.goal, ctx.client) {
        Err(reason) => Ending::Failed(reason),
        Ok(request) => {
            let plan = DrivePlan {
                request,
                start: StartOptions {
                    timeout: ctx.start_timeout,
                    timeout_setting: Some("--start-timeout-s"),
                    unreachable_after: None,
                },
                run: RunOptions {
                    max_duration: entry.goal.max_duration(),
                    ..ctx.run.clone()
                },
                record: None,
            };
            let result: Result<Summary<Abort>, DriveError<Ros2Error>> = runner::drive_with(
                station,
                ctx.client,
                &plan,
                ctx.actor,
                ctx.navigator,
                ctx.clock.clone(),
                ctx.wake,
                |tick, nav, s| run.watch(tick, nav, s),
                |end, s| s.finish_request(end),
            );
            match result {
                Ok(summary) => Ending::Ended(summary.end),
                Err(DriveError::Start(StartError::Interrupted)) => Ending::Interrupted,
                Err(e) => Ending::Failed(e.to_string()),
            }
        }
    };
    let mut interrupt = station.control.interrupt;
    if ctx.shutdown.load(Ordering::Relaxed) && interrupt.is_none() {
        interrupt = Some(Interrupt::Shutdown);
    }
    let (status, outcome, reason) = conclude(&ending, interrupt, entry.goal.max_duration_s);
    let result = NavResult {
        outcome: outcome.as_str().into(),
        reason,
        episode_id: run.episode_id,
        steps: run.steps,
        rollbacks: run.rollbacks,
        path_length_m: run.path_length_m,
        duration_s: seconds_since(entry.stamp),
    };
    eprintln!(
        "navheads-robot: goal {id:?} {}: {} (episode {:?}, {} steps, {} rollbacks, {:.2} m, {:.1} s)",
        result.outcome,
        result.reason,
        result.episode_id,
        result.steps,
        result.rollbacks,
        result.path_length_m,
        result.duration_s
    );
    station
        .control
        .action
        .finish(&id, status, result, ctx.clock.now());
    station.control.current = None;
    station.control.interrupt = None;
    station.goal = None;
    station.last_hold = None;
    if !ctx.shutdown.load(Ordering::Relaxed) {
        ctx.wake.store(false, Ordering::Relaxed);
    }
}

/// The goal's episode request; the server's detector defaults are asked for only when the goal
/// overrides some of them.
fn episode_request(
    goal: &super::navigate::Goal,
    client: &PlannerClient,
) -> Result<navheads_api::CreateEpisodeRequest, String> {
    let defaults = if goal.overrides_detector() {
        Some(
            client
                .model()
                .map_err(|e| format!("the server's detector defaults (GET /v1/model): {e}"))?
                .detector,
        )
    } else {
        None
    };
    goal.request(defaults.as_ref()).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_ending_gets_its_status_outcome_and_reason() {
        let some_goal = GoalId::new_random();
        let cases = [
            (
                Ending::Ended(End::Stopped),
                None,
                GoalStatusEnum::Succeeded,
                Outcome::Stopped,
            ),
            (
                Ending::Ended(End::Duration),
                None,
                GoalStatusEnum::Aborted,
                Outcome::Aborted,
            ),
            (
                Ending::Ended(End::Signal),
                Some(Interrupt::Canceled),
                GoalStatusEnum::Canceled,
                Outcome::Canceled,
            ),
            (
                Ending::Interrupted,
                Some(Interrupt::Preempted(some_goal)),
                GoalStatusEnum::Aborted,
                Outcome::Preempted,
            ),
            (
                Ending::Ended(End::Signal),
                None,
                GoalStatusEnum::Aborted,
                Outcome::Aborted,
            ),
            (
                Ending::Ended(End::Watch(Abort("input stale too long".into()))),
                None,
                GoalStatusEnum::Aborted,
                Outcome::Aborted,
            ),
            (
                Ending::Failed("no camera arrived within 3 s".into()),
                Some(Interrupt::Canceled),
                GoalStatusEnum::Aborted,
                Outcome::Aborted,
            ),
        ];
        for (ending, interrupt, status, outcome) in cases {
            let (s, o, reason) = conclude(&ending, interrupt, 4.0);
            assert_eq!((s, o), (status, outcome), "{ending:?}");
            assert!(!reason.is_empty());
        }
        assert_eq!(
            conclude(&Ending::Ended(End::Duration), None, 4.0).2,
            "the goal's max_duration_s (4 s) passed"
        );
        assert!(
            conclude(
                &Ending::Interrupted,
                Some(Interrupt::Preempted(some_goal)),
                0.0
            )
            .2
            .starts_with("preempted by goal ")
        );
        assert_eq!(
            conclude(&Ending::Ended(End::Signal), None, 0.0).2,
            "the node is shutting down"
        );
    }
}
