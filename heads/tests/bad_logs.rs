//! The log reader never panics: a corpus of broken files (truncated gzip, a cut last line, wrong
//! types, huge numbers, NaN, …) each gives an error that names the file and the line, and a property
//! test throws thousands of random corruptions of valid logs, plain and gzipped, at it.

use std::collections::BTreeMap;
use std::io::Write;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use flate2::Compression;
use flate2::write::GzEncoder;
use navheads_heads::config::head_key;
use navheads_heads::log::{
    EpisodeHeader, EpisodeSummary, LogRecord, ReadOptions, RollbackRecord, StepRecord, read_logs,
};
use navheads_heads::{ActionKind, FrameInstructionMatrix, HeadsError, Pose, RecordHeads};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn line(record: &LogRecord) -> String {
    serde_json::to_string(record).unwrap() + "\n"
}

/// A valid log: two interleaved episodes with inline matrices, a rollback and a summary.
fn valid_log() -> String {
    let header = |id: &str| {
        LogRecord::Header(EpisodeHeader {
            episode_id: id.into(),
            source_episode_id: Some("17".into()),
            instruction: "Walk past the sofa.".into(),
            detector: None,
            heads: vec![(1, 2)],
            record_heads: RecordHeads::Selected,
            sidecar: None,
            model: Some("tiny".into()),
        })
    };
    let step = |id: &str, t: usize| {
        let m =
            FrameInstructionMatrix::new(2, 3, vec![0.5, 1.0, 0.0, 0.25, t as f32, 1.0]).unwrap();
        LogRecord::Step(StepRecord {
            episode_id: id.into(),
            step: t,
            action: ActionKind::TurnLeft,
            action_prob: Some(0.75),
            pose: Pose {
                x: t as f64,
                y: -1.5,
                z: 0.0,
                yaw: 0.3,
            },
            raw_text: Some("The next action is turn left 15 degree.".into()),
            anomaly: None,
            matrices: BTreeMap::from([(head_key((1, 2)), m)]),
            metrics_per_head: BTreeMap::new(),
        })
    };
    let mut out = line(&header("a")) + &line(&header("b"));
    for t in 0..3 {
        out += &line(&step("a", t));
        out += &line(&step("b", t));
    }
    out += &line(&LogRecord::Rollback(RollbackRecord {
        episode_id: "a".into(),
        to_step: 1,
    }));
    out += &line(&step("a", 2));
    out += &line(&LogRecord::Summary(EpisodeSummary {
        episode_id: "a".into(),
        success: true,
        spl: 0.5,
        final_pose: None,
        distance_to_goal: Some(1.0),
        ndtw: None,
    }));
    out
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = GzEncoder::new(Vec::new(), Compression::default());
    enc.write_all(bytes).unwrap();
    enc.finish().unwrap()
}

/// Every episode or error the reader gives for `path`, or the panic's message.
fn read_all(path: &Path) -> Result<Vec<Result<usize, HeadsError>>, String> {
    catch_unwind(AssertUnwindSafe(|| {
        match read_logs(&[path.to_path_buf()], None, ReadOptions::default()) {
            Ok(iter) => iter.map(|ep| ep.map(|e| e.steps.len())).collect(),
            Err(e) => vec![Err(e)],
        }
    }))
    .map_err(|panic| {
        panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default()
    })
}

