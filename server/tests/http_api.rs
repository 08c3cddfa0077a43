//! The action API over loopback HTTP with the real embedded tiny model: a full episode along a real
//! R2R reference path and its log read back by `navheads study`, a detector that must fire and the rollback it triggers,
//! the one-time ban, `record_heads: all`, the OpenAPI document and the metrics.

mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::process::Command;

use common::{TestServer, code, test_config};
use navheads_heads::log::{ReadOptions, read_logs, read_sidecar};
use navheads_server::ServeConfig;
use navheads_server::api::{
    CreateEpisodeResponse, EpisodeResponse, RollbackResponse, StepResponse, routes,
};
use navheads_study::r2r::{R2rEpisode, read_episodes};
use serde_json::{Value, json};

fn parse<T: serde::de::DeserializeOwned>(v: Value) -> T {
    serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("{e}: {v}"))
}

/// The first episode of R2R val_seen (real instruction and reference path).
fn r2r_episode() -> R2rEpisode {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../shared/data/R2R_VLNCE_v1-3_preprocessed/val_seen/val_seen.json.gz"
    );
    read_episodes(path).unwrap().into_iter().next().unwrap()
}

fn study(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .arg("study")
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "navheads study {args:?}:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

#[test]
fn full_episode_and_its_log_read_back_by_the_study() {
    let logs = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    let t = TestServer::start(ServeConfig {
        log_dir: Some(logs.path().to_path_buf()),
        ..test_config()
    });
    let r2r = r2r_episode();

    let (status, model) = t.get("/v1/model");
    assert_eq!(status, 200, "{model}");
    assert_eq!(model["embedded_tiny"], true);
    let frame_bytes = model["frame_bytes"].as_u64().unwrap() as usize;
    assert!(frame_bytes > 0);

    let (status, created) = t.post(
        "/v1/episodes",
        &json!({"instruction": r2r.instruction, "source_episode_id": r2r.episode_id}),
    );
    assert_eq!(status, 201, "{created}");
    let created: CreateEpisodeResponse = parse(created);
    let id = created.episode_id.clone();
    assert!(created.ban_after_rollback);

    // Walk the reference path: one inference step per waypoint, a queued primitive after the first.
    let path = &r2r.reference_path;
    let pose = |p: &[f64; 3]| json!({"x": p[0], "y": p[1], "z": p[2], "yaw": 0.0});
    for (i, p) in path.iter().enumerate() {
        let body = json!({"image": common::frame_b64(i as u8), "pose": pose(p)});
        let (status, step) = t.post(&format!("/v1/episodes/{id}/steps"), &body);
        assert_eq!(status, 200, "{step}");
        let step: StepResponse = parse(step);
        assert_eq!(step.step, i as u64);
        let action = step.action.expect("an inference step has an action");
        assert!(!action.raw_text.is_empty());
        assert!(!action.fallback, "constrained decoding always parses");
        assert!(step.anomaly.is_some() && step.checkpoint.is_some());
        assert!(step.timing_ms.total >= step.timing_ms.llm);
        if i == 0 {
            let body = json!({"image": common::frame_b64(200), "pose": pose(p), "infer": false});
            let queued: StepResponse = parse(t.post(&format!("/v1/episodes/{id}/steps"), &body).1);
            assert_eq!(
                (queued.step, queued.frames),
                (1, 2),
                "no inference, step counter unchanged"
            );
            assert!(queued.action.is_none() && queued.anomaly.is_none());
        }
    }
    let n = path.len();
    let (status, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(status, 200);
    let view: EpisodeResponse = parse(view);
    assert_eq!(
        (view.next_step, view.frames, view.trace.len()),
        (n as u64, n + 1, n + 1)
    );
    assert_eq!(view.cache_bytes, (n + 1) * frame_bytes);

    let last = path[n - 1];
    let finish = json!({"success": true, "spl": 1.0, "ndtw": 0.9, "final_pose": pose(&last)});
    let (status, finished) = t.post(&format!("/v1/episodes/{id}/finish"), &finish);
    assert_eq!(status, 200, "{finished}");
    assert_eq!(
        (
            finished["steps"].as_u64(),
            finished["frames_posted"].as_u64()
        ),
        (Some(n as u64), Some(n as u64 + 1))
    );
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

    // The study's reader sees every step, its pose and the detector's matrices.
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
    assert_eq!(
        (ep.episode_id.as_str(), ep.reference_id()),
        (id.as_str(), r2r.episode_id.as_str())
    );
    assert_eq!(ep.instruction.as_deref(), Some(r2r.instruction.as_str()));
    assert_eq!((ep.success, ep.spl), (Some(true), Some(1.0)));
    assert_eq!(
        ep.steps.iter().map(|s| s.step).collect::<Vec<_>>(),
        (0..n).collect::<Vec<_>>()
    );
    let detector_heads: BTreeSet<_> = created.detector.heads.iter().copied().collect();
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
        assert!(s.action_prob.is_some_and(|p| p > 0.0 && p <= 1.0));
        // Position after step i's action = the pose of step i + 1 (the final pose after the last).
        assert_eq!(s.position, path[(i + 1).min(n - 1)]);
    }

    // And `navheads study` itself: labels against the R2R reference path, then H_tmp on SPL = 1.
    let labels = out.path().join("labels.jsonl");
    let episodes_file = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../shared/data/R2R_VLNCE_v1-3_preprocessed/val_seen/val_seen.json.gz"
    );
    let (logs_arg, labels_arg) = (logs.path().to_str().unwrap(), labels.to_str().unwrap());
    study(&[
        "label",
        "--episodes",
        episodes_file,
        "--logs",
        logs_arg,
        "--out",
        labels_arg,
    ]);
    let rows: Vec<Value> = std::fs::read_to_string(&labels)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), n);
    assert!(
        rows.iter()
            .all(|r| r["episode_id"] == id.as_str() && r.get("gt_label").is_some())
    );
    let htmp = out.path().join("htmp.json");
    study(&["htmp", "--logs", logs_arg, "--out", htmp.to_str().unwrap()]);
    let htmp: Value = serde_json::from_str(&std::fs::read_to_string(&htmp).unwrap()).unwrap();
    assert_eq!(
        htmp["ranking"].as_array().unwrap().len(),
        detector_heads.len(),
        "{htmp}"
    );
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
    let anomaly = |s: &StepResponse| s.anomaly.unwrap();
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

    // Free decoding cannot enforce a ban: it stays pending for the next constrained step.
    let id =
        t.create(json!({"instruction": "Turn around and leave the room.", "detector": detector}));
    let first: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({})));
    t.step_ok(&id, 2, 1.0, json!({}));
    let (status, _) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!(status, 200);
    let free: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({"decoding": "free"})));
    assert_eq!(free.banned_answer, None);
    let constrained: StepResponse = parse(t.step_ok(&id, 1, 0.0, json!({})));
    let answer = first.action.unwrap().raw_text;
    assert_eq!(constrained.banned_answer.as_deref(), Some(answer.as_str()));
    assert_ne!(constrained.action.unwrap().raw_text, answer);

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
        ("get", routes::INDEX),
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
        ("get", routes::EPISODES),
        ("get", routes::EVENTS),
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

    // With a key: bearer on every /v1 route and its 401, none on the service routes.
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );
    for (method, path) in &expected {
        let op = &doc["paths"][path][method];
        let v1 = path.starts_with("/v1/");
        assert_eq!(op["security"].is_array(), v1, "{method} {path}");
        assert_eq!(op["responses"]["401"].is_object(), v1, "{method} {path}");
    }
    // Every error code a step can send is listed under its status.
    let step = &doc["paths"][routes::STEPS]["post"]["responses"];
    for code in [
        "bad_base64",
        "image_too_large",
        "queue_full",
        "deadline_exceeded",
    ] {
        let status = navheads_server::api::ErrorCode::ALL
            .iter()
            .find(|c| c.as_str() == code)
            .unwrap()
            .status();
        let listed = step[status.to_string()]["description"].as_str().unwrap();
        assert!(
            listed.contains(&format!("`{code}`")),
            "{code} under {status}: {listed}"
        );
    }
    // Episode creation links to every route that takes its id.
    let links = doc["paths"][routes::EPISODES]["post"]["responses"]["201"]["links"]
        .as_object()
        .unwrap();
    let operations: BTreeSet<&str> = doc["paths"]
        .as_object()
        .unwrap()
        .values()
        .flat_map(|ops| ops.as_object().unwrap().values())
        .filter_map(|op| op["operationId"].as_str())
        .collect();
    assert_eq!(links.len(), 5);
    for link in links.values() {
        assert!(
            operations.contains(link["operationId"].as_str().unwrap()),
            "{link}"
        );
        assert_eq!(link["parameters"]["id"], "$response.body#/episode_id");
    }
    // The bounds the validators enforce are in the schemas, the model's among them.
    let create = &schemas["CreateEpisodeRequest"]["properties"];
    assert_eq!(create["instruction"]["maxLength"], 4000);
    assert_eq!(create["instruction"]["minLength"], 1);
    let detector = &schemas["DetectorConfig"]["properties"];
    assert_eq!(detector["window"]["maximum"], 1000);
    let (_, model) = t.get(routes::MODEL);
    let layers = model["config"]["llm"]["layers"].as_u64();
    let pair = &detector["heads"]["items"]["prefixItems"];
    assert_eq!(
        pair[0]["maximum"].as_u64().map(|m| m + 1),
        layers,
        "{model}"
    );
    // `extra` is flattened, so the finish schema is an allOf of the fields and a free object.
    let spl = schemas["FinishRequest"]["allOf"]
        .as_array()
        .unwrap()
        .iter()
        .find_map(|part| part["properties"].get("spl"))
        .unwrap();
    assert_eq!(
        (spl["minimum"].as_f64(), spl["maximum"].as_f64()),
        (Some(0.0), Some(1.0))
    );
    assert_eq!(
        schemas["StepRequest"]["properties"]["image"]["format"],
        "byte"
    );
}

