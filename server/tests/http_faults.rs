//! Faults, each on a real server over loopback: the process SIGKILLed mid-step, the log folder full
//! or gone mid-episode, a client that leaves mid-request, SIGTERM with steps in flight. Every wait is
//! bounded; every server listens on 127.0.0.1 only.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{TestServer, code, frame_b64, test_config};
use navheads_heads::log::{ReadOptions, read_logs};
use navheads_server::ServeConfig;
use navheads_study::r2r::read_episodes;
use serde_json::{Value, json};

const R2R_VAL_SEEN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../shared/data/R2R_VLNCE_v1-3_preprocessed/val_seen/val_seen.json.gz"
);

/// `navheads serve` as a child process, its stderr drained into `log` by a thread (a full pipe
/// would block the server's logging).
struct Served {
    child: Child,
    base: String,
    log: Arc<Mutex<String>>,
}

impl Served {
    /// Runs `shell` (a bash command line ending in `exec "$@"`) with the binary and `args`, and
    /// waits until `/readyz` answers 200.
    fn start_with(shell: &str, args: &[&str]) -> Self {
        let mut child = Command::new("bash")
            .arg("-c")
            .arg(shell)
            .arg("bash")
            .arg(env!("CARGO_BIN_EXE_navheads"))
            .args(["serve", "--bind", "127.0.0.1:0"])
            .args(args)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("bash runs the server");
        let log = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let mut stderr = BufReader::new(child.stderr.take().unwrap());
        let sink = Arc::clone(&log);
        std::thread::spawn(move || {
            let mut line = String::new();
            while stderr.read_line(&mut line).is_ok_and(|n| n > 0) {
                if let Some(rest) = line.split("listening on http://").nth(1) {
                    let _ = tx.send(rest.trim().to_string());
                }
                sink.lock().unwrap().push_str(&line);
                line.clear();
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(120))
            .unwrap_or_else(|_| panic!("the server never listened:\n{}", log.lock().unwrap()));
        let base = format!("http://{addr}");
        let started = Instant::now();
        while ureq::get(&format!("{base}/readyz")).call().is_err() {
            assert!(started.elapsed() < Duration::from_secs(120), "never ready");
            std::thread::sleep(Duration::from_millis(20));
        }
        Served { child, base, log }
    }

    fn start(args: &[&str]) -> Self {
        Self::start_with(r#"exec "$@""#, args)
    }

    fn signal(&self, name: &str) {
        let sent = Command::new("kill")
            .args([&format!("-{name}"), &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(sent.success());
    }

    /// Waits for the process to end, at most `limit`.
    fn wait(&mut self, limit: Duration) -> std::process::ExitStatus {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            if started.elapsed() > limit {
                let _ = self.child.kill();
                panic!(
                    "the server did not exit within {limit:?}:\n{}",
                    self.log.lock().unwrap()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn agent() -> ureq::Agent {
    ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(60))
        .build()
}

/// (status, body) for an answer, or None when there was none (connection refused or cut).
fn send(result: Result<ureq::Response, ureq::Error>) -> Option<(u16, Value)> {
    match result {
        Ok(r) | Err(ureq::Error::Status(_, r)) => {
            let status = r.status();
            Some((status, r.into_json().unwrap_or(Value::Null)))
        }
        Err(ureq::Error::Transport(_)) => None,
    }
}

fn pose(x: f64) -> Value {
    json!({"x": x, "y": 0.0, "z": 0.0, "yaw": 0.0})
}

/// Every line of every `*.jsonl` in `dir` is a whole JSON record ending in a newline.
fn assert_whole_records(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jsonl"))
        .collect();
    files.sort();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        assert!(text.ends_with('\n'), "{} ends mid-record", file.display());
        for (i, line) in text.lines().enumerate() {
            serde_json::from_str::<Value>(line).unwrap_or_else(|e| {
                panic!("{}:{}: not a whole record ({e})", file.display(), i + 1)
            });
        }
    }
    files
}

#[test]
fn sigkill_mid_step_leaves_logs_of_whole_records_that_the_study_reads() {
    let logs = tempfile::tempdir().unwrap();
    let mut served = Served::start(&["--log-dir", logs.path().to_str().unwrap()]);
    let r2r: Vec<_> = read_episodes(R2R_VAL_SEEN)
        .unwrap()
        .into_iter()
        .take(3)
        .collect();
    let ids: Vec<String> = r2r
        .iter()
        .map(|ep| {
            let (status, v) = send(
                agent()
                    .post(&format!("{}/v1/episodes", served.base))
                    .send_json(
                        json!({"instruction": ep.instruction, "source_episode_id": ep.episode_id}),
                    ),
            )
            .unwrap();
            assert_eq!(status, 201, "{v}");
            v["episode_id"].as_str().unwrap().to_string()
        })
        .collect();
    // Three robots step as fast as they are answered until the server dies under them.
    let answered = Arc::new(Mutex::new(0usize));
    let robots: Vec<_> = ids
        .iter()
        .zip(&r2r)
        .map(|(id, ep)| {
            let url = format!("{}/v1/episodes/{id}/steps", served.base);
            let path = ep.reference_path.clone();
            let answered = Arc::clone(&answered);
            std::thread::spawn(move || {
                for (i, p) in path.iter().cycle().enumerate().take(200) {
                    let body = json!({"image": frame_b64(i as u8), "pose": {"x": p[0], "y": p[1], "z": p[2], "yaw": 0.0}});
                    match send(agent().post(&url).send_json(body)) {
                        Some((200, _)) => *answered.lock().unwrap() += 1,
                        Some((status, v)) => panic!("step answered {status}: {v}"),
                        None => return,
                    }
                }
            })
        })
        .collect();
    let started = Instant::now();
    while *answered.lock().unwrap() < 9 {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "steps too slow"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // Three robots and one worker: steps are in flight whenever one was just answered.
    served.signal("KILL");
    served.wait(Duration::from_secs(10));
    for r in robots {
        r.join().expect("a robot saw a non-200 answer");
    }

    let files = assert_whole_records(logs.path());
    assert_eq!(files.len(), 3);
    let episodes: Vec<_> = read_logs(&[logs.path().to_path_buf()], None, ReadOptions::default())
        .unwrap()
        .map(|e| e.expect("the reader takes a killed server's log"))
        .collect();
    assert_eq!(episodes.len(), 3);
    let logged: usize = episodes.iter().map(|e| e.steps.len()).sum();
    assert!(logged >= 9, "{logged} steps logged, 9 were answered");
    for ep in &episodes {
        let steps: Vec<usize> = ep.steps.iter().map(|s| s.step).collect();
        assert_eq!(
            steps,
            (0..steps.len()).collect::<Vec<_>>(),
            "{}",
            ep.episode_id
        );
        assert_eq!(ep.success, None, "killed: no summary");
    }
    let labels = logs.path().join("labels.out");
    let out = Command::new(env!("CARGO_BIN_EXE_navheads"))
        .args(["study", "label", "--episodes", R2R_VAL_SEEN, "--logs"])
        .arg(logs.path())
        .arg("--out")
        .arg(&labels)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "study label on a killed server's logs:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = std::fs::read_to_string(&labels).unwrap().lines().count();
    assert_eq!(rows, logged, "one label per logged step");
}

#[test]
fn a_full_log_disk_mid_episode_never_fails_a_step() {
    let logs = tempfile::tempdir().unwrap();
    // The file-size limit is the full disk: every log write past 48 KiB fails (EFBIG; SIGXFSZ is
    // ignored, as it would be for ENOSPC, which has no signal). No root needed.
    let mut served = Served::start_with(
        r#"trap '' XFSZ; ulimit -f 48; exec "$@""#,
        &["--log-dir", logs.path().to_str().unwrap()],
    );
    let agent = agent();
    let (status, v) = send(
        agent
            .post(&format!("{}/v1/episodes", served.base))
            .send_json(json!({"instruction": "Walk down the hall and stop at the stairs."})),
    )
    .unwrap();
    assert_eq!(status, 201, "{v}");
    let id = v["episode_id"].as_str().unwrap().to_string();
    let steps = 40;
    for i in 0..steps {
        let (status, v) = send(
            agent
                .post(&format!("{}/v1/episodes/{id}/steps", served.base))
                .send_json(json!({"image": frame_b64(i as u8), "pose": pose(i as f64 * 0.25)})),
        )
        .unwrap();
        assert_eq!(status, 200, "step {i} with the log disk full: {v}");
    }
    let (_, view) = send(
        agent
            .get(&format!("{}/v1/episodes/{id}", served.base))
            .call(),
    )
    .unwrap();
    let error = view["log_error"]
        .as_str()
        .expect("the episode reports its log stopped");
    assert!(error.contains("episode log stopped"), "{error}");
    assert_eq!(view["next_step"], steps);
    let metrics = agent
        .get(&format!("{}/metrics", served.base))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    assert!(
        metrics.contains("navheads_log_errors_total 1\n"),
        "one failure counted:\n{metrics}"
    );
    let (status, finished) = send(
        agent
            .post(&format!("{}/v1/episodes/{id}/finish", served.base))
            .send_json(json!({"success": false, "spl": 0.0})),
    )
    .unwrap();
    assert_eq!(status, 200, "{finished}");
    assert_eq!(finished["steps"], steps);
    assert!(finished["log_error"].is_string(), "{finished}");
    served.signal("TERM");
    assert!(served.wait(Duration::from_secs(30)).success());

    // The log holds whole records up to the failure and reads as the first steps of the episode.
    assert_whole_records(logs.path());
    let ep = read_logs(&[logs.path().to_path_buf()], None, ReadOptions::default())
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let logged: Vec<usize> = ep.steps.iter().map(|s| s.step).collect();
    assert!(
        !logged.is_empty() && logged.len() < steps,
        "{} of {steps} steps logged",
        logged.len()
    );
    assert_eq!(logged, (0..logged.len()).collect::<Vec<_>>());
}

#[test]
fn a_log_folder_gone_mid_run_still_serves_new_episodes() {
    let root = tempfile::tempdir().unwrap();
    let logs = root.path().join("logs");
    let t = TestServer::start(ServeConfig {
        log_dir: Some(logs.clone()),
        ..test_config()
    });
    let before = t.create(json!({"instruction": "Go to the kitchen."}));
    t.step_ok(&before, 0, 0.0, json!({}));
    // The folder is moved away and a file takes its name: no new log can be created there, even
    // by root (which ignores permission bits).
    std::fs::rename(&logs, root.path().join("moved")).unwrap();
    std::fs::write(&logs, b"not a folder").unwrap();

    let (status, created) = t.post("/v1/episodes", &json!({"instruction": "Go to the porch."}));
    assert_eq!(status, 201, "{created}");
    let after = created["episode_id"].as_str().unwrap().to_string();
    let why = created["log_error"]
        .as_str()
        .expect("creation reports the log error");
    assert!(why.contains("cannot create the episode log"), "{why}");
    t.step_ok(&after, 1, 0.0, json!({}));
    t.step_ok(&before, 2, 0.25, json!({}));
    let (_, view) = t.get(&format!("/v1/episodes/{after}"));
    assert_eq!(view["log_error"], created["log_error"]);
    let (_, view) = t.get(&format!("/v1/episodes/{before}"));
    assert!(
        view.get("log_error").is_none(),
        "the open log goes on: {view}"
    );
    let (_, metrics) = t.get_text("/metrics");
    assert!(
        metrics.contains("navheads_log_errors_total 1\n"),
        "{metrics}"
    );
}

/// Sends a whole step request on a raw connection and closes it before any answer.
fn post_and_leave(addr: std::net::SocketAddr, path: &str, body: &[u8], send_all: bool) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream
        .set_write_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    write!(
        stream,
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    let sent = if send_all {
        body
    } else {
        &body[..body.len() / 2]
    };
    stream.write_all(sent).unwrap();
    stream.flush().unwrap();
    // Long enough for the request to reach the worker's (slowed) queue.
    std::thread::sleep(Duration::from_millis(300));
    stream.shutdown(std::net::Shutdown::Both).unwrap();
}

#[test]
fn a_client_that_leaves_mid_request_never_leaves_its_episode_busy() {
    // A slow worker (the documented test hook) makes sure the request is still running when its
    // client goes.
    let t = TestServer::start(ServeConfig {
        worker_delay: Duration::from_millis(1500),
        deadline: Duration::from_secs(20),
        ..test_config()
    });
    let id = t.create(json!({"instruction": "Wait by the door."}));
    let path = format!("/v1/episodes/{id}/steps");
    let body = json!({"image": frame_b64(0), "pose": pose(0.0)}).to_string();
    for send_all in [true, false] {
        post_and_leave(t.server.addr(), &path, body.as_bytes(), send_all);
        // The next step on the episode must be served, after at most the abandoned one's time.
        let started = Instant::now();
        loop {
            let (status, v) = t.step(&id, 1, 0.0, json!({}));
            if status == 200 {
                break;
            }
            assert_eq!(
                (status, code(&v)),
                (409, "episode_busy"),
                "after a client left (whole body: {send_all})"
            );
            assert!(
                started.elapsed() < Duration::from_secs(10),
                "the episode stayed busy after its client left (whole body: {send_all})"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    // Only the answered steps count: an abandoned step is skipped, not run for nobody.
    let (_, view) = t.get(&format!("/v1/episodes/{id}"));
    assert_eq!(
        (view["frames"].as_u64(), view["next_step"].as_u64()),
        (Some(2), Some(2)),
        "{view}"
    );
}

#[test]
fn sigterm_drains_the_steps_in_flight_within_the_deadline() {
    let logs = tempfile::tempdir().unwrap();
    let mut served = Served::start(&[
        "--log-dir",
        logs.path().to_str().unwrap(),
        "--deadline-ms",
        "20000",
        // Room for all nine in the queue: they may all arrive before the worker takes the first.
        "--queue",
        "9",
    ]);
    let client = agent();
    // Nine steps in flight, each on its own episode: one running, the rest queued.
    let ids: Vec<String> = (0..9)
        .map(|i| {
            let (status, v) = send(
                client
                    .post(&format!("{}/v1/episodes", served.base))
                    .send_json(json!({"instruction": format!("Robot {i}: walk to the door.")})),
            )
            .unwrap();
            assert_eq!(status, 201, "{v}");
            v["episode_id"].as_str().unwrap().to_string()
        })
        .collect();
    let (tx, rx) = std::sync::mpsc::channel();
    let robots: Vec<_> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let url = format!("{}/v1/episodes/{id}/steps", served.base);
            let tx = tx.clone();
            std::thread::spawn(move || {
                let answer = send(
                    agent()
                        .post(&url)
                        .send_json(json!({"image": frame_b64(i as u8), "pose": pose(0.0)})),
                );
                let _ = tx.send(());
                answer
            })
        })
        .collect();
    // The first answer means the other eight are queued or running.
    rx.recv_timeout(Duration::from_secs(60))
        .expect("no step was answered");
    let term = Instant::now();
    served.signal("TERM");
    let status = served.wait(Duration::from_secs(20));
    let drained_in = term.elapsed();
    assert!(
        status.success(),
        "exit {status:?}:\n{}",
        served.log.lock().unwrap()
    );
    for (i, r) in robots.into_iter().enumerate() {
        let answer = r.join().unwrap();
        assert_eq!(
            answer.as_ref().map(|(s, _)| *s),
            Some(200),
            "step {i} in flight at SIGTERM: {answer:?}"
        );
    }
    assert!(
        drained_in < Duration::from_secs(20),
        "drained in {drained_in:?}"
    );
    assert!(
        served
            .log
            .lock()
            .unwrap()
            .contains("all episode logs closed")
    );
    let episodes: Vec<_> = read_logs(&[logs.path().to_path_buf()], None, ReadOptions::default())
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(episodes.len(), 9);
    assert!(
        episodes.iter().all(|e| e.steps.len() == 1),
        "every drained step is logged"
    );
}
