//! One episode, start to end, for every robot: wait until the server is ready and the station's
//! inputs have arrived (commanding zero meanwhile), open the episode with a typed request and
//! build its navigator, tick it at the control rate while the holds watch the inputs and the
//! server's pulse, publish what the station publishes, end on the model's `stop`, a signal, a
//! time limit or the caller's own rule, finish the episode on the server (asking again while a
//! step is still in flight) and command zero last. `navheads-robot drive --ros2`
//! (`crate::ros2::drive`), `navheads-lab demo` and the end-to-end tests are callers of this
//! module, over the [`Robot`](crate::robot::Robot) trait, a [`Station`] and an injected
//! [`Clock`].

use std::convert::Infallible;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use navheads_api::{
    Action, Anomaly, Checkpoint, CreateEpisodeRequest, CreateEpisodeResponse, ErrorCode,
    FinishRequest, FinishResponse,
};
use navheads_record::{Nanos, RecordError};
use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use crate::client::{ClientError, PlannerClient};
use crate::clock::Clock;
use crate::config::ConfigError;
use crate::geometry::{Pose2, yaw};
use crate::heartbeat::{Heartbeat, HeartbeatConfig};
use crate::kinematics::Twist;
use crate::navigator::{BuildError, Navigator, NavigatorConfig, NavigatorError, TickOutcome};
use crate::pilot::PilotError;
use crate::policy::NetworkWeights;
use crate::recording::{RecordingRobot, unix_now};
use crate::robot::Robot;
use crate::rollback::RollbackPhase;
use crate::station::Station;

/// Zero is commanded this many times, [`FINAL_ZERO_GAP`] apart, when a drive ends: a reliable
/// writer resends each, and the gap gives DDS time to send before the process exits.
pub const FINAL_ZEROS: usize = 3;
/// See [`FINAL_ZEROS`].
pub const FINAL_ZERO_GAP: Duration = Duration::from_millis(30);
/// How long [`drive`] asks a busy server to finish the episode before leaving it to the server's
/// TTL.
pub const FINISH_PATIENCE: Duration = Duration::from_secs(5);
/// The pause between two finish requests that found the episode busy.
const FINISH_RETRY: Duration = Duration::from_millis(20);
/// The first wait before a finish is sent again after no answer or a gateway error, doubling up
/// to [`FINISH_BACKOFF_MAX`].
const FINISH_BACKOFF: Duration = Duration::from_millis(250);
const FINISH_BACKOFF_MAX: Duration = Duration::from_secs(2);

/// How long the start may take.
#[derive(Debug, Clone, PartialEq)]
pub struct StartOptions {
    /// Give up when the server is not ready, or an input has not arrived, within this (on the
    /// episode's clock).
    pub timeout: Duration,
    /// The setting `timeout` comes from, named in its error (`--start-timeout-s`).
    pub timeout_setting: Option<&'static str>,
    /// Give up sooner on a server that does not answer at all (refused, unreachable) once this
    /// long has passed; none: a server may come up later, within `timeout`.
    pub unreachable_after: Option<Duration>,
}

/// What the tick loop does besides driving.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunOptions {
    /// Ask the server's `/healthz` on a thread of its own and hold zero while it does not answer.
    pub heartbeat: Option<HeartbeatConfig>,
    /// Hand the station the costmap this often (none: never).
    pub costmap_period: Option<Duration>,
    /// End the episode once it has run this long on the episode's clock, counted in whole control
    /// periods (none: until `stop`, an error or a signal).
    pub max_duration: Option<Duration>,
}

/// Why the robot is held at zero this tick instead of navigating.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hold {
    /// This input of the station has not arrived within its limit (or never arrived).
    Stale(&'static str),
    /// The server's health check has not answered within its limit.
    Server,
}

impl std::fmt::Display for Hold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Hold::Stale(input) => write!(f, "{input} stale"),
            Hold::Server => f.write_str("server unreachable"),
        }
    }
}

/// As the status topic and the log spell it: `odometry stale`, `server unreachable`.
impl Serialize for Hold {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// Ticks held at zero, by cause: `{"odometry": 0, "points": 2, "camera": 0, "server": 5}`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct HoldCounts {
    /// By input, in the station's order.
    pub stale: Vec<(&'static str, u64)>,
    pub server: u64,
}

impl HoldCounts {
    /// Zero for each of `inputs`.
    pub fn new(inputs: Vec<&'static str>) -> Self {
        Self {
            stale: inputs.into_iter().map(|i| (i, 0)).collect(),
            server: 0,
        }
    }