#[test]
fn the_front_door_sends_a_browser_to_the_dashboard_and_a_client_to_the_routes() {
    let t = TestServer::start(ServeConfig {
        api_key: Some("k".into()),
        ..test_config()
    });
    let no_redirects = ureq::AgentBuilder::new().redirects(0).build();
    let firefox = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8";
    let browser = no_redirects
        .get(&t.url(routes::INDEX))
        .set("Accept", firefox)
        .call()
        .unwrap();
    assert_eq!(browser.status(), 303);
    assert_eq!(browser.header("Location"), Some(routes::UI));
    assert_eq!(browser.header("Vary"), Some("accept"));
    let (status, page) = t.get_text(routes::UI);
    assert_eq!(status, 200);
    assert!(page.contains("<html"), "{page}");

    for accept in [None, Some("application/json"), Some("*/*")] {
        let mut req = no_redirects.get(&t.url(routes::INDEX));
        if let Some(accept) = accept {
            req = req.set("Accept", accept);
        }
        let answer = req.call().unwrap();
        assert_eq!(answer.status(), 200, "{accept:?}");
        assert_eq!(answer.content_type(), "application/json", "{accept:?}");
        assert_eq!(answer.header("Vary"), Some("accept"));
    }
    let (status, index) = t
        .raw("GET", routes::INDEX)
        .call()
        .map(|r| (r.status(), r.into_json::<Value>().unwrap()))
        .unwrap();
    assert_eq!(status, 200, "public, no key needed");
    let index: navheads_server::api::ServiceIndex = parse(index);
    assert_eq!(
        (
            index.ui.as_str(),
            index.openapi.as_str(),
            index.version.as_str()
        ),
        (routes::UI, routes::OPENAPI, "1")
    );
    assert_eq!(index.name, "navheads HTTP action API");

    // The index is the document's operations, then the dashboard; it says which need the key.
    let (_, doc) = t.get(routes::OPENAPI);
    let mut documented: Vec<(String, String, bool)> = doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(path, ops)| {
            ops.as_object().unwrap().iter().map(move |(method, op)| {
                (
                    method.to_uppercase(),
                    path.clone(),
                    op.get("security").is_some(),
                )
            })
        })
        .collect();
    documented.push(("GET".into(), routes::UI.into(), false));
    let listed: Vec<(String, String, bool)> = index
        .routes
        .iter()
        .map(|r| (r.method.clone(), r.path.clone(), r.auth))
        .collect();
    assert_eq!(listed, documented);
    for (method, path, auth) in [
        ("GET", routes::UI, false),
        ("GET", routes::OPENAPI, false),
        ("GET", routes::METRICS, false),
        ("GET", routes::MODEL, true),
        ("POST", routes::STEPS, true),
    ] {
        let route = index
            .routes
            .iter()
            .find(|r| r.method == method && r.path == path)
            .unwrap_or_else(|| panic!("{method} {path} missing from the index"));
        assert_eq!(route.auth, auth, "{method} {path}");
        assert!(!route.summary.is_empty(), "{method} {path}");
    }
    // Every route it lists is served.
    for route in &index.routes {
        let concrete = routes::episode_path(&route.path, "no-such-episode");
        let (status, _) = t.call(&route.method, &concrete);
        assert!(
            status != 404 || concrete.contains("no-such-episode"),
            "{} {} is listed but not routed",
            route.method,
            route.path
        );
        assert_ne!(status, 405, "{} {}", route.method, route.path);
    }
}

#[test]
fn openapi_document_of_an_open_server_declares_no_security() {
    let t = TestServer::start(test_config());
    let (status, doc) = t.get(routes::OPENAPI);
    assert_eq!(status, 200);
    assert!(
        doc["components"].get("securitySchemes").is_none(),
        "{}",
        doc["components"]
    );
    let text = doc.to_string();
    assert!(
        !text.contains("\"security\""),
        "no operation may ask for a key"
    );
    assert!(!text.contains("`unauthorized`"), "no route can answer 401");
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
