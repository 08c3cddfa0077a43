//! Episode logs: our JSONL (writer and streaming reader, interleaving, rollback, pose shift), the
//! paper's JSONL, and the safetensors sidecar.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;

use navheads_heads::config::head_key;
use navheads_heads::log::{
    EpisodeHeader, EpisodeLogWriter, EpisodeSummary, LogFormat, LogRecord, ReadOptions,
    RollbackRecord, SidecarWriter, StepRecord, read_logs, read_sidecar,
};
use navheads_heads::{
    ActionKind, FrameInstructionMatrix, HeadMetrics, HeadsError, Pose, RecordHeads,
};

fn header(id: &str, sidecar: Option<&str>) -> LogRecord {
    LogRecord::Header(EpisodeHeader {
        episode_id: id.into(),
        source_episode_id: Some(format!("r2r-{id}")),
        instruction: "go".into(),
        detector: None,
        heads: vec![(1, 2), (3, 4)],
        record_heads: if sidecar.is_some() {
            RecordHeads::All
        } else {
            RecordHeads::Selected
        },
        sidecar: sidecar.map(String::from),
        model: None,
    })
}

fn matrix(v: f32) -> FrameInstructionMatrix {
    FrameInstructionMatrix::new(2, 3, vec![v, 1.0, 0.0, 0.5, v, 1.0]).unwrap()
}

fn step(id: &str, t: usize, x: f64, inline: bool) -> LogRecord {
    let mut matrices = BTreeMap::new();
    if inline {
        matrices.insert(head_key((1, 2)), matrix(t as f32));
        matrices.insert(head_key((3, 4)), matrix(2.0));
    }
    LogRecord::Step(StepRecord {
        episode_id: id.into(),
        step: t,
        action: ActionKind::Forward,
        action_prob: Some(0.9),
        pose: Pose {
            x,
            y: 0.0,
            z: 0.0,
            yaw: 0.0,
        },
        raw_text: None,
        anomaly: None,
        matrices,
        metrics_per_head: BTreeMap::new(),
    })
}

fn summary(id: &str, x: f64) -> LogRecord {
    LogRecord::Summary(EpisodeSummary {
        episode_id: id.into(),
        success: true,
        spl: 1.0,
        final_pose: Some(Pose {
            x,
            y: 0.0,
            z: 0.0,
            yaw: 0.0,
        }),
        distance_to_goal: None,
        ndtw: None,
    })
}

#[test]
fn interleaved_episodes_round_trip_with_positions_after_the_action() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.jsonl");
    let mut w = EpisodeLogWriter::create(&path).unwrap();
    for rec in [
        header("a", None),
        header("b", None),
        step("a", 0, 0.0, true),
        step("b", 0, 10.0, true),
        step("a", 1, 0.5, true),
        step("a", 2, 1.0, true),
        LogRecord::Rollback(RollbackRecord {
            episode_id: "a".into(),
            to_step: 1,
        }),
        step("a", 2, 0.7, true),
        summary("a", 1.2),
        step("b", 1, 10.5, true),
    ] {
        w.write(&rec).unwrap();
    }
    drop(w);
    let eps: Vec<_> = read_logs(std::slice::from_ref(&path), None, ReadOptions::default())
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(eps.len(), 2);
    // "a" finishes first (its summary), "b" at the end of the file without a summary.
    let a = &eps[0];
    assert_eq!(
        (a.episode_id.as_str(), a.reference_id(), a.spl),
        ("a", "r2r-a", Some(1.0))
    );
    // The rollback dropped the first step 2; positions are the next step's pose, then the final pose.
    let xs: Vec<f64> = a.steps.iter().map(|s| s.position[0]).collect();
    assert_eq!(xs, vec![0.5, 0.7, 1.2]);
    // Metrics computed from the inline matrices; matrices dropped unless asked for.
    let obs = &a.steps[1].heads[&(1, 2)];
    assert_eq!(obs.metrics, HeadMetrics::from_matrix(&matrix(1.0)));
    assert!(obs.matrix.is_none());
    let b = &eps[1];
    assert_eq!((b.success, b.steps.len()), (None, 2));
    assert_eq!(
        b.steps[1].position[0], 10.5,
        "without a summary the last pose stands in"
    );

    // Head filter and matrices on request.
    let opts = ReadOptions {
        heads: Some(BTreeSet::from([(3, 4)])),
        matrices: true,
    };
    let eps: Vec<_> = read_logs(&[dir.path().to_path_buf()], Some(LogFormat::Navheads), opts)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(
        eps[0].steps[0].heads.keys().copied().collect::<Vec<_>>(),
        vec![(3, 4)]
    );
    assert_eq!(eps[0].steps[0].heads[&(3, 4)].matrix, Some(matrix(2.0)));
}

