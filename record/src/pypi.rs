//! Reading a recording back with the PyPI `mcap` reader, Foxglove's own, as the tests of every
//! crate that writes MCAP do (feature `pypi-check`; `scripts/test.sh` installs the reader).

use std::path::Path;
use std::process::Command;

/// What `record/tests/read_mcap.py` finds in `file`: per channel its topic, encodings, schema and
/// message count, the log-time order, and one decoded message per topic. Panics, naming the
/// reader's error, when it cannot read the file: this is for tests.
pub fn read_back(file: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_mcap.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(file)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "the mcap reader failed (`pip install mcap`; scripts/test.sh does): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reader prints JSON")
}
