//! `navheads-lab demo` end to end, as a user runs it: an in-process server on the embedded tiny
//! model, a forced anomaly, the rollback, the printed steps, the files it writes and its
//! `--record` file.

use std::process::Command;

use navheads_record::pypi::read_back;

const BIN: &str = env!("CARGO_BIN_EXE_navheads-lab");

#[test]
fn demo_rolls_back_on_a_forced_anomaly_and_writes_its_figures() {
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("episode.mcap");
    let run = Command::new(BIN)
        .args([
            "demo",
            "--force-anomaly-at",
            "2",
            "--policy",
            "pursuit",
            "--out",
        ])
        .arg(out.path())
        .arg("--record")
        .arg(&mcap)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stdout}\n{stderr}");
    // W = 1, P = 2: step 2 fires, the robot drives back to step 0's pose, the server restores it,
    // step 1 is asked again and the forced detector fires once more at step 2.
    assert!(stdout.contains("W = 1, P = 2, τ = 0"), "{stdout}");
    assert_eq!(stdout.matches("FIRED").count(), 2, "{stdout}");
    assert!(stdout.contains("ROLLBACK: drove"), "{stdout}");
    assert!(stdout.contains("back to step 0's pose"), "{stdout}");
    assert!(stdout.contains("1 rollback(s)"), "{stdout}");
    assert!(stdout.contains("policy: pursuit"), "{stdout}");
    for file in ["map.png", "r_t.png"] {
        let img = image::open(out.path().join(file)).unwrap();
        assert!(img.width() >= 800, "{file}");
    }
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("trace.json")).unwrap())
            .unwrap();
    let events: Vec<&str> = trace
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["event"].as_str().unwrap())
        .collect();
    assert_eq!(
        &events[..5],
        ["step", "step", "step", "rollback", "step"],
        "{events:?}"
    );
    assert_eq!(events.last(), Some(&"finish"));
    let logs: Vec<_> = std::fs::read_dir(out.path().join("logs"))
        .unwrap()
        .collect();
    assert_eq!(logs.len(), 1);
    recording_holds_the_episode(&mcap, &stdout);
}

