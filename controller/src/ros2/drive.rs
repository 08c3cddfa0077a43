//! One episode on a ROS 2 robot: wait for the server and for every input, open the episode, then
//! tick the navigator at the control rate (VLA steps over HTTP, the RL policy between them, the
//! smoother, rollback) while the safety holds watch the inputs and the server, publishing the
//! costmap and one status object per tick. Every way out publishes zero on `/cmd_vel` last.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use navheads_api::{Action, CreateEpisodeRequest, ErrorCode, FinishRequest};
use navheads_record::RecordError;
use serde::Serialize;

use super::config::DriveConfig;
use super::msg::Time;
use super::robot::{InputCounts, Ros2Error, Ros2Robot};
use super::safety::{Heartbeat, Hold};
use crate::client::{ClientConfig, ClientError, PlannerClient};
use crate::clock::Clock;
use crate::config::ConfigError;
use crate::navigator::{Navigator, NavigatorError, TickOutcome};
use crate::pilot::Pilot;
use crate::policy::{NetworkWeights, Policy, PolicyError};
use crate::recorder::TrajectoryRecorder;
use crate::recording::{RecordingRobot, unix_now};
use crate::robot::Robot;
use crate::rollback::{Rollback, RollbackPhase};
use crate::watchdog::PlannerLink;

/// What the episode needs besides the config file.
#[derive(Debug, Clone)]
pub struct DriveOptions {
    /// Where the server is, and its key.
    pub client: ClientConfig,
    /// The navigation instruction.
    pub instruction: String,
    /// Give up if the server is not ready, or an input has not arrived, within this (s).
    pub start_timeout_s: f64,
    /// End the episode after this long (s); none: until `stop`, a fatal error or a signal.
    pub max_duration_s: Option<f64>,
    /// Record the episode into this MCAP file (`crate::recording`), stamped with the wall clock.
    pub record: Option<PathBuf>,
}

/// Why the episode ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum End {
    /// The model said `stop` and the robot stopped.
    Stopped,
    /// SIGINT or SIGTERM.
    Signal,
    /// `max_duration_s` passed.
    Duration,
}

/// Ticks held at zero, by cause.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct HoldCounts {
    pub odometry: u64,
    pub points: u64,
    pub camera: u64,
    pub server: u64,
}

impl HoldCounts {
    fn add(&mut self, hold: Hold) {
        use super::safety::Sensor;
        match hold {
            Hold::Stale(Sensor::Odometry) => self.odometry += 1,
            Hold::Stale(Sensor::Points) => self.points += 1,
            Hold::Stale(Sensor::Camera) => self.camera += 1,
            Hold::Server => self.server += 1,
        }
    }
}

/// The closing report.
#[derive(Debug, Clone, Serialize)]
pub struct DriveSummary {
    pub episode_id: String,
    pub end: End,
    pub ticks: u64,
    pub actions: u64,
    pub rollbacks: u64,
    pub held: HoldCounts,
    pub inputs: InputCounts,
}

