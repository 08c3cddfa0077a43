//! `navheads study …` end to end: the built binary runs label → htmp → select → sweep → compare →
//! report on generated logs with planted navigation heads.

use std::path::{Path, PathBuf};
use std::process::Command;

use navheads_heads::DetectorConfig;
use navheads_heads::config::DetectorConfigFile;
use navheads_study::synth::{SynthConfig, write_study};

fn navheads(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .arg("study")
        .args(args)
        .output()
        .expect("run navheads");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "navheads study {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn workdir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn study_pipeline_through_the_cli() {
    let dir = workdir("study_cli");
    let cfg = SynthConfig {
        episodes: 160,
        ..SynthConfig::default()
    };
    let data = dir.join("data");
    std::fs::create_dir_all(&data).unwrap();
    let files = write_study(&cfg, &data).unwrap();
    let (labels, htmp, heads, best, table) = (
        dir.join("labels.jsonl"),
        dir.join("htmp.json"),
        dir.join("heads.json"),
        dir.join("best_config.json"),
        dir.join("sweep.csv"),
    );

    let out = navheads(&[
        "label",
        "--episodes",
        s(&files.episodes),
        "--logs",
        s(&files.log),
        "--out",
        s(&labels),
    ]);
    assert!(out.contains("only normal"), "{out}");
    let rows = std::fs::read_to_string(&labels).unwrap();
    assert_eq!(rows.lines().count(), cfg.episodes * cfg.steps);
    let first: serde_json::Value = serde_json::from_str(rows.lines().next().unwrap()).unwrap();
    for key in ["episode_id", "step", "gt_label", "category"] {
        assert!(first.get(key).is_some(), "labels row lacks {key}: {first}");
    }

    navheads(&[
        "htmp",
        "--logs",
        s(&data),
        "--format",
        "navheads",
        "--out",
        s(&htmp),
    ]);
    let h: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&htmp).unwrap()).unwrap();
    assert_eq!(h["top_k"], 1, "10 % of 16 heads");

    navheads(&[
        "select",
        "--logs",
        s(&files.log),
        "--labels",
        s(&labels),
        "--out",
        s(&heads),
    ]);
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&heads).unwrap()).unwrap();
    let top: Vec<&str> = r["ranking"].as_array().unwrap()[..2]
        .iter()
        .map(|e| e["head"].as_str().unwrap())
        .collect();
    assert!(top.contains(&"2,1") && top.contains(&"3,2"), "{top:?}");
    assert!(r["k"].as_u64().unwrap() >= 1);

    let out = navheads(&[
        "sweep",
        "--logs",
        s(&files.log),
        "--labels",
        s(&labels),
        "--heads",
        s(&heads),
        "--out",
        s(&best),
        "--table",
        s(&table),
    ]);
    assert!(out.contains("9000 settings"), "{out}");
    assert_eq!(
        std::fs::read_to_string(&table).unwrap().lines().count(),
        9_001
    );
    let b: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&best).unwrap()).unwrap();
    for key in [
        "K",
        "W",
        "P",
        "tau",
        "direction",
        "heads",
        "EDR",
        "FER",
        "Gap",
        "precision",
        "recall",
        "f1",
    ] {
        assert!(b.get(key).is_some(), "best_config lacks {key}: {b}");
    }
    assert!(b["EDR"].as_f64().unwrap() > 0.8, "{b}");
    // The server's loader takes the file as a detector config.
    let det = DetectorConfig::from_json_file(&best).unwrap();
    assert_eq!(det.heads.len(), b["K"].as_u64().unwrap() as usize);

    let md = dir.join("compare.md");
    let json = dir.join("compare.json");
    let out = navheads(&[
        "compare",
        "--logs",
        s(&files.log),
        "--labels",
        s(&labels),
        "--config",
        s(&best),
        "--out-md",
        s(&md),
        "--out-json",
        s(&json),
    ]);
    let methods = [
        "Stagnation",
        "Act.Failure",
        "Uncertainty",
        "Step count",
        "Ours",
    ];
    for method in methods {
        assert!(out.contains(&format!("| {method} |")), "{out}");
    }
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows: Vec<&str> = c["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["method"].as_str().unwrap())
        .collect();
    assert_eq!(rows, methods);

    let report = dir.join("report");
    navheads(&[
        "report",
        "--logs",
        s(&files.log),
        "--labels",
        s(&labels),
        "--heads",
        s(&heads),
        "--config",
        s(&best),
        "--out",
        s(&report),
    ]);
    for f in [
        "cohens_d.png",
        "ablation_k.png",
        "ablation_w.png",
        "ablation_p.png",
        "ablation_tau.png",
        "trace.png",
        "summary.md",
    ] {
        assert!(report.join(f).is_file(), "missing {f}");
    }
}

#[test]
fn bad_inputs_fail_with_a_message() {
    let dir = workdir("study_cli_bad");
    let out = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .args([
            "study",
            "select",
            "--logs",
            s(&dir.join("none.jsonl")),
            "--labels",
            s(&dir.join("l.jsonl")),
            "--out",
            s(&dir.join("o.json")),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("l.jsonl"), "{err}");
}