/// `--record`: the same episode read back with the PyPI `mcap` reader (`record/tests/read_mcap.py`;
/// `scripts/test.sh` installs it): five answers, two alarms, one rollback.
fn recording_holds_the_episode(mcap: &std::path::Path, stdout: &str) {
    let read = read_back(mcap);
    let count = |topic: &str| {
        read["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("no channel {topic}: {read:#}"))
    };
    for (topic, schema) in [
        ("/navheads/pose", "foxglove.PoseInFrame"),
        ("/navheads/camera", "foxglove.CompressedImage"),
        ("/navheads/costmap", "foxglove.Grid"),
        ("/navheads/action", "navheads.Action"),
        ("/navheads/detector", "navheads.Detector"),
        ("/navheads/anomaly", "navheads.Anomaly"),
        ("/navheads/rollback", "navheads.Rollback"),
    ] {
        let c = count(topic);
        assert_eq!(
            (c["schema"].as_str(), c["schema_title"].as_str()),
            (Some(schema), Some(schema))
        );
        assert_eq!(
            (
                c["message_encoding"].as_str(),
                c["schema_encoding"].as_str()
            ),
            (Some("json"), Some("jsonschema"))
        );
    }
    let n = |topic: &str| count(topic)["count"].as_u64().unwrap();
    assert_eq!(n("/navheads/camera"), 5, "one frame per VLA request");
    assert_eq!(n("/navheads/action"), 5);
    assert_eq!(n("/navheads/detector"), 5);
    assert_eq!(n("/navheads/anomaly"), 2);
    assert_eq!(n("/navheads/rollback"), 1);
    assert!(n("/navheads/costmap") >= 1);
    // What the demo said it recorded is what the reader found.
    let line = stdout
        .lines()
        .find(|l| l.starts_with("recorded "))
        .unwrap_or_else(|| panic!("{stdout}"));
    for c in read["channels"].as_array().unwrap() {
        let said = format!("{} {}", c["topic"].as_str().unwrap(), c["count"]);
        assert!(line.contains(&said), "{said} not in {line}");
    }
    assert_eq!(read["log_time_ordered"], true);
    let first = &read["first_message"];
    assert_eq!(first["/navheads/camera"]["format"], "png");
    assert_eq!(first["/navheads/costmap"]["column_count"], 128);
    assert_eq!(first["/navheads/costmap"]["cell_size"]["x"], 0.05);
    assert_eq!(first["/navheads/rollback"]["to_step"], 0);
    assert_eq!(first["/navheads/pose"]["frame_id"], "odom");
}

/// With the shipped actor, a rollback drives at most 1.5× the path it undoes and touches nothing.
/// Seeds 3 and 7 are the worst without the turns in place (5.2× looping round the checkpoint, and
/// never reaching it); both the default `retrace` and `direct` are checked.
#[test]
fn rollbacks_with_the_shipped_actor_are_short() {
    for (seed, path) in [("3", "retrace"), ("7", "retrace"), ("7", "direct")] {
        let out = tempfile::tempdir().unwrap();
        let run = Command::new(BIN)
            .args(["demo", "--force-anomaly-at", "4", "--terrain-seed", seed])
            .args(["--rollback-path", path, "--out"])
            .arg(out.path())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(run.status.success(), "{stdout}");
        assert!(stdout.contains("policy: the shipped actor"), "{stdout}");
        assert!(!stdout.contains("TOUCHED"), "seed {seed} {path}: {stdout}");
        let line = stdout
            .lines()
            .find(|l| l.contains("ROLLBACK: drove"))
            .unwrap_or_else(|| panic!("seed {seed} {path}: no rollback finished\n{stdout}"));
        // "…, 1.02× the 1.96 m driven from it to the alarm; …"
        let ratio: f64 = line
            .split('×')
            .next()
            .and_then(|head| head.rsplit(' ').next())
            .and_then(|r| r.parse().ok())
            .unwrap_or_else(|| panic!("no ratio in {line}"));
        assert!(ratio <= 1.5, "seed {seed} {path}: {line}");
    }
}

#[test]
fn demo_names_bad_arguments() {
    for (args, says) in [
        (
            &["demo", "--force-anomaly-at", "0"][..],
            "--force-anomaly-at",
        ),
        (&["demo", "--max-steps", "0"][..], "--max-steps"),
        (&["demo", "--max-sim-s=-1"][..], "--max-sim-s"),
        (
            &["demo", "--rollback-path", "around"][..],
            "direct or retrace",
        ),
        (
            &["demo", "--policy", "/nonexistent.safetensors"][..],
            "/nonexistent.safetensors",
        ),
        (&["demo", "--vla-episode", "test"][..], "SPLIT:INDEX"),
        (
            &["demo", "--vla-episode", "dev:3"][..],
            "train, val or test",
        ),
        (&["demo", "--vla-episode", "test:x"][..], "whole number"),
        (&["demo", "--deviation", "push"][..], "--vla-episode"),
        (
            &["demo", "--vla-episode", "test:1", "--force-anomaly-at", "3"][..],
            "--force-anomaly-at",
        ),
    ] {
        let out = tempfile::tempdir().unwrap();
        let run = Command::new(BIN)
            .args(args)
            .arg("--out")
            .arg(out.path())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success(), "{args:?}");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    }
}

fn landmark_demo(index: u32, out: &std::path::Path) -> (String, serde_json::Value) {
    landmark_demo_of("vla-tiny", &[], index, out)
}

/// The landmark mode on committed checkpoint `name` with its `detector.json`, the expert driving,
/// on test episode `index` of the worlds `worlds` names (`vla-data`'s flags).
fn landmark_demo_of(
    name: &str,
    worlds: &[&str],
    index: u32,
    out: &std::path::Path,
) -> (String, serde_json::Value) {
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(name);
    let run = Command::new(BIN)
        .args(["demo", "--vla-episode", &format!("test:{index}")])
        .args(worlds)
        .args([
            "--deviation",
            "mixed",
            "--expert-drives",
            "--max-steps",
            "40",
            "--model",
        ])
        .arg(&model)
        .arg("--detector")
        .arg(model.join("detector.json"))
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let outcome =
        serde_json::from_str(&std::fs::read_to_string(out.join("outcome.json")).unwrap()).unwrap();
    (stdout, outcome)
}

/// The landmark mode on the committed VLA (`lab/models/vla-tiny`) with the study's detector
/// (`detector.json`, the sweep's K = 9, W = 10, P = 10, τ = 1.00107 below) on fixed test seeds,
/// the expert driving and the model's attention watched, as in the study's `watch` logs. A
/// pushed episode (test 3, push before step 9) raises the alarm at step 25, 16 steps after the
/// push (the study's mean delay on the test split is 17.9 steps), and the rollback returns it to
/// the checkpoint of step 15; a clean short episode (test 4) ends at the goal with no alarm. A
/// clean long episode (test 2) is alarmed at the same step 25: what the detector keys on is how
/// long the episode has run (study/README.md#the-trained-vla), and this test keeps that on record.
#[test]
fn the_landmark_mode_runs_the_studys_detector_on_the_trained_vla() {
    let out = tempfile::tempdir().unwrap();
    let pushed = out.path().join("pushed");
    let (stdout, outcome) = landmark_demo(3, &pushed);
    assert!(stdout.contains("deviation: Push { at_step: 9"), "{stdout}");
    assert!(stdout.contains("pushed to"), "{stdout}");
    assert!(stdout.contains("the expert drives"), "{stdout}");
    assert_eq!(outcome["fired_at"][0], 25, "{outcome}");
    assert!(outcome["rollbacks"].as_u64().unwrap() >= 1, "{outcome}");
    assert!(
        stdout.contains("ALARM at step 25: rolled back to the checkpoint of step 15"),
        "{stdout}"
    );
    for file in ["map.png", "r_t.png", "trace.json"] {
        assert!(pushed.join(file).exists(), "{file}");
    }

    let (stdout, outcome) = landmark_demo(4, &out.path().join("clean"));
    assert!(stdout.contains("no deviation, no alarm"), "{stdout}");
    assert_eq!(outcome["success"], true, "{outcome}");
    assert_eq!(outcome["rollbacks"], 0, "{outcome}");

    let (_, outcome) = landmark_demo(2, &out.path().join("clean-long"));
    assert!(outcome["deviation"].is_null(), "{outcome}");
    assert_eq!(outcome["fired_at"][0], 25, "{outcome}");
}

/// The same on `lab/models/vla-nav` in its single-landmark worlds, with the study's detector
/// (K = 8, W = 6, P = 9, τ = 0.9 above: a threshold every scored step passes). It keeps on record
/// what study/README.md#the-vla-that-navigates-a-little finds: the alarm comes at the first step the
/// patience allows (step 14) whether or not the episode deviated. A wrong turn at step 5 (test 1)
/// and a clean episode that runs long (test 10) are both alarmed at step 14; a clean episode that
/// ends at step 11 (test 4) raises none.
#[test]
fn the_navigating_vlas_detector_counts_steps() {
    let out = tempfile::tempdir().unwrap();
    let worlds = ["--route-landmarks", "1", "--world-landmarks", "1-1"];
    let (stdout, outcome) = landmark_demo_of("vla-nav", &worlds, 1, &out.path().join("turned"));
    assert!(
        stdout.contains("deviation: WrongTurn { at_step: 5"),
        "{stdout}"
    );
    assert_eq!(outcome["fired_at"][0], 14, "{outcome}");
    assert!(
        stdout.contains("ALARM at step 14: rolled back to the checkpoint of step 5"),
        "{stdout}"
    );

    let (_, outcome) = landmark_demo_of("vla-nav", &worlds, 10, &out.path().join("clean-long"));
    assert!(outcome["deviation"].is_null(), "{outcome}");
    assert_eq!(outcome["fired_at"][0], 14, "{outcome}");

    let (stdout, outcome) = landmark_demo_of("vla-nav", &worlds, 4, &out.path().join("clean"));
    assert!(stdout.contains("no deviation, no alarm"), "{stdout}");
    assert_eq!(outcome["success"], true, "{outcome}");
    assert_eq!(outcome["rollbacks"], 0, "{outcome}");
}
