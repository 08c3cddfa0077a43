//! `demo`: one simulated episode through the whole system. The simulator's camera frames go to the
//! VLA server over HTTP, the policy drives the answers through the pilot, the detector watches, and
//! when it fires the robot drives back to the checkpoint and the server restores its history.
//! The episode is the robot runtime's runner (`navheads_controller::runner`) on the simulator's
//! station; the demo adds its limits, prints one line per VLA step and writes the map with the
//! trajectory and the R_t plot.

use std::f64::consts::PI;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use navheads_api::limits::MAX_WINDOW_OR_PATIENCE;
use navheads_api::{
    Action, ActionKind, AnomalyState, CreateEpisodeResponse, DetectorConfig, Direction,
    FinishRequest, FinishResponse, HeadId, ModelResponse, TraceEvent,
};
use navheads_controller::client::episode_request;
use navheads_controller::clock::ManualClock;
use navheads_controller::geometry::{Pose2, pose2, wrap_angle, yaw};
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::recording::RecordingRobot;
use navheads_controller::runner::{self, RunOptions, StartOptions, wait_for_start};
use navheads_controller::{
    ClientConfig, End, IdlePace, Navigator, NavigatorConfig, NetworkWeights, PURSUIT_GAIN,
    PilotConfig, PlannerClient, PolicyConfig, RollbackConfig, RollbackPath, RollbackPhase, Runner,
    Simulated, Twist,
};
use navheads_heads::Detector;
use navheads_server::{ModelChoice, RunningServer, ServeConfig};
use navheads_sim::{Camera, CameraConfig, Lidar, LidarConfig, SimRobot, Terrain, TerrainConfig};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use serde_json::json;

/// Longest wait for the server's first forward pass.
const READY_TIMEOUT: Duration = Duration::from_secs(120);
/// A server that has not answered at all after this long is not coming.
const UNREACHABLE_AFTER: Duration = Duration::from_secs(5);

/// Half-width of the corridor the start heading must keep clear (m): the footprint's half
/// diagonal, 0.70, plus margin.
const START_CORRIDOR_M: f64 = 0.8;

/// Run one simulated episode against the VLA server (an in-process one on the embedded tiny model
/// unless --server is given): one line per VLA step, then `map.png` (trajectory, checkpoint,
/// rollback path), `r_t.png` (R_t over the steps), `trace.json` (the server's trace) in --out.
#[derive(clap::Args)]
pub struct Args {
    /// A running `navheads serve` (e.g. http://127.0.0.1:8080); default: start one in-process on
    /// a free loopback port.
    #[arg(long)]
    server: Option<String>,
    /// Bearer key for --server.
    #[arg(long, env = "NAVHEADS_API_KEY", requires = "server")]
    api_key: Option<String>,
    /// Model of the in-process server: a checkpoint directory or hub id; default: the embedded
    /// tiny model (random weights: its actions mean nothing).
    #[arg(long, conflicts_with = "server")]
    model: Option<String>,
    /// The navigation instruction.
    #[arg(
        long,
        default_value = "Walk forward along the open way and stop at the end."
    )]
    instruction: String,
    /// Make the detector fire at this VLA step (≥ 1): the episode runs τ = 0 on the server's heads,
    /// so every scored step is suspicious, with W = STEP/2 and P = STEP − W + 1; the checkpoint is
    /// step W − 1. Such a detector fires again after every rollback, hence --max-rollbacks.
    #[arg(long, value_name = "STEP")]
    force_anomaly_at: Option<usize>,
    /// End the episode after this many VLA steps (answers, rolled-back ones included).
    #[arg(long, default_value_t = 12)]
    max_steps: usize,
    /// End the episode when the detector fires after this many completed rollbacks.
    #[arg(long, default_value_t = 1)]
    max_rollbacks: u64,
    /// End the episode after this much simulated time (s).
    #[arg(long, default_value_t = 300.0)]
    max_sim_s: f64,
    /// End the episode when a rollback has not reached the checkpoint pose after this much
    /// simulated time (s).
    #[arg(long, default_value_t = 60.0)]
    rollback_timeout_s: f64,
    /// The actor: a safetensors file (paper tensor names), `pursuit` (a hand-set law that drives
    /// straight at the goal and avoids nothing) or `seeded` (untrained); default: the shipped
    /// actor, embedded in the binary.
    #[arg(long)]
    policy: Option<String>,
    /// How a rollback drives back to the checkpoint: `retrace` (back along the recorded path) or
    /// `direct` (the policy straight at it, the paper's way); default: the runtime's
    /// (`RollbackConfig::default()`).
    #[arg(long, value_parser = parse_rollback_path)]
    rollback_path: Option<RollbackPath>,
    /// Seed of the evaluation-tile terrain; the robot starts at its centre, facing the clearest way.
    #[arg(long, default_value_t = 10)]
    terrain_seed: u64,
    /// Output folder (created); the in-process server logs the episode into its `logs/`.
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Record the episode into this MCAP file (poses, camera frames, costmap, actions, R_t/E_t,
    /// anomalies, rollbacks; time stamps on the simulated clock from the demo's start), for
    /// Foxglove, ROS 2 bag tools or the `mcap` Python package.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
}

