//! The action API over loopback HTTP with the real embedded tiny model: a full episode and its log
//! read back as `navheads study` reads it, a detector that must fire and the rollback it triggers,
//! the one-time ban, `record_heads: all`, the OpenAPI document and the metrics.

mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;

use common::{TestServer, code, test_config};
use navheads_heads::ActionName;
use navheads_heads::log::{ReadOptions, read_logs, read_sidecar};
use navheads_server::ServeConfig;
use navheads_server::api::{
    CreateEpisodeResponse, EpisodeResponse, RollbackResponse, StepResponse, routes,
};
use serde_json::{Value, json};

fn parse<T: serde::de::DeserializeOwned>(v: Value) -> T {
    serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("{e}: {v}"))
}

#[test]
fn full_episode_and_its_log_read_back_by_the_study() {
    let logs = tempfile::tempdir().unwrap();
    let t = TestServer::start(ServeConfig {
        log_dir: Some(logs.path().to_path_buf()),
        ..test_config()
    });

    let (status, model) = t.get("/v1/model");
    assert_eq!(status, 200, "{model}");
    assert_eq!(model["embedded_tiny"], true);
    assert!(model["frame_bytes"].as_u64().unwrap() > 0);

    let (status, created) = t.post(
        "/v1/episodes",
        &json!({"instruction": "Walk past the sofa and stop at the door."}),
    );
    assert_eq!(status, 201, "{created}");
    let created: CreateEpisodeResponse = parse(created);
    let id = created.episode_id.clone();
    assert!(created.ban_after_rollback);

    let mut poses = Vec::new();
    for i in 0..4u8 {
        let step: StepResponse = parse(t.step_ok(&id, i, f64::from(i), json!({})));
        assert_eq!(step.step, u64::from(i));
        assert_eq!(step.frames, usize::from(i) + 1);
        let action = step.action.expect("an inference step has an action");
        assert!(!action.raw_text.is_empty());
        assert!(!action.fallback, "constrained decoding always parses");
        assert!(step.anomaly.is_some());
        assert!(step.timing_ms.total >= step.timing_ms.llm);
        poses.push(f64::from(i));
    }
    // A queued primitive: the frame joins the history, no inference, step counter unchanged.
    let queued: StepResponse = parse(t.step_ok(&id, 9, 4.0, json!({"infer": false})));
    assert_eq!((queued.step, queued.frames), (4, 5));
    assert!(queued.action.is_none() && queued.anomaly.is_none());

    let (status, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(status, 200);
    let view: EpisodeResponse = parse(view);
    assert_eq!((view.next_step, view.frames, view.trace.len()), (4, 5, 5));
    assert_eq!(
        view.cache_bytes,
        5 * model["frame_bytes"].as_u64().unwrap() as usize
    );

    let (status, finished) = t.post(
        &format!("/v1/episodes/{id}/finish"),
        &json!({"success": true, "spl": 0.8, "ndtw": 0.7}),
    );
    assert_eq!(status, 200, "{finished}");
    assert_eq!(finished["steps"], 4);
    assert_eq!(finished["frames_posted"], 5);
    let log_path = PathBuf::from(finished["log_path"].as_str().unwrap());
    assert_eq!(log_path, logs.path().join(format!("{id}.jsonl")));

    // Finished: frames freed, no more steps.
    let (_, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(
        (view["status"].as_str(), view["cache_bytes"].as_u64()),
        (Some("finished"), Some(0))
    );
    let (status, err) = t.step(&id, 0, 0.0, json!({}));
    assert_eq!((status, code(&err)), (409, "episode_finished"));

    let opts = ReadOptions {
        heads: None,
        matrices: true,
    };
    let episodes: Vec<_> = read_logs(&[logs.path().to_path_buf()], None, opts)
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(episodes.len(), 1);
    let ep = &episodes[0];
    assert_eq!(ep.episode_id, id);
    assert_eq!(
        ep.instruction.as_deref(),
        Some("Walk past the sofa and stop at the door.")
    );
    assert_eq!((ep.success, ep.spl), (Some(true), Some(0.8)));
    assert_eq!(
        ep.steps.iter().map(|s| s.step).collect::<Vec<_>>(),
        vec![0, 1, 2, 3]
    );
    let detector_heads: BTreeSet<_> = created
        .detector
        .heads
        .iter()
        .map(|[l, h]| (*l, *h))
        .collect();
    for (i, s) in ep.steps.iter().enumerate() {
        assert_eq!(
            s.heads.keys().copied().collect::<BTreeSet<_>>(),
            detector_heads
        );
        assert!(
            s.heads
                .values()
                .all(|h| h.matrix.as_ref().is_some_and(|m| m.frames == 8))
        );
        assert!(matches!(
            s.action,
            ActionName::Forward | ActionName::TurnLeft | ActionName::TurnRight | ActionName::Stop
        ));
        assert!(s.action_prob.is_some_and(|p| p > 0.0 && p <= 1.0));
        // The study takes the next step's pose as the position after a step's action.
        if i + 1 < poses.len() {
            assert_eq!(s.position[0], poses[i + 1]);
        }
    }
}

#[test]
fn detector_fires_at_the_predicted_step_and_rollback_restores_the_checkpoint() {
    let t = TestServer::start(test_config());
    // W = 1, P = 2, τ = 0.001 (heads requires τ > 0), above: step 0 is warm-up (R_t null, checkpoint 0); from step 1 on R_t > 0
    // always holds, so the alarm fires when consecutive reaches P at step W + P − 1 = 2.
    let id = t.create(json!({
        "instruction": "Go up the stairs and wait at the top.",
        "detector": {"heads": [[1, 0], [0, 3]], "window": 1, "patience": 2, "threshold": 0.001, "direction": "above"},
    }));
    let mut steps: Vec<StepResponse> = Vec::new();
    for i in 0..3u8 {
        steps.push(parse(t.step_ok(&id, i * 40, f64::from(i), json!({}))));
    }
    let anomaly = |s: &StepResponse| s.anomaly.clone().unwrap();
    assert_eq!(anomaly(&steps[0]).r_t, None);
    assert_eq!(
        (anomaly(&steps[1]).consecutive, anomaly(&steps[1]).fired),
        (1, false)
    );
    let fired = anomaly(&steps[2]);
    assert!(fired.fired && fired.consecutive == 2, "{fired:?}");
    assert_eq!(serde_json::to_value(fired.state).unwrap(), "anomaly");
    let checkpoint = steps[2].checkpoint.clone().unwrap();
    assert_eq!(
        (checkpoint.step, checkpoint.frames, checkpoint.pose.x),
        (0, 1, 0.0)
    );
    // Three-frame history after step 2, one queued primitive on top.
    t.step_ok(&id, 99, 2.5, json!({"infer": false}));

    let (status, back) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!(status, 200, "{back}");
    let back: RollbackResponse = parse(back);
    assert_eq!(back.checkpoint, checkpoint);
    assert_eq!((back.next_step, back.frames), (1, 1));
    let (_, view) = t.get(&format!("/v1/episodes/{id}"));
    let view: EpisodeResponse = parse(view);
    assert_eq!((view.next_step, view.frames), (1, 1));

    // The buffer is back to [E_0]: the next step's R_t is E_t / (E_0 + ε), not E_t / (E_2 + ε),
    // and the suspicious count restarted.
    let (e0, e2) = (anomaly(&steps[0]).e_t, anomaly(&steps[2]).e_t);
    assert_ne!(
        e0, e2,
        "precondition: the tiny model's entropies differ between frames"
    );
    let after: StepResponse = parse(t.step_ok(&id, 7, 0.0, json!({})));
    assert_eq!((after.step, after.frames), (1, 2));
    let a = after.anomaly.unwrap();
    let expected = a.e_t / (e0 + 1e-6);
    assert!(
        (a.r_t.unwrap() - expected).abs() <= 1e-12 * expected,
        "{a:?} vs {expected}"
    );
    assert_eq!((a.consecutive, a.fired), (1, false));
}

#[test]
fn the_checkpoint_answer_is_banned_once_after_rollback() {
    let t = TestServer::start(test_config());
    let detector = json!({"heads": [[1, 1]], "window": 1, "patience": 1, "threshold": 0.001});
    let id =
        t.create(json!({"instruction": "Turn around and leave the room.", "detector": detector}));
    // Step 0 is the warm-up step and stays the checkpoint; step 1 fires at once (P = 1).
    let first: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({})));
    let second: StepResponse = parse(t.step_ok(&id, 2, 1.0, json!({})));
    assert!(second.anomaly.unwrap().fired);
    let checkpoint_answer = first.action.unwrap().raw_text;

    let (status, back) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!(status, 200, "{back}");
    assert_eq!(
        back["banned_answer"].as_str(),
        Some(checkpoint_answer.as_str())
    );

    // The same frame as the checkpoint step: without the ban greedy decoding repeats its answer.
    let banned: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({})));
    assert_eq!(
        banned.banned_answer.as_deref(),
        Some(checkpoint_answer.as_str())
    );
    assert_ne!(banned.action.unwrap().raw_text, checkpoint_answer);

    // Once: the step after that may give the answer again, and carries no ban.
    let free: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({})));
    assert_eq!(free.banned_answer, None);

    // An episode that opts out gets no ban.
    let id = t.create(json!({"instruction": "Turn around and leave the room.", "detector": detector, "ban_after_rollback": false}));
    t.step_ok(&id, 1, 0.0, json!({}));
    t.step_ok(&id, 2, 1.0, json!({}));
    let (_, back) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert!(back.get("banned_answer").is_none(), "{back}");
    let again: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({})));
    assert_eq!(again.banned_answer, None);
}

