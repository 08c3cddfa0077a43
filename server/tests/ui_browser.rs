//! `/ui` in a real browser: Debian's Chromium driven by playwright-core (`tests/ui/dashboard.mjs`)
//! against a server on loopback with an API key. `scripts/test.sh` installs Chromium, Node's
//! packages (`tests/ui/package-lock.json`) and runs this; without them the test fails and says
//! what is missing.
//!
//! Screenshots go to `NAVHEADS_UI_SCREENSHOTS` (default: this test's folder under `target/`);
//! `NAVHEADS_UI_SCREENSHOTS=$PWD/docs/img cargo test -p navheads-server --test ui_browser`
//! refreshes the README's.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{TestServer, test_config};

const KEY: &str = "dashboard-test-key";
/// The whole browser run; it takes about 10 s on two cores.
const LIMIT: Duration = Duration::from_secs(180);

#[test]
fn the_dashboard_follows_an_episode_in_chromium_and_shows_a_wrong_key_error() {
    let ui = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ui");
    let chromium = std::env::var_os("NAVHEADS_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    assert!(
        chromium.exists(),
        "{} is missing: `apt-get install chromium` (scripts/test.sh does), or set NAVHEADS_CHROMIUM",
        chromium.display()
    );
    assert!(
        ui.join("node_modules/playwright-core").is_dir(),
        "playwright-core is missing: `npm ci --prefix server/tests/ui` (scripts/test.sh does)"
    );
    let shots = std::env::var_os("NAVHEADS_UI_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("ui-screenshots"));
    std::fs::create_dir_all(&shots).unwrap();

    let t = TestServer::start(navheads_server::ServeConfig {
        api_key: Some(KEY.into()),
        ..test_config()
    });
    let mut child = Command::new("node")
        .arg(ui.join("dashboard.mjs"))
        .current_dir(&ui)
        .env("NAVHEADS_URL", t.server.url())
        .env("NAVHEADS_KEY", KEY)
        .env("NAVHEADS_SCREENSHOTS", &shots)
        .env("NAVHEADS_CHROMIUM", &chromium)
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("node runs (Node.js 18 or newer)");
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > LIMIT {
            let _ = child.kill();
            panic!("the browser test ran past {LIMIT:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "the browser test failed: {status}");
    for name in [
        "dashboard.png",
        "dashboard-narrow.png",
        "dashboard-wrong-key.png",
    ] {
        let bytes = std::fs::read(shots.join(name)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{name} is a PNG");
    }
}
