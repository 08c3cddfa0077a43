//! `navheads-lab demo --record FILE.mcap`: the recording of a simulated episode with a forced
//! alarm, read back with the PyPI `mcap` reader (`record/tests/read_mcap.py`; `scripts/test.sh`
//! installs it).

use std::process::Command;

use navheads_record::pypi::read_back;

const BIN: &str = env!("CARGO_BIN_EXE_navheads-lab");

#[test]
fn the_demo_records_every_channel_and_the_reader_counts_what_it_printed() {
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("episode.mcap");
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
        .arg("--record")
        .arg(&mcap)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // W = 1, P = 2: steps 0, 1, 2 (fired), the rollback to step 0, steps 1, 2 (fired again, and
    // the demo ends there, --max-rollbacks 1): five answers, two alarms, one rollback.
    assert_eq!(stdout.matches("FIRED").count(), 2, "{stdout}");
    let read = read_back(&mcap);
    let count = |topic: &str| {
        read["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("no channel {topic}: {read:#}"))
    };
    for (topic, schema) in [
        ("/navheads/pose", "foxglove.PoseInFrame"),
        ("/navheads/camera", "foxglove.CompressedImage"),
        ("/navheads/costmap", "foxglove.Grid"),
        ("/navheads/action", "navheads.Action"),
        ("/navheads/detector", "navheads.Detector"),
        ("/navheads/anomaly", "navheads.Anomaly"),
        ("/navheads/rollback", "navheads.Rollback"),
    ] {
        let c = count(topic);
        assert_eq!(
            (c["schema"].as_str(), c["schema_title"].as_str()),
            (Some(schema), Some(schema))
        );
        assert_eq!(
            (
                c["message_encoding"].as_str(),
                c["schema_encoding"].as_str()
            ),
            (Some("json"), Some("jsonschema"))
        );
    }
    let n = |topic: &str| count(topic)["count"].as_u64().unwrap();
    assert_eq!(n("/navheads/camera"), 5, "one frame per VLA request");
    assert_eq!(n("/navheads/action"), 5);
    assert_eq!(n("/navheads/detector"), 5);
    assert_eq!(n("/navheads/anomaly"), 2);
    assert_eq!(n("/navheads/rollback"), 1);
    assert!(n("/navheads/costmap") >= 1);
    // What the demo said it recorded is what the reader found.
    let line = stdout
        .lines()
        .find(|l| l.starts_with("recorded "))
        .unwrap_or_else(|| panic!("{stdout}"));
    for c in read["channels"].as_array().unwrap() {
        let said = format!("{} {}", c["topic"].as_str().unwrap(), c["count"]);
        assert!(line.contains(&said), "{said} not in {line}");
    }
    assert_eq!(read["log_time_ordered"], true);
    let first = &read["first_message"];
    assert_eq!(first["/navheads/camera"]["format"], "png");
    assert_eq!(first["/navheads/costmap"]["column_count"], 128);
    assert_eq!(first["/navheads/costmap"]["cell_size"]["x"], 0.05);
    assert_eq!(first["/navheads/rollback"]["to_step"], 0);
    assert_eq!(first["/navheads/pose"]["frame_id"], "odom");
}
