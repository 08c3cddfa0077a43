//! Episodes in the shared state (`--state redis://…`, Debian's `redis-server` on loopback): one
//! episode served by two replicas in turn answers what one server alone answers; a resent step
//! (`seq`) is answered once; two replicas never advance one episode at once; Redis down is 503
//! `state_unavailable`; the log of an episode two replicas served is one whole log.

mod common;

use std::time::Duration;

use common::{RedisServer, TestServer, code, test_config};
use navheads_heads::log::{ReadOptions, read_logs};
use navheads_server::ServeConfig;
use serde_json::{Value, json};

fn replica(redis: &RedisServer, logs: Option<&std::path::Path>) -> TestServer {
    TestServer::start(ServeConfig {
        state: Some(redis.url()),
        log_dir: logs.map(std::path::Path::to_path_buf),
        ..test_config()
    })
}

fn create_body() -> Value {
    json!({
        "instruction": "Walk past the table, turn left at the door and stop by the stairs.",
        "detector": {"heads": [[1, 0], [0, 3]], "window": 2, "patience": 1, "threshold": 1.0},
    })
}

/// The answer without what may differ between two runs of the same step: its timings and the
/// replay flag.
fn comparable(answer: &Value) -> Value {
    let mut answer = answer.clone();
    if let Some(map) = answer.as_object_mut() {
        map.remove("timing_ms");
        map.remove("replayed");
    }
    answer
}

