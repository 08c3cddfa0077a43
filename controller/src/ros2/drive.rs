//! `navheads-robot drive --ros2`: the episode loop of `crate::runner` with [`Ros2Robot`] as its
//! station. The robot waits, publishing zero, for the server and for every input; then the
//! navigator ticks at the control rate while the holds watch the inputs and the server's pulse,
//! the costmap goes out at its rate and one status object per tick; every way out publishes zero
//! on `/cmd_vel` last. What is ROS 2 here is the station (the inputs' staleness, the DDS wait,
//! the status and costmap topics) and the mapping of the config file onto the episode's options
//! ([`plan`]).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use serde::Serialize;

use super::config::DriveConfig;
use super::inputs::InputCounts;
use super::msg::Time;
use super::robot::{Ros2Error, Ros2Robot};
use super::waiting::{Waiting, summary};
use crate::client::{ClientConfig, PlannerClient, episode_request};
use crate::clock::Clock;
use crate::config::ConfigError;
use crate::costmap::Costmap;
use crate::geometry::planar;
use crate::heartbeat::HeartbeatConfig;
use crate::navigator::Navigator;
use crate::policy::NetworkWeights;
use crate::runner::{self, DrivePlan, RunOptions, StartOptions, Status, Summary, Tick};
use crate::station::Station;

/// What the episode needs besides the config file.
#[derive(Debug, Clone)]
pub struct DriveOptions {
    /// Where the server is, and its key.
    pub client: ClientConfig,
    /// The navigation instruction.
    pub instruction: String,
    /// Give up if the server is not ready, or an input has not arrived, within this (s).
    pub start_timeout_s: f64,
    /// End the episode after this long (s); none: until `stop`, a fatal error or a signal.
    pub max_duration_s: Option<f64>,
    /// Record the episode into this MCAP file (`crate::recording`), stamped with the robot's
    /// clock from the Unix time it started at.
    pub record: Option<PathBuf>,
}

/// The closing report: the episode's, and the input counters.
#[derive(Debug, Clone, Serialize)]
pub struct DriveSummary {
    #[serde(flatten)]
    pub episode: Summary,
    pub inputs: InputCounts,
}

/// A failure that ends the drive (zero has been published before it is returned).
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Ros2(#[from] Ros2Error),
    #[error(transparent)]
    Episode(#[from] runner::DriveError<Ros2Error>),
}

/// The episode's options from the config file and the command line: the start limit, the
/// heartbeat (`server_timeout_s`, `heartbeat_period_s`), the costmap rate and the time limit.
pub fn plan(cfg: &DriveConfig, opts: &DriveOptions) -> Result<DrivePlan, ConfigError> {
    let secs = |config: &'static str, parameter: &'static str, s: f64| {
        Duration::try_from_secs_f64(s).map_err(|_| {
            ConfigError::new(
                config,
                parameter,
                s,
                "must be a number of seconds a Duration holds",
            )
        })
    };
    Ok(DrivePlan {
        request: episode_request(opts.instruction.clone(), None),
        start: StartOptions {
            timeout: secs("DriveOptions", "start_timeout_s", opts.start_timeout_s)?,
            timeout_setting: Some("--start-timeout-s"),
            unreachable_after: None,
        },
        run: RunOptions {
            heartbeat: Some(HeartbeatConfig {
                period: secs(
                    "Ros2Config",
                    "heartbeat_period_s",
                    cfg.ros2.heartbeat_period_s,
                )?,
                timeout: secs("Ros2Config", "server_timeout_s", cfg.ros2.server_timeout_s)?,
            }),
            costmap_period: Some(secs(
                "Ros2Config",
                "costmap_rate_hz",
                1.0 / cfg.ros2.costmap_rate_hz,
            )?),
            max_duration: opts
                .max_duration_s
                .map(|s| secs("DriveOptions", "max_duration_s", s))
                .transpose()?,
        },
        record: opts.record.clone(),
    })
}

/// Runs one episode. `stop` is set by the caller's signal handler; `clock` is the robot's.
pub fn drive(
    cfg: &DriveConfig,
    opts: &DriveOptions,
    actor: &NetworkWeights,
    stop: Arc<AtomicBool>,
    clock: Arc<dyn Clock>,
) -> Result<DriveSummary, DriveError> {
    cfg.validate()?;
    let plan = plan(cfg, opts)?;
    let domain = cfg
        .ros2
        .domain(std::env::var("ROS_DOMAIN_ID").ok().as_deref())?;
    let client = PlannerClient::new(&opts.client)?;
    let mut robot = Ros2Robot::new(&cfg.ros2, domain, clock.clone())?;
    let episode = runner::drive(
        &mut robot,
        &client,
        &plan,
        actor,
        &cfg.navigator(),
        clock,
        &stop,
    )?;
    Ok(DriveSummary {
        episode,
        inputs: robot.counts(),
    })
}

/// The status topic's object: the episode's state, the stamp of the odometry this tick's command
/// was computed from, the input counters and what the robot waits for.
#[derive(Debug, Serialize)]
pub(super) struct Ros2Status<'a> {
    #[serde(flatten)]
    pub status: Status<'a>,
    /// Header stamp (s) of the odometry this tick's command was computed from.
    pub odom_stamp_s: Option<f64>,
    pub inputs: InputCounts,
    /// The inputs missing or stale, as last reported (once a second), with what the domain
    /// offers that could be meant.
    pub waiting_for: &'a [Waiting],
}

impl Station for Ros2Robot {
    fn watched(&self) -> Vec<&'static str> {
        self.watched_inputs()
    }

    fn stale(&self) -> Option<&'static str> {
        self.stale_input()
    }

    fn waiting_for(&self) -> Option<String> {
        let waiting = self.diagnose();
        (!waiting.is_empty()).then(|| summary(&waiting))
    }

    fn command_zero(&mut self) {
        self.publish_zero();
    }

    fn wait_until(&mut self, deadline: Duration, _idle: bool, stop: &AtomicBool) {
        self.pump_until(deadline, stop);
    }

    fn publish(&mut self, tick: &Tick, nav: &Navigator) {
        let status = Ros2Status {
            status: Status::new(tick, nav, self.pose().map(|p| planar(&p))),
            odom_stamp_s: self.odometry_stamp().map(|t| t.as_secs_f64()),
            inputs: self.counts(),
            waiting_for: self.waiting(),
        };
        let json =
            serde_json::to_string(&status).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
        self.publish_status_text(json);
    }

    /// Stamped with the wall clock, as ROS header stamps are.
    fn publish_costmap(&mut self, costmap: &Costmap) {
        self.publish_costmap_at(costmap, Time::from_secs_f64(wall_s()));
    }
}

/// Seconds since the Unix epoch: ROS header stamps are wall-clock time.
pub(super) fn wall_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}