/// The line an error names, if it names `path` and a line (1-based).
fn named_line(error: &HeadsError, path: &Path) -> Option<usize> {
    let text = error.to_string();
    let rest = text.strip_prefix(&format!("{}:", path.display()))?;
    rest.split(':').next()?.parse().ok().filter(|&n| n >= 1)
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn each_bad_file_gives_an_error_naming_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let good = valid_log();
    let lines: Vec<&str> = good.lines().collect();
    let with_line = |n: usize, text: &str| {
        let mut out: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
        out[n - 1] = text.to_string();
        out.join("\n") + "\n"
    };
    let step_with = |field: &str, value: &str| {
        let mut v: serde_json::Value = serde_json::from_str(lines[2]).unwrap();
        v[field] = serde_json::Value::Null;
        v.to_string().replace(
            &format!("\"{field}\":null"),
            &format!("\"{field}\":{value}"),
        )
    };
    let gz = gzip(good.as_bytes());
    let cut_at = good.len() - 40;
    let cases: Vec<(&str, Vec<u8>, usize)> = vec![
        (
            "cut_last_line.jsonl",
            good.as_bytes()[..cut_at].to_vec(),
            lines.len(),
        ),
        (
            "wrong_type.jsonl",
            with_line(3, &step_with("step", "\"three\"")).into_bytes(),
            3,
        ),
        (
            "huge_step.jsonl",
            with_line(3, &step_with("step", "1e400")).into_bytes(),
            3,
        ),
        (
            "huge_integer.jsonl",
            with_line(3, &step_with("step", "184467440737095516160")).into_bytes(),
            3,
        ),
        (
            "nan.jsonl",
            with_line(4, &step_with("action_prob", "NaN")).into_bytes(),
            4,
        ),
        (
            "nan_string.jsonl",
            with_line(3, &step_with("action_prob", "\"NaN\"")).into_bytes(),
            3,
        ),
        (
            "negative_step.jsonl",
            with_line(3, &step_with("step", "-1")).into_bytes(),
            3,
        ),
        (
            "unknown_type.jsonl",
            with_line(2, r#"{"type": "teleport"}"#).into_bytes(),
            2,
        ),
        (
            "not_json.jsonl",
            with_line(5, "step 3: forward").into_bytes(),
            5,
        ),
        (
            "deep.jsonl",
            with_line(3, &("[".repeat(10_000) + &"]".repeat(10_000))).into_bytes(),
            3,
        ),
        (
            "bad_matrix.jsonl",
            with_line(3, &lines[2].replace("[0.5,1.0,0.0,0.25,0.0,1.0]", "[0.5]")).into_bytes(),
            3,
        ),
        (
            "negative_matrix.jsonl",
            with_line(
                3,
                &lines[2].replace("[0.5,1.0,0.0,0.25,0.0,1.0]", "[0.5,1.0,0.0,0.25,0.0,-1e38]"),
            )
            .into_bytes(),
            3,
        ),
        (
            "huge_matrix_shape.jsonl",
            with_line(
                3,
                &lines[2].replace("\"frames\":2", "\"frames\":18446744073709551615"),
            )
            .into_bytes(),
            3,
        ),
        (
            "bad_head_key.jsonl",
            with_line(3, &lines[2].replace("\"1,2\"", "\"1,x\"")).into_bytes(),
            3,
        ),
        ("step_order.jsonl", with_line(5, lines[2]).into_bytes(), 5),
        (
            "step_before_header.jsonl",
            [lines[2], lines[0]].join("\n").into_bytes(),
            1,
        ),
        (
            "invalid_utf8.jsonl",
            [&good.as_bytes()[..30], b"\xff\xfe", &good.as_bytes()[30..]].concat(),
            1,
        ),
        ("truncated.jsonl.gz", gz[..gz.len() / 2].to_vec(), 0),
        ("gzip_tail_cut.jsonl.gz", gz[..gz.len() - 6].to_vec(), 0),
        ("not_gzip.jsonl.gz", good.as_bytes().to_vec(), 1),
        (
            "missing_sidecar.jsonl",
            with_line(1, &{
                let mut header: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
                header["sidecar"] = "gone.heads.safetensors".into();
                header.to_string()
            })
            .replace("\"matrices\":{", "\"no_matrices\":{")
            .into_bytes(),
            1,
        ),
    ];
    for (name, bytes, want_line) in cases {
        let path = write(dir.path(), name, &bytes);
        let items =
            read_all(&path).unwrap_or_else(|panic| panic!("{name}: the reader panicked: {panic}"));
        let error = items
            .iter()
            .find_map(|r| r.as_ref().err())
            .unwrap_or_else(|| panic!("{name}: read without an error: {items:?}"));
        let line = named_line(error, &path)
            .unwrap_or_else(|| panic!("{name}: the error names no file and line: {error}"));
        if want_line > 0 {
            assert_eq!(line, want_line, "{name}: {error}");
        }
    }
}

/// One random corruption of `bytes`.
fn corrupt(rng: &mut ChaCha8Rng, bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    for _ in 0..rng.random_range(1..4) {
        if out.is_empty() {
            break;
        }
        let at = rng.random_range(0..out.len());
        match rng.random_range(0..6) {
            0 => out.truncate(at),
            1 => out[at] = rng.random(),
            2 => {
                let junk: Vec<u8> = (0..rng.random_range(1..8)).map(|_| rng.random()).collect();
                out.splice(at..at, junk);
            }
            3 => {
                let end = (at + rng.random_range(1..64)).min(out.len());
                out.drain(at..end);
            }
            4 => {
                // A digit becomes a number JSON can write but no f64 or usize can hold.
                if let Some(d) = out[at..].iter().position(u8::is_ascii_digit) {
                    out.splice(at + d..at + d + 1, b"9e999".iter().copied());
                }
            }
            _ => {
                let piece = ["NaN", "-", "null", "\"x\"", "[]", "{}", "1e-999", "-0"]
                    [rng.random_range(0..8)];
                out.splice(at..at, piece.bytes());
            }
        }
    }
    out
}

#[test]
fn no_corruption_of_a_valid_log_makes_the_reader_panic() {
    let dir = tempfile::tempdir().unwrap();
    let good = valid_log();
    let gz = gzip(good.as_bytes());
    let mut rng = ChaCha8Rng::seed_from_u64(0x1065);
    let mut errors = 0;
    for case in 0..3000 {
        let (name, bytes) = if case % 3 == 0 {
            // Corrupt the compressed stream, or the text before it is compressed.
            let bytes = if case % 2 == 0 {
                corrupt(&mut rng, &gz)
            } else {
                gzip(&corrupt(&mut rng, good.as_bytes()))
            };
            (format!("case{case}.jsonl.gz"), bytes)
        } else {
            (
                format!("case{case}.jsonl"),
                corrupt(&mut rng, good.as_bytes()),
            )
        };
        let path = write(dir.path(), &name, &bytes);
        let items = read_all(&path).unwrap_or_else(|panic| {
            panic!(
                "case {case}: the reader panicked ({panic}) on {:?}",
                String::from_utf8_lossy(&bytes)
            )
        });
        for error in items.iter().filter_map(|r| r.as_ref().err()) {
            errors += 1;
            assert!(
                named_line(error, &path).is_some(),
                "case {case}: the error names no file and line: {error}"
            );
        }
        std::fs::remove_file(&path).unwrap();
    }
    assert!(
        errors > 1000,
        "the corruptions should mostly be caught: {errors} errors"
    );
}
