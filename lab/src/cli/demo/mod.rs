//! `demo`: one simulated episode through the whole system. The simulator's camera frames go to the
//! VLA server over HTTP, the policy drives the answers through the pilot, the detector watches, and
//! when it fires the robot drives back to the checkpoint and the server restores its history.
//! The episode is the robot runtime's runner (`navheads_controller::runner`) on the simulator's
//! station; the demo adds its limits, prints one line per VLA step and writes the map with the
//! trajectory and the R_t plot.
//!
//! - this file: the flags, the set-up (server, simulator, episode) and the closing report;
//! - `follow`: what is kept of each tick, and the demo's limits;
//! - `trace`: the printed lines of the server's trace;
//! - `figures`: `map.png` and `r_t.png`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use navheads_api::limits::MAX_WINDOW_OR_PATIENCE;
use navheads_api::{
    CreateEpisodeResponse, DetectorConfig, Direction, FinishRequest, FinishResponse, HeadId,
    ModelResponse, TraceEvent,
};
use navheads_controller::client::episode_request;
use navheads_controller::clock::ManualClock;
use navheads_controller::geometry::{Pose2, pose2};
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::recording::RecordingRobot;
use navheads_controller::runner::{RunOptions, StartOptions, wait_for_start};
use navheads_controller::{
    ClientConfig, End, IdlePace, NavigatorConfig, NetworkWeights, PURSUIT_GAIN, PilotConfig,
    PlannerClient, PolicyConfig, RollbackConfig, RollbackPath, Runner, Simulated,
};
use navheads_heads::Detector;
use navheads_lab::vla::eval::DeviationChoice;
use navheads_server::{ModelChoice, RunningServer, ServeConfig};
use navheads_sim::{Camera, CameraConfig, Lidar, LidarConfig, SimRobot, Terrain, TerrainConfig};
use serde_json::json;

mod figures;
mod follow;
mod landmarks;
mod trace;

use figures::{draw_map, draw_r_t, font};
use follow::{Attempt, Follow, Limit, Tick, path_length};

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
    /// Run an episode of the trained VLA's landmark worlds instead (`navheads-lab vla-data`'s
    /// simulator): the world, start and instruction of episode INDEX of SPLIT (e.g. `test:17`),
    /// NaVILA's answers carried out exactly as in its training data, the server's detector
    /// watching, and on its alarm a rollback that returns the robot to the checkpoint along the
    /// poses it passed. Give --model a checkpoint trained there (lab/models/vla-tiny) and
    /// --detector the study's best_config.json.
    #[arg(long, value_name = "SPLIT:INDEX", value_parser = landmarks::parse_vla_episode,
          conflicts_with_all = ["force_anomaly_at", "policy", "rollback_path", "record", "instruction"])]
    vla_episode: Option<landmarks::VlaEpisode>,
    /// With --vla-episode: the deviation injected, as `vla-eval`'s (`push`: 2 m square to the
    /// route and turned 60°; `wrong-turn`: 2 × 45° then 3 × 75 cm forced; `mixed`: drawn from
    /// the episode's seed).
    #[arg(long, value_enum, default_value_t = DeviationChoice::None, requires = "vla_episode")]
    deviation: DeviationChoice,
    /// With --vla-episode: the step the deviation starts at; by default drawn from the episode's
    /// seed in 3..=10.
    #[arg(long, requires = "vla_episode")]
    deviation_step: Option<usize>,
    /// With --vla-episode: the episode's detector config (the wire form or `navheads study
    /// sweep`'s best_config.json); default: the server's.
    #[arg(long, requires = "vla_episode")]
    detector: Option<PathBuf>,
    /// With --vla-episode: the A* expert drives and the model only answers (unobeyed), so the
    /// detector reads the model's attention on the expert's path (the study's `watch` driver).
    #[arg(long, requires = "vla_episode")]
    expert_drives: bool,
    /// With --vla-episode: the worlds and routes, as `vla-data`'s.
    #[command(flatten)]
    task: crate::cli::vla_task::TaskArgs,
    /// Record the episode into this MCAP file (poses, camera frames, costmap, actions, R_t/E_t,
    /// anomalies, rollbacks; time stamps on the simulated clock from the demo's start), for
    /// Foxglove, ROS 2 bag tools or the `mcap` Python package.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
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

pub fn run(args: &Args) -> anyhow::Result<()> {
    check(args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating --out {}", args.out.display()))?;
    if let Some(episode) = args.vla_episode {
        let (server, url, client) = connect(args)?;
        wait_until_ready(&client, &url)?;
        landmarks::run(
            &client,
            &url,
            &landmarks::LandmarkRun {
                episode,
                deviation: args.deviation,
                deviation_step: args.deviation_step,
                task: args.task,
                detector: args.detector.as_deref(),
                expert_drives: args.expert_drives,
                max_steps: args.max_steps,
                max_rollbacks: args.max_rollbacks,
                out: &args.out,
            },
        )?;
        if let Some(server) = server {
            server
                .shutdown()
                .context("stopping the in-process server")?;
        }
        return Ok(());
    }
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
    write_figures(
        &args.out,
        &terrain,
        &follow.ticks,
        &follow.attempts,
        &view.trace,
        spec.threshold,
    )?;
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

/// Waits for the server's first forward pass (the landmark mode has no station to idle).
fn wait_until_ready(client: &PlannerClient, url: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    loop {
        match client.ready() {
            Ok(true) => return Ok(()),
            Ok(false) if started.elapsed() < READY_TIMEOUT => {}
            Err(_) if started.elapsed() < UNREACHABLE_AFTER => {}
            Ok(false) => bail!("{url} was not ready after {READY_TIMEOUT:?}"),
            Err(e) => bail!("{url} does not answer: {e}"),
        }
        std::thread::sleep(Duration::from_millis(100));
    }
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

/// `trace.json`, `map.png` and `r_t.png` in `out`.
fn write_figures(
    out: &Path,
    terrain: &Terrain,
    ticks: &[follow::Tick],
    attempts: &[Attempt],
    trace: &[TraceEvent],
    tau: f64,
) -> anyhow::Result<()> {
    let trace_path = out.join("trace.json");
    std::fs::write(&trace_path, serde_json::to_string_pretty(trace)?)
        .with_context(|| format!("writing {}", trace_path.display()))?;
    let text = font();
    if !text {
        eprintln!("note: no TrueType font found (set NAVHEADS_FONT); the PNGs have no text");
    }
    let map_path = out.join("map.png");
    draw_map(&map_path, terrain, ticks, attempts, trace, text)
        .with_context(|| format!("drawing {}", map_path.display()))?;
    let r_t_path = out.join("r_t.png");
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
