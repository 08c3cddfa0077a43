//! `server`: N simulated robots against the HTTP action API at once, each on its own thread with the
//! blocking client: it renders its camera frame, posts the step, waits for the answer and moves by
//! the answered action, M times. Measures throughput, per-step latency as the robot sees it, and
//! every refused or failed step; nothing is retried, so a full queue shows up as errors.
//!
//! `--clients`, `--max-batch` and `--config` take lists: one command sweeps robot counts, batching
//! off (`--max-batch 1`) against on, and models, each run on a fresh in-process server. At each
//! robot count the `--max-batch` values run back to back (in alternating order over `--rounds`),
//! so the machine's drift falls on both alike.
//!
//! It also holds the server to the contract under load: every answer must be 200 or a documented
//! refusal (429 `queue_full`, 503 `deadline_exceeded` / `not_ready` / `shutting_down`), and every
//! episode must finish at once afterwards (none left busy). Anything else is listed and makes the
//! command fail after the table is printed.

use std::collections::BTreeMap;
use std::f64::consts::TAU;
use std::path::PathBuf;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use nalgebra::{Isometry3, Vector3};
use navheads_controller::client::{ClientError, step_request};
use navheads_controller::geometry::{Pose2, pose2, yaw};
use navheads_controller::{ClientConfig, PlannerClient};
use navheads_model::{TinyPreset, TinySpec, TinyTokenizer, make_tiny};
use navheads_server::api::{
    ActionKind, CreateEpisodeRequest, ErrorCode, FinishRequest, StepResponse,
};
use navheads_server::{ModelChoice, RunningServer, ServeConfig};
use navheads_sim::{Camera, CameraConfig, Terrain, TerrainConfig};
use serde::Serialize;

use crate::stats::{MeanInterval, percentile, table};

/// How long a robot waits for an answer, and the in-process server's `--deadline-ms`: a robot at
/// the back of a long queue still gets its answer, and the bench its latency.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(300);

#[derive(Args)]
pub struct ServerArgs {
    /// Concurrent simulated robots, one episode each; a list (`1,2,4,8,16,64`) runs each count.
    #[arg(long, value_delimiter = ',', default_value = "4")]
    clients: Vec<usize>,
    /// VLA steps each robot posts.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Runs of every (model, robots, --max-batch) cell, pooled into one row; the --max-batch values
    /// alternate their order from round to round.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// A running `navheads serve`; default: one in-process server per run on a free loopback port.
    #[arg(long)]
    url: Option<String>,
    /// Bearer key for --url.
    #[arg(long, env = "NAVHEADS_API_KEY", requires = "url")]
    api_key: Option<String>,
    /// Model of the in-process server: `tiny` (embedded), `small` (the `small` preset, ~100M
    /// parameters at NaVILA's frame and prompt shapes, written once to a temporary checkpoint and
    /// loaded from it), or a checkpoint directory / hub id; a list (`tiny,small`) runs each.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "tiny",
        conflicts_with = "url"
    )]
    config: Vec<String>,
    /// Llama-3 tokenizer.json for `small` (default: $NAVHEADS_LLAMA3_TOKENIZER, else the generated
    /// byte-level tokenizer, which makes the prompt ~4x longer).
    #[arg(long, conflicts_with = "url")]
    tokenizer: Option<PathBuf>,
    /// `navheads serve --max-batch` of the in-process server; a list (`1,8`: batching off, on) runs
    /// each.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "8",
        conflicts_with = "url"
    )]
    max_batch: Vec<usize>,
    /// `navheads serve --batch-wait-ms` of the in-process server.
    #[arg(long, default_value_t = 0, conflicts_with = "url")]
    batch_wait_ms: u64,
    /// Inference queue of the in-process server (`navheads serve --queue`: jobs that may wait
    /// behind the running batch; more are refused with 429). Default: the number of robots, so
    /// no step is refused (a robot has one step in flight at a time).
    #[arg(long, conflicts_with = "url")]
    queue: Option<usize>,
    /// Measure only while the rest of the machine keeps fewer than this many cores busy (a shared
    /// machine): before each run wait until it does (over 5 s), and run again, up to 20 times, a
    /// run during which it did not on average.
    #[arg(long)]
    quiet_below: Option<f64>,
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