#[test]
fn malformed_logs_are_errors_with_a_line_number() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.jsonl");
    let mut f = std::fs::File::create(&path).unwrap();
    writeln!(f, "{}", serde_json::to_string(&header("a", None)).unwrap()).unwrap();
    writeln!(
        f,
        "{}",
        serde_json::to_string(&step("a", 3, 0.0, true)).unwrap()
    )
    .unwrap();
    writeln!(
        f,
        "{}",
        serde_json::to_string(&step("a", 2, 0.0, true)).unwrap()
    )
    .unwrap();
    drop(f);
    let err = read_logs(std::slice::from_ref(&path), None, ReadOptions::default())
        .unwrap()
        .next()
        .unwrap()
        .unwrap_err();
    assert!(
        err.to_string().contains("bad.jsonl:3: step 2 after step 3"),
        "{err}"
    );
    std::fs::write(&path, "{\"type\": \"step\", \"episode_id\": \"x\"}\n").unwrap();
    let err = read_logs(std::slice::from_ref(&path), None, ReadOptions::default())
        .unwrap()
        .next()
        .unwrap()
        .unwrap_err();
    assert!(err.to_string().contains("bad.jsonl:1"), "{err}");
    std::fs::write(&path, "{\"hello\": 1}\n").unwrap();
    assert!(
        read_logs(&[path], None, ReadOptions::default())
            .unwrap()
            .next()
            .unwrap()
            .is_err()
    );
}

#[test]
fn errors_inside_a_record_keep_their_typed_cause() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.jsonl");
    let line = |r: &LogRecord| serde_json::to_string(r).unwrap() + "\n";
    let bad_key = line(&step("a", 0, 0.0, true)).replace("\"3,4\"", "\"3;4\"");
    std::fs::write(&path, line(&header("a", None)) + &bad_key).unwrap();
    let err = read_logs(std::slice::from_ref(&path), None, ReadOptions::default())
        .unwrap()
        .find_map(Result::err)
        .unwrap();
    assert!(
        err.to_string()
            .starts_with(&format!("{}:2: ", path.display())),
        "{err}"
    );
    match &err {
        HeadsError::Record {
            line: 2, source, ..
        } => {
            assert!(
                matches!(&**source, HeadsError::HeadKey { key } if key == "3;4"),
                "{source:?}"
            )
        }
        other => panic!("{other:?}"),
    }
    let cause = std::error::Error::source(&err).unwrap();
    assert_eq!(cause.to_string(), r#"head key "3;4" is not "layer,head""#);

    // An episode whose sidecar is gone: the header's line, the episode, and the I/O error.
    let mut header = header("b", Some("gone.safetensors"));
    if let LogRecord::Header(h) = &mut header {
        h.heads = vec![(1, 2)];
    }
    std::fs::write(&path, line(&header) + &line(&step("b", 0, 0.0, false))).unwrap();
    let err = read_logs(std::slice::from_ref(&path), None, ReadOptions::default())
        .unwrap()
        .find_map(Result::err)
        .unwrap();
    match &err {
        HeadsError::Episode {
            line: 1,
            episode,
            source,
            ..
        } => {
            assert_eq!(episode, "b");
            assert!(
                matches!(&**source, HeadsError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound),
                "{source:?}"
            );
        }
        other => panic!("{other:?}"),
    }
}

/// `record_heads` is the wire's `RecordHeads`, spelled in the log as it always was.
#[test]
fn record_heads_keeps_its_log_spelling() {
    for (value, text) in [
        (RecordHeads::Selected, "selected"),
        (RecordHeads::All, "all"),
    ] {
        let line = format!(
            r#"{{"type":"header","episode_id":"a","instruction":"go","heads":[[1,2]],"record_heads":"{text}"}}"#
        );
        let record = LogRecord::Header(EpisodeHeader {
            episode_id: "a".into(),
            source_episode_id: None,
            instruction: "go".into(),
            detector: None,
            heads: vec![(1, 2)],
            record_heads: value,
            sidecar: None,
            model: None,
        });
        assert_eq!(serde_json::to_string(&record).unwrap(), line);
        assert_eq!(serde_json::from_str::<LogRecord>(&line).unwrap(), record);
    }
    // Absent, as in logs written before the field existed: `selected`.
    let old = r#"{"type":"header","episode_id":"a","instruction":"go","heads":[]}"#;
    match serde_json::from_str::<LogRecord>(old).unwrap() {
        LogRecord::Header(h) => assert_eq!(h.record_heads, RecordHeads::Selected),
        other => panic!("{other:?}"),
    }
}

