//! `drive --ros2`: one episode on a real robot over ROS 2.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, bail};
use navheads_controller::ClientConfig;
use navheads_controller::clock::MonotonicClock;
use navheads_controller::policy::{ACTION_DIM, NetworkWeights};
use navheads_controller::ros2::{DriveConfig, DriveOptions, drive};
use signal_hook::consts::{SIGINT, SIGTERM};

/// Drive one episode on a robot over ROS 2: VLA steps from the server over HTTP, the RL policy
/// between them, the velocity smoother and rollback, at the control rate.
///
/// Reads odometry (nav_msgs/Odometry, /odom), the LiDAR (sensor_msgs/PointCloud2, /points, or a
/// LaserScan) and the camera (sensor_msgs/Image or CompressedImage); publishes
/// geometry_msgs/Twist on /cmd_vel, the costmap as nav_msgs/OccupancyGrid and the episode state
/// as JSON in a std_msgs/String (/navheads/status). Topics, frames, QoS, rates, sensor mounts and
/// the DDS domain come from --config (default: the Scout Mini set-up of the paper,
/// controller/config/scout_mini.json); ROS_DOMAIN_ID applies unless the file sets domain_id. No
/// ROS installation is needed: DDS is RustDDS, in this binary.
///
/// Safety: /cmd_vel gets zero within 0.5 s when odometry, the cloud or the camera goes stale, or
/// the server stops answering /healthz; it is held until they are back. While an input is missing
/// or stale the robot says once a second, on stderr and in the status topic, which one and what
/// the domain offers that could be meant. SIGINT/SIGTERM publish a last zero and end the episode.
/// Exit status 0 when the model said stop, the time limit passed or a signal ended the episode; 1
/// on an error (a signal before the episode started is one).
#[derive(clap::Args)]
pub struct Args {
    /// Drive through ROS 2 topics (the only robot interface so far; required, so a future
    /// interface cannot be picked by accident).
    #[arg(long, required = true)]
    ros2: bool,
    /// The drive config (JSON: sections ros2, pilot, policy, motion, rollback, recorder,
    /// watchdog; each optional, unknown fields refused); default: the built-in defaults.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The navheads server, e.g. http://192.168.1.10:8080.
    #[arg(long, value_name = "URL")]
    server: String,
    /// Bearer key for the server's /v1 routes.
    #[arg(long, env = "NAVHEADS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// The navigation instruction.
    #[arg(long)]
    instruction: String,
    /// The actor: a safetensors file with the paper's tensor names; default: the shipped actor,
    /// embedded in this binary.
    #[arg(long, value_name = "FILE")]
    policy: Option<PathBuf>,
    /// Fail if the server is not ready, or an input has not arrived, within this many seconds
    /// (the robot is held at zero meanwhile).
    #[arg(long, default_value_t = 60.0)]
    start_timeout_s: f64,
    /// End the episode after this many seconds; default: run until the model says stop.
    #[arg(long)]
    max_duration_s: Option<f64>,
    /// Record the episode into this MCAP file (poses, the frames sent to the planner, answers,
    /// R_t/E_t, anomalies, rollbacks, the costmap once a second; wall-clock stamps), for Foxglove,
    /// ROS 2 bag tools or the `mcap` Python package.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    for (flag, v) in [
        ("--start-timeout-s", Some(args.start_timeout_s)),
        ("--max-duration-s", args.max_duration_s),
    ] {
        if let Some(v) = v
            && !(v.is_finite() && v > 0.0)
        {
            bail!("{flag} must be a positive number of seconds, got {v}");
        }
    }
    let cfg = match &args.config {
        Some(path) => DriveConfig::load(path)?,
        None => DriveConfig::default(),
    };
    let actor = match &args.policy {
        Some(path) => NetworkWeights::load(path, "", ACTION_DIM)
            .with_context(|| format!("loading the actor {}", path.display()))?,
        None => NetworkWeights::shipped_actor(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [SIGINT, SIGTERM] {
        signal_hook::flag::register(signal, stop.clone())
            .with_context(|| format!("installing the handler of signal {signal}"))?;
    }
    let opts = DriveOptions {
        client: ClientConfig {
            base_url: args.server.clone(),
            api_key: args.api_key.clone(),
            ..ClientConfig::default()
        },
        instruction: args.instruction.clone(),
        start_timeout_s: args.start_timeout_s,
        max_duration_s: args.max_duration_s,
        record: args.record.clone(),
    };
    eprintln!(
        "navheads-robot: ROS 2 on domain {}, node {}/{}; server {}",
        cfg.ros2
            .domain(std::env::var("ROS_DOMAIN_ID").ok().as_deref())?,
        cfg.ros2.namespace.trim_end_matches('/'),
        cfg.ros2.node_name,
        args.server
    );
    let summary = drive(&cfg, &opts, &actor, stop, Arc::new(MonotonicClock::new()))?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