/// The in-process server's settings of one cell (absent for --url).
#[derive(Clone, Serialize)]
struct Served {
    config: String,
    max_batch: usize,
    batch_wait_ms: u64,
    queue: usize,
    deadline_s: u64,
}

/// One run: N robots against one server.
#[derive(Default)]
struct Sample {
    robots: Vec<RobotRun>,
    wall_s: f64,
    /// `navheads_batches_total` and `navheads_batch_size_sum` of the in-process server.
    batches: Option<(f64, f64)>,
    /// CPU seconds the rest of the machine used meanwhile (other processes, and time the
    /// hypervisor took): what else competed for the cores.
    others_cpu_s: Option<f64>,
    /// Earlier tries of this run that the rest of the machine disturbed (`--quiet-below`).
    rerun: usize,
}

impl Sample {
    fn others_cores(&self) -> Option<f64> {
        self.others_cpu_s.map(|cpu| cpu / self.wall_s)
    }
}

/// Cores the rest of the machine keeps busy over the next `window`.
fn others_cores_now(window: Duration) -> Option<f64> {
    let before = cpu_ticks()?;
    std::thread::sleep(window);
    let after = cpu_ticks()?;
    Some(others_ticks(before, after) as f64 / TICKS_PER_S / window.as_secs_f64())
}

/// Busy ticks of the machine between two readings, less this process's own.
fn others_ticks((busy0, own0): (u64, u64), (busy1, own1): (u64, u64)) -> u64 {
    (busy1 - busy0).saturating_sub(own1 - own0)
}

/// Tries a run up to 20 times until the rest of the machine stays below `limit` cores during it,
/// waiting for it to be quiet (at most 2 h) before each try; without a limit, one try.
fn quietly(limit: Option<f64>, mut run: impl FnMut() -> Result<Sample>) -> Result<Sample> {
    let Some(limit) = limit else { return run() };
    const TRIES: usize = 20;
    for tries in 0..TRIES {
        let started = Instant::now();
        while others_cores_now(Duration::from_secs(5)).is_some_and(|c| c >= limit) {
            if started.elapsed() > Duration::from_secs(1800) {
                bail!(
                    "the rest of the machine stayed above --quiet-below {limit} cores for 30 min"
                );
            }
        }
        let mut sample = run()?;
        if sample.others_cores().is_none_or(|c| c < limit) {
            sample.rerun = tries;
            return Ok(sample);
        }
        eprintln!(
            "the rest of the machine kept {:.2} cores busy during the run; measuring it again",
            sample.others_cores().unwrap_or(f64::NAN)
        );
    }
    bail!(
        "every one of {TRIES} tries ran beside more than --quiet-below {limit} cores of other work"
    )
}

#[derive(Serialize)]
struct Report {
    url: String,
    in_process: bool,
    /// The in-process server's model and batching (absent for --url).
    server: Option<Served>,
    clients: usize,
    steps_per_client: usize,
    rounds: usize,
    steps_ok: usize,
    errors: usize,
    errors_by_code: BTreeMap<String, usize>,
    /// Answers outside the documented refusals (must be empty).
    unexpected: Vec<String>,
    /// Episodes that could not be finished after the run (must be 0).
    stuck_episodes: usize,
    /// Summed over the rounds.
    wall_s: f64,
    throughput_steps_per_s: f64,
    latency_p50_ms: f64,
    latency_p99_ms: f64,
    server_p50_ms: f64,
    queue_p50_ms: f64,
    queue_p99_ms: f64,
    /// Inference batches the in-process server ran, and the mean jobs per batch.
    batches: Option<f64>,
    mean_batch: Option<f64>,
    /// Cores the rest of the machine kept busy on average during the runs (Linux only): 0 on an
    /// otherwise idle machine; a row with a large figure competed with other work.
    others_cores: Option<f64>,
    /// Runs measured again because the rest of the machine was busy (`--quiet-below`).
    rerun: usize,
    /// Against the first `--max-batch` value at the same model and robot count, round by round
    /// (each round runs both back to back): the mean of the per-round ratios of throughput and of
    /// p50 latency with their 95 % intervals (needs `--rounds` 2 or more; absent for the first).
    vs_first: Option<Paired>,
}