    fn add(&mut self, hold: Hold) {
        match hold {
            Hold::Server => self.server += 1,
            Hold::Stale(input) => match self.stale.iter_mut().find(|(i, _)| *i == input) {
                Some((_, n)) => *n += 1,
                None => self.stale.push((input, 1)),
            },
        }
    }

    /// Ticks held because `input` was stale.
    pub fn stale(&self, input: &str) -> u64 {
        self.stale
            .iter()
            .find(|(i, _)| *i == input)
            .map_or(0, |(_, n)| *n)
    }
}

impl Serialize for HoldCounts {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.stale.len() + 1))?;
        for (input, n) in &self.stale {
            map.serialize_entry(input, n)?;
        }
        map.serialize_entry("server", &self.server)?;
        map.end()
    }
}

/// One control tick, as the loop ran it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// 1 for the episode's first tick.
    pub number: u64,
    /// The episode's clock when the tick was done (before the wait for the next).
    pub at: Duration,
    /// How long the episode has run once this tick's control period is over: ticks × period.
    pub elapsed: Duration,
    pub outcome: TickOutcome,
    pub hold: Option<Hold>,
    /// What the robot was commanded.
    pub cmd: Twist,
    /// The tick only held zero (a hold, or nothing to execute while the planner thinks).
    pub idle: bool,
}

/// Why an episode ended without an error; `L` is the caller's own reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End<L = Infallible> {
    /// The model said `stop` and the robot stopped.
    Stopped,
    /// The stop flag was set (SIGINT or SIGTERM).
    Signal,
    /// [`RunOptions::max_duration`] passed.
    Duration,
    /// The caller's watch ended it.
    Watch(L),
}

/// `"stopped"`, `"signal"`, `"duration"` or the caller's reason as it displays, in the summary
/// and the finish request.
impl<L: std::fmt::Display> Serialize for End<L> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            End::Stopped => s.serialize_str("stopped"),
            End::Signal => s.serialize_str("signal"),
            End::Duration => s.serialize_str("duration"),
            End::Watch(reason) => s.collect_str(reason),
        }
    }
}

/// The closing report of an episode; `L` is the caller's reason to end it (none for `drive`).
#[derive(Debug, Clone, Serialize)]
#[serde(bound(serialize = "L: std::fmt::Display"))]
pub struct Summary<L = Infallible> {
    pub episode_id: String,
    pub end: End<L>,
    pub ticks: u64,
    pub actions: u64,
    pub rollbacks: u64,
    pub held: HoldCounts,
}

/// The episode's state after a tick, as a station publishes it (the ROS 2 status topic).
#[derive(Debug, Serialize)]
pub struct Status<'a> {
    pub episode_id: &'a str,
    pub tick: u64,
    /// The episode's clock (s).
    pub t_s: f64,
    /// What the robot was commanded this tick.
    pub cmd: Cmd,
    /// Why the robot is held at zero, if it is.
    pub hold: Option<Hold>,
    /// x (m), y (m), yaw (rad).
    pub pose: Option<[f64; 3]>,
    pub action: Option<&'a Action>,
    pub subgoal: Option<[f64; 2]>,
    pub anomaly: Option<&'a Anomaly>,
    pub checkpoint: Option<&'a Checkpoint>,
    pub rollback_phase: RollbackPhase,
    /// Distance (m) to the checkpoint while rolling back.
    pub rollback_remaining_m: Option<f64>,
    pub actions: u64,
    pub rollbacks: u64,
}

/// A command as the status spells it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Cmd {
    pub v: f64,
    pub omega: f64,
}