/// Why the demo ended the episode, besides the runner's own reasons (the model's `stop`, and
/// `--max-sim-s` as the runner's time limit).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Limit {
    MaxSteps,
    MaxRollbacks,
    RollbackStuck,
}

fn describe(end: End<Limit>) -> &'static str {
    match end {
        End::Stopped => "the model said stop",
        End::Duration => "--max-sim-s reached",
        End::Signal => "interrupted",
        End::Watch(Limit::MaxSteps) => "--max-steps reached",
        End::Watch(Limit::MaxRollbacks) => {
            "the detector fired again after --max-rollbacks rollbacks"
        }
        End::Watch(Limit::RollbackStuck) => {
            "a rollback did not reach the checkpoint within --rollback-timeout-s"
        }
    }
}

/// A rollback the navigator started: when, and the checkpoint it drives back to.
struct Attempt {
    from_tick: usize,
    started_s: f64,
    checkpoint: Pose2,
}

/// One control tick as drawn on the map.
struct Tick {
    pose: Pose2,
    phase: RollbackPhase,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    check(args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating --out {}", args.out.display()))?;
    let started = Instant::now();
    let (server, url, client) = connect(args)?;
    let (terrain, start, sim) = simulator(args.terrain_seed)?;
    // Simulated time: the runner's clock, moved one control period per tick by the station.
    let clock = ManualClock::new();
    let never = AtomicBool::new(false);
    let mut station = Simulated::new(sim, clock.clone(), IdlePace::RealTime);
    let period = Duration::from_secs_f64(PilotConfig::default().dt_s);
    wait_for_start(&client, &mut station, &clock, period, &START, &never)?;
    let (mut runner, model, policy_line) = open_episode(args, &client, &url, &clock)?;
    let id = runner.episode().episode_id.clone();
    let spec = runner.episode().detector.clone();
    print_episode(&url, &model, runner.episode(), args.force_anomaly_at);
    if let Some(line) = policy_line {
        println!("{line}");
    }
    let mut robot = match &args.record {
        Some(path) => RecordingRobot::create(station, path, Some(spec.threshold))
            .with_context(|| format!("--record {}", path.display()))?,
        None => RecordingRobot::unrecorded(station),
    };

    println!(
        "\n{:>4} {:>7}  {:<26}  {:<18} {:>8} {:>7}  {:<8} {:>5}",
        "step", "t_sim", "pose (x m, y m, yaw)", "action", "R_t", "E_t", "state", "k/P"
    );
    let mut follow = Follow::new(args, &client, &id, start, spec.patience);
    let end = runner
        .run(&mut robot, &never, |tick, nav, sim| {
            follow.after(tick, nav, sim)
        })
        .map_err(|e| anyhow::anyhow!("episode {id}: {e}"))?;
    let end = settle(end)?;
    let collided = robot.inner().robot().collided();
    let path_m = path_length(&follow.ticks);
    let finished = runner
        .finish(&finish_request(end, path_m, collided), READY_TIMEOUT)
        .with_context(|| format!("finishing episode {id}"))?;
    let view = client.episode(&id)?;
    follow
        .reporter
        .catch_up(&view.trace, follow.clock_s, &follow.ticks);
    if let Some(server) = server {
        server
            .shutdown()
            .context("stopping the in-process server")?;
    }

    let ran = Ran {
        end,
        finished: &finished,
        path_m,
        sim_s: follow.clock_s,
        wall_s: started.elapsed().as_secs_f64(),
        collided,
    };
    report(args, &ran, &follow);
    write_figures(args, &terrain, &follow, &view.trace, spec.threshold)?;
    if let Some(log) = &finished.log_path {
        println!("episode log: {log}");
    }
    let recorded = robot.finish().context("recording the episode (--record)")?;
    if let Some(path) = &args.record {
        let counts: Vec<String> = recorded
            .iter()
            .map(|(topic, n)| format!("{} {n}", topic.name()))
            .collect();
        println!("recorded {}: {}", path.display(), counts.join(", "));
    }
    Ok(())
}

/// Opens the episode on the server with the demo's detector (forced by `--force-anomaly-at`, the
/// server's otherwise) and navigator (`--policy`, `--rollback-path`), timed on the simulated
/// clock and ended at `--max-sim-s`; also the server's model and the line naming the policy.
fn open_episode(
    args: &Args,
    client: &PlannerClient,
    url: &str,
    clock: &ManualClock,
) -> anyhow::Result<(Runner, ModelResponse, Option<String>)> {
    let model = client
        .model()
        .with_context(|| format!("asking {url} for its model"))?;
    let detector = args
        .force_anomaly_at
        .map(|step| forced_detector(&model.detector.heads, step))
        .transpose()?;
    let (actor, policy, policy_line) = choose_actor(args.policy.as_deref())?;
    let cfg = NavigatorConfig {
        policy,
        rollback: rollback_config(args),
        ..NavigatorConfig::default()
    };
    let run_opts = RunOptions {
        max_duration: Some(Duration::from_secs_f64(args.max_sim_s)),
        ..RunOptions::default()
    };
    let request = episode_request(args.instruction.clone(), detector);
    let runner = Runner::open(
        client.clone(),
        &request,
        &actor,
        &cfg,
        Arc::new(clock.clone()),
        run_opts,
    )
    .with_context(|| format!("creating the episode on {url}"))?;
    Ok((runner, model, policy_line))
}

/// How the demo waits for the server: its first forward pass may take a while, but a server that
/// has not answered at all after a few seconds is not coming.
const START: StartOptions = StartOptions {
    timeout: READY_TIMEOUT,
    timeout_setting: None,
    unreachable_after: Some(UNREACHABLE_AFTER),
};

/// The server (`--server`, or one started in-process), its URL and a client for it.
fn connect(args: &Args) -> anyhow::Result<(Option<RunningServer>, String, PlannerClient)> {
    let (server, url) = match &args.server {
        Some(url) => (None, url.clone()),
        None => {
            let server = start_server(args)?;
            let url = server.url();
            (Some(server), url)
        }
    };
    let client = PlannerClient::new(&ClientConfig {
        base_url: url.clone(),
        api_key: args.api_key.clone(),
        ..ClientConfig::default()
    })?;
    Ok((server, url, client))
}

/// The runner's end with the watch's failure, if it failed, taken out.
fn settle(end: End<anyhow::Result<Limit>>) -> anyhow::Result<End<Limit>> {
    Ok(match end {
        End::Watch(limit) => End::Watch(limit?),
        End::Stopped => End::Stopped,
        End::Signal => End::Signal,
        End::Duration => End::Duration,
    })
}

fn check(args: &Args) -> anyhow::Result<()> {
    if args.max_steps == 0 {
        bail!("--max-steps must be at least 1");
    }
    for (flag, v) in [
        ("--max-sim-s", args.max_sim_s),
        ("--rollback-timeout-s", args.rollback_timeout_s),
    ] {
        if !(v.is_finite() && v > 0.0 && Duration::try_from_secs_f64(v).is_ok()) {
            bail!("{flag} must be a positive number of seconds, got {v}");
        }
    }
    if args.force_anomaly_at == Some(0) {
        bail!(
            "--force-anomaly-at must be at least 1: R_t needs W ≥ 1 earlier steps to compare with"
        );
    }
    Ok(())
}

/// The evaluation-tile terrain of `seed` and the simulated robot at its centre, facing the
/// clearest way.
fn simulator(seed: u64) -> anyhow::Result<(Arc<Terrain>, Pose2, SimRobot)> {
    let terrain = Arc::new(Terrain::generate(TerrainConfig {
        seed,
        ..TerrainConfig::evaluation()
    })?);
    let centre = terrain.origins()[0];
    let start = pose2(
        centre.x,
        centre.y,
        terrain.clearest_heading(centre, START_CORRIDOR_M, 10.0, 72),
    );
    let sim = SimRobot::new(
        Arc::clone(&terrain),
        Lidar::new(LidarConfig::default())?,
        Camera::new(CameraConfig::default())?,
        start,
    );
    Ok((terrain, start, sim))
}

fn print_episode(
    url: &str,
    model: &ModelResponse,
    created: &CreateEpisodeResponse,
    forced: Option<usize>,
) {
    let spec = &created.detector;
    println!(
        "server {url}: model {} ({}), episode {}\ndetector: heads {:?}, W = {}, P = {}, τ = {}{}",
        model.name,
        if model.embedded_tiny {
            "embedded tiny, random weights"
        } else {
            model.source.as_str()
        },
        created.episode_id,
        spec.heads,
        spec.window,
        spec.patience,
        spec.threshold,
        match forced {
            Some(s) => format!(" (forced: fires at step {s})"),
            None => String::new(),
        }
    );
}

/// The forced detector: τ = 0 on the server's heads, so every scored step is suspicious. W is half
/// of `step`, so steps 0..W-1 fill the buffer and the checkpoint stays at step W-1 (the rollback
/// has somewhere to go); P is the run of suspicious steps that the heads' [`Detector`] counts by
/// `step`, so the alarm fires there.
fn forced_detector(heads: &[HeadId], step: usize) -> anyhow::Result<DetectorConfig> {
    let mut cfg = DetectorConfig {
        heads: heads.to_vec(),
        window: (step / 2).max(1),
        patience: MAX_WINDOW_OR_PATIENCE,
        threshold: 0.0,
        direction: Direction::Above,
    };
    let mut probe =
        Detector::<()>::new(cfg.clone()).with_context(|| format!("--force-anomaly-at {step}"))?;
    let mut run = 0;
    for k in 0..=step {
        // Any positive E_t is above τ = 0 once it is scored.
        run = probe
            .update_signal(k, Default::default(), 1.0, ())?
            .consecutive;
    }
    cfg.patience = run;
    Ok(cfg)
}

fn start_server(args: &Args) -> anyhow::Result<RunningServer> {
    let config = ServeConfig {
        bind: "127.0.0.1:0".parse()?,
        model: args
            .model
            .clone()
            .map_or(ModelChoice::EmbeddedTiny, ModelChoice::Load),
        log_dir: Some(args.out.join("logs")),
        ..ServeConfig::default()
    };
    RunningServer::start(config).context("starting the in-process server")
}

/// What the demo keeps of the episode as it runs: every tick's pose and phase, the rollbacks, and
/// the server's trace printed as it grows; and its own limits.
struct Follow<'a> {
    args: &'a Args,
    client: &'a PlannerClient,
    id: &'a str,
    ticks: Vec<Tick>,
    attempts: Vec<Attempt>,
    reporter: Reporter,
    /// Actions, rollbacks and phase when the trace was last read.
    seen: (u64, u64, RollbackPhase),
    /// Simulated time at the end of the last tick (s).
    clock_s: f64,
}

