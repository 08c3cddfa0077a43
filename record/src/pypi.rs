//! Reading a recording back with the PyPI `mcap` reader, Foxglove's own, and validating every
//! message against its channel's schema with the PyPI `jsonschema` package, as the tests of every
//! crate that writes MCAP do (feature `pypi-check`; `scripts/test.sh` installs both packages).

use std::path::Path;
use std::process::Command;

/// What `record/tests/read_mcap.py` finds in `file`: per channel its topic, encodings, schema and
/// message count, the log-time order, and one decoded message per topic. Panics, naming the
/// reader's error, when it cannot read the file or a message does not match its schema: this is
/// for tests.
pub fn read_back(file: &Path) -> serde_json::Value {
    try_read_back(file).unwrap_or_else(|e| {
        panic!("the mcap reader refused the file (`pip install mcap jsonschema`; scripts/test.sh does): {e}")
    })
}

/// [`read_back`], with the reader's complaint as the error instead of a panic.
pub fn try_read_back(file: &Path) -> Result<serde_json::Value, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_mcap.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(file)
        .output()
        .map_err(|e| format!("running python3: {e}"))?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("the reader's output is not JSON: {e}"))
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::path::Path;

    use crate::Topic;

    /// A file whose one `/navheads/action` message is `message`, on the channel's real schema.
    fn action_file(dir: &Path, message: &str) -> std::path::PathBuf {
        let file = dir.join("action.mcap");
        let out = std::io::BufWriter::new(std::fs::File::create(&file).unwrap());
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .create(out)
            .unwrap();
        let topic = Topic::Action;
        let schema = w
            .add_schema(topic.schema_name(), "jsonschema", topic.schema().as_bytes())
            .unwrap();
        let channel = w
            .add_channel(schema, topic.name(), "json", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 1,
            log_time: 1,
            publish_time: 1,
        };
        w.write_to_known_channel(&header, message.as_bytes())
            .unwrap();
        w.finish().unwrap();
        file
    }

    const TIME: &str = r#""timestamp": {"sec": 0, "nsec": 1}, "step": 0"#;

    #[test]
    fn a_message_off_its_schema_is_refused_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let good = format!(r#"{{{TIME}, "kind": "stop", "raw_text": "stop", "fallback": false}}"#);
        assert!(super::try_read_back(&action_file(dir.path(), &good)).is_ok());
        for (message, complaint) in [
            // Off the embedded schema: a kind that `ActionKind` does not have.
            (
                format!(r#"{{{TIME}, "kind": "jump", "raw_text": "", "fallback": false}}"#),
                "embedded schema at kind: 'jump' is not one of",
            ),
            // Off the closed schema: a field the schema does not describe, one it needs.
            (
                format!(
                    r#"{{{TIME}, "kind": "stop", "raw_text": "", "fallback": false, "speed": 1}}"#
                ),
                "closed schema at (the message): Additional properties are not allowed ('speed'",
            ),
            (
                format!(r#"{{{TIME}, "kind": "stop", "fallback": false}}"#),
                "closed schema at (the message): 'raw_text' is a required property",
            ),
        ] {
            let err = super::try_read_back(&action_file(dir.path(), &message)).unwrap_err();
            assert!(
                err.contains("/navheads/action message 1") && err.contains(complaint),
                "{message}: {err}"
            );
        }
    }
}
