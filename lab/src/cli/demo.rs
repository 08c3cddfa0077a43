//! `demo`: one simulated episode through the whole system. The simulator's camera frames go to the
//! VLA server over HTTP, the policy drives the answers through the pilot, the detector watches, and
//! when it fires the robot drives back to the checkpoint and the server restores its history.
//! Prints one line per VLA step and writes the map with the trajectory and the R_t plot.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use navheads_api::{
    Action, ActionKind, AnomalyState, CreateEpisodeRequest, ErrorCode, FinishRequest, TraceEvent,
};
use navheads_controller::client::ClientError;
use navheads_controller::geometry::{Pose2, pose2, wrap_angle, yaw};
use navheads_controller::motion::MotionConfig;
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::recording::{RecordingRobot, unix_now};
use navheads_controller::{
    ClientConfig, Navigator, NetworkWeights, Pilot, PilotConfig, PlannerClient, PlannerLink,
    Policy, PolicyConfig, RecorderConfig, Rollback, RollbackConfig, RollbackPath, RollbackPhase,
    TickOutcome, TrajectoryRecorder, Twist, WatchdogConfig,
};
use navheads_server::{ModelChoice, RunningServer, ServeConfig};
use navheads_sim::{Camera, CameraConfig, Lidar, LidarConfig, SimRobot, Terrain, TerrainConfig};
use plotters::prelude::*;
use serde_json::json;

/// Gain of the pursuit stand-in: a = tanh(40 · d / 20 m), full speed from about a metre out.
const PURSUIT_GAIN: f32 = 40.0;
/// Longest wait for the server's first forward pass.
const READY_TIMEOUT: Duration = Duration::from_secs(120);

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

/// Why the episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    Stopped,
    MaxSteps,
    MaxRollbacks,
    SimTime,
    RollbackStuck,
}