impl<'a> Follow<'a> {
    fn new(
        args: &'a Args,
        client: &'a PlannerClient,
        id: &'a str,
        start: Pose2,
        patience: usize,
    ) -> Self {
        Self {
            args,
            client,
            id,
            ticks: vec![Tick {
                pose: start,
                phase: RollbackPhase::Navigating,
            }],
            attempts: Vec::new(),
            reporter: Reporter {
                patience,
                ..Reporter::default()
            },
            seen: (0, 0, RollbackPhase::Navigating),
            clock_s: 0.0,
        }
    }

    /// After each tick: records it, reads and prints the trace when the navigator's state
    /// changed, and ends the episode at one of the demo's limits.
    fn after(
        &mut self,
        tick: &runner::Tick,
        nav: &Navigator,
        sim: &Simulated<SimRobot>,
    ) -> ControlFlow<anyhow::Result<Limit>> {
        match self.record(tick, nav, sim) {
            Ok(None) => ControlFlow::Continue(()),
            Ok(Some(limit)) => ControlFlow::Break(Ok(limit)),
            Err(e) => ControlFlow::Break(Err(e)),
        }
    }

    fn record(
        &mut self,
        tick: &runner::Tick,
        nav: &Navigator,
        sim: &Simulated<SimRobot>,
    ) -> anyhow::Result<Option<Limit>> {
        self.clock_s = tick.elapsed.as_secs_f64();
        let phase = nav.rollback_phase();
        self.ticks.push(Tick {
            pose: sim.robot().pose(),
            phase,
        });
        let stats = nav.stats();
        let now = (stats.actions, stats.rollbacks, phase);
        if now != self.seen {
            let view = self
                .client
                .episode(self.id)
                .with_context(|| format!("reading episode {}", self.id))?;
            if stats.rollbacks > self.seen.1 {
                let cp = view
                    .checkpoint
                    .as_ref()
                    .context("the detector fired but the server reports no checkpoint")?;
                let checkpoint = pose2(cp.pose.x, cp.pose.y, cp.pose.yaw);
                self.attempts.push(Attempt {
                    from_tick: self.ticks.len() - 1,
                    started_s: self.clock_s,
                    checkpoint,
                });
                self.reporter.rollback_from = self.ticks.len() - 1;
                self.reporter.recorded_m = recorded_since(&self.ticks, &checkpoint);
            }
            self.seen = now;
            self.reporter
                .catch_up(&view.trace, self.clock_s, &self.ticks);
        }
        Ok(if stats.rollbacks > self.args.max_rollbacks {
            Some(Limit::MaxRollbacks)
        } else if self.reporter.steps >= self.args.max_steps && tick.cmd == Twist::ZERO {
            Some(Limit::MaxSteps)
        } else if phase != RollbackPhase::Navigating
            && self
                .attempts
                .last()
                .is_some_and(|a| self.clock_s - a.started_s > self.args.rollback_timeout_s)
        {
            Some(Limit::RollbackStuck)
        } else {
            None
        })
    }
}

