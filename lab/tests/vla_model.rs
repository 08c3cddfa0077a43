//! The committed checkpoints `lab/models/vla-tiny` (the run of `scripts/train-vla.sh`) and
//! `lab/models/vla-nav` (`scripts/train-vla-nav.sh`): each loads as any VILA-layout checkpoint, and
//! driving three test episodes closed loop gives exactly what its `eval/test3.episodes.jsonl`
//! recorded when it was trained, in the worlds its `eval/test3.json` names:
//!
//! ```sh
//! navheads-lab vla-eval --model lab/models/vla-tiny --split test --episodes 3 --max-steps 20 \
//!     --out lab/models/vla-tiny/eval/test3.json
//! navheads-lab vla-eval --model lab/models/vla-nav --split test --first 20 --episodes 3 \
//!     --max-steps 20 --route-landmarks 1 --world-landmarks 1-1 \
//!     --out lab/models/vla-nav/eval/test3.json
//! ```

use std::path::{Path, PathBuf};
use std::process::Command;

use navheads_lab::vla::EpisodeResult;
use navheads_model::{LoadOptions, Navila};

fn model_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(name)
}

fn episodes(path: &Path) -> Vec<EpisodeResult> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The episodes a recording drove: its `--first`, `--route-landmarks` and `--world-landmarks` (the
/// last two absent from recordings made before the flags, which ran the defaults).
fn world_flags(recorded: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(recorded).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut flags = vec!["--first".to_string(), json["first"].to_string()];
    if let Some(n) = json["route_landmarks"].as_u64() {
        flags.extend(["--route-landmarks".to_string(), n.to_string()]);
    }
    if let Some(range) = json["world_landmarks"].as_array() {
        let (lo, hi) = (range[0].as_u64().unwrap(), range[1].as_u64().unwrap());
        flags.extend(["--world-landmarks".to_string(), format!("{lo}-{hi}")]);
    }
    flags
}

#[test]
fn the_committed_checkpoint_loads_and_drives_as_recorded() {
    drives_as_recorded("vla-tiny");
}

#[test]
fn the_navigating_checkpoint_loads_and_drives_as_recorded() {
    drives_as_recorded("vla-nav");
}

fn drives_as_recorded(name: &str) {
    let dir = model_dir(name);
    let model = Navila::load(dir.to_str().unwrap(), &LoadOptions::default()).unwrap();
    let summary = model.summary();
    assert_eq!(model.config().vision.image_size, 64, "{summary:?}");
    let bytes: u64 = ["llm", "vision_tower", "mm_projector"]
        .iter()
        .map(|c| {
            std::fs::metadata(dir.join(c).join("model.safetensors"))
                .unwrap()
                .len()
        })
        .sum();
    assert!(bytes < 25 << 20, "{bytes} bytes");

    let out = tempfile::tempdir().unwrap();
    let json = out.path().join("test3.json");
    let run = Command::new(env!("CARGO_BIN_EXE_navheads-lab"))
        .args(["vla-eval", "--model"])
        .arg(&dir)
        .args(["--split", "test", "--episodes", "3", "--max-steps", "20"])
        .args(world_flags(&dir.join("eval/test3.json")))
        .arg("--out")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let got = episodes(&out.path().join("test3.episodes.jsonl"));
    let want = episodes(&dir.join("eval/test3.episodes.jsonl"));
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(
            (g.world_seed, g.success, g.stopped, g.steps, g.collisions),
            (w.world_seed, w.success, w.stopped, w.steps, w.collisions),
            "episode {}",
            w.world_seed
        );
        assert!(
            (g.path_m - w.path_m).abs() < 1e-6,
            "{} vs {}",
            g.path_m,
            w.path_m
        );
        assert!(
            (g.final_distance_m - w.final_distance_m).abs() < 1e-6,
            "{} vs {}",
            g.final_distance_m,
            w.final_distance_m
        );
    }
}
