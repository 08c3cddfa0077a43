//! The committed checkpoint `lab/models/vla-tiny` (the run of `scripts/train-vla.sh`): it loads as
//! any VILA-layout checkpoint, and driving three test episodes closed loop gives exactly what
//! `lab/models/vla-tiny/eval/test3.episodes.jsonl` recorded when it was trained:
//!
//! ```sh
//! navheads-lab vla-eval --model lab/models/vla-tiny --split test --episodes 3 --max-steps 20 \
//!     --out lab/models/vla-tiny/eval/test3.json
//! ```

use std::path::{Path, PathBuf};
use std::process::Command;

use navheads_lab::vla::EpisodeResult;
use navheads_model::{LoadOptions, Navila};

fn model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/vla-tiny")
}

fn episodes(path: &Path) -> Vec<EpisodeResult> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn the_committed_checkpoint_loads_and_drives_as_recorded() {
    let dir = model_dir();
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
        .args([
            "--split",
            "test",
            "--episodes",
            "3",
            "--max-steps",
            "20",
            "--out",
        ])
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