/// The length of the path through the ticks (m).
fn path_length(ticks: &[Tick]) -> f64 {
    ticks
        .windows(2)
        .map(|w| (w[1].pose.translation.vector - w[0].pose.translation.vector).norm())
        .sum()
}

/// The demo never reaches a goal; its figures go into the log's summary.
fn finish_request(end: End<Limit>, path_m: f64, collided: bool) -> FinishRequest {
    FinishRequest {
        success: false,
        spl: 0.0,
        extra: [
            ("demo".to_string(), json!(true)),
            ("stopped".to_string(), json!(end == End::Stopped)),
            ("path_length_m".to_string(), json!(path_m)),
            ("collided".to_string(), json!(collided)),
        ]
        .into_iter()
        .collect(),
    }
}

/// How the episode went, for the closing lines.
struct Ran<'a> {
    end: End<Limit>,
    finished: &'a FinishResponse,
    path_m: f64,
    sim_s: f64,
    wall_s: f64,
    collided: bool,
}

/// The closing lines: how the episode ended, and what to try when a rollback got stuck or the
/// detector never fired.
fn report(args: &Args, ran: &Ran, follow: &Follow) {
    println!(
        "\nended: {} after {} VLA steps, {} rollback(s), {:.2} m driven in {:.1} s simulated ({:.1} s wall){}",
        describe(ran.end),
        ran.finished.steps,
        ran.finished.rollbacks,
        ran.path_m,
        ran.sim_s,
        ran.wall_s,
        if ran.collided {
            ", TOUCHED AN OBSTACLE"
        } else {
            ""
        }
    );
    if let (End::Watch(Limit::RollbackStuck), Some(a)) = (ran.end, follow.attempts.last()) {
        let cp = a.checkpoint.translation.vector;
        let closest = follow.ticks[a.from_tick..]
            .iter()
            .map(|t| (t.pose.translation.vector - cp).norm())
            .fold(f64::INFINITY, f64::min);
        println!(
            "the policy came within {closest:.2} m of the checkpoint, the rollback needs {:.2} m \
             (RollbackConfig.position_tolerance_m); `--policy pursuit` drives straight to it",
            rollback_config(args).position_tolerance_m
        );
    }
    if ran.finished.rollbacks == 0 && args.force_anomaly_at.is_none() {
        println!(
            "the detector did not fire; with the tiny model, --force-anomaly-at STEP makes it"
        );
    }
}