/// A failure that ends the drive (zero has been published before it is returned).
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Ros2(#[from] Ros2Error),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("server: {0}")]
    Client(#[from] ClientError),
    /// Boxed: the navigator's error is large, and this one travels up every return.
    #[error("episode {episode}: {source}")]
    Navigator {
        episode: String,
        #[source]
        source: Box<NavigatorError<Ros2Error>>,
    },
    #[error("{what} within {limit_s} s (--start-timeout-s)")]
    StartTimeout { what: String, limit_s: f64 },
    #[error("the heartbeat thread could not start: {0}")]
    Heartbeat(#[source] std::io::Error),
    #[error("interrupted by a signal before the episode started")]
    Interrupted,
    #[error("recording the episode (--record): {0}")]
    Record(#[from] RecordError),
}

/// The episode state published on the status topic each tick.
#[derive(Debug, Serialize)]
struct Status<'a> {
    episode_id: &'a str,
    tick: u64,
    /// The robot's clock (s).
    t_s: f64,
    /// Header stamp (s) of the odometry this tick's command was computed from.
    odom_stamp_s: Option<f64>,
    /// What `/cmd_vel` got this tick.
    cmd: Cmd,
    /// Why the robot is held at zero, if it is.
    hold: Option<&'static str>,
    pose: Option<[f64; 3]>,
    action: Option<&'a Action>,
    subgoal: Option<[f64; 2]>,
    anomaly: Option<&'a navheads_api::Anomaly>,
    checkpoint: Option<&'a navheads_api::Checkpoint>,
    rollback_phase: RollbackPhase,
    /// Distance (m) to the checkpoint while rolling back.
    rollback_remaining_m: Option<f64>,
    actions: u64,
    rollbacks: u64,
    inputs: InputCounts,
}

#[derive(Debug, Clone, Copy, Serialize)]
struct Cmd {
    v: f64,
    omega: f64,
}

/// Zero is published this many times, `FINAL_ZERO_GAP` apart, when the drive ends: a reliable
/// writer resends each, and the gap gives DDS time to send before the process exits.
const FINAL_ZEROS: usize = 3;
const FINAL_ZERO_GAP: Duration = Duration::from_millis(30);

/// Runs one episode. `stop` is set by the caller's signal handler; `clock` is the robot's.
pub fn drive(
    cfg: &DriveConfig,
    opts: &DriveOptions,
    actor: &NetworkWeights,
    stop: Arc<AtomicBool>,
    clock: Arc<dyn Clock>,
) -> Result<DriveSummary, DriveError> {
    cfg.validate()?;
    let domain = cfg
        .ros2
        .domain(std::env::var("ROS_DOMAIN_ID").ok().as_deref())?;
    let mut robot = Ros2Robot::new(&cfg.ros2, domain, clock.clone())?;
    let result = run(&mut robot, cfg, opts, actor, &stop, &clock);
    for _ in 0..FINAL_ZEROS {
        robot.publish_zero();
        std::thread::sleep(FINAL_ZERO_GAP);
    }
    result
}

fn run(
    robot: &mut Ros2Robot,
    cfg: &DriveConfig,
    opts: &DriveOptions,
    actor: &NetworkWeights,
    stop: &AtomicBool,
    shared_clock: &Arc<dyn Clock>,
) -> Result<DriveSummary, DriveError> {
    let clock = shared_clock.as_ref();
    let dt = Duration::from_secs_f64(cfg.pilot.dt_s);
    let client = PlannerClient::new(&opts.client)?;
    let policy = Policy::new(actor, cfg.policy.clone())?;

    // Hold the base at zero while waiting for the server and the inputs.
    let limit = Duration::from_secs_f64(opts.start_timeout_s);
    let started = clock.now();
    let waiting_for = |robot: &mut Ros2Robot, what: &str| -> Result<(), DriveError> {
        if stop.load(Ordering::Relaxed) {
            return Err(DriveError::Interrupted);
        }
        if clock.now().saturating_sub(started) > limit {
            return Err(DriveError::StartTimeout {
                what: what.to_string(),
                limit_s: opts.start_timeout_s,
            });
        }
        robot.publish_zero();
        robot.pump_until(clock.now() + dt, stop);
        Ok(())
    };
    while !client.ready().unwrap_or(false) {
        waiting_for(
            robot,
            &format!("the server at {} was not ready", opts.client.base_url),
        )?;
    }
    while let Some(sensor) = robot.stale() {
        waiting_for(robot, &format!("no {} arrived", sensor.as_str()))?;
    }

    let request: CreateEpisodeRequest = serde_json::from_value(
        serde_json::json!({ "instruction": opts.instruction }),
    )
    .map_err(|e| ClientError::Decode {
        url: opts.client.base_url.clone(),
        message: e.to_string(),
    })?;
    let episode = client.create_episode(&request)?.episode_id;
    let heartbeat = Heartbeat::start(
        &opts.client.base_url,
        Duration::from_secs_f64(cfg.ros2.heartbeat_period_s),
        Duration::from_secs_f64(cfg.ros2.server_timeout_s),
        shared_clock.clone(),
    )
    .map_err(DriveError::Heartbeat)?;
    let mut nav = Navigator::new(
        Pilot::new(cfg.pilot.clone(), policy)?,
        PlannerLink::new(client.clone(), cfg.watchdog.clone())?,
        episode.clone(),
        cfg.motion.clone(),
        Rollback::new(cfg.rollback.clone(), cfg.motion.clone())?,
        TrajectoryRecorder::new(cfg.recorder.clone())?,
    )?;

    // The recorder wraps the driver for the navigator; the ROS 2 calls of its own go through
    // `inner_mut`.
    let mut robot = match &opts.record {
        Some(path) => RecordingRobot::create(robot, path, None)?,
        None => RecordingRobot::unrecorded(robot),
    };
    let costmap_every = Duration::from_secs_f64(1.0 / cfg.ros2.costmap_rate_hz);
    let episode_start = clock.now();
    let mut next_costmap = episode_start;
    let mut next_tick = episode_start;
    let mut held = HoldCounts::default();
    let mut ticks = 0u64;
    let end = loop {
        next_tick += dt;
        if stop.load(Ordering::Relaxed) {
            break End::Signal;
        }
        ticks += 1;
        robot.set_time(unix_now());
        let hold = robot
            .inner_mut()
            .stale()
            .map(Hold::Stale)
            .or((!heartbeat.alive()).then_some(Hold::Server));
        let outcome = match hold {
            Some(h) => {
                held.add(h);
                robot.apply(crate::Twist::ZERO, cfg.pilot.dt_s)?;
                nav.halt();
                TickOutcome::Running
            }
            None => nav
                .tick(&mut robot)
                .map_err(|source| DriveError::Navigator {
                    episode: episode.clone(),
                    source: Box::new(source),
                })?,
        };
        robot.after_tick(&nav);
        let now = clock.now();
        publish_status(robot.inner_mut(), &nav, &episode, ticks, now, hold);
        if now >= next_costmap {
            next_costmap = now + costmap_every;
            robot
                .inner_mut()
                .publish_costmap(nav.pilot().costmap(), Time::from_secs_f64(wall_s()));
        }
        if outcome == TickOutcome::Stopped {
            break End::Stopped;
        }
        if opts
            .max_duration_s
            .is_some_and(|m| now.saturating_sub(episode_start).as_secs_f64() >= m)
        {
            break End::Duration;
        }
        robot.inner_mut().pump_until(next_tick, stop);
    };
    robot.inner_mut().publish_zero();
    let stats = nav.stats();
    let summary = DriveSummary {
        episode_id: episode.clone(),
        end,
        ticks,
        actions: stats.actions,
        rollbacks: stats.rollbacks,
        held,
        inputs: robot.inner().counts(),
    };
    robot.finish()?;
    // The link may still have a step in flight; the server refuses to finish until it is done.
    drop(nav);
    finish(&client, &episode, end, clock);
    Ok(summary)
}

/// Closes the episode's log on the server, best effort: a server that is gone or busy past a
/// few seconds leaves the episode to its TTL.
fn finish(client: &PlannerClient, episode: &str, end: End, clock: &dyn Clock) {
    let req = FinishRequest {
        success: end == End::Stopped,
        spl: 0.0,
        extra: [("ended".to_string(), serde_json::json!(end))]
            .into_iter()
            .collect(),
    };
    let started = clock.now();
    while clock.now().saturating_sub(started) < Duration::from_secs(5) {
        match client.finish(episode, &req) {
            Err(ClientError::Api {
                code: ErrorCode::EpisodeBusy,
                ..
            }) => std::thread::sleep(Duration::from_millis(50)),
            _ => return,
        }
    }
}

fn publish_status(
    robot: &mut Ros2Robot,
    nav: &Navigator,
    episode: &str,
    tick: u64,
    now: Duration,
    hold: Option<Hold>,
) {
    let answer = nav.last_answer();
    let pose = robot.pose().map(|p| crate::geometry::planar(&p));
    let checkpoint = answer.and_then(|a| a.checkpoint.as_ref());
    let rollback_phase = nav.rollback_phase();
    let rollback_remaining_m = match (rollback_phase, pose, checkpoint) {
        (RollbackPhase::Navigating, ..) => None,
        (_, Some(p), Some(c)) => Some(
            ((p.translation.x - c.pose.x).powi(2) + (p.translation.y - c.pose.y).powi(2)).sqrt(),
        ),
        _ => None,
    };
    let last = nav.pilot().last_command();
    let stats = nav.stats();
    let status = Status {
        episode_id: episode,
        tick,
        t_s: now.as_secs_f64(),
        odom_stamp_s: robot.odometry_stamp().map(|t| t.as_secs_f64()),
        cmd: match hold {
            Some(_) => Cmd { v: 0.0, omega: 0.0 },
            None => Cmd {
                v: last.v,
                omega: last.omega,
            },
        },
        hold: hold.map(Hold::as_str),
        pose: pose.map(|p| [p.translation.x, p.translation.y, crate::geometry::yaw(&p)]),
        action: answer.and_then(|a| a.action.as_ref()),
        subgoal: nav.subgoal().map(|g| [g.x, g.y]),
        anomaly: answer.and_then(|a| a.anomaly.as_ref()),
        checkpoint,
        rollback_phase,
        rollback_remaining_m,
        actions: stats.actions,
        rollbacks: stats.rollbacks,
        inputs: robot.counts(),
    };
    robot.publish_status(&status);
}

/// Seconds since the Unix epoch: ROS header stamps are wall-clock time.
fn wall_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}
