//! Bad requests over loopback HTTP: each gets its contract status and error code, in the contract's
//! JSON shape, and no input makes the server answer 5xx.

mod common;

use std::time::Duration;

use base64::Engine;
use common::{TestServer, code, frame_b64, png_bomb_b64, test_config};
use navheads_server::ServeConfig;
use serde_json::{Value, json};

const KEY: &str = "test-key-0123";

fn guarded_server() -> TestServer {
    TestServer::start(ServeConfig {
        api_key: Some(KEY.into()),
        body_limit: 256 << 10,
        max_frames: 3,
        ..test_config()
    })
}

fn pose() -> Value {
    json!({"x": 0.0, "y": 0.0, "yaw": 0.0})
}

fn assert_error(what: &str, (status, body): (u16, Value), want_status: u16, want_code: &str) {
    assert_eq!(status, want_status, "{what}: {body}");
    assert_eq!(code(&body), want_code, "{what}: {body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(!message.is_empty(), "{what}: empty message");
    assert_eq!(
        body.as_object().unwrap().len(),
        1,
        "{what}: extra top-level fields in {body}"
    );
}

#[test]
fn bad_requests_get_their_status_and_code() {
    let t = guarded_server();
    let id = t.create(json!({"instruction": "Walk to the window."}));
    let steps = format!("/v1/episodes/{id}/steps");
    let b64 = |bytes: &[u8]| base64::engine::general_purpose::STANDARD.encode(bytes);
    let step_with = |image: String| {
        json!({"image": image, "pose": pose()})
            .to_string()
            .into_bytes()
    };

    let table: Vec<(&str, String, Vec<u8>, u16, &str)> = vec![
        ("malformed JSON", "/v1/episodes".into(), b"{\"instruction\": ".to_vec(), 400, "malformed_json"),
        ("not JSON at all", "/v1/episodes".into(), b"instruction=go".to_vec(), 400, "malformed_json"),
        ("missing field", "/v1/episodes".into(), b"{}".to_vec(), 422, "invalid_body"),
        ("wrong type", "/v1/episodes".into(), br#"{"instruction": 5}"#.to_vec(), 422, "invalid_body"),
        ("null body", "/v1/episodes".into(), b"null".to_vec(), 422, "invalid_body"),
        ("empty instruction", "/v1/episodes".into(), br#"{"instruction": "  "}"#.to_vec(), 422, "invalid_field"),
        (
            "head outside the model",
            "/v1/episodes".into(),
            json!({"instruction": "go", "detector": {"heads": [[9, 9]], "window": 2, "patience": 1, "threshold": 1.0}})
                .to_string()
                .into_bytes(),
            422,
            "invalid_detector",
        ),
        (
            "zero window",
            "/v1/episodes".into(),
            json!({"instruction": "go", "detector": {"heads": [[0, 0]], "window": 0, "patience": 1, "threshold": 1.0}})
                .to_string()
                .into_bytes(),
            422,
            "invalid_detector",
        ),
        ("missing pose", steps.clone(), json!({"image": frame_b64(0)}).to_string().into_bytes(), 422, "invalid_body"),
        (
            "unknown decoding",
            steps.clone(),
            json!({"image": frame_b64(0), "pose": pose(), "decoding": "beam"}).to_string().into_bytes(),
            422,
            "invalid_body",
        ),
        ("bad base64", steps.clone(), step_with("@@not base64@@".into()), 400, "bad_base64"),
        ("not an image", steps.clone(), step_with(b64(b"just some text, no pixels")), 422, "invalid_image"),
        ("huge image header", steps.clone(), step_with(png_bomb_b64(100_000, 100_000)), 413, "image_too_large"),
        ("just over 4096 wide", steps.clone(), step_with(png_bomb_b64(4097, 8)), 413, "image_too_large"),
        ("body over the limit", steps.clone(), step_with("A".repeat(300 << 10)), 413, "payload_too_large"),
        (
            "unknown episode",
            "/v1/episodes/ep-nope/steps".into(),
            step_with(frame_b64(0)),
            404,
            "episode_not_found",
        ),
        ("rollback before any step", format!("/v1/episodes/{id}/rollback"), Vec::new(), 409, "no_checkpoint"),
        (
            "spl out of range",
            format!("/v1/episodes/{id}/finish"),
            br#"{"success": true, "spl": 2.0}"#.to_vec(),
            422,
            "invalid_field",
        ),
        ("unknown episode finish", "/v1/episodes/ep-nope/finish".into(), br#"{"success": true, "spl": 1.0}"#.to_vec(), 404, "episode_not_found"),
        ("unknown route", "/v1/nothing".into(), Vec::new(), 404, "not_found"),
    ];
    for (what, path, body, status, want) in table {
        assert_error(what, t.post_bytes(&path, &body), status, want);
    }

    assert_error(
        "unknown episode GET",
        t.get("/v1/episodes/ep-nope"),
        404,
        "episode_not_found",
    );
    assert_error(
        "unknown episode DELETE",
        t.delete("/v1/episodes/ep-nope"),
        404,
        "episode_not_found",
    );
    assert_error(
        "wrong method",
        t.call("PUT", "/v1/episodes"),
        405,
        "method_not_allowed",
    );

    // Authentication: missing, wrong, and wrong scheme are 401; public routes need no key.
    let no_key = t
        .raw("POST", "/v1/episodes")
        .send_string(r#"{"instruction": "go"}"#);
    assert_error("missing key", answer(no_key), 401, "unauthorized");
    let wrong = t
        .raw("GET", "/v1/model")
        .set("Authorization", "Bearer test-key-0124")
        .call();
    assert_error("wrong key", answer(wrong), 401, "unauthorized");
    let basic = t
        .raw("GET", "/v1/model")
        .set("Authorization", &format!("Basic {KEY}"))
        .call();
    assert_error("wrong scheme", answer(basic), 401, "unauthorized");
    assert_eq!(answer(t.raw("GET", "/healthz").call()).0, 200);

    // The frame limit: three frames fit, the fourth is refused and the history is unchanged.
    for i in 0..3 {
        t.step_ok(&id, i, 0.0, json!({"infer": false}));
    }
    assert_error(
        "frame limit",
        t.step(&id, 3, 0.0, json!({})),
        422,
        "frame_limit_exceeded",
    );
    let (_, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(view["frames"], 3);

    // A finished episode takes no more steps, rollbacks or finishes.
    let (status, _) = t.post(
        &format!("/v1/episodes/{id}/finish"),
        &json!({"success": false, "spl": 0.0}),
    );
    assert_eq!(status, 200);
    assert_error(
        "step after finish",
        t.step(&id, 0, 0.0, json!({})),
        409,
        "episode_finished",
    );
    assert_error(
        "rollback after finish",
        t.post_empty(&format!("/v1/episodes/{id}/rollback")),
        409,
        "episode_finished",
    );
    assert_error(
        "finish twice",
        t.post(
            &format!("/v1/episodes/{id}/finish"),
            &json!({"success": true, "spl": 1.0}),
        ),
        409,
        "episode_finished",
    );
}

fn answer(result: Result<ureq::Response, ureq::Error>) -> (u16, Value) {
    let r = match result {
        Ok(r) | Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("transport error: {e}"),
    };
    (r.status(), r.into_json().unwrap_or(Value::Null))
}

#[test]
fn garbage_never_gets_a_server_error() {
    let t = guarded_server();
    let id = t.create(json!({"instruction": "Walk to the window."}));
    let paths = [
        "/v1/episodes".to_string(),
        format!("/v1/episodes/{id}/steps"),
        format!("/v1/episodes/{id}/finish"),
        format!("/v1/episodes/{id}/rollback"),
        "/v1/episodes/%ff%fe/steps".to_string(),
    ];
    // A seeded generator of byte soup and near-miss JSON.
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let templates = [
        r#"{"image": "#,
        r#"{"image": "iVBORw0KGgo=", "pose": {"x": 1, "y": 2, "yaw": 3}}"#,
        r#"{"image": 7, "pose": []}"#,
        r#"{"success": "yes", "spl": null}"#,
        r#"{"instruction": "go", "detector": {"heads": [[-1, 2]], "window": 1e99, "patience": 1, "threshold": 1}}"#,
        r#"{"instruction": "go", "detector": {"heads": [[0, 0]], "window": 1, "patience": 1, "threshold": -1}}"#,
        r#"{"instruction": "go", "record_heads": "some"}"#,
        r#"[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[]]]]"#,
    ];
    for round in 0..40 {
        let mut body = templates[round % templates.len()].as_bytes().to_vec();
        for _ in 0..(next() % 24) {
            let at = (next() as usize) % (body.len() + 1);
            body.insert(at, (next() % 256) as u8);
        }
        for path in &paths {
            let (status, v) = t.post_bytes(path, &body);
            assert!(
                status < 500,
                "{path} answered {status} to {:?}: {v}",
                String::from_utf8_lossy(&body)
            );
            if status >= 400 {
                code(&v);
            }
        }
    }
}

#[test]
fn concurrent_steps_on_one_episode_and_a_full_queue() {
    // A deliberately slow worker (the documented `worker_delay` hook) holds each job 1.5 s, so the
    // concurrent requests below overlap whatever the machine's speed.
    let t = TestServer::start(ServeConfig {
        queue: 1,
        worker_delay: Duration::from_millis(1500),
        ..test_config()
    });
    let t = &t;

    let id = t.create(json!({"instruction": "Go left."}));
    let id = id.as_str();
    let statuses: Vec<(u16, Value)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|i| s.spawn(move || t.step(id, i, 0.0, json!({}))))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let ok = statuses.iter().filter(|(s, _)| *s == 200).count();
    let busy: Vec<_> = statuses.iter().filter(|(s, _)| *s == 409).collect();
    assert_eq!((ok, busy.len()), (1, 1), "{statuses:?}");
    assert_eq!(code(&busy[0].1), "episode_busy");
    let (_, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(view["frames"], 1, "the refused step left no trace");

    // One job runs, one waits in the queue of 1: of three concurrent steps at least one is refused.
    let ids: Vec<String> = (0..3)
        .map(|_| t.create(json!({"instruction": "Go right."})))
        .collect();
    let statuses: Vec<(u16, Value)> = std::thread::scope(|s| {
        let handles: Vec<_> = ids
            .iter()
            .map(|id| s.spawn(move || t.step(id, 5, 0.0, json!({}))))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let full: Vec<_> = statuses.iter().filter(|(s, _)| *s == 429).collect();
    assert!(!full.is_empty() && full.len() < 3, "{statuses:?}");
    assert!(
        statuses.iter().all(|(s, _)| *s == 200 || *s == 429),
        "{statuses:?}"
    );
    assert!(full.iter().all(|(_, v)| code(v) == "queue_full"));
}

#[test]
fn a_step_past_its_deadline_is_refused_and_leaves_no_trace() {
    let t = TestServer::start(ServeConfig {
        deadline: Duration::from_millis(300),
        worker_delay: Duration::from_millis(1200),
        ..test_config()
    });
    let id = t.create(json!({"instruction": "Stop at the table."}));
    assert_error(
        "deadline",
        t.step(&id, 0, 0.0, json!({})),
        503,
        "deadline_exceeded",
    );
    let (_, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(
        (view["frames"].as_u64(), view["next_step"].as_u64()),
        (Some(0), Some(0))
    );
}

#[test]
fn episode_limit_frees_finished_episodes_first() {
    let t = TestServer::start(ServeConfig {
        max_episodes: 2,
        ..test_config()
    });
    let a = t.create(json!({"instruction": "one"}));
    t.create(json!({"instruction": "two"}));
    assert_error(
        "third episode",
        t.post("/v1/episodes", &json!({"instruction": "three"})),
        429,
        "episode_limit_exceeded",
    );
    let (status, _) = t.post(
        &format!("/v1/episodes/{a}/finish"),
        &json!({"success": true, "spl": 1.0}),
    );
    assert_eq!(status, 200);
    t.create(json!({"instruction": "three"}));
    assert_error(
        "finished one was dropped",
        t.get(&format!("/v1/episodes/{a}")),
        404,
        "episode_not_found",
    );
}

#[test]
fn early_refusals_keep_the_connection_usable() {
    // 401 and 404 are decided before a handler would read the body; the server still reads it, so
    // the client's pooled keep-alive connection stays in sync (a transport error would panic).
    let t = guarded_server();
    let body = json!({"image": frame_b64(0), "pose": pose()});
    for i in 0..150 {
        let (status, v) = if i % 2 == 0 {
            answer(t.raw("POST", "/v1/episodes/ep-nope/steps").send_json(&body))
        } else {
            t.post("/v1/episodes/ep-nope/steps", &body)
        };
        assert_eq!(status, if i % 2 == 0 { 401 } else { 404 }, "{v}");
    }
}

#[test]
fn a_head_of_the_wrong_shape_is_422_naming_the_field() {
    let t = guarded_server();
    let heads = ["1"; 13].join(", ");
    let body = format!(
        r#"{{"instruction": "go", "detector": {{"heads": [[{heads}]], "window": 2, "patience": 1, "threshold": 1.0}}}}"#
    );
    let (status, v) = t.post_bytes("/v1/episodes", body.as_bytes());
    assert_error(
        "13 numbers for a head",
        (status, v.clone()),
        422,
        "invalid_body",
    );
    let message = v["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("`detector.heads[0]`: invalid length 13, expected a [layer, head] pair"),
        "{message}"
    );
    // JSON Schema's integers include 2.0: a count written so is taken.
    let (status, v) = t.post(
        "/v1/episodes",
        &json!({"instruction": "go", "detector": {"heads": [[0.0, 1.0]], "window": 2.0, "patience": 1, "threshold": 1}}),
    );
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["detector"]["heads"], json!([[0, 1]]));
}

#[test]
fn over_limit_bodies_are_answered_413_with_and_without_content_length() {
    let t = guarded_server(); // body limit 256 KiB
    let body = json!({"image": "A".repeat(10 << 20), "pose": pose()}).to_string();
    let url = t.url("/v1/episodes/ep-nope/steps");
    // ureq sends a byte slice with Content-Length, a reader without one (chunked); either way it
    // writes the whole 10 MiB before it reads, so it only sees the 413 if the server takes it all.
    let sized = ureq::post(&url)
        .set("Authorization", &format!("Bearer {KEY}"))
        .send_bytes(body.as_bytes());
    assert_error(
        "10 MiB with Content-Length",
        answer(sized),
        413,
        "payload_too_large",
    );
    let chunked = ureq::post(&url)
        .set("Authorization", &format!("Bearer {KEY}"))
        .send(std::io::Cursor::new(body.clone().into_bytes()));
    assert_error("10 MiB chunked", answer(chunked), 413, "payload_too_large");
    // The server is fine afterwards, on a fresh connection.
    let (status, _) = t.get("/healthz");
    assert_eq!(status, 200);
}
