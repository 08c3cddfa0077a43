//! A fleet on loopback: Debian's `redis-server` and `haproxy` (with `deploy/haproxy.cfg`, the file
//! operators use) in front of `navheads serve` replicas, each a real process started and stopped
//! by its PID, every wait bounded.

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::HarnessError;
use crate::server::{WALL_LIMIT, client};

/// A free loopback port (bound, then let go: the process started next takes it).
pub fn free_port() -> Result<u16, HarnessError> {
    let io = |e: std::io::Error| HarnessError::Process(format!("finding a free port: {e}"));
    Ok(TcpListener::bind("127.0.0.1:0")
        .map_err(io)?
        .local_addr()
        .map_err(io)?
        .port())
}

/// A child process, SIGKILLed and reaped when dropped unless it ended before.
pub struct Process {
    child: Child,
    /// Where its stderr goes.
    pub log: PathBuf,
}

impl Process {
    fn spawn(name: &str, mut command: Command, log_dir: &Path) -> Result<Self, HarnessError> {
        let log = log_dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log)
            .map_err(|e| HarnessError::Process(format!("{}: {e}", log.display())))?;
        let child = command
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .map_err(|e| HarnessError::Process(format!("starting {name}: {e}")))?;
        Ok(Process { child, log })
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL (a replica that dies), then reap it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// What it wrote to stderr, for a failure message.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.kill();
        }
    }
}

/// Waits until `addr` accepts connections, for at most [`WALL_LIMIT`].
fn wait_listening(what: &str, addr: SocketAddr) -> Result<(), HarnessError> {
    let started = Instant::now();
    while TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
        if started.elapsed() > WALL_LIMIT {
            return Err(HarnessError::Timeout {
                what: format!("{what} listening on {addr}"),
                limit: WALL_LIMIT,
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// Waits until `GET url/readyz` answers 200.
pub fn wait_ready(url: &str) -> Result<(), HarnessError> {
    let client = client(url)?;
    let started = Instant::now();
    while !client.ready().unwrap_or(false) {
        if started.elapsed() > WALL_LIMIT {
            return Err(HarnessError::Timeout {
                what: format!("{url} becoming ready"),
                limit: WALL_LIMIT,
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// `redis-server` on `port`, loopback only, nothing written to disk.
pub fn redis(port: u16, log_dir: &Path) -> Result<Process, HarnessError> {
    let mut command = Command::new("redis-server");
    command
        .args(["--bind", "127.0.0.1", "--port", &port.to_string()])
        .args(["--save", "", "--appendonly", "no"]);
    let process = Process::spawn("redis", command, log_dir)?;
    wait_listening("redis-server", SocketAddr::from(([127, 0, 0, 1], port)))?;
    Ok(process)
}

/// `haproxy` in the foreground with `deploy/haproxy.cfg`, listening on `port` in front of
/// `replicas` (two, as the file names them).
pub fn haproxy(port: u16, replicas: [u16; 2], log_dir: &Path) -> Result<Process, HarnessError> {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/haproxy.cfg");
    let mut command = Command::new("haproxy");
    command
        .arg("-db")
        .arg("-f")
        .arg(&config)
        .env("NAVHEADS_LB_BIND", format!("127.0.0.1:{port}"))
        .env("NAVHEADS_REPLICA1", format!("127.0.0.1:{}", replicas[0]))
        .env("NAVHEADS_REPLICA2", format!("127.0.0.1:{}", replicas[1]));
    let process = Process::spawn("haproxy", command, log_dir)?;
    wait_listening("haproxy", SocketAddr::from(([127, 0, 0, 1], port)))?;
    Ok(process)
}

/// The `navheads` binary the workspace's tests built (beside this test's binary), or
/// `$NAVHEADS_BIN`.
pub fn navheads_bin() -> Result<PathBuf, HarnessError> {
    if let Some(path) = std::env::var_os("NAVHEADS_BIN") {
        return Ok(path.into());
    }
    let exe = std::env::current_exe()
        .map_err(|e| HarnessError::Process(format!("locating the test binary: {e}")))?;
    // target/<profile>/deps/<test> → target/<profile>/navheads
    let bin = exe
        .parent()
        .and_then(Path::parent)
        .map(|dir| dir.join("navheads"))
        .filter(|bin| bin.exists())
        .ok_or_else(|| {
            HarnessError::Process(format!(
                "no navheads binary next to {}: run `cargo test --workspace` (it builds it) or set NAVHEADS_BIN",
                exe.display()
            ))
        })?;
    Ok(bin)
}

/// `navheads serve` on `port` with the shared state at `redis_url`, serving `model`, and `extra`
/// flags.
pub fn replica(
    name: &str,
    port: u16,
    model: &str,
    redis_url: &str,
    extra: &[&str],
    log_dir: &Path,
) -> Result<Process, HarnessError> {
    let mut command = Command::new(navheads_bin()?);
    command
        .args(["serve", "--bind", &format!("127.0.0.1:{port}")])
        .args(["--model", model, "--state", redis_url])
        .args(extra)
        .env("RUST_LOG", "info");
    Process::spawn(name, command, log_dir)
}