impl<'a> Status<'a> {
    /// The state after `tick` of `nav`'s episode, with the robot at `pose` (the newest the
    /// station knows).
    pub fn new(tick: &Tick, nav: &'a Navigator, pose: Option<Pose2>) -> Self {
        let answer = nav.last_answer();
        let checkpoint = answer.and_then(|a| a.checkpoint.as_ref());
        let rollback_phase = nav.rollback_phase();
        let rollback_remaining_m = match (rollback_phase, pose, checkpoint) {
            (RollbackPhase::Navigating, ..) => None,
            (_, Some(p), Some(c)) => Some(
                ((p.translation.x - c.pose.x).powi(2) + (p.translation.y - c.pose.y).powi(2))
                    .sqrt(),
            ),
            _ => None,
        };
        let stats = nav.stats();
        Self {
            episode_id: nav.episode(),
            tick: tick.number,
            t_s: tick.at.as_secs_f64(),
            cmd: Cmd {
                v: tick.cmd.v,
                omega: tick.cmd.omega,
            },
            hold: tick.hold,
            pose: pose.map(|p| [p.translation.x, p.translation.y, yaw(&p)]),
            action: answer.and_then(|a| a.action.as_ref()),
            subgoal: nav.subgoal().map(|g| [g.x, g.y]),
            anomaly: answer.and_then(|a| a.anomaly.as_ref()),
            checkpoint,
            rollback_phase,
            rollback_remaining_m,
            actions: stats.actions,
            rollbacks: stats.rollbacks,
        }
    }
}

/// Why the episode could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(
        "{what} within {limit_s} s{}{}",
        setting.map(|s| format!(" ({s})")).unwrap_or_default(),
        detail.as_ref().map(|d| format!(": {d}")).unwrap_or_default()
    )]
    Timeout {
        what: String,
        limit_s: f64,
        setting: Option<&'static str>,
        /// What the station says it waits for (`Station::waiting_for`).
        detail: Option<String>,
    },
    #[error("the server at {url} does not answer: {source}")]
    Unreachable {
        url: String,
        #[source]
        source: ClientError,
    },
    #[error("interrupted by a signal before the episode started")]
    Interrupted,
}

