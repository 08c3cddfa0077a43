//! A fleet on loopback: HAProxy (`deploy/haproxy.cfg`) in front of two `navheads serve --state
//! redis://…` replicas (the tiny model that answers `stop`), Redis, and eight simulated robots,
//! each driving a whole episode to `stop` through the load balancer. Mid-run, the replica that has
//! served more steps is SIGKILLed.
//!
//! What must hold: every episode finishes; on the server every episode's steps are 0, 1, 2, …
//! with none lost or applied twice; each episode's actions and R_t sequence equal those of the
//! same robot run against one server alone, uninterrupted; the surviving replica answered no 5xx
//! of its own (the robots saw only the gateway's 502 for the dead replica, `episode_busy` while its
//! lease ran out, and retried); and each episode's log, written by whichever replica finished it,
//! holds every step.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use navheads_api::{
    ActionKind, DetectorConfig, Direction, EpisodeStatus, ErrorCode, FinishRequest, TraceEvent,
};
use navheads_controller::TickOutcome;
use navheads_controller::client::{ClientError, episode_request};
use navheads_controller::geometry::Pose2;
use navheads_controller::watchdog::LinkStats;
use navheads_heads::log::{ReadOptions, read_logs};
use navheads_server::ServeConfig;
use navheads_sim::Terrain;
use navheads_tests::Drive;
use navheads_tests::fleet::{free_port, haproxy, redis, replica, wait_ready};
use navheads_tests::server::{
    WALL_LIMIT, any_port, client, loopback_config, serve, stopping_model,
};
use navheads_tests::world::{sim_robot, world};

const INSTRUCTIONS: [&str; 8] = [
    "Walk forward and stop.",
    "Go straight ahead along the clear way, then stop.",
    "Move forward past the open ground and stop there.",
    "Head forward.",
    "Walk ahead along the corridor of free space and stop before anything blocks the way.",
    "Go forward a little and stop.",
    "Keep walking straight until the way ahead narrows, then stop and wait.",
    "Forward, then stop.",
];

/// Steps answered over the fleet before a replica is killed.
const KILL_AFTER_STEPS: usize = 6;

/// R_t scored from the second step on (W = 1); τ so high that the alarm never fires, so every
/// episode drives straight to `stop` and the sequences compare step for step.
fn detector() -> DetectorConfig {
    DetectorConfig {
        heads: vec![(1, 0), (1, 2)],
        window: 1,
        patience: 1,
        threshold: 1e6,
        direction: Direction::Above,
    }
}

/// One robot's run: its episode's steps as the server traced them, and when answers came.
struct RobotRun {
    episode: String,
    /// (step, action, R_t) of each inference step.
    steps: Vec<(u64, ActionKind, Option<f64>)>,
    /// Wall time of each answer the robot executed.
    answered_at: Vec<Instant>,
    link: LinkStats,
    finished_steps: u64,
}