#[test]
fn record_all_heads_writes_a_sidecar_and_refuses_rollback() {
    let logs = tempfile::tempdir().unwrap();
    let t = TestServer::start(ServeConfig {
        log_dir: Some(logs.path().to_path_buf()),
        ..test_config()
    });
    let id = t.create(json!({"instruction": "Go to the kitchen.", "record_heads": "all"}));
    let step = t.step_ok(&id, 3, 0.0, json!({"return_attention": true}));
    // The answer carries only the detector's heads, not all of them.
    let attention = &step["attention"];
    assert_eq!(attention["heads"].as_array().unwrap().len(), 3);
    assert_eq!(attention["frames"], 8);
    let tokens = attention["tokens"].as_u64().unwrap() as usize;
    assert_eq!(attention["values"][0][7].as_array().unwrap().len(), tokens);
    t.step_ok(&id, 4, 1.0, json!({}));
    let (status, err) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!((status, code(&err)), (409, "rollback_not_supported"));
    let (status, _) = t.post(
        &format!("/v1/episodes/{id}/finish"),
        &json!({"success": false, "spl": 0.0}),
    );
    assert_eq!(status, 200);

    let sidecar = read_sidecar(logs.path().join(format!("{id}.heads.safetensors"))).unwrap();
    assert_eq!(
        sidecar.heads.len(),
        2 * 4,
        "every head of the 2-layer, 4-head tiny model"
    );
    assert_eq!(
        sidecar.steps.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
        vec![0, 1]
    );
    let opts = ReadOptions {
        heads: None,
        matrices: true,
    };
    let ep = read_logs(&[logs.path().join(format!("{id}.jsonl"))], None, opts)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    assert_eq!(ep.steps[1].heads.len(), 8);
    assert!(ep.steps[1].heads.values().all(|h| h.matrix.is_some()));
}