#[derive(Serialize)]
struct Paired {
    throughput_ratio: MeanInterval,
    latency_p50_ratio: MeanInterval,
}

impl Sample {
    fn throughput(&self) -> f64 {
        self.robots
            .iter()
            .map(|r| r.latency_ms.len())
            .sum::<usize>() as f64
            / self.wall_s
    }

    fn latency_p50(&self) -> f64 {
        let mut v: Vec<f64> = self
            .robots
            .iter()
            .flat_map(|r| r.latency_ms.iter().copied())
            .collect();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            f64::NAN
        } else {
            percentile(&v, 50.0)
        }
    }
}

/// Round-by-round ratios of `samples` to `first` (the same rounds of the first --max-batch value).
fn paired(samples: &[Sample], first: &[Sample]) -> Option<Paired> {
    if samples.len() < 2 {
        return None;
    }
    let ratios = |f: fn(&Sample) -> f64| -> Vec<f64> {
        samples
            .iter()
            .zip(first)
            .map(|(s, b)| f(s) / f(b))
            .collect()
    };
    Some(Paired {
        throughput_ratio: MeanInterval::of(&ratios(Sample::throughput)),
        latency_p50_ratio: MeanInterval::of(&ratios(Sample::latency_p50)),
    })
}

#[derive(Serialize)]
struct SweepReport {
    /// `/proc/loadavg`'s 1-minute figure before and after the sweep (Linux only).
    load_average: (Option<f64>, Option<f64>),
    runs: Vec<Report>,
}

/// The model of the in-process server, and what must live as long as it is served.
struct ServedModel {
    choice: ModelChoice,
    _dir: Option<tempfile::TempDir>,
}

impl ServedModel {
    fn prepare(config: &str, tokenizer: Option<&PathBuf>) -> Result<Self> {
        Ok(match config {
            "tiny" => ServedModel {
                choice: ModelChoice::EmbeddedTiny,
                _dir: None,
            },
            "small" => {
                let tokenizer = tokenizer
                    .cloned()
                    .or_else(|| std::env::var_os("NAVHEADS_LLAMA3_TOKENIZER").map(PathBuf::from));
                if tokenizer.is_none() {
                    eprintln!(
                        "note: no Llama-3 tokenizer given: the generated byte-level tokenizer makes the prompt longer than NaVILA's"
                    );
                }
                let dir = tempfile::tempdir().context("a folder for the small checkpoint")?;
                let spec = TinySpec {
                    seed: 0,
                    preset: TinyPreset::Small,
                    tokenizer: tokenizer.map_or(TinyTokenizer::Generated, TinyTokenizer::Llama3),
                };
                eprintln!("writing the small checkpoint to {}", dir.path().display());
                make_tiny(dir.path(), &spec).context("writing the small checkpoint")?;
                ServedModel {
                    choice: ModelChoice::Load(dir.path().to_string_lossy().into_owned()),
                    _dir: Some(dir),
                }
            }
            other => ServedModel {
                choice: ModelChoice::Load(other.to_string()),
                _dir: None,
            },
        })
    }
}

/// Busy CPU time of the whole machine (steal included) and of this process, in clock ticks.
fn cpu_ticks() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu: Vec<u64> = stat
        .lines()
        .next()?
        .split_whitespace()
        .skip(1)
        .map(|v| v.parse().ok())
        .collect::<Option<_>>()?;
    // user nice system idle iowait irq softirq steal …: everything but idle and iowait.
    let busy = cpu.iter().take(8).sum::<u64>() - cpu.get(3)? - cpu.get(4)?;
    let me = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command's closing parenthesis start at field 3 (state); utime and stime
    // are fields 14 and 15.
    let fields: Vec<&str> = me.rsplit_once(')')?.1.split_whitespace().collect();
    let own = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some((busy, own))
}

/// Linux reports /proc times in USER_HZ ticks, 100 per second on every mainstream architecture.
const TICKS_PER_S: f64 = 100.0;

fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