/// The episode as the fleet serves it, read as a robot would: a read in flight when a replica is
/// killed gets HAProxy's 502 (docs/deployment.md), and is sent again, for at most 10 s.
fn episode_view(url: &str, episode: &str) -> navheads_api::EpisodeResponse {
    let started = Instant::now();
    loop {
        match client(url).unwrap().episode(episode) {
            Ok(view) => return view,
            Err(e) if e.is_retryable() && started.elapsed() < Duration::from_secs(10) => {
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => panic!("reading episode {episode}: {e}"),
        }
    }
}

fn drive_robot(
    url: &str,
    instruction: &str,
    terrain: Arc<Terrain>,
    start: Pose2,
    answered: &AtomicUsize,
) -> RobotRun {
    let mut drive = Drive::open(
        url,
        &episode_request(instruction, Some(detector())),
        sim_robot(terrain, start).unwrap(),
    )
    .unwrap();
    let episode = drive.episode_id().to_string();
    let mut answered_at = Vec::new();
    let mut seen = 0;
    let last = drive.run_until("the episode's stop", |s| {
        if s.stats.actions > seen {
            seen = s.stats.actions;
            answered_at.push(Instant::now());
            answered.fetch_add(1, Ordering::SeqCst);
        }
        s.outcome == TickOutcome::Stopped
    });
    let last = last.unwrap_or_else(|e| panic!("{instruction:?}: {e}"));
    let view = episode_view(url, &episode);
    let steps = view
        .trace
        .iter()
        .filter_map(|e| match e {
            TraceEvent::Step {
                step,
                action,
                anomaly,
                ..
            } => Some((*step, action.kind, anomaly.r_t)),
            _ => None,
        })
        .collect();
    let finished_steps = match drive.runner.finish(
        &FinishRequest {
            success: true,
            spl: 1.0,
            extra: Default::default(),
        },
        WALL_LIMIT,
    ) {
        Ok(finished) => finished.steps,
        // The finish was applied by a replica killed before it answered; the runtime sent it
        // again and the survivor refuses a second finish. The episode says what ran.
        Err(ClientError::Api {
            code: ErrorCode::EpisodeFinished,
            ..
        }) => {
            let view = episode_view(url, &episode);
            assert_eq!(view.status, EpisodeStatus::Finished);
            view.trace
                .iter()
                .filter(|e| matches!(e, TraceEvent::Step { .. }))
                .count() as u64
        }
        Err(e) => panic!("{instruction:?}: finish: {e}"),
    };
    RobotRun {
        episode,
        steps,
        answered_at,
        link: last.link,
        finished_steps,
    }
}

/// Every robot at once against `url`.
fn drive_fleet(url: &str, answered: &AtomicUsize, during: impl FnOnce()) -> Vec<RobotRun> {
    let (terrain, start) = world().unwrap();
    std::thread::scope(|s| {
        let robots: Vec<_> = INSTRUCTIONS
            .iter()
            .map(|instruction| {
                let terrain = Arc::clone(&terrain);
                s.spawn(move || drive_robot(url, instruction, terrain, start, answered))
            })
            .collect();
        during();
        robots.into_iter().map(|r| r.join().unwrap()).collect()
    })
}

fn metric(url: &str, name: &str) -> f64 {
    let text = ureq::get(&format!("{url}/metrics"))
        .call()
        .ok()
        .and_then(|r| r.into_string().ok())
        .unwrap_or_default();
    text.lines()
        .filter(|l| l.starts_with(name) && !l.starts_with('#'))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

#[test]
fn a_fleet_survives_a_replica_killed_mid_run() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let model = match stopping_model(&dir.path().join("model")).unwrap() {
        navheads_server::ModelChoice::Load(dir) => dir,
        other => panic!("{other:?}"),
    };

    // The reference: one server alone, in memory, nobody killed.
    let alone = serve(ServeConfig {
        queue: 16,
        ..loopback_config(
            any_port(),
            navheads_server::ModelChoice::Load(model.clone()),
            None,
        )
    })
    .unwrap();
    let reference = drive_fleet(&alone.url(), &AtomicUsize::new(0), || {});
    alone.shutdown().unwrap();

    let redis_port = free_port().unwrap();
    let _redis = redis(redis_port, dir.path()).unwrap();
    let redis_url = format!("redis://127.0.0.1:{redis_port}");
    let ports = [free_port().unwrap(), free_port().unwrap()];
    let logs_flag = logs.display().to_string();
    let extra = [
        "--lease-ms",
        "2000",
        "--queue",
        "16",
        "--log-dir",
        &logs_flag,
    ];
    let mut replicas: Vec<_> = ports
        .iter()
        .enumerate()
        .map(|(i, port)| {
            replica(
                &format!("replica{}", i + 1),
                *port,
                &model,
                &redis_url,
                &extra,
                dir.path(),
            )
            .unwrap()
        })
        .collect();
    let urls: Vec<String> = ports
        .iter()
        .map(|p| format!("http://127.0.0.1:{p}"))
        .collect();
    for url in &urls {
        wait_ready(url).unwrap();
    }
    let lb_port = free_port().unwrap();
    let _haproxy = haproxy(lb_port, ports, dir.path()).unwrap();
    let lb = format!("http://127.0.0.1:{lb_port}");
    wait_ready(&lb).unwrap();

    let answered = AtomicUsize::new(0);
    let mut killed = None;
    let fleet = drive_fleet(&lb, &answered, || {
        let started = Instant::now();
        while answered.load(Ordering::SeqCst) < KILL_AFTER_STEPS {
            assert!(started.elapsed() < WALL_LIMIT, "the fleet never got going");
            std::thread::sleep(Duration::from_millis(5));
        }
        let served: Vec<f64> = urls
            .iter()
            .map(|u| metric(u, "navheads_inference_steps_total"))
            .collect();
        let victim = usize::from(served[1] > served[0]);
        replicas[victim].kill();
        eprintln!(
            "SIGKILLed replica{} (pid gone) after {} answered steps; replicas had served {served:?}",
            victim + 1,
            answered.load(Ordering::SeqCst)
        );
        killed = Some((victim, Instant::now()));
    });
    let (victim, killed_at) = killed.unwrap();
    let survivor = &urls[1 - victim];

    for (robot, (got, want)) in fleet.iter().zip(&reference).enumerate() {
        let steps: Vec<u64> = got.steps.iter().map(|s| s.0).collect();
        let contiguous: Vec<u64> = (0..steps.len() as u64).collect();
        assert_eq!(
            steps, contiguous,
            "robot {robot}: steps lost or applied twice"
        );
        assert_eq!(got.finished_steps, steps.len() as u64, "robot {robot}");
        assert_eq!(
            got.steps.len(),
            want.steps.len(),
            "robot {robot}: {:?} vs {:?}",
            got.steps,
            want.steps
        );
        for ((_, a, r), (_, b, s)) in got.steps.iter().zip(&want.steps) {
            assert_eq!(a, b, "robot {robot}: actions differ");
            match (r, s) {
                (Some(r), Some(s)) => assert!(
                    (r - s).abs() <= 1e-5 * s.abs().max(1.0),
                    "robot {robot}: R_t {r} vs {s}"
                ),
                (None, None) => {}
                other => panic!("robot {robot}: R_t {other:?}"),
            }
        }
    }
    assert!(
        fleet
            .iter()
            .any(|r| r.link.retryable_errors + r.link.timeouts > 0),
        "no robot noticed the kill: it came too late to test anything"
    );
    // The survivor answered no 5xx of its own (its /readyz is 503 while it warms up, which is what
    // keeps HAProxy off it then).
    let text = ureq::get(&format!("{survivor}/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    let server_errors: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("navheads_http_requests_total{") && l.contains("status=\"5"))
        .filter(|l| !l.contains("route=\"/readyz\""))
        .filter(|l| !l.ends_with(" 0"))
        .collect();
    assert!(server_errors.is_empty(), "{server_errors:?}");
    // Each episode's log is whole, whichever replica finished it.
    let opts = ReadOptions {
        heads: None,
        matrices: false,
    };
    let logged: Vec<_> = read_logs(std::slice::from_ref(&logs), None, opts)
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(logged.len(), INSTRUCTIONS.len());
    for run in &fleet {
        let log = logged
            .iter()
            .find(|l| l.episode_id == run.episode)
            .unwrap_or_else(|| panic!("no log of {}", run.episode));
        assert_eq!(log.steps.len(), run.steps.len(), "{}", run.episode);
        assert_eq!(log.success, Some(true));
    }

    // The figures of docs/deployment.md.
    let retried: u64 = fleet
        .iter()
        .map(|r| r.link.retryable_errors + r.link.timeouts)
        .sum();
    let recovery = fleet
        .iter()
        .filter(|r| r.link.retryable_errors + r.link.timeouts > 0)
        .filter_map(|r| r.answered_at.iter().find(|t| **t > killed_at))
        .map(|t| t.duration_since(killed_at))
        .max()
        .unwrap_or_default();
    let affected = fleet
        .iter()
        .filter(|r| r.link.retryable_errors + r.link.timeouts > 0)
        .count();
    let loaded = metric(survivor, "navheads_episodes_loaded_total");
    let replayed = metric(survivor, "navheads_steps_replayed_total");
    eprintln!(
        "fleet: {} episodes, {} steps; {affected} robots retried {retried} requests; \
         longest wait from the kill to a robot's next answer {:.2} s; the survivor loaded {loaded} \
         episodes and replayed {replayed} steps",
        fleet.len(),
        fleet.iter().map(|r| r.steps.len()).sum::<usize>(),
        recovery.as_secs_f64()
    );
}
