//! Server life cycle over loopback HTTP: graceful drain (in-process and SIGTERM on the real
//! binary), idle eviction, and the frame-cache budget.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{TestServer, code, test_config};
use navheads_heads::DetectorConfig;
use navheads_heads::log::{ReadOptions, read_logs};
use navheads_server::{RunningServer, ServeConfig, ServeError};
use serde_json::json;

#[test]
fn shutdown_drains_the_step_in_flight_and_keeps_its_log() {
    let logs = tempfile::tempdir().unwrap();
    let t = TestServer::start(ServeConfig {
        log_dir: Some(logs.path().to_path_buf()),
        worker_delay: Duration::from_millis(1500),
        ..test_config()
    });
    let id = t.create(json!({"instruction": "Go through the door."}));
    let url = t.server.url();
    let TestServer { server, .. } = t;
    let in_flight = std::thread::spawn(move || {
        let body = json!({"image": common::frame_b64(1), "pose": {"x": 0.0, "y": 0.0, "yaw": 0.0}});
        ureq::post(&format!("{url}/v1/episodes/{id}/steps"))
            .send_json(body)
            .map(|r| r.status())
            .map_err(|e| e.to_string())
    });
    // The step is now inside the worker's 1.5 s delay.
    std::thread::sleep(Duration::from_millis(500));
    server.shutdown().expect("clean shutdown");
    assert_eq!(
        in_flight
            .join()
            .unwrap()
            .expect("the in-flight step is answered"),
        200
    );

    let ep = read_logs(&[logs.path().to_path_buf()], None, ReadOptions::default())
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    assert_eq!(ep.steps.len(), 1, "the drained step is in the log");
    assert_eq!(ep.success, None, "no finish, no summary");
}

#[test]
fn sigterm_drains_and_exits_cleanly() {
    let logs = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .args(["serve", "--bind", "127.0.0.1:0", "--log-dir"])
        .arg(logs.path())
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    let addr = loop {
        let mut line = String::new();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "server exited early:\n{seen}"
        );
        seen.push_str(&line);
        if let Some(rest) = line.split("listening on http://").nth(1) {
            break rest.trim().to_string();
        }
    };
    assert!(
        seen.contains("EMBEDDED TINY"),
        "the tiny-model warning is loud:\n{seen}"
    );
    let base = format!("http://{addr}");
    let started = Instant::now();
    while ureq::get(&format!("{base}/readyz")).call().is_err() {
        assert!(started.elapsed() < Duration::from_secs(120), "never ready");
        std::thread::sleep(Duration::from_millis(20));
    }
    let created: serde_json::Value = ureq::post(&format!("{base}/v1/episodes"))
        .send_json(json!({"instruction": "Walk on."}))
        .unwrap()
        .into_json()
        .unwrap();
    let id = created["episode_id"].as_str().unwrap();
    let body = json!({"image": common::frame_b64(2), "pose": {"x": 0.0, "y": 0.0, "yaw": 0.0}});
    assert_eq!(
        ureq::post(&format!("{base}/v1/episodes/{id}/steps"))
            .send_json(body)
            .unwrap()
            .status(),
        200
    );

    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let rest: Vec<String> = stderr.lines().map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    assert!(status.success(), "exit {status:?}\n{}", rest.join("\n"));
    assert!(
        rest.iter().any(|l| l.contains("all episode logs closed")),
        "{}",
        rest.join("\n")
    );
    let log = std::fs::read_to_string(logs.path().join(format!("{id}.jsonl"))).unwrap();
    assert_eq!(
        log.lines()
            .filter(|l| l.contains("\"type\":\"step\""))
            .count(),
        1
    );
}

#[test]
fn idle_episodes_are_evicted_and_their_frames_freed() {
    let t = TestServer::start(ServeConfig {
        episode_ttl: Duration::from_millis(300),
        ..test_config()
    });
    let id = t.create(json!({"instruction": "Wait here."}));
    t.step_ok(&id, 0, 0.0, json!({"infer": false}));
    let started = Instant::now();
    loop {
        let (status, body) = t.get(&format!("/v1/episodes/{id}"));
        if status == 404 {
            assert_eq!(code(&body), "episode_not_found");
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(30), "never evicted");
        std::thread::sleep(Duration::from_millis(400));
    }
    let (_, metrics) = t.get_text("/metrics");
    for needle in [
        "navheads_episodes_evicted_total 1",
        "navheads_cached_frames 0",
        "navheads_frame_cache_bytes 0",
    ] {
        assert!(metrics.contains(needle), "missing {needle:?} in\n{metrics}");
    }
}

#[test]
fn the_frame_cache_budget_refuses_then_recovers() {
    let t = TestServer::start(ServeConfig {
        cache_mib: 1,
        ..test_config()
    });
    let (_, model) = t.get("/v1/model");
    let frame_bytes = model["frame_bytes"].as_u64().unwrap() as usize;
    let fit = (1 << 20) / frame_bytes;
    assert!(
        fit >= 2,
        "the tiny model's frames must be small ({frame_bytes} B)"
    );
    let id = t.create(json!({"instruction": "Look around."}));
    for i in 0..fit {
        t.step_ok(&id, i as u8, 0.0, json!({"infer": false}));
    }
    let (status, err) = t.step(&id, 0, 0.0, json!({"infer": false}));
    assert_eq!((status, code(&err)), (429, "cache_full"));
    let (status, _) = t.delete(&format!("/v1/episodes/{id}"));
    assert_eq!(status, 204);
    let other = t.create(json!({"instruction": "Look around again."}));
    t.step_ok(&other, 0, 0.0, json!({}));
}

#[test]
fn a_model_that_cannot_load_or_a_detector_that_does_not_fit_stops_the_server() {
    let missing = ServeConfig {
        model: navheads_server::ModelChoice::Load("/no/such/checkpoint".into()),
        ..test_config()
    };
    let err = RunningServer::start(missing).unwrap().wait().unwrap_err();
    assert!(matches!(err, ServeError::Model(_)), "{err}");

    let paper_heads = ServeConfig {
        detector: Some(DetectorConfig::default()),
        ..test_config()
    };
    let err = RunningServer::start(paper_heads)
        .unwrap()
        .wait()
        .unwrap_err();
    assert!(
        matches!(&err, ServeError::Detector(e) if e.to_string().contains("[21, 12]")),
        "{err}"
    );
}