#[test]
fn reads_the_papers_jsonl() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("anomaly_metrics_chunk0.jsonl");
    let row = |ep: &str, t: usize, e: f64| {
        format!(
            r#"{{"episode_id": "{ep}", "step": {t}, "action_name": "MOVE_FORWARD", "action_prob": null, "agent_x": {t}.0, "agent_y": 0.1, "agent_z": 2.0, "metrics_per_head": {{"21,12": {{"e_system": {e}, "s_peak": 0.3, "entropy_list": [{e}]}}, "16,1": {{"e_system": 0.5, "s_peak": 0.2, "entropy_list": [0.5]}}}}}}"#
        )
    };
    let lines = [row("7", 0, 0.4), row("7", 1, 0.6), row("9", 0, 0.7)];
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    let opts = ReadOptions {
        heads: Some(BTreeSet::from([(21, 12)])),
        matrices: false,
    };
    let eps: Vec<_> = read_logs(std::slice::from_ref(&path), None, opts)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!(eps[0].episode_id, "7");
    assert_eq!(eps[0].steps[1].position, [1.0, 0.1, 2.0]);
    assert_eq!(eps[0].steps[1].heads[&(21, 12)].metrics.e_system, 0.6);
    assert_eq!(eps[0].steps[0].heads.len(), 1);
    assert_eq!(eps[0].steps[0].action_prob, None);
    // An episode split into two runs of rows is refused.
    std::fs::write(
        &path,
        [row("7", 0, 0.4), row("9", 0, 0.7), row("7", 1, 0.6)].join("\n"),
    )
    .unwrap();
    let res: Result<Vec<_>, _> = read_logs(&[path], Some(LogFormat::Hivla), ReadOptions::default())
        .unwrap()
        .collect();
    assert!(res.unwrap_err().to_string().contains("two separate runs"));
}

#[test]
fn gzip_logs_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.jsonl.gz");
    let mut gz = flate2::write::GzEncoder::new(
        std::fs::File::create(&path).unwrap(),
        flate2::Compression::fast(),
    );
    for rec in [
        header("a", None),
        step("a", 0, 0.0, true),
        summary("a", 1.0),
    ] {
        writeln!(gz, "{}", serde_json::to_string(&rec).unwrap()).unwrap();
    }
    gz.finish().unwrap();
    let eps: Vec<_> = read_logs(&[dir.path().to_path_buf()], None, ReadOptions::default())
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(eps[0].steps.len(), 1);
}

#[test]
fn sidecar_round_trip_and_reader_lookup() {
    let dir = tempfile::tempdir().unwrap();
    let side = dir.path().join("a.safetensors");
    let mut sw = SidecarWriter::create(&side, "a", &[(1, 2), (3, 4)]).unwrap();
    sw.push_step(0, &[matrix(0.0), matrix(2.0)]).unwrap();
    sw.push_step(1, &[matrix(1.0), matrix(2.0)]).unwrap();
    assert!(
        sw.push_step(1, &[matrix(1.0), matrix(2.0)]).is_err(),
        "steps must increase"
    );
    assert!(
        sw.push_step(2, &[matrix(1.0)]).is_err(),
        "one matrix per head"
    );
    sw.finish().unwrap();
    assert!(!dir.path().join("a.safetensors.partial").exists());
    // The safetensors crate itself reads what we wrote.
    let bytes = std::fs::read(&side).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("step.000001").unwrap().shape(), &[2, 2, 3]);
    let back = read_sidecar(&side).unwrap();
    assert_eq!(back.heads, vec![(1, 2), (3, 4)]);
    assert_eq!(back.steps[1], (1, vec![matrix(1.0), matrix(2.0)]));

    // A log with the sidecar and no inline data: the reader fills matrices and metrics from it.
    let log = dir.path().join("log.jsonl");
    let mut w = EpisodeLogWriter::create(&log).unwrap();
    for rec in [
        header("a", Some("a.safetensors")),
        step("a", 0, 0.0, false),
        step("a", 1, 0.5, false),
        summary("a", 1.0),
    ] {
        w.write(&rec).unwrap();
    }
    drop(w);
    let opts = ReadOptions {
        heads: None,
        matrices: true,
    };
    let eps: Vec<_> = read_logs(&[log], None, opts)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let obs = &eps[0].steps[1].heads[&(1, 2)];
    assert_eq!(obs.matrix, Some(matrix(1.0)));
    assert_eq!(obs.metrics, HeadMetrics::from_matrix(&matrix(1.0)));
}

#[test]
fn create_new_never_replaces_an_existing_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.jsonl");
    let mut w = EpisodeLogWriter::create_new(&path).unwrap();
    w.write(&header("a", None)).unwrap();
    let err = EpisodeLogWriter::create_new(&path).unwrap_err();
    assert!(err.to_string().contains("ep.jsonl"), "{err}");
    let kept: Vec<_> = read_logs(std::slice::from_ref(&path), None, ReadOptions::default())
        .unwrap()
        .map(|e| e.unwrap().episode_id)
        .collect();
    assert_eq!(kept, ["a"]);
}