#[test]
fn openapi_document_validates_and_lists_every_route() {
    let t = TestServer::start(ServeConfig {
        api_key: Some("k".into()),
        ..test_config()
    });
    let (status, doc) = t
        .raw("GET", routes::OPENAPI)
        .call()
        .map(|r| (r.status(), r.into_json::<Value>().unwrap()))
        .unwrap();
    assert_eq!(status, 200, "public, no key needed");
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    let listed: BTreeSet<(String, String)> = doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(path, ops)| {
            ops.as_object()
                .unwrap()
                .keys()
                .map(move |m| (m.clone(), path.clone()))
        })
        .collect();
    let expected: BTreeSet<(String, String)> = [
        ("get", routes::HEALTHZ),
        ("get", routes::READYZ),
        ("get", routes::METRICS),
        ("get", routes::OPENAPI),
        ("get", routes::MODEL),
        ("post", routes::EPISODES),
        ("get", routes::EPISODE),
        ("delete", routes::EPISODE),
        ("post", routes::STEPS),
        ("post", routes::ROLLBACK),
        ("post", routes::FINISH),
    ]
    .into_iter()
    .map(|(m, p)| (m.to_string(), p.to_string()))
    .collect();
    assert_eq!(listed, expected);

    // Every operation answers something, every $ref resolves, every route really exists.
    let schemas = doc["components"]["schemas"].as_object().unwrap();
    let mut refs = Vec::new();
    collect_refs(&doc, &mut refs);
    assert!(refs.len() > 20);
    for r in refs {
        let name = r
            .strip_prefix("#/components/schemas/")
            .unwrap_or_else(|| panic!("unexpected ref {r}"));
        assert!(schemas.contains_key(name), "dangling $ref {r}");
    }
    for (method, path) in &expected {
        assert!(
            !doc["paths"][path][method]["responses"]
                .as_object()
                .unwrap()
                .is_empty()
        );
        let concrete = routes::episode_path(path, "no-such-episode");
        let (status, _) = t.call(&method.to_uppercase(), &concrete);
        assert_ne!(status, 405, "{method} {path} is documented but not routed");
    }
    for name in [
        "StepRequest",
        "StepResponse",
        "ErrorBody",
        "ErrorCode",
        "Pose",
        "Anomaly",
        "Checkpoint",
        "Attention",
    ] {
        assert!(schemas.contains_key(name), "schema {name} missing");
    }
}