/// Equal JSON, numbers within `tol` (relative to their size).
fn assert_close(a: &Value, b: &Value, tol: f64, at: &str) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= tol * x.abs().max(y.abs()).max(1.0),
                "{at}: {x} vs {y}"
            );
        }
        (Value::Object(x), Value::Object(y)) => {
            let keys = |m: &serde_json::Map<String, Value>| m.keys().cloned().collect::<Vec<_>>();
            assert_eq!(keys(x), keys(y), "{at}: keys");
            for (k, v) in x {
                assert_close(v, &y[k], tol, &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: length");
            for (i, (v, w)) in x.iter().zip(y).enumerate() {
                assert_close(v, w, tol, &format!("{at}[{i}]"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

/// What the robot does, one request at a time: `Step(seed, infer)` or `Rollback`.
enum Call {
    Step(u8, bool),
    Rollback,
}

const PLAN: [Call; 11] = [
    Call::Step(1, true),
    Call::Step(2, true),
    Call::Step(3, false),
    Call::Step(4, true),
    Call::Step(5, true),
    Call::Rollback,
    Call::Step(6, true),
    Call::Step(7, true),
    Call::Step(8, true),
    Call::Step(9, true),
    Call::Step(10, true),
];

fn run(server: &TestServer, id: &str, call: &Call, k: usize) -> Value {
    match call {
        Call::Step(seed, infer) => server.step_ok(
            id,
            *seed,
            k as f64 * 0.25,
            json!({"infer": infer, "return_attention": *infer, "seq": k}),
        ),
        Call::Rollback => {
            let (status, v) = server.post_empty(&format!("/v1/episodes/{id}/rollback"));
            assert_eq!(status, 200, "{v}");
            v
        }
    }
}

#[test]
fn an_episode_served_by_two_replicas_in_turn_answers_as_one_server_does() {
    let redis = RedisServer::start();
    let logs = tempfile::tempdir().unwrap();
    let reference_logs = tempfile::tempdir().unwrap();
    let a = replica(&redis, Some(logs.path()));
    let b = replica(&redis, Some(logs.path()));
    let alone = TestServer::start(ServeConfig {
        log_dir: Some(reference_logs.path().to_path_buf()),
        ..test_config()
    });

    let shared_id = a.create(create_body());
    let alone_id = alone.create(create_body());
    // The replica of each request: runs of one, then back (a copy gone stale must be reloaded).
    let order = [&b, &b, &a, &b, &a, &a, &b, &a, &b, &b, &a];
    for (k, (call, server)) in PLAN.iter().zip(order).enumerate() {
        let got = run(server, &shared_id, call, k);
        let want = run(&alone, &alone_id, call, k);
        assert_close(
            &comparable(&got),
            &comparable(&want),
            1e-5,
            &format!("call {k}"),
        );
    }
    // Each replica loaded the episode at least once, frames encoded again.
    for server in [&a, &b] {
        let (_, metrics) = server.get_text("/metrics");
        assert!(
            metrics
                .lines()
                .any(|l| l.starts_with("navheads_episodes_loaded_total ") && !l.ends_with(" 0")),
            "{metrics}"
        );
    }
    // Either replica shows the episode as it now is, trace included.
    let (_, view_a) = a.get(&format!("/v1/episodes/{shared_id}"));
    let (_, view_b) = b.get(&format!("/v1/episodes/{shared_id}"));
    let (_, view_alone) = alone.get(&format!("/v1/episodes/{alone_id}"));
    for view in [&view_a, &view_b] {
        for field in ["next_step", "frames", "checkpoint", "anomaly", "status"] {
            assert_close(&view[field], &view_alone[field], 1e-5, field);
        }
        assert_eq!(
            view["trace"].as_array().unwrap().len(),
            view_alone["trace"].as_array().unwrap().len()
        );
    }

    let finish = json!({"success": true, "spl": 0.5});
    let (status, done) = b.post(&format!("/v1/episodes/{shared_id}/finish"), &finish);
    assert_eq!(status, 200, "{done}");
    let (status, done_alone) = alone.post(&format!("/v1/episodes/{alone_id}/finish"), &finish);
    assert_eq!(status, 200, "{done_alone}");
    for field in ["steps", "frames_posted", "anomalies_fired", "rollbacks"] {
        assert_eq!(done[field], done_alone[field], "{field}");
    }
    assert!(
        done["log_path"].as_str().unwrap().ends_with(".jsonl"),
        "{done}"
    );

    // One whole log, as the study reads it: the same steps as the server alone logged.
    let read = |dir: &std::path::Path| {
        let opts = ReadOptions {
            heads: None,
            matrices: true,
        };
        let mut episodes: Vec<_> = read_logs(&[dir.to_path_buf()], None, opts)
            .unwrap()
            .map(Result::unwrap)
            .collect();
        assert_eq!(episodes.len(), 1);
        episodes.remove(0)
    };
    let (shared_log, alone_log) = (read(logs.path()), read(reference_logs.path()));
    assert_eq!(shared_log.success, Some(true));
    assert_eq!(shared_log.steps.len(), alone_log.steps.len());
    for (s, t) in shared_log.steps.iter().zip(&alone_log.steps) {
        assert_eq!(
            (s.step, s.action, s.position),
            (t.step, t.action, t.position)
        );
        let prob = |p: Option<f64>| p.unwrap();
        assert!((prob(s.action_prob) - prob(t.action_prob)).abs() < 1e-5);
        assert_eq!(s.heads.len(), t.heads.len());
    }
}

#[test]
fn a_resent_step_is_answered_once_on_any_replica() {
    let redis = RedisServer::start();
    let a = replica(&redis, None);
    let b = replica(&redis, None);
    let alone = TestServer::start(test_config());
    for (first, second) in [(&a, &b), (&alone, &alone)] {
        let id = first.create(create_body());
        let one = first.step_ok(&id, 1, 0.0, json!({"seq": 0}));
        // The answer was lost: the robot sends the same step again, here to the other replica.
        let again = second.step_ok(&id, 1, 0.0, json!({"seq": 0}));
        assert_eq!(again["replayed"], true, "{again}");
        assert_eq!(comparable(&again), comparable(&one));
        assert!(one.get("replayed").is_none(), "{one}");
        let next = second.step_ok(&id, 2, 0.25, json!({"seq": 1}));
        assert_eq!(
            (next["step"].as_u64(), next["frames"].as_u64()),
            (Some(1), Some(2))
        );
        // A late duplicate of an older step is refused, not applied.
        let (status, stale) = first.step(&id, 1, 0.0, json!({"seq": 0}));
        assert_eq!((status, code(&stale)), (409, "stale_step"), "{stale}");
        // Without seq, steps are applied as they come (today's clients).
        let plain = first.step_ok(&id, 3, 0.5, json!({}));
        assert_eq!(plain["frames"].as_u64(), Some(3));
        let (_, metrics) = second.get_text("/metrics");
        assert!(
            metrics.contains("navheads_steps_replayed_total 1"),
            "{metrics}"
        );
    }
}

#[test]
fn two_replicas_never_advance_one_episode_at_once() {
    let redis = RedisServer::start();
    let slow = TestServer::start(ServeConfig {
        state: Some(redis.url()),
        worker_delay: Duration::from_millis(1500),
        ..test_config()
    });
    let other = replica(&redis, None);
    let id = other.create(create_body());
    std::thread::scope(|s| {
        let running = s.spawn(|| slow.step(&id, 1, 0.0, json!({"seq": 0})));
        std::thread::sleep(Duration::from_millis(600));
        // `slow` holds the episode's lease while its (slowed) step runs.
        let (status, busy) = other.step(&id, 2, 0.0, json!({"seq": 0}));
        assert_eq!((status, code(&busy)), (409, "episode_busy"), "{busy}");
        assert!(
            busy["error"]["message"]
                .as_str()
                .unwrap()
                .contains("another replica"),
            "{busy}"
        );
        let (status, first) = running.join().unwrap();
        assert_eq!(status, 200, "{first}");
    });
    // Done: the other replica carries on from the step `slow` committed.
    let next = other.step_ok(&id, 2, 0.25, json!({"seq": 1}));
    assert_eq!(
        (next["step"].as_u64(), next["frames"].as_u64()),
        (Some(1), Some(2))
    );
}

#[test]
fn redis_down_is_503_state_unavailable_and_nothing_is_applied() {
    let mut redis = RedisServer::start();
    let a = replica(&redis, None);
    let id = a.create(create_body());
    a.step_ok(&id, 1, 0.0, json!({"seq": 0}));
    redis.kill();
    let (status, down) = a.step(&id, 2, 0.25, json!({"seq": 1}));
    assert_eq!((status, code(&down)), (503, "state_unavailable"), "{down}");
    let (status, down) = a.post("/v1/episodes", &create_body());
    assert_eq!((status, code(&down)), (503, "state_unavailable"), "{down}");
    let (status, ready) = a.get("/readyz");
    assert_eq!(
        (status, code(&ready)),
        (503, "state_unavailable"),
        "{ready}"
    );
    // The server itself is fine: it answers, it did not panic.
    let (status, _) = a.get("/healthz");
    assert_eq!(status, 200);
}

#[test]
fn record_heads_all_is_refused_with_shared_state() {
    let redis = RedisServer::start();
    let a = replica(&redis, None);
    let mut body = create_body();
    body["record_heads"] = json!("all");
    let (status, v) = a.post("/v1/episodes", &body);
    assert_eq!((status, code(&v)), (422, "invalid_field"), "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("record_heads"),
        "{v}"
    );
}
