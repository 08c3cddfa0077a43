//! `navheads study export-mcap` on a real server's log: an episode with a forced alarm and a
//! rollback, exported and read back with the PyPI `mcap` reader (`record/tests/read_mcap.py`;
//! `scripts/test.sh` installs it).

mod common;

use std::process::Command;

use common::{TestServer, test_config};
use navheads_record::pypi::read_back;
use serde_json::json;

#[test]
fn a_logged_episode_exports_to_mcap_that_the_python_reader_reads() {
    let logs = tempfile::tempdir().unwrap();
    let t = TestServer::start(navheads_server::ServeConfig {
        log_dir: Some(logs.path().to_path_buf()),
        ..test_config()
    });
    // W = 1, P = 2, τ = 0.001: the alarm fires at step 2; the rollback returns to step 0.
    let id = t.create(json!({
        "instruction": "Walk past the sofa and stop at the door.",
        "detector": {"heads": [[1, 0], [0, 3]], "window": 1, "patience": 2, "threshold": 0.001},
    }));
    for i in 0..3u8 {
        t.step_ok(&id, i, f64::from(i), json!({}));
    }
    let (status, _) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!(status, 200);
    t.step_ok(&id, 9, 0.5, json!({}));
    let (status, finished) = t.post(
        &format!("/v1/episodes/{id}/finish"),
        &json!({"success": true, "spl": 0.5}),
    );
    assert_eq!(status, 200, "{finished}");
    let log = finished["log_path"].as_str().unwrap();

    let mcap = logs.path().join("episode.mcap");
    let run = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .args(["study", "export-mcap", "--log", log, "--out"])
        .arg(&mcap)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains(&id), "{stdout}");

    let read = read_back(&mcap);
    let channels: Vec<(String, String, u64)> = read["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert_eq!(c["message_encoding"], "json");
            assert_eq!(c["schema_encoding"], "jsonschema");
            assert_eq!(c["schema"], c["schema_title"]);
            (
                c["topic"].as_str().unwrap().to_string(),
                c["schema"].as_str().unwrap().to_string(),
                c["count"].as_u64().unwrap(),
            )
        })
        .collect();
    let expected = [
        ("/navheads/action", "navheads.Action", 4),
        ("/navheads/anomaly", "navheads.Anomaly", 1),
        ("/navheads/detector", "navheads.Detector", 4),
        ("/navheads/pose", "foxglove.PoseInFrame", 4),
        ("/navheads/rollback", "navheads.Rollback", 1),
    ]
    .map(|(t, s, n)| (t.to_string(), s.to_string(), n));
    assert_eq!(channels, expected, "{read:#}");
    assert_eq!(read["message_count"], 14);
    assert_eq!(read["log_time_ordered"], true);
    let first = &read["first_message"];
    assert_eq!(first["/navheads/rollback"]["to_step"], 0);
    assert_eq!(first["/navheads/rollback"]["pose"]["x"], 0.0);
    assert_eq!(first["/navheads/detector"]["threshold"], 0.001);
    assert_eq!(first["/navheads/anomaly"]["step"], 2);
    assert_eq!(first["/navheads/action"]["fallback"], false);
    // One log record per second (--step-s defaults to 1): four steps and a rollback, 0 s to 4 s.
    assert_eq!(read["first_log_time"].as_u64(), Some(0));
    assert_eq!(read["last_log_time"].as_u64(), Some(4_000_000_000));
}

#[test]
fn export_names_a_file_that_is_not_our_log() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(&bad, "{\"episode_id\": \"1\", \"step\": 0}\n").unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .args(["study", "export-mcap", "--log"])
        .arg(&bad)
        .arg("--out")
        .arg(dir.path().join("x.mcap"))
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("bad.jsonl line 1"), "{stderr}");
}
