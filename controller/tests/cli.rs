//! `navheads-robot costmap-replay` and `policy-eval` end to end, as a user runs them.

use std::path::Path;
use std::process::Command;

use navheads_controller::policy::{ACTION_DIM, NetworkWeights};
use navheads_controller::tensors::{TensorFile, write_f32};

const BIN: &str = env!("CARGO_BIN_EXE_navheads-robot");
const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/reference.safetensors"
);

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(BIN).args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn costmap_replay_writes_maps_and_pngs() {
    let dir = tempfile::tempdir().unwrap();
    let scans = dir.path().join("scans.safetensors");
    // Step 0: an obstacle 1 m ahead, 0.5 m left. Step 1: 0.25 m further, no new points.
    write_f32(
        &scans,
        &[
            ("poses", vec![2, 3], &[0.0, 0.0, 0.0, 0.25, 0.0, 0.0]),
            ("points_0", vec![1, 3], &[1.0, 0.5, 0.5]),
            ("points_1", vec![0, 3], &[]),
        ],
    )
    .unwrap();
    let out = dir.path().join("maps.safetensors");
    let png = dir.path().join("png");
    let (ok, err) = run(&[
        "costmap-replay",
        "--scans",
        scans.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let maps = TensorFile::open(&out).unwrap();
    let (shape, stored) = maps.f32("stored", &[]).unwrap();
    assert_eq!(shape, [2, 128, 128]);
    let cell = |step: usize, row: usize, col: usize| (step * 128 + row) * 128 + col;
    assert_eq!(stored[cell(0, 74, 84)], 1.0);
    // Warped 5 cells nearer and decayed once.
    assert!((stored[cell(1, 74, 79)] - 0.9).abs() < 1e-6 && stored[cell(1, 74, 84)] == 0.0);
    let (shape, policy) = maps.f32("policy_input", &[]).unwrap();
    assert_eq!(shape, [2, 128, 128]);
    assert_eq!(policy[cell(0, 43, 53)], 1.0);
    let img = image::open(png.join("policy_0000.png")).unwrap().to_luma8();
    assert_eq!(img.get_pixel(53, 43).0[0], 0);
    assert_eq!(img.get_pixel(0, 0).0[0], 255);
    assert!(png.join("policy_0001.png").exists());
}

#[test]
fn costmap_replay_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let scans = dir.path().join("scans.safetensors");
    write_f32(
        &scans,
        &[
            ("poses", vec![2, 3], &[0.0, 0.0, 0.0, 0.1, 0.0, 0.0]),
            ("points_0", vec![1, 3], &[1.0, 0.5, 0.5]),
        ],
    )
    .unwrap();
    let out = dir.path().join("maps.safetensors");
    let (ok, err) = run(&[
        "costmap-replay",
        "--scans",
        scans.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("points_1"), "{err}");
    let (ok, err) = run(&[
        "costmap-replay",
        "--scans",
        "/nonexistent.safetensors",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("/nonexistent.safetensors"), "{err}");
    let cfg = dir.path().join("bad.json");
    std::fs::write(&cfg, r#"{"decay": 2.0}"#).unwrap();
    let (ok, err) = run(&[
        "costmap-replay",
        "--scans",
        scans.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("CostmapConfig.decay"), "{err}");
}

#[test]
fn policy_eval_matches_the_pytorch_fixture() {
    let dir = tempfile::tempdir().unwrap();
    // The fixture's actor, written as a converted checkpoint under a `policy.` prefix.
    let weights = dir.path().join("actor.safetensors");
    let seeded = NetworkWeights::seeded(ACTION_DIM, 2026);
    let named: Vec<(String, Vec<usize>, &[f32])> = seeded
        .iter()
        .map(|(name, shape, values)| (format!("policy.{name}"), shape, values))
        .collect();
    let refs: Vec<(&str, Vec<usize>, &[f32])> = named
        .iter()
        .map(|(n, s, v)| (n.as_str(), s.clone(), *v))
        .collect();
    write_f32(&weights, &refs).unwrap();
    let fixture = TensorFile::open(Path::new(FIXTURE)).unwrap();
    let (map_shape, costmap) = fixture.f32("policy.costmap", &[]).unwrap();
    let (goal_shape, goal) = fixture.f32("policy.goal", &[]).unwrap();
    let inputs = dir.path().join("inputs.safetensors");
    write_f32(
        &inputs,
        &[
            ("costmap", map_shape, &costmap),
            ("goal", goal_shape, &goal),
        ],
    )
    .unwrap();
    let out = dir.path().join("actions.safetensors");
    let args = |prefix: &str| {
        vec![
            "policy-eval".to_string(),
            "--weights".into(),
            weights.to_str().unwrap().into(),
            "--prefix".into(),
            prefix.into(),
            "--inputs".into(),
            inputs.to_str().unwrap().into(),
            "--out".into(),
            out.to_str().unwrap().into(),
        ]
    };
    let a: Vec<String> = args("policy");
    let (ok, err) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let (_, action) = TensorFile::open(&out).unwrap().f32("action", &[]).unwrap();
    let (_, want) = fixture.f32("policy.action", &[]).unwrap();
    assert_eq!(action.len(), want.len());
    let diff = action
        .iter()
        .zip(&want)
        .map(|(a, w)| (a - w).abs())
        .fold(0.0, f32::max);
    assert!(diff < 2e-5, "differs from torch by {diff}");
    // Without the prefix the tensors are not found, and the error names the first one.
    let a = args("");
    let (ok, err) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!ok);
    assert!(err.contains("net_cnn.0.weight"), "{err}");
}

#[test]
fn help_lists_both_commands() {
    let out = Command::new(BIN).arg("--help").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("costmap-replay") && text.contains("policy-eval"),
        "{text}"
    );
}