pub fn run(args: ServerArgs) -> Result<()> {
    if args.clients.contains(&0) || args.steps == 0 || args.rounds == 0 {
        bail!("--clients, --steps and --rounds must be at least 1");
    }
    if args.max_batch.contains(&0) {
        bail!("--max-batch must be at least 1");
    }
    let terrain = Arc::new(Terrain::generate(TerrainConfig::evaluation())?);
    let camera = Camera::new(CameraConfig::default())?;
    let world = World {
        terrain: &terrain,
        camera: &camera,
        steps: args.steps,
        api_key: args.api_key.as_deref(),
    };
    let load_before = load_average();
    let mut reports = Vec::new();
    match &args.url {
        Some(url) => {
            for &clients in &args.clients {
                let samples = (0..args.rounds)
                    .map(|_| quietly(args.quiet_below, || world.measure(url, clients)))
                    .collect::<Result<Vec<_>>>()?;
                reports.push(report(url, None, clients, &args, &samples));
            }
        }
        None => {
            for config in &args.config {
                let model = ServedModel::prepare(config, args.tokenizer.as_ref())?;
                for &clients in &args.clients {
                    let served: Vec<Served> = args
                        .max_batch
                        .iter()
                        .map(|&max_batch| Served {
                            config: config.clone(),
                            max_batch,
                            batch_wait_ms: args.batch_wait_ms,
                            queue: args.queue.unwrap_or(clients),
                            deadline_s: REQUEST_TIMEOUT.as_secs(),
                        })
                        .collect();
                    let mut samples: Vec<Vec<Sample>> = served.iter().map(|_| Vec::new()).collect();
                    for round in 0..args.rounds {
                        let mut order: Vec<usize> = (0..served.len()).collect();
                        if round % 2 == 1 {
                            order.reverse();
                        }
                        for i in order {
                            samples[i].push(quietly(args.quiet_below, || {
                                world.in_process(&model, &served[i], clients)
                            })?);
                        }
                    }
                    for (i, served) in served.into_iter().enumerate() {
                        let url = "in-process".to_string();
                        let mut report = report(&url, Some(served), clients, &args, &samples[i]);
                        if i > 0 {
                            report.vs_first = paired(&samples[i], &samples[0]);
                        }
                        reports.push(report);
                    }
                }
            }
        }
    }
    let sweep = SweepReport {
        load_average: (load_before, load_average()),
        runs: reports,
    };
    let broken = || {
        let unexpected: Vec<&String> = sweep.runs.iter().flat_map(|r| &r.unexpected).collect();
        let stuck: usize = sweep.runs.iter().map(|r| r.stuck_episodes).sum();
        if unexpected.is_empty() && stuck == 0 {
            Ok(())
        } else {
            bail!(
                "the server broke the contract under load: {} undocumented answers {:?}, {stuck} stuck episodes",
                unexpected.len(),
                unexpected.iter().take(10).collect::<Vec<_>>(),
            )
        }
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&sweep)?);
        return broken();
    }
    print_tables(&sweep, &args);
    broken()
}

/// What every run shares: the world the robots see and how many steps each posts.
struct World<'a> {
    terrain: &'a Arc<Terrain>,
    camera: &'a Camera,
    steps: usize,
    api_key: Option<&'a str>,
}

