//! Servers and episodes for the tests: the `navheads serve` library on a free loopback port.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use std::convert::Infallible;

use navheads_api::{DetectorConfig, Direction, HeadId};
use navheads_controller::navigator::NavigatorError;
use navheads_controller::runner::OpenError;
use navheads_controller::{ClientConfig, PlannerClient};
use navheads_model::{TinySpec, make_tiny};
use navheads_server::{ModelChoice, RunningServer, ServeConfig};

/// Longest a helper waits on the server (wall clock) before it fails the test instead of hanging;
/// a bound, never a timing assertion.
pub const WALL_LIMIT: Duration = Duration::from_secs(120);

/// Seed of a tiny checkpoint that answers `move forward 25 cm` for a few steps and then `stop`
/// (three forwards on synthetic frames, two on the simulator's): found by a scan of seeds 1–16
/// with the current tiny generator, since the embedded seed-0 model never says `stop`. If the
/// generator changes, rescan and update this seed.
pub const STOPPING_SEED: u64 = 8;

/// Why a helper failed.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error("starting the server: {0}")]
    Serve(#[from] navheads_server::ServeError),
    #[error("writing the tiny checkpoint to {dir}: {message}")]
    Checkpoint { dir: PathBuf, message: String },
    #[error("client: {0}")]
    Client(#[from] navheads_controller::client::ClientError),
    #[error("config: {0}")]
    Config(#[from] navheads_controller::ConfigError),
    #[error("policy: {0}")]
    Policy(#[from] navheads_controller::PolicyError),
    #[error("opening the episode: {0}")]
    Open(#[from] OpenError),
    #[error("navigator: {0}")]
    Navigator(#[from] NavigatorError<Infallible>),
    #[error("{0}")]
    Process(String),
    #[error("{what} did not happen within {limit:?} of wall time")]
    Timeout { what: String, limit: Duration },
}

/// A config for `bind` (port 0 picks a free one) serving `model`, logging into `log_dir` if given.
pub fn loopback_config(
    bind: SocketAddr,
    model: ModelChoice,
    log_dir: Option<&Path>,
) -> ServeConfig {
    ServeConfig {
        bind,
        model,
        log_dir: log_dir.map(Path::to_path_buf),
        ..ServeConfig::default()
    }
}

/// Any free loopback port.
pub fn any_port() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 0))
}

/// Starts the server and waits until `/readyz` answers 200 (the model's warm-up pass).
pub fn serve(config: ServeConfig) -> Result<RunningServer, HarnessError> {
    let server = RunningServer::start(config)?;
    let client = client(&server.url())?;
    let started = Instant::now();
    while !client.ready().unwrap_or(false) {
        if started.elapsed() > WALL_LIMIT {
            return Err(HarnessError::Timeout {
                what: format!("{} becoming ready", server.url()),
                limit: WALL_LIMIT,
            });
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(server)
}

/// Writes the [`STOPPING_SEED`] tiny checkpoint into `dir` and returns it as a model to serve.
pub fn stopping_model(dir: &Path) -> Result<ModelChoice, HarnessError> {
    let spec = TinySpec {
        seed: STOPPING_SEED,
        ..TinySpec::default()
    };
    make_tiny(dir, &spec).map_err(|e| HarnessError::Checkpoint {
        dir: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(ModelChoice::Load(dir.display().to_string()))
}

/// A blocking client for `url` with the default timeouts.
pub fn client(url: &str) -> Result<PlannerClient, HarnessError> {
    Ok(PlannerClient::new(&ClientConfig {
        base_url: url.to_string(),
        ..ClientConfig::default()
    })?)
}

/// A detector that must fire: every R_t is above τ = 0, so the alarm fires on the first scored
/// step after the warm-up of `window` steps (patience 1), on the server's own heads.
pub fn firing_detector(heads: &[HeadId], window: usize) -> DetectorConfig {
    DetectorConfig {
        heads: heads.to_vec(),
        window,
        patience: 1,
        threshold: 0.0,
        direction: Direction::Above,
    }
}