fn collect_refs(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(map) => {
            for (k, v) in map {
                match (k.as_str(), v) {
                    ("$ref", Value::String(r)) => out.push(r.clone()),
                    _ => collect_refs(v, out),
                }
            }
        }
        Value::Array(items) => items.iter().for_each(|v| collect_refs(v, out)),
        _ => {}
    }
}

#[test]
fn metrics_count_requests_stages_and_anomalies() {
    let t = TestServer::start(test_config());
    let id = t.create(json!({
        "instruction": "Walk forward.",
        "detector": {"heads": [[0, 0]], "window": 1, "patience": 1, "threshold": 0.001},
    }));
    t.step_ok(&id, 0, 0.0, json!({}));
    t.step_ok(&id, 1, 0.0, json!({}));
    let (status, _) = t.get("/v1/episodes/nope");
    assert_eq!(status, 404);
    let (status, text) = t.get_text(routes::METRICS);
    assert_eq!(status, 200);
    for needle in [
        "navheads_http_requests_total{method=\"POST\",route=\"/v1/episodes/{id}/steps\",status=\"200\"} 2",
        "navheads_http_requests_total{method=\"GET\",route=\"/v1/episodes/{id}\",status=\"404\"} 1",
        "navheads_stage_duration_seconds_count{stage=\"llm\"} 2",
        "navheads_stage_duration_seconds_count{stage=\"queue\"} 2",
        "navheads_inference_steps_total 2",
        "navheads_anomalies_fired_total 1",
        "navheads_active_episodes 1",
        "navheads_cached_frames 2",
        "navheads_queue_depth 0",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in\n{text}");
    }
}