/// Why the episode could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error("server: {0}")]
    Client(#[from] ClientError),
    #[error(transparent)]
    Build(#[from] BuildError),
    #[error("the heartbeat thread could not start: {0}")]
    Heartbeat(#[source] std::io::Error),
}

/// A failure that ends a [`drive`] (zero has been commanded before it is returned).
#[derive(Debug, thiserror::Error)]
pub enum DriveError<E: std::error::Error + 'static> {
    #[error(transparent)]
    Start(#[from] StartError),
    #[error(transparent)]
    Open(#[from] OpenError),
    /// Boxed: the navigator's error is large, and this one travels up every return.
    #[error("episode {episode}: {source}")]
    Navigator {
        episode: String,
        #[source]
        source: Box<NavigatorError<E>>,
    },
    #[error("recording the episode (--record): {0}")]
    Record(#[from] RecordError),
}

/// Commands zero every control period until the server is ready and no input of the station is
/// stale.
pub fn wait_for_start<S: Station>(
    client: &PlannerClient,
    station: &mut S,
    clock: &dyn Clock,
    period: Duration,
    opts: &StartOptions,
    stop: &AtomicBool,
) -> Result<(), StartError> {
    let started = clock.now();
    let waited = |clock: &dyn Clock| clock.now().saturating_sub(started);
    let hold_on = |station: &mut S, what: &dyn Fn() -> String| {
        if stop.load(Ordering::Relaxed) {
            return Err(StartError::Interrupted);
        }
        if waited(clock) > opts.timeout {
            return Err(StartError::Timeout {
                what: what(),
                limit_s: opts.timeout.as_secs_f64(),
                setting: opts.timeout_setting,
                detail: station.waiting_for(),
            });
        }
        station.command_zero();
        station.wait_until(clock.now() + period, true, stop);
        Ok(())
    };
    let url = client.base_url();
    loop {
        match client.ready() {
            Ok(true) => break,
            Ok(false) => {}
            Err(source) if opts.unreachable_after.is_some_and(|t| waited(clock) > t) => {
                return Err(StartError::Unreachable {
                    url: url.to_string(),
                    source,
                });
            }
            Err(_) => {}
        }
        hold_on(station, &|| format!("the server at {url} was not ready"))?;
    }
    while let Some(input) = station.stale() {
        hold_on(station, &|| format!("no {input} arrived"))?;
    }
    Ok(())
}

/// One open episode and its navigator, ticked on the episode's clock.
pub struct Runner {
    nav: Navigator,
    client: PlannerClient,
    created: CreateEpisodeResponse,
    clock: Arc<dyn Clock>,
    heartbeat: Option<Heartbeat>,
    opts: RunOptions,
    dt: Duration,
    started: Duration,
    next_tick: Duration,
    next_costmap: Duration,
    /// The Unix time of the clock's zero: recordings are stamped on the episode's clock.
    epoch: Nanos,
    ticks: u64,
    held: HoldCounts,
}

impl Runner {
    /// Opens an episode for `request` on the server at `client` and builds its navigator: `actor`
    /// with `cfg`, timed on `clock`.
    pub fn open(
        client: PlannerClient,
        request: &CreateEpisodeRequest,
        actor: &NetworkWeights,
        cfg: &NavigatorConfig,
        clock: Arc<dyn Clock>,
        opts: RunOptions,
    ) -> Result<Self, OpenError> {
        // A bad config is refused before an episode exists on the server.
        let dt = control_period(cfg)?;
        let created = client.create_episode(request)?;
        let heartbeat = opts
            .heartbeat
            .map(|h| Heartbeat::start(client.base_url(), h.period, h.timeout, clock.clone()))
            .transpose()
            .map_err(OpenError::Heartbeat)?;
        let nav = Navigator::build(actor, cfg, client.clone(), created.episode_id.clone())?;
        let now = clock.now();
        Ok(Self {
            nav,
            client,
            created,
            epoch: unix_now().saturating_sub(nanos(now)),
            clock,
            heartbeat,
            opts,
            dt,
            started: now,
            next_tick: now,
            next_costmap: now,
            ticks: 0,
            held: HoldCounts::default(),
        })
    }

    /// The server's answer to the creation: the episode id and the detector in force.
    pub fn episode(&self) -> &CreateEpisodeResponse {
        &self.created
    }

    /// The episode's navigator.
    pub fn navigator(&self) -> &Navigator {
        &self.nav
    }

    /// Ticks held at zero so far, by cause.
    pub fn held(&self) -> &HoldCounts {
        &self.held
    }

    /// One control tick: held at zero while a station input is stale or the server's pulse is
    /// gone (the smoother then restarts from rest, the motion and the planner link carry on),
    /// the navigator's tick otherwise; then the recording, the station's status and, when due,
    /// its costmap.
    pub fn tick<S: Station>(
        &mut self,
        robot: &mut RecordingRobot<S>,
    ) -> Result<Tick, NavigatorError<S::Error>> {
        if self.ticks == 0 {
            self.held = HoldCounts::new(robot.inner().watched());
        }
        self.ticks += 1;
        self.next_tick += self.dt;
        robot.set_time(self.epoch + nanos(self.clock.now()));
        let hold = robot.inner().stale().map(Hold::Stale).or_else(|| {
            self.heartbeat
                .as_ref()
                .is_some_and(|h| !h.alive())
                .then_some(Hold::Server)
        });
        let held_before = self.nav.stats().held_ticks;
        let outcome = match hold {
            Some(h) => {
                self.held.add(h);
                robot
                    .apply(Twist::ZERO, self.nav.pilot().dt())
                    .map_err(|e| NavigatorError::Pilot(PilotError::Robot(e)))?;
                self.nav.halt();
                TickOutcome::Running
            }
            None => self.nav.tick(robot)?,
        };
        robot.after_tick(&self.nav);
        let cmd = match hold {
            Some(_) => Twist::ZERO,
            None => self.nav.pilot().last_command(),
        };
        let tick = Tick {
            number: self.ticks,
            at: self.clock.now(),
            elapsed: self.next_tick.saturating_sub(self.started),
            outcome,
            hold,
            cmd,
            idle: hold.is_some()
                || (self.nav.stats().held_ticks > held_before && cmd == Twist::ZERO),
        };
        robot.inner_mut().publish(&tick, &self.nav);
        if let Some(every) = self.opts.costmap_period
            && tick.at >= self.next_costmap
        {
            self.next_costmap = tick.at + every;
            robot
                .inner_mut()
                .publish_costmap(self.nav.pilot().costmap());
        }
        Ok(tick)
    }

    /// Waits for the next tick's time (the station's wait: the robot's clock, or simulated time).
    pub fn wait_next_tick<S: Station>(
        &self,
        robot: &mut RecordingRobot<S>,
        last: &Tick,
        stop: &AtomicBool,
    ) {
        robot
            .inner_mut()
            .wait_until(self.next_tick, last.idle, stop);
    }

    /// Ticks until the model's `stop`, the `stop` flag, [`RunOptions::max_duration`] or `watch`
    /// ends the episode, in that order of precedence. `watch` sees every tick, with the station,
    /// before the episode may end on it.
    pub fn run<S: Station, L>(
        &mut self,
        robot: &mut RecordingRobot<S>,
        stop: &AtomicBool,
        mut watch: impl FnMut(&Tick, &Navigator, &S) -> ControlFlow<L>,
    ) -> Result<End<L>, NavigatorError<S::Error>> {
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(End::Signal);
            }
            let tick = self.tick(robot)?;
            let flow = watch(&tick, &self.nav, robot.inner());
            if tick.outcome == TickOutcome::Stopped {
                return Ok(End::Stopped);
            }
            if self
                .opts
                .max_duration
                .is_some_and(|limit| tick.elapsed >= limit)
            {
                return Ok(End::Duration);
            }
            if let ControlFlow::Break(reason) = flow {
                return Ok(End::Watch(reason));
            }
            self.wait_next_tick(robot, &tick, stop);
        }
    }

    /// The closing report.
    pub fn summary<L>(&self, end: End<L>) -> Summary<L> {
        let stats = self.nav.stats();
        Summary {
            episode_id: self.created.episode_id.clone(),
            end,
            ticks: self.ticks,
            actions: stats.actions,
            rollbacks: stats.rollbacks,
            held: self.held.clone(),
        }
    }

    /// Closes the episode on the server. The navigator goes first: its link may still have a step
    /// in flight, and the server refuses to finish a busy episode, so the request is made again
    /// while it answers `episode_busy`, for at most `patience` of wall time.
    pub fn finish(
        self,
        req: &FinishRequest,
        patience: Duration,
    ) -> Result<FinishResponse, ClientError> {
        let Self {
            nav,
            client,
            created,
            ..
        } = self;
        drop(nav);
        finish_when_free(&client, &created.episode_id, req, patience)
    }
}

/// `POST …/finish`, asked again every few milliseconds while the server answers `episode_busy`, and
/// after a back-off while the link fails or a gateway finds no replica (the errors
/// [`ClientError::is_retryable`] names: behind HAProxy a replica can die with the finish in
/// flight), until `patience` (wall time) has passed; then the last answer. A finish that went out
/// and got no answer may have been applied: its retry then answers `episode_finished`, which is
/// returned as it is, for the caller to read as "finished earlier".
pub fn finish_when_free(
    client: &PlannerClient,
    episode: &str,
    req: &FinishRequest,
    patience: Duration,
) -> Result<FinishResponse, ClientError> {
    let started = Instant::now();
    let mut backoff = FINISH_BACKOFF;
    loop {
        match client.finish(episode, req) {
            Err(ClientError::Api {
                code: ErrorCode::EpisodeBusy,
                ..
            }) if started.elapsed() < patience => std::thread::sleep(FINISH_RETRY),
            Err(e) if e.is_retryable() && started.elapsed() + backoff < patience => {
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(FINISH_BACKOFF_MAX);
            }
            answer => return answer,
        }
    }
}

/// Commands zero [`FINAL_ZEROS`] times, [`FINAL_ZERO_GAP`] apart.
pub fn final_zeros<S: Station>(station: &mut S, clock: &dyn Clock) {
    // The gaps are kept even after a signal: they are what lets the zeros go out.
    let never = AtomicBool::new(false);
    for _ in 0..FINAL_ZEROS {
        station.command_zero();
        station.wait_until(clock.now() + FINAL_ZERO_GAP, true, &never);
    }
}

/// What a [`drive`] runs: the episode request, the limits of the start and the loop, and where to
/// record it.
#[derive(Debug, Clone)]
pub struct DrivePlan {
    pub request: CreateEpisodeRequest,
    pub start: StartOptions,
    pub run: RunOptions,
    /// Record the episode into this MCAP file (`crate::recording`).
    pub record: Option<PathBuf>,
}

/// One episode on `station`, start to end: [`wait_for_start`], [`Runner::open`], [`Runner::run`]
/// until `stop`, the `stop` flag or the time limit, zero, the summary, the recording closed, the
/// episode finished on the server (best effort: a server that is gone or busy past
/// [`FINISH_PATIENCE`] leaves it to its TTL), and [`final_zeros`] on every way out, errors
/// included. This is `navheads-robot drive --ros2` on any station.
pub fn drive<S: Station>(
    station: &mut S,
    client: &PlannerClient,
    plan: &DrivePlan,
    actor: &NetworkWeights,
    cfg: &NavigatorConfig,
    clock: Arc<dyn Clock>,
    stop: &AtomicBool,
) -> Result<Summary, DriveError<S::Error>> {
    drive_with(
        station,
        client,
        plan,
        actor,
        cfg,
        clock,
        stop,
        |_, _, _| ControlFlow::<Infallible>::Continue(()),
        |end, _| finish_request(end),
    )
}

/// [`drive`] with the caller's `watch` over every tick (as [`Runner::run`] takes it), which may
/// end the episode with a reason of its own, and the finish request made from how it ended and
/// the station (`navheads-robot node --ros2` tells the server a goal was cancelled or preempted).
#[allow(clippy::too_many_arguments)]
pub fn drive_with<S: Station, L>(
    station: &mut S,
    client: &PlannerClient,
    plan: &DrivePlan,
    actor: &NetworkWeights,
    cfg: &NavigatorConfig,
    clock: Arc<dyn Clock>,
    stop: &AtomicBool,
    watch: impl FnMut(&Tick, &Navigator, &S) -> ControlFlow<L>,
    finish: impl FnOnce(&End<L>, &S) -> FinishRequest,
) -> Result<Summary<L>, DriveError<S::Error>> {
    let result = drive_episode(
        station,
        client,
        plan,
        actor,
        cfg,
        clock.clone(),
        stop,
        watch,
        finish,
    );
    final_zeros(station, clock.as_ref());
    result
}

/// The finish request of an episode that ended so: success on the model's `stop`, the end in
/// `extra.ended`.
pub fn finish_request<L: std::fmt::Display>(end: &End<L>) -> FinishRequest {
    FinishRequest {
        success: matches!(end, End::Stopped),
        spl: 0.0,
        extra: [("ended".to_string(), serde_json::json!(end))]
            .into_iter()
            .collect(),
    }
}

#[allow(clippy::too_many_arguments)]
fn drive_episode<S: Station, L>(
    station: &mut S,
    client: &PlannerClient,
    plan: &DrivePlan,
    actor: &NetworkWeights,
    cfg: &NavigatorConfig,
    clock: Arc<dyn Clock>,
    stop: &AtomicBool,
    mut watch: impl FnMut(&Tick, &Navigator, &S) -> ControlFlow<L>,
    finish: impl FnOnce(&End<L>, &S) -> FinishRequest,
) -> Result<Summary<L>, DriveError<S::Error>> {
    let period = control_period(cfg).map_err(OpenError::Build)?;
    wait_for_start(client, station, clock.as_ref(), period, &plan.start, stop)?;
    let mut runner = Runner::open(
        client.clone(),
        &plan.request,
        actor,
        cfg,
        clock,
        plan.run.clone(),
    )?;
    let mut robot = match &plan.record {
        Some(path) => RecordingRobot::create(&mut *station, path, None)?,
        None => RecordingRobot::unrecorded(&mut *station),
    };
    let end = runner
        .run(&mut robot, stop, |tick, nav, station: &&mut S| {
            watch(tick, nav, station)
        })
        .map_err(|source| DriveError::Navigator {
            episode: runner.episode().episode_id.clone(),
            source: Box::new(source),
        })?;
    robot.inner_mut().command_zero();
    let req = finish(&end, &**robot.inner());
    let summary = runner.summary(end);
    robot.finish()?;
    // Best effort: the summary stands whether or not the server took it.
    let _ = runner.finish(&req, FINISH_PATIENCE);
    Ok(summary)
}

/// `cfg` validated, and its control period.
fn control_period(cfg: &NavigatorConfig) -> Result<Duration, BuildError> {
    cfg.validate()?;
    Duration::try_from_secs_f64(cfg.pilot.dt_s).map_err(|_| {
        BuildError::Config(ConfigError::new(
            "PilotConfig",
            "dt_s",
            cfg.pilot.dt_s,
            "must be a number of seconds a Duration holds",
        ))
    })
}

fn nanos(d: Duration) -> Nanos {
    Nanos::try_from(d.as_nanos()).unwrap_or(Nanos::MAX)
}