/// `trace.json`, `map.png` and `r_t.png` in --out.
fn write_figures(
    args: &Args,
    terrain: &Terrain,
    follow: &Follow,
    trace: &[TraceEvent],
    tau: f64,
) -> anyhow::Result<()> {
    let trace_path = args.out.join("trace.json");
    std::fs::write(&trace_path, serde_json::to_string_pretty(trace)?)
        .with_context(|| format!("writing {}", trace_path.display()))?;
    let text = font();
    if !text {
        eprintln!("note: no TrueType font found (set NAVHEADS_FONT); the PNGs have no text");
    }
    let map_path = args.out.join("map.png");
    draw_map(
        &map_path,
        terrain,
        &follow.ticks,
        &follow.attempts,
        trace,
        text,
    )
    .with_context(|| format!("drawing {}", map_path.display()))?;
    let r_t_path = args.out.join("r_t.png");
    draw_r_t(&r_t_path, trace, tau, text)
        .with_context(|| format!("drawing {}", r_t_path.display()))?;
    println!(
        "wrote {}, {}, {}",
        map_path.display(),
        r_t_path.display(),
        trace_path.display()
    );
    Ok(())
}

/// The actor for `--policy`, its observation/action config and the line that names it: a trained
/// actor (the shipped one by default, embedded in the binary) gets the robot's deployment config
/// (near subgoals rescaled so they do not read as "arrived", ω dead-zone), the pursuit law the
/// simulation one (its gain is set on the plain encoding).
fn choose_actor(
    choice: Option<&str>,
) -> anyhow::Result<(NetworkWeights, PolicyConfig, Option<String>)> {
    match choice {
        Some("pursuit") => Ok((
            NetworkWeights::pursuit(PURSUIT_GAIN),
            PolicyConfig::simulation(),
            Some("policy: pursuit (hand-set: straight at each subgoal, avoids nothing)".into()),
        )),
        Some("seeded") => {
            let bar = "!".repeat(96);
            eprintln!(
                "\n{bar}\nPOLICY: SEEDED, UNTRAINED weights: expect the robot to barely move \
                 (forward motions time out).\n{bar}\n"
            );
            Ok((
                NetworkWeights::seeded(ACTION_DIM, 0),
                PolicyConfig::default(),
                None,
            ))
        }
        Some(file) => {
            let actor = NetworkWeights::load(Path::new(file), "", ACTION_DIM)
                .with_context(|| format!("loading the actor {file}"))?;
            Ok((
                actor,
                PolicyConfig::default(),
                Some(format!("policy: {file}")),
            ))
        }
        None => Ok((
            NetworkWeights::shipped_actor(),
            PolicyConfig::default(),
            Some("policy: the shipped actor".into()),
        )),
    }
}

