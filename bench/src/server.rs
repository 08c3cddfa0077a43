//! `server`: N simulated robots against the HTTP action API at once, each on its own thread with the
//! blocking client: it renders its camera frame, posts the step, waits for the answer and moves by
//! the answered action, M times. Measures throughput, per-step latency as the robot sees it, and
//! every refused or failed step; nothing is retried, so a full queue shows up as errors.
//!
//! It also holds the server to the contract under load: every answer must be 200 or a documented
//! refusal (429 `queue_full`, 503 `deadline_exceeded` / `not_ready` / `shutting_down`), and every
//! episode must finish at once afterwards (none left busy). Anything else is listed and makes the
//! command fail after the table is printed.

use std::collections::BTreeMap;
use std::f64::consts::TAU;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use nalgebra::{Isometry3, Vector3};
use navheads_controller::client::{ClientError, step_request};
use navheads_controller::geometry::{Pose2, pose2, yaw};
use navheads_controller::{ClientConfig, PlannerClient};
use navheads_server::api::{
    ActionKind, CreateEpisodeRequest, ErrorCode, FinishRequest, StepResponse,
};
use navheads_server::{RunningServer, ServeConfig};
use navheads_sim::{Camera, CameraConfig, Terrain, TerrainConfig};
use serde::Serialize;

use crate::stats::{percentile, table};

#[derive(Args)]
pub struct ServerArgs {
    /// Concurrent simulated robots, one episode each.
    #[arg(long, default_value_t = 4)]
    clients: usize,
    /// VLA steps each robot posts.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// A running `navheads serve`; default: one in-process on a free loopback port with the
    /// embedded tiny model.
    #[arg(long)]
    url: Option<String>,
    /// Bearer key for --url.
    #[arg(long, env = "NAVHEADS_API_KEY", requires = "url")]
    api_key: Option<String>,
    /// Inference queue of the in-process server (jobs that may wait behind the running one; more
    /// are refused with 429): `navheads serve --queue`.
    #[arg(long, default_value_t = 8, conflicts_with = "url")]
    queue: usize,
    #[arg(long)]
    json: bool,
}

/// What one robot saw.
#[derive(Default)]
struct RobotRun {
    /// Round-trip of each answered step (ms).
    latency_ms: Vec<f64>,
    /// The server's own total per answered step (ms).
    server_ms: Vec<f64>,
    /// Time in the inference queue per answered step (ms).
    queue_ms: Vec<f64>,
    /// Failed steps by error code (`transport` for no answer).
    errors: BTreeMap<String, usize>,
    /// Answers outside the contract's documented refusals, as `status code`.
    unexpected: Vec<String>,
    /// Why the episode could not be finished after the run (it was left stuck), if it could not.
    stuck: Option<String>,
}

/// The refusals a step may get under load without anything being wrong: the documented 429 and
/// 503s. Everything else (another status, no answer, an unreadable one) breaks the contract.
fn documented(status: u16, code: ErrorCode) -> bool {
    matches!(
        (status, code),
        (429, ErrorCode::QueueFull)
            | (
                503,
                ErrorCode::DeadlineExceeded | ErrorCode::NotReady | ErrorCode::ShuttingDown
            )
    )
}

#[derive(Serialize)]
struct Report {
    url: String,
    in_process: bool,
    clients: usize,
    steps_per_client: usize,
    queue: Option<usize>,
    steps_ok: usize,
    errors: usize,
    errors_by_code: BTreeMap<String, usize>,
    /// Answers outside the documented refusals (must be empty).
    unexpected: Vec<String>,
    /// Episodes that could not be finished after the run (must be 0).
    stuck_episodes: usize,
    wall_s: f64,
    throughput_steps_per_s: f64,
    latency_p50_ms: f64,
    latency_p99_ms: f64,
    server_p50_ms: f64,
    queue_p50_ms: f64,
    queue_p99_ms: f64,
}

