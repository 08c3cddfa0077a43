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

/// Item 4 of issue 14: with the shipped actor, a rollback drives at most 1.5× the path it undoes
/// and touches nothing. Seeds 3 and 7 were the worst before the turns in place (5.2× looping
/// round the checkpoint, and never reaching it); both the default `retrace` and `direct` are
/// checked.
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