/// Prints the trace events not printed yet.
#[derive(Default)]
struct Reporter {
    printed: usize,
    /// Step events seen.
    steps: usize,
    /// P, for the consecutive-suspicious column.
    patience: usize,
    /// The tick the current rollback began at.
    rollback_from: usize,
    /// The path driven from the checkpoint to the alarm (m), what the rollback undoes.
    recorded_m: f64,
}

impl Reporter {
    fn catch_up(&mut self, trace: &[TraceEvent], clock_s: f64, ticks: &[Tick]) {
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
fn recorded_since(ticks: &[Tick], checkpoint: &Pose2) -> f64 {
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

fn parse_rollback_path(text: &str) -> Result<RollbackPath, String> {
    serde_json::from_value(json!(text)).map_err(|_| format!("`{text}`: direct or retrace"))
}

fn rollback_config(args: &Args) -> RollbackConfig {
    let default = RollbackConfig::default();
    RollbackConfig {
        path: args.rollback_path.unwrap_or(default.path),
        ..default
    }
}

/// Registers the figures' TrueType font once; false when none is found, and the figures are drawn
/// without text.
fn font() -> bool {
    navheads_study::font::register_font().is_ok()
}

type Draw = anyhow::Result<()>;

fn save(path: &Path, buf: &[u8], (w, h): (u32, u32)) -> Draw {
    image::save_buffer(path, buf, w, h, image::ExtendedColorType::Rgb8)?;
    Ok(())
}

const PATH_BLUE: RGBColor = RGBColor(40, 90, 200);
const ROLLBACK_RED: RGBColor = RGBColor(215, 40, 40);
const CHECKPOINT_ORANGE: RGBColor = RGBColor(240, 150, 20);
const START_GREEN: RGBColor = RGBColor(30, 160, 60);

/// A chart in metres on both axes.
type MapChart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The map: obstacles near the path, the driven path (blue), the rollback path (red), the VLA
/// step poses, the start and each rollback's checkpoint, at equal scale on both axes.
fn draw_map(
    path: &Path,
    terrain: &Terrain,
    ticks: &[Tick],
    attempts: &[Attempt],
    trace: &[TraceEvent],
    text: bool,
) -> Draw {
    let size = (900u32, 900u32);
    let mut buf = vec![0u8; (size.0 * size.1 * 3) as usize];
    let (margin, labels) = (20u32, 40u32);
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE)?;
        let area = if text {
            root.titled(
                "demo episode: driven path, checkpoint and rollback path (m)",
                (navheads_study::font::FONT_FAMILY, 20),
            )?
        } else {
            root.clone()
        };
        let (x, y) = map_ranges(ticks, area.dim_in_pixel(), 2 * margin + labels);
        let mut chart = ChartBuilder::on(&area)
            .margin(margin)
            .x_label_area_size(labels)
            .y_label_area_size(labels)
            .build_cartesian_2d(x, y)?;
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if text {
            mesh.label_style((navheads_study::font::FONT_FAMILY, 13));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;
        draw_obstacles(&mut chart, terrain)?;
        draw_paths(&mut chart, ticks, text)?;
        draw_markers(&mut chart, ticks, attempts, trace, text)?;
        if text {
            chart
                .configure_series_labels()
                .label_font((navheads_study::font::FONT_FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperLeft)
                .draw()?;
        }
        root.present()?;
    }
    save(path, &buf, size)
}

/// The x and y ranges (m) around the driven path, 2.5 m beyond it and at least 6 m across, at
/// equal scale on both axes: they follow the aspect of the plot area, `(w, h)` pixels less the
/// `reserved` ones of the margins and labels.
fn map_ranges(
    ticks: &[Tick],
    (w, h): (u32, u32),
    reserved: u32,
) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let first = ticks
        .first()
        .map_or(nalgebra::Vector2::zeros(), |t| t.pose.translation.vector);
    let (lo, hi) = ticks.iter().fold((first, first), |(lo, hi), t| {
        (
            lo.inf(&t.pose.translation.vector),
            hi.sup(&t.pose.translation.vector),
        )
    });
    let centre = (lo + hi) / 2.0;
    let half = ((hi - lo).max() / 2.0 + 2.5).max(3.0);
    let (pw, ph) = (
        f64::from(w.saturating_sub(reserved).max(1)),
        f64::from(h.saturating_sub(reserved).max(1)),
    );
    let (hx, hy) = if pw >= ph {
        (half * pw / ph, half)
    } else {
        (half, half * ph / pw)
    };
    (centre.x - hx..centre.x + hx, centre.y - hy..centre.y + hy)
}

/// The obstacles within a metre of the chart.
fn draw_obstacles(chart: &mut MapChart, terrain: &Terrain) -> Draw {
    let (x, y) = (chart.x_range(), chart.y_range());
    for o in terrain.obstacles() {
        let c = o.shape.center();
        if c.x + 1.0 < x.start || c.x - 1.0 > x.end || c.y + 1.0 < y.start || c.y - 1.0 > y.end {
            continue;
        }
        let pts: Vec<(f64, f64)> = o.shape.vertices().iter().map(|v| (v.x, v.y)).collect();
        chart.draw_series(std::iter::once(Polygon::new(
            pts,
            RGBColor(150, 150, 150).filled(),
        )))?;
    }
    Ok(())
}

/// The driven path and the rollback path: runs of consecutive ticks of one kind form polylines;
/// the rollback runs are drawn thinner and on top, since a rollback often drives back along the
/// path it came by.
fn draw_paths(chart: &mut MapChart, ticks: &[Tick], text: bool) -> Draw {
    let rolling = |p: RollbackPhase| p != RollbackPhase::Navigating;
    let mut runs: Vec<(bool, Vec<(f64, f64)>)> = Vec::new();
    for pair in ticks.windows(2) {
        let kind = rolling(pair[1].phase);
        let p = |t: &Tick| (t.pose.translation.x, t.pose.translation.y);
        match runs.last_mut() {
            Some((k, pts)) if *k == kind => pts.push(p(&pair[1])),
            _ => runs.push((kind, vec![p(&pair[0]), p(&pair[1])])),
        }
    }
    for (kind, colour, width, label) in [
        (false, PATH_BLUE, 6, "driven path"),
        (true, ROLLBACK_RED, 2, "rollback path"),
    ] {
        let mut labelled = false;
        for (_, pts) in runs.iter().filter(|(k, _)| *k == kind) {
            let series = chart.draw_series(LineSeries::new(
                pts.iter().copied(),
                colour.stroke_width(width),
            ))?;
            if text && !std::mem::replace(&mut labelled, true) {
                series.label(label).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(width))
                });
            }
        }
    }
    Ok(())
}