impl End {
    fn describe(self) -> &'static str {
        match self {
            End::Stopped => "the model said stop",
            End::MaxSteps => "--max-steps reached",
            End::MaxRollbacks => "the detector fired again after --max-rollbacks rollbacks",
            End::SimTime => "--max-sim-s reached",
            End::RollbackStuck => {
                "a rollback did not reach the checkpoint within --rollback-timeout-s"
            }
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
    if args.max_steps == 0 {
        bail!("--max-steps must be at least 1");
    }
    for (flag, v) in [
        ("--max-sim-s", args.max_sim_s),
        ("--rollback-timeout-s", args.rollback_timeout_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{flag} must be a positive number of seconds, got {v}");
        }
    }
    if args.force_anomaly_at == Some(0) {
        bail!(
            "--force-anomaly-at must be at least 1: R_t needs W ≥ 1 earlier steps to compare with"
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating --out {}", args.out.display()))?;
    let started = Instant::now();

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
    wait_ready(&client, &url)?;
    let model = client
        .model()
        .with_context(|| format!("asking {url} for its model"))?;
    let detector = args.force_anomaly_at.map(|step| {
        let (window, patience) = forced_window_patience(step);
        json!({"heads": model.detector.heads, "window": window, "patience": patience,
               "threshold": 0.0, "direction": "above"})
    });
    let mut request = json!({"instruction": args.instruction});
    if let Some(d) = detector {
        request["detector"] = d;
    }
    let request: CreateEpisodeRequest = serde_json::from_value(request)?;
    let created = client
        .create_episode(&request)
        .with_context(|| format!("creating the episode on {url}"))?;
    let id = created.episode_id.clone();
    let spec = &created.detector;
    println!(
        "server {url}: model {} ({}), episode {id}\ndetector: heads {:?}, W = {}, P = {}, τ = {}{}",
        model.name,
        if model.embedded_tiny {
            "embedded tiny, random weights"
        } else {
            model.source.as_str()
        },
        spec.heads,
        spec.window,
        spec.patience,
        spec.threshold,
        match args.force_anomaly_at {
            Some(s) => format!(" (forced: fires at step {s})"),
            None => String::new(),
        }
    );

    let terrain = Arc::new(Terrain::generate(TerrainConfig {
        seed: args.terrain_seed,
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
    let mut robot = match &args.record {
        Some(path) => RecordingRobot::create(sim, path, Some(spec.threshold))
            .with_context(|| format!("--record {}", path.display()))?,
        None => RecordingRobot::unrecorded(sim),
    };
    let recording_epoch = unix_now();
    let (actor, policy_config) = choose_actor(args.policy.as_deref())?;
    let policy = Policy::new(&actor, policy_config)?;
    let mut nav = Navigator::new(
        Pilot::new(PilotConfig::default(), policy)?,
        PlannerLink::new(client.clone(), WatchdogConfig::default())?,
        id.clone(),
        MotionConfig::default(),
        Rollback::new(rollback_config(args), MotionConfig::default())?,
        TrajectoryRecorder::new(RecorderConfig::default())?,
    )?;

    println!(
        "\n{:>4} {:>7}  {:<26}  {:<18} {:>8} {:>7}  {:<8} {:>5}",
        "step", "t_sim", "pose (x m, y m, yaw)", "action", "R_t", "E_t", "state", "k/P"
    );
    let mut reporter = Reporter {
        patience: spec.patience,
        ..Reporter::default()
    };
    let mut ticks = vec![Tick {
        pose: start,
        phase: RollbackPhase::Navigating,
    }];
    let mut clock_s = 0.0;
    let mut seen = (0u64, 0u64, RollbackPhase::Navigating);
    let mut attempts: Vec<Attempt> = Vec::new();
    let end = loop {
        let tick_started = Instant::now();
        let held_before = nav.stats().held_ticks;
        robot.set_time(recording_epoch + (clock_s * 1e9) as u64);
        let outcome = nav
            .tick(&mut robot)
            .map_err(|e| anyhow::anyhow!("episode {id}: {e}"))?;
        robot.after_tick(&nav);
        clock_s += nav.pilot().dt();
        let pose = robot.inner().pose();
        let phase = nav.rollback_phase();
        ticks.push(Tick { pose, phase });
        let stats = nav.stats();
        let now = (stats.actions, stats.rollbacks, phase);
        if now != seen {
            let view = client
                .episode(&id)
                .with_context(|| format!("reading episode {id}"))?;
            if stats.rollbacks > seen.1 {
                let cp = view
                    .checkpoint
                    .as_ref()
                    .context("the detector fired but the server reports no checkpoint")?;
                attempts.push(Attempt {
                    from_tick: ticks.len() - 1,
                    started_s: clock_s,
                    checkpoint: pose2(cp.pose.x, cp.pose.y, cp.pose.yaw),
                });
                reporter.rollback_from = ticks.len() - 1;
                reporter.recorded_m =
                    recorded_since(&ticks, &attempts[attempts.len() - 1].checkpoint);
            }
            seen = now;
            reporter.catch_up(&view.trace, clock_s, &ticks);
        }
        if outcome == TickOutcome::Stopped {
            break End::Stopped;
        }
        if stats.rollbacks > args.max_rollbacks {
            break End::MaxRollbacks;
        }
        if reporter.steps >= args.max_steps && nav.pilot().last_command() == Twist::ZERO {
            break End::MaxSteps;
        }
        if clock_s >= args.max_sim_s {
            break End::SimTime;
        }
        if phase != RollbackPhase::Navigating
            && attempts
                .last()
                .is_some_and(|a| clock_s - a.started_s > args.rollback_timeout_s)
        {
            break End::RollbackStuck;
        }
        // Waiting for the server runs in real time (the robot's clock shows how long it held);
        // driving runs as fast as the simulator goes.
        if stats.held_ticks > held_before && nav.pilot().last_command() == Twist::ZERO {
            let period = Duration::from_secs_f64(nav.pilot().dt());
            std::thread::sleep(period.saturating_sub(tick_started.elapsed()));
        }
    };
    let path_m: f64 = ticks
        .windows(2)
        .map(|w| (w[1].pose.translation.vector - w[0].pose.translation.vector).norm())
        .sum();
    let finish = FinishRequest {
        success: false,
        spl: 0.0,
        extra: [
            ("demo".to_string(), json!(true)),
            ("stopped".to_string(), json!(end == End::Stopped)),
            ("path_length_m".to_string(), json!(path_m)),
            ("collided".to_string(), json!(robot.inner().collided())),
        ]
        .into_iter()
        .collect(),
    };
    // The navigator may have a step in flight; the server refuses to finish until it is done.
    drop(nav);
    let finish_started = Instant::now();
    let finished = loop {
        match client.finish(&id, &finish) {
            Err(ClientError::Api {
                code: ErrorCode::EpisodeBusy,
                ..
            }) if finish_started.elapsed() < READY_TIMEOUT => {
                std::thread::sleep(Duration::from_millis(20));
            }
            other => break other.with_context(|| format!("finishing episode {id}"))?,
        }
    };
    let view = client.episode(&id)?;
    reporter.catch_up(&view.trace, clock_s, &ticks);
    if let Some(server) = server {
        server
            .shutdown()
            .context("stopping the in-process server")?;
    }

    println!(
        "\nended: {} after {} VLA steps, {} rollback(s), {:.2} m driven in {:.1} s simulated ({:.1} s wall){}",
        end.describe(),
        finished.steps,
        finished.rollbacks,
        path_m,
        clock_s,
        started.elapsed().as_secs_f64(),
        if robot.inner().collided() {
            ", TOUCHED AN OBSTACLE"
        } else {
            ""
        }
    );
    if let (End::RollbackStuck, Some(a)) = (end, attempts.last()) {
        let cp = a.checkpoint.translation.vector;
        let closest = ticks[a.from_tick..]
            .iter()
            .map(|t| (t.pose.translation.vector - cp).norm())
            .fold(f64::INFINITY, f64::min);
        println!(
            "the policy came within {closest:.2} m of the checkpoint, the rollback needs {:.2} m \
             (RollbackConfig.position_tolerance_m); `--policy pursuit` drives straight to it",
            rollback_config(args).position_tolerance_m
        );
    }
    if finished.rollbacks == 0 && args.force_anomaly_at.is_none() {
        println!(
            "the detector did not fire; with the tiny model, --force-anomaly-at STEP makes it"
        );
    }
    let trace_path = args.out.join("trace.json");
    std::fs::write(&trace_path, serde_json::to_string_pretty(&view.trace)?)
        .with_context(|| format!("writing {}", trace_path.display()))?;
    let text = font();
    if !text {
        eprintln!("note: no TrueType font found (set NAVHEADS_FONT); the PNGs have no text");
    }
    let map_path = args.out.join("map.png");
    draw_map(&map_path, &terrain, &ticks, &attempts, &view.trace, text)
        .with_context(|| format!("drawing {}", map_path.display()))?;
    let r_t_path = args.out.join("r_t.png");
    draw_r_t(&r_t_path, &view.trace, spec.threshold, text)
        .with_context(|| format!("drawing {}", r_t_path.display()))?;
    println!(
        "wrote {}, {}, {}",
        map_path.display(),
        r_t_path.display(),
        trace_path.display()
    );
    if let Some(log) = finished.log_path {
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

/// W and P of the forced detector: with τ = 0 every scored step is suspicious, so steps 0..W-1
/// fill the buffer (the checkpoint stays at step W-1) and the alarm fires at step W + P - 1 =
/// `step`; W is half of it, so the rollback has somewhere to go.
fn forced_window_patience(step: usize) -> (usize, usize) {
    let window = (step / 2).max(1);
    (window, step + 1 - window)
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

fn wait_ready(client: &PlannerClient, url: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    loop {
        match client.ready() {
            Ok(true) => return Ok(()),
            Ok(false) => {}
            Err(e) if started.elapsed() > Duration::from_secs(5) => {
                bail!("the server at {url} does not answer: {e}")
            }
            Err(_) => {}
        }
        if started.elapsed() > READY_TIMEOUT {
            bail!("the server at {url} was not ready within {READY_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The actor for `--policy` and its observation/action config: a trained actor (the shipped one
/// by default, embedded in the binary) gets the robot's deployment config (near subgoals rescaled
/// so they do not read as "arrived", ω dead-zone), the pursuit law the simulation one (its gain is
/// set on the plain encoding).
fn choose_actor(choice: Option<&str>) -> anyhow::Result<(NetworkWeights, PolicyConfig)> {
    match choice {
        Some("pursuit") => {
            println!("policy: pursuit (hand-set: straight at each subgoal, avoids nothing)");
            Ok((
                NetworkWeights::pursuit(PURSUIT_GAIN),
                PolicyConfig::simulation(),
            ))
        }
        Some("seeded") => {
            let bar = "!".repeat(96);
            eprintln!(
                "\n{bar}\nPOLICY: SEEDED, UNTRAINED weights: expect the robot to barely move \
                 (forward motions time out).\n{bar}\n"
            );
            Ok((
                NetworkWeights::seeded(ACTION_DIM, 0),
                PolicyConfig::default(),
            ))
        }
        Some(file) => {
            let actor = NetworkWeights::load(Path::new(file), "", ACTION_DIM)
                .with_context(|| format!("loading the actor {file}"))?;
            println!("policy: {file}");
            Ok((actor, PolicyConfig::default()))
        }
        None => {
            println!("policy: the shipped actor");
            Ok((NetworkWeights::shipped_actor(), PolicyConfig::default()))
        }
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
        ActionKind::Forward => format!("forward {:.2} m", a.distance_m.unwrap_or(0.25)),
        ActionKind::TurnLeft => format!("left {:.0}°", a.angle_deg.unwrap_or(15.0)),
        ActionKind::TurnRight => format!("right {:.0}°", a.angle_deg.unwrap_or(15.0)),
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
    let (mut lo, mut hi) = (
        ticks[0].pose.translation.vector,
        ticks[0].pose.translation.vector,
    );
    for t in ticks {
        lo = lo.inf(&t.pose.translation.vector);
        hi = hi.sup(&t.pose.translation.vector);
    }
    let centre = (lo + hi) / 2.0;
    let half = ((hi - lo).max() / 2.0 + 2.5).max(3.0);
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
        // Equal scale on both axes: the ranges follow the plot area's pixel aspect.
        let (aw, ah) = area.dim_in_pixel();
        let (pw, ph) = (
            f64::from(aw.saturating_sub(2 * margin + labels).max(1)),
            f64::from(ah.saturating_sub(2 * margin + labels).max(1)),
        );
        let (hx, hy) = if pw >= ph {
            (half * pw / ph, half)
        } else {
            (half, half * ph / pw)
        };
        let (x0, x1, y0, y1) = (centre.x - hx, centre.x + hx, centre.y - hy, centre.y + hy);
        let mut chart = ChartBuilder::on(&area)
            .margin(margin)
            .x_label_area_size(labels)
            .y_label_area_size(labels)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if text {
            mesh.label_style((navheads_study::font::FONT_FAMILY, 13));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;

        for o in terrain.obstacles() {
            let c = o.shape.center();
            if c.x + 1.0 < x0 || c.x - 1.0 > x1 || c.y + 1.0 < y0 || c.y - 1.0 > y1 {
                continue;
            }
            let pts: Vec<(f64, f64)> = o.shape.vertices().iter().map(|v| (v.x, v.y)).collect();
            chart.draw_series(std::iter::once(Polygon::new(
                pts,
                RGBColor(150, 150, 150).filled(),
            )))?;
        }
        // Runs of consecutive ticks of one kind form polylines; the rollback runs are drawn
        // thinner and on top, since a rollback often drives back along the path it came by.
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
        let start = &ticks[0].pose;
        let s = chart.draw_series(std::iter::once(Circle::new(
            (start.translation.x, start.translation.y),
            7,
            START_GREEN.filled(),
        )))?;
        if text {
            s.label("start")
                .legend(|(x, y)| Circle::new((x + 9, y), 5, START_GREEN.filled()));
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