impl World<'_> {
    /// One run on a fresh in-process server with `served`'s settings.
    fn in_process(&self, model: &ServedModel, served: &Served, clients: usize) -> Result<Sample> {
        let server = RunningServer::start(ServeConfig {
            bind: "127.0.0.1:0".parse()?,
            model: model.choice.clone(),
            queue: served.queue,
            max_batch: served.max_batch,
            batch_wait: Duration::from_millis(served.batch_wait_ms),
            deadline: REQUEST_TIMEOUT,
            max_episodes: clients.max(ServeConfig::default().max_episodes),
            ..ServeConfig::default()
        })
        .context("starting the in-process server")?;
        let url = server.url();
        let mut sample = self.measure(&url, clients)?;
        sample.batches = Some(batch_counts(&url)?);
        server
            .shutdown()
            .context("stopping the in-process server")?;
        Ok(sample)
    }

    /// `clients` robots, `steps` steps each, against `url`.
    fn measure(&self, url: &str, clients: usize) -> Result<Sample> {
        let client = PlannerClient::new(&ClientConfig {
            base_url: url.to_string(),
            api_key: self.api_key.map(str::to_string),
            request_timeout_s: REQUEST_TIMEOUT.as_secs_f64(),
            ..ClientConfig::default()
        })?;
        wait_ready(&client, url)?;
        let start = Arc::new(Barrier::new(clients + 1));
        let handles: Vec<_> = (0..clients)
            .map(|k| {
                let (client, terrain, camera, start) = (
                    client.clone(),
                    Arc::clone(self.terrain),
                    self.camera.clone(),
                    Arc::clone(&start),
                );
                let centre = terrain.origins()[0];
                let pose = pose2(centre.x, centre.y, k as f64 * TAU / clients as f64);
                let steps = self.steps;
                std::thread::spawn(move || robot(&client, &terrain, &camera, pose, steps, &start))
            })
            .collect();
        // Every robot has its episode before the clock starts.
        start.wait();
        let started = Instant::now();
        let ticks_before = cpu_ticks();
        let mut robots = Vec::new();
        for h in handles {
            robots.push(
                h.join()
                    .map_err(|_| anyhow::anyhow!("a robot thread panicked"))??,
            );
        }
        let others_cpu_s = ticks_before
            .zip(cpu_ticks())
            .map(|(before, after)| others_ticks(before, after) as f64 / TICKS_PER_S);
        Ok(Sample {
            robots,
            wall_s: started.elapsed().as_secs_f64(),
            batches: None,
            others_cpu_s,
            rerun: 0,
        })
    }
}

/// `navheads_batches_total` and `navheads_batch_size_sum` from the server's `/metrics`.
fn batch_counts(url: &str) -> Result<(f64, f64)> {
    let text = ureq::get(&format!("{url}/metrics"))
        .call()
        .context("reading the server's /metrics")?
        .into_string()?;
    let value = |name: &str| {
        text.lines()
            .find_map(|line| line.strip_prefix(name)?.strip_prefix(' '))
            .and_then(|v| v.trim().parse::<f64>().ok())
            .with_context(|| format!("{name} missing from /metrics"))
    };
    Ok((
        value("navheads_batches_total")?,
        value("navheads_batch_size_sum")?,
    ))
}

fn report(
    url: &str,
    server: Option<Served>,
    clients: usize,
    args: &ServerArgs,
    samples: &[Sample],
) -> Report {
    let runs: Vec<&RobotRun> = samples.iter().flat_map(|s| &s.robots).collect();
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
    let wall_s: f64 = samples.iter().map(|s| s.wall_s).sum();
    let batches: Option<(f64, f64)> = samples
        .iter()
        .map(|s| s.batches)
        .collect::<Option<Vec<_>>>()
        .map(|v| {
            v.into_iter()
                .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
        });
    Report {
        url: url.to_string(),
        in_process: server.is_some(),
        server,
        clients,
        steps_per_client: args.steps,
        rounds: samples.len(),
        steps_ok: latency.len(),
        errors: errors_by_code.values().sum(),
        errors_by_code,
        unexpected: runs.iter().flat_map(|r| r.unexpected.clone()).collect(),
        stuck_episodes: runs.iter().filter(|r| r.stuck.is_some()).count(),
        wall_s,
        throughput_steps_per_s: latency.len() as f64 / wall_s,
        latency_p50_ms: pct(&latency, 50.0),
        latency_p99_ms: pct(&latency, 99.0),
        server_p50_ms: pct(&server_ms, 50.0),
        queue_p50_ms: pct(&queue_ms, 50.0),
        queue_p99_ms: pct(&queue_ms, 99.0),
        batches: batches.map(|b| b.0),
        mean_batch: batches.map(|(n, jobs)| jobs / n),
        others_cores: samples
            .iter()
            .map(|s| s.others_cpu_s)
            .sum::<Option<f64>>()
            .map(|cpu| cpu / wall_s),
        rerun: samples.iter().map(|s| s.rerun).sum(),
        vs_first: None,
    }
}