/// The VLA step poses, each rollback's checkpoint and the start.
fn draw_markers(
    chart: &mut MapChart,
    ticks: &[Tick],
    attempts: &[Attempt],
    trace: &[TraceEvent],
    text: bool,
) -> Draw {
    let steps: Vec<(f64, f64)> = trace
        .iter()
        .filter_map(|e| match e {
            TraceEvent::Step { pose, .. } => Some((pose.x, pose.y)),
            _ => None,
        })
        .collect();
    let s = chart.draw_series(steps.iter().map(|&p| Circle::new(p, 3, BLACK.filled())))?;
    if text {
        s.label("VLA step")
            .legend(|(x, y)| Circle::new((x + 9, y), 3, BLACK.filled()));
    }
    let checkpoints: Vec<(f64, f64)> = attempts
        .iter()
        .map(|a| (a.checkpoint.translation.x, a.checkpoint.translation.y))
        .collect();
    let s = chart.draw_series(
        checkpoints
            .iter()
            .map(|&p| TriangleMarker::new(p, 11, CHECKPOINT_ORANGE.filled())),
    )?;
    if text && !checkpoints.is_empty() {
        s.label("checkpoint")
            .legend(|(x, y)| TriangleMarker::new((x + 9, y), 8, CHECKPOINT_ORANGE.filled()));
    }
    if let Some(start) = ticks.first().map(|t| t.pose) {
        let s = chart.draw_series(std::iter::once(Circle::new(
            (start.translation.x, start.translation.y),
            7,
            START_GREEN.filled(),
        )))?;
        if text {
            s.label("start")
                .legend(|(x, y)| Circle::new((x + 9, y), 5, START_GREEN.filled()));
        }
    }
    Ok(())
}

