//! `navheads-robot costmap-replay` and `policy-eval` end to end, as a user runs them.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use candle_core::{Device, Tensor};
use navheads_controller::policy::seeded_parameters;

const BIN: &str = env!("CARGO_BIN_EXE_navheads-robot");
const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/reference.safetensors"
);

fn save(path: &Path, tensors: Vec<(&str, Tensor)>) {
    let map: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    candle_core::safetensors::save(&map, path).unwrap();
}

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
    let dev = Device::Cpu;
    let scans = dir.path().join("scans.safetensors");
    // Step 0: an obstacle 1 m ahead, 0.5 m left. Step 1: 0.25 m further, no new points.
    save(
        &scans,
        vec![
            (
                "poses",
                Tensor::new(&[[0.0f32, 0.0, 0.0], [0.25, 0.0, 0.0]], &dev).unwrap(),
            ),
            (
                "points_0",
                Tensor::new(&[[1.0f32, 0.5, 0.5]], &dev).unwrap(),
            ),
            (
                "points_1",
                Tensor::zeros((0, 3), candle_core::DType::F32, &dev).unwrap(),
            ),
        ],
    );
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
    let maps = candle_core::safetensors::load(&out, &dev).unwrap();
    assert_eq!(maps["stored"].dims(), &[2, 128, 128]);
    assert_eq!(maps["policy_input"].dims(), &[2, 128, 128]);
    let stored = maps["stored"].to_vec3::<f32>().unwrap();
    assert_eq!(stored[0][74][84], 1.0);
    // Warped 5 cells nearer and decayed once.
    assert!((stored[1][74][79] - 0.9).abs() < 1e-6 && stored[1][74][84] == 0.0);
    let policy = maps["policy_input"].to_vec3::<f32>().unwrap();
    assert_eq!(policy[0][43][53], 1.0);
    let img = image::open(png.join("policy_0000.png")).unwrap().to_luma8();
    assert_eq!(img.get_pixel(53, 43).0[0], 0);
    assert_eq!(img.get_pixel(0, 0).0[0], 255);
    assert!(png.join("policy_0001.png").exists());
}

#[test]
fn costmap_replay_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let scans = dir.path().join("scans.safetensors");
    save(
        &scans,
        vec![
            (
                "poses",
                Tensor::new(&[[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0]], &dev).unwrap(),
            ),
            (
                "points_0",
                Tensor::new(&[[1.0f32, 0.5, 0.5]], &dev).unwrap(),
            ),
        ],
    );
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
    let dev = Device::Cpu;
    // The fixture's actor, written as a converted checkpoint under a `policy.` prefix.
    let weights = dir.path().join("actor.safetensors");
    let params: HashMap<String, Tensor> = seeded_parameters(2, 2026, &dev)
        .unwrap()
        .into_iter()
        .map(|(k, v)| (format!("policy.{k}"), v))
        .collect();
    candle_core::safetensors::save(&params, &weights).unwrap();
    let fixture = candle_core::safetensors::load(FIXTURE, &dev).unwrap();
    let inputs = dir.path().join("inputs.safetensors");
    save(
        &inputs,
        vec![
            ("costmap", fixture["policy.costmap"].clone()),
            ("goal", fixture["policy.goal"].clone()),
        ],
    );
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
    let action = candle_core::safetensors::load(&out, &dev).unwrap()["action"].clone();
    let diff = (action - &fixture["policy.action"])
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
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
