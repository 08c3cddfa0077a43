//! `navheads-lab train` and `eval` end to end, as a user runs them.

use std::process::Command;

use candle_core::Device;

const BIN: &str = env!("CARGO_BIN_EXE_navheads-lab");
const SHIPPED_ACTOR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../controller/policy/actor.safetensors"
);

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(BIN).args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn train_init_actor_starts_from_the_given_actor() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = SHIPPED_ACTOR;
    let cfg = dir.path().join("train.json");
    // A learning rate too small to move an f16 weight: the exported actor must be the given one.
    std::fs::write(
        &cfg,
        r#"{"envs": 2, "bc_rounds": 1, "bc_steps": 2, "bc_epochs": 1, "bc_learning_rate": 1e-9}"#,
    )
    .unwrap();
    let out = dir.path().join("run");
    let (out_s, cfg_s) = (out.to_str().unwrap(), cfg.to_str().unwrap());
    let (ok, err) = run(&[
        "train",
        "--out",
        out_s,
        "--config",
        cfg_s,
        "--init-actor",
        shipped,
    ]);
    assert!(ok, "{err}");
    let given = candle_core::safetensors::load(shipped, &Device::Cpu).unwrap();
    let exported =
        candle_core::safetensors::load(out.join("actor.safetensors"), &Device::Cpu).unwrap();
    for (name, t) in &given {
        let e = exported[name].to_dtype(candle_core::DType::F32).unwrap();
        let t = t.to_dtype(candle_core::DType::F32).unwrap();
        let diff = (e - t).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-3, "{name} moved");
    }
    // Resuming a run cannot also start it from an actor.
    let (ok, err) = run(&["train", "--out", out_s, "--resume", "--init-actor", shipped]);
    assert!(!ok && err.contains("--init-actor"), "{err}");
}

#[test]
fn eval_writes_every_trial_and_checks_the_goal_floor() {
    let dir = tempfile::tempdir().unwrap();
    let lines = dir.path().join("trials.jsonl");
    let common = [
        "eval",
        "--planner",
        "expert",
        "--trials",
        "2",
        "--distances",
        "5",
        "--azimuth-step",
        "2",
    ];
    let out = Command::new(BIN)
        .args(common)
        .args(["--json", "--trials-out", lines.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&lines).unwrap();
    let trials: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(trials.len(), 2);
    for (k, t) in trials.iter().enumerate() {
        assert_eq!(t["controller"], "expert");
        assert_eq!(t["trial"], k);
        assert_eq!(t["outcome"], "Success", "{t}");
        let (goal, end) = (&t["goal"], &t["end"]);
        let gap = (0..2)
            .map(|i| (goal[i].as_f64().unwrap() - end[i].as_f64().unwrap()).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(gap < 0.6, "ended {gap} m from the goal: {t}");
    }
    let (ok, err) = run(&[&common[..], &["--min-goal-norm", "1.5"]].concat());
    assert!(!ok && err.contains("min_goal_norm"), "{err}");
}