/// R_t over the VLA calls in order (a rolled-back step is asked again, so server step indices
/// repeat): τ as a line, fired steps in red, a dashed line where each rollback happened.
fn draw_r_t(path: &Path, trace: &[TraceEvent], tau: f64, text: bool) -> Draw {
    let size = (900u32, 420u32);
    let mut buf = vec![0u8; (size.0 * size.1 * 3) as usize];
    let mut points = Vec::new();
    let mut fired = Vec::new();
    let mut rollbacks = Vec::new();
    let mut calls = 0usize;
    for e in trace {
        match e {
            TraceEvent::Step { anomaly, .. } => {
                if let Some(r) = anomaly.r_t {
                    points.push((calls as f64, r));
                    if anomaly.fired {
                        fired.push((calls as f64, r));
                    }
                }
                calls += 1;
            }
            TraceEvent::Rollback { .. } => rollbacks.push(calls as f64 - 0.5),
            _ => {}
        }
    }
    let values = points.iter().map(|p| p.1).chain(std::iter::once(tau));
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let (y0, y1) = (lo - pad, hi + pad);
    let x1 = calls.max(2) as f64 - 0.5;
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE)?;
        let mut builder = ChartBuilder::on(&root);
        builder
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(70);
        if text {
            builder.caption(
                "R_t (Eq. 5) per VLA call",
                (navheads_study::font::FONT_FAMILY, 20),
            );
        }
        let mut chart = builder.build_cartesian_2d(-0.5..x1, y0..y1)?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("VLA call (a rolled-back step is asked again)")
                .y_desc("R_t")
                .x_label_formatter(&|x| format!("{x:.0}"))
                .label_style((navheads_study::font::FONT_FAMILY, 13));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;
        for &x in &rollbacks {
            chart.draw_series(DashedLineSeries::new(
                [(x, y0), (x, y1)],
                6,
                4,
                ROLLBACK_RED.stroke_width(1),
            ))?;
        }
        let s = chart.draw_series(LineSeries::new(
            [(-0.5, tau), (x1, tau)],
            CHECKPOINT_ORANGE.stroke_width(2),
        ))?;
        if text {
            s.label(format!("τ = {tau}")).legend(|(x, y)| {
                PathElement::new([(x, y), (x + 18, y)], CHECKPOINT_ORANGE.stroke_width(2))
            });
        }
        let s = chart.draw_series(LineSeries::new(
            points.iter().copied(),
            PATH_BLUE.stroke_width(2),
        ))?;
        if text {
            s.label("R_t").legend(|(x, y)| {
                PathElement::new([(x, y), (x + 18, y)], PATH_BLUE.stroke_width(2))
            });
        }
        chart.draw_series(
            points
                .iter()
                .map(|&p| Circle::new(p, 3, PATH_BLUE.filled())),
        )?;
        let s = chart.draw_series(
            fired
                .iter()
                .map(|&p| Circle::new(p, 7, ROLLBACK_RED.filled())),
        )?;
        if text {
            s.label("fired (rollback)")
                .legend(|(x, y)| Circle::new((x + 9, y), 5, ROLLBACK_RED.filled()));
            chart
                .configure_series_labels()
                .label_font((navheads_study::font::FONT_FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerRight)
                .draw()?;
        }
        root.present()?;
    }
    save(path, &buf, size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_forced_detector_fires_at_the_step_asked_for() {
        for step in [1, 2, 3, 4, 7, 12] {
            let cfg = forced_detector(&[(0, 0)], step).unwrap();
            assert_eq!(cfg.window, (step / 2).max(1));
            let mut detector = Detector::<()>::new(cfg).unwrap();
            let fired: Vec<usize> = (0..step + 4)
                .filter(|&k| {
                    detector
                        .update_signal(k, Default::default(), 1.0, ())
                        .unwrap()
                        .fired
                })
                .collect();
            assert_eq!(fired, [step], "--force-anomaly-at {step}");
        }
        // The figures `lab/tests/demo.rs` reads off the demo's header.
        let at_2 = forced_detector(&[(0, 0)], 2).unwrap();
        assert_eq!((at_2.window, at_2.patience), (1, 2));
        // A step past what W may be is refused, naming the field.
        let err = forced_detector(&[(0, 0)], 2 * MAX_WINDOW_OR_PATIENCE + 2).unwrap_err();
        assert!(format!("{err:#}").contains("window"), "{err:#}");
    }
}