/// A ratio's mean with its 95 % interval.
fn interval(m: &MeanInterval) -> String {
    format!("{:.3} [{:.3}, {:.3}]", m.mean, m.low, m.high)
}

/// Milliseconds to three significant figures, at least whole ones.
fn ms(v: f64) -> String {
    if v < 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.0}")
    }
}

fn print_tables(sweep: &SweepReport, args: &ServerArgs) {
    let fmt_load = |l: Option<f64>| l.map_or("?".to_string(), |l| format!("{l:.2}"));
    println!(
        "{} ({} steps per robot, {} round(s), 384×384 PNG frames, constrained decoding; load average {} before, {} after)\n",
        args.url
            .as_ref()
            .map_or("in-process servers".to_string(), |u| format!(
                "external server {u}"
            )),
        args.steps,
        args.rounds,
        fmt_load(sweep.load_average.0),
        fmt_load(sweep.load_average.1),
    );
    // Throughput against the first --max-batch value's run at the same model and robot count.
    let baseline = |r: &Report| {
        let served = r.server.as_ref()?;
        sweep.runs.iter().find(|b| {
            b.clients == r.clients && b.server.as_ref().is_some_and(|s| s.config == served.config)
        })
    };
    let rows: Vec<Vec<String>> = sweep
        .runs
        .iter()
        .map(|r| {
            let errors = if r.errors_by_code.is_empty() {
                "0".to_string()
            } else {
                let codes: Vec<String> = r
                    .errors_by_code
                    .iter()
                    .map(|(c, n)| format!("{n} `{c}`"))
                    .collect();
                codes.join(", ")
            };
            let served = r.server.as_ref();
            vec![
                served.map_or("—".into(), |s| s.config.clone()),
                served.map_or("—".into(), |s| s.max_batch.to_string()),
                r.clients.to_string(),
                served.map_or("—".into(), |s| s.queue.to_string()),
                r.steps_ok.to_string(),
                errors,
                format!("{:.2}", r.throughput_steps_per_s),
                baseline(r).map_or("—".into(), |b| {
                    format!(
                        "{:.2}×",
                        r.throughput_steps_per_s / b.throughput_steps_per_s
                    )
                }),
                r.vs_first
                    .as_ref()
                    .map_or("—".into(), |p| interval(&p.throughput_ratio)),
                ms(r.latency_p50_ms),
                r.vs_first
                    .as_ref()
                    .map_or("—".into(), |p| interval(&p.latency_p50_ratio)),
                ms(r.latency_p99_ms),
                ms(r.queue_p50_ms),
                r.mean_batch.map_or("—".into(), |m| format!("{m:.1}")),
                r.others_cores.map_or("—".into(), |c| format!("{c:.2}")),
            ]
        })
        .collect();
    print!(
        "{}",
        table(
            &[
                "model",
                "max batch",
                "robots",
                "queue",
                "steps ok",
                "errors",
                "steps/s",
                "vs first max batch",
                "per round (95 %)",
                "p50 ms",
                "p50 per round (95 %)",
                "p99 ms",
                "queue p50 ms",
                "mean batch",
                "others' cores",
            ],
            &rows
        )
    );
    println!(
        "\nvs first max batch: steps/s over the first --max-batch value's at the same robots; per \
         round: the mean of the round-by-round ratios of steps/s (and of p50) with its 95 % interval\n\
         latency: post to answer as the robot sees it (frame rendering and PNG encoding excluded); \
         queue: waiting for the inference worker; mean batch: jobs per inference batch; \
         others' cores: how many cores the rest of the machine kept busy meanwhile"
    );
    let unexpected: usize = sweep.runs.iter().map(|r| r.unexpected.len()).sum();
    let stuck: usize = sweep.runs.iter().map(|r| r.stuck_episodes).sum();
    let episodes: usize = sweep.runs.iter().map(|r| r.clients * r.rounds).sum();
    let rerun: usize = sweep.runs.iter().map(|r| r.rerun).sum();
    if let Some(limit) = args.quiet_below {
        println!(
            "{rerun} runs were measured again because the rest of the machine kept {limit} cores or more busy"
        );
    }
    println!("contract: {unexpected} undocumented answers, {stuck} of {episodes} episodes stuck");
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
