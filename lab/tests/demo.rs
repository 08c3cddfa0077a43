//! `navheads-robot demo` end to end, as a user runs it: an in-process server on the embedded tiny
//! model, a forced anomaly, the rollback, the printed steps and the files it writes.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_navheads-lab");

#[test]
fn demo_rolls_back_on_a_forced_anomaly_and_writes_its_figures() {
    let out = tempfile::tempdir().unwrap();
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
            &["demo", "--policy", "/nonexistent.safetensors"][..],
            "/nonexistent.safetensors",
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