pub fn run(args: ServerArgs) -> Result<()> {
    if args.clients == 0 || args.steps == 0 {
        bail!("--clients and --steps must be at least 1");
    }
    let (server, url) = match &args.url {
        Some(url) => (None, url.clone()),
        None => {
            let server = RunningServer::start(ServeConfig {
                bind: "127.0.0.1:0".parse()?,
                queue: args.queue,
                max_episodes: args.clients.max(ServeConfig::default().max_episodes),
                ..ServeConfig::default()
            })
            .context("starting the in-process server")?;
            let url = server.url();
            (Some(server), url)
        }
    };
    let client = PlannerClient::new(&ClientConfig {
        base_url: url.clone(),
        api_key: args.api_key.clone(),
        // A robot at the back of a long queue still gets its answer, and the bench its latency.
        request_timeout_s: 300.0,
        ..ClientConfig::default()
    })?;
    wait_ready(&client, &url)?;

    let terrain = Arc::new(Terrain::generate(TerrainConfig::evaluation())?);
    let camera = Camera::new(CameraConfig::default())?;
    let start = Arc::new(Barrier::new(args.clients + 1));
    let handles: Vec<_> = (0..args.clients)
        .map(|k| {
            let (client, terrain, camera, start) = (
                client.clone(),
                Arc::clone(&terrain),
                camera.clone(),
                Arc::clone(&start),
            );
            let centre = terrain.origins()[0];
            let pose = pose2(centre.x, centre.y, k as f64 * TAU / args.clients as f64);
            let steps = args.steps;
            std::thread::spawn(move || robot(&client, &terrain, &camera, pose, steps, &start))
        })
        .collect();
    // Every robot has its episode before the clock starts.
    start.wait();
    let started = Instant::now();
    let mut runs = Vec::new();
    for h in handles {
        runs.push(
            h.join()
                .map_err(|_| anyhow::anyhow!("a robot thread panicked"))??,
        );
    }
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(s) = server {
        s.shutdown().context("stopping the in-process server")?;
    }

    let all = |f: fn(&RobotRun) -> &Vec<f64>| -> Vec<f64> {
        let mut v: Vec<f64> = runs.iter().flat_map(|r| f(r).iter().copied()).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let (latency, server_ms, queue_ms) = (
        all(|r| &r.latency_ms),
        all(|r| &r.server_ms),
        all(|r| &r.queue_ms),
    );
    let mut errors_by_code = BTreeMap::new();
    for r in &runs {
        for (code, n) in &r.errors {
            *errors_by_code.entry(code.clone()).or_insert(0) += n;
        }
    }
    let pct = |v: &[f64], p: f64| {
        if v.is_empty() {
            f64::NAN
        } else {
            percentile(v, p)
        }
    };
    let unexpected: Vec<String> = runs.iter().flat_map(|r| r.unexpected.clone()).collect();
    let stuck: Vec<&String> = runs.iter().filter_map(|r| r.stuck.as_ref()).collect();
    let report = Report {
        url,
        in_process: args.url.is_none(),
        clients: args.clients,
        steps_per_client: args.steps,
        queue: args.url.is_none().then_some(args.queue),
        steps_ok: latency.len(),
        errors: errors_by_code.values().sum(),
        errors_by_code,
        unexpected: unexpected.clone(),
        stuck_episodes: stuck.len(),
        wall_s,
        throughput_steps_per_s: latency.len() as f64 / wall_s,
        latency_p50_ms: pct(&latency, 50.0),
        latency_p99_ms: pct(&latency, 99.0),
        server_p50_ms: pct(&server_ms, 50.0),
        queue_p50_ms: pct(&queue_ms, 50.0),
        queue_p99_ms: pct(&queue_ms, 99.0),
    };
    let broken = || {
        if unexpected.is_empty() && stuck.is_empty() {
            Ok(())
        } else {
            bail!(
                "the server broke the contract under load: {} undocumented answers {:?}, {} stuck episodes {:?}",
                unexpected.len(),
                unexpected.iter().take(10).collect::<Vec<_>>(),
                stuck.len(),
                stuck.iter().take(10).collect::<Vec<_>>()
            )
        }
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return broken();
    }
    println!(
        "{} server {} ({} robots × {} steps, 384×384 PNG frames, constrained decoding){}\n",
        if report.in_process {
            "in-process"
        } else {
            "external"
        },
        report.url,
        report.clients,
        report.steps_per_client,
        report
            .queue
            .map_or(String::new(), |q| format!(", queue {q}"))
    );
    let row = vec![
        report.clients.to_string(),
        report.steps_ok.to_string(),
        report.errors.to_string(),
        format!("{:.2}", report.throughput_steps_per_s),
        format!("{:.0}", report.latency_p50_ms),
        format!("{:.0}", report.latency_p99_ms),
        format!("{:.0}", report.server_p50_ms),
        format!("{:.0}", report.queue_p50_ms),
        format!("{:.0}", report.queue_p99_ms),
    ];
    print!(
        "{}",
        table(
            &[
                "clients",
                "steps ok",
                "errors",
                "steps/s",
                "p50 ms",
                "p99 ms",
                "server p50 ms",
                "queue p50 ms",
                "queue p99 ms",
            ],
            &[row]
        )
    );
    if !report.errors_by_code.is_empty() {
        let codes: Vec<String> = report
            .errors_by_code
            .iter()
            .map(|(c, n)| format!("{c}: {n}"))
            .collect();
        println!("\nerrors by code: {}", codes.join(", "));
    }
    println!(
        "\nlatency: post to answer as the robot sees it (frame rendering and PNG encoding excluded); \
         server: its own total; queue: waiting for the inference worker"
    );
    println!(
        "contract: {} undocumented answers, {} of {} episodes stuck",
        report.unexpected.len(),
        report.stuck_episodes,
        report.clients
    );
    broken()
}

fn wait_ready(client: &PlannerClient, url: &str) -> Result<()> {
    let started = Instant::now();
    loop {
        match client.ready() {
            Ok(true) => return Ok(()),
            Err(e) if started.elapsed() > Duration::from_secs(5) => {
                bail!("the server at {url} does not answer: {e}")
            }
            _ if started.elapsed() > Duration::from_secs(120) => {
                bail!("the server at {url} was not ready within 120 s")
            }
            _ => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

/// One robot: its episode, then `steps` render → post → move rounds.
fn robot(
    client: &PlannerClient,
    terrain: &Terrain,
    camera: &Camera,
    mut pose: Pose2,
    steps: usize,
    start: &Barrier,
) -> Result<RobotRun> {
    let created = client.create_episode(&serde_json::from_value::<CreateEpisodeRequest>(
        serde_json::json!({"instruction": "Walk forward past the pillars and stop at the wall."}),
    )?);
    start.wait();
    let id = created.context("creating a bench episode")?.episode_id;
    let mut run = RobotRun::default();
    for _ in 0..steps {
        let frame = camera.render(terrain, &pose);
        let odometry = Isometry3::new(
            Vector3::new(pose.translation.x, pose.translation.y, 0.0),
            Vector3::new(0.0, 0.0, yaw(&pose)),
        );
        let request = step_request(&frame, &odometry)?;
        let sent = Instant::now();
        match client.step(&id, &request) {
            Ok(answer) => {
                run.latency_ms.push(sent.elapsed().as_secs_f64() * 1e3);
                run.server_ms.push(answer.timing_ms.total);
                run.queue_ms.push(answer.timing_ms.queue);
                pose = moved(&pose, &answer);
            }
            Err(e) => {
                let code = match &e {
                    ClientError::Api { status, code, .. } => {
                        if !documented(*status, *code) {
                            run.unexpected.push(format!("{status} {}", code.as_str()));
                        }
                        code.as_str().to_string()
                    }
                    ClientError::Transport { .. } => "transport".to_string(),
                    ClientError::Decode { .. } => "unreadable_answer".to_string(),
                    ClientError::Image(_) => return Err(e.into()),
                };
                if matches!(
                    e,
                    ClientError::Transport { .. } | ClientError::Decode { .. }
                ) {
                    run.unexpected.push(e.to_string());
                }
                *run.errors.entry(code).or_insert(0) += 1;
            }
        }
    }
    let finish = FinishRequest {
        success: false,
        spl: 0.0,
        extra: Default::default(),
    };
    if let Err(e) = client.finish(&id, &finish) {
        run.stuck = Some(format!("{id}: {e}"));
    }
    Ok(run)
}

/// The pose after the answered action, executed exactly (the bench measures the server, not the
/// robot's control loop).
fn moved(pose: &Pose2, answer: &StepResponse) -> Pose2 {
    let (x, y, th) = (pose.translation.x, pose.translation.y, yaw(pose));
    match answer.action.as_ref().map(|a| (a.kind, a)) {
        Some((ActionKind::Forward, a)) => {
            let d = a.distance_m.unwrap_or(0.25);
            pose2(x + d * th.cos(), y + d * th.sin(), th)
        }
        Some((ActionKind::TurnLeft, a)) => {
            pose2(x, y, th + a.angle_deg.unwrap_or(15.0).to_radians())
        }
        Some((ActionKind::TurnRight, a)) => {
            pose2(x, y, th - a.angle_deg.unwrap_or(15.0).to_radians())
        }
        Some((ActionKind::Stop, _)) | None => *pose,
    }
}
