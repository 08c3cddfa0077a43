//! `node --ros2`: the robot as a long-lived ROS 2 node that takes instructions as an action.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, bail};
use navheads_controller::ClientConfig;
use navheads_controller::clock::MonotonicClock;
use navheads_controller::policy::{ACTION_DIM, NetworkWeights};
use navheads_controller::ros2::{DriveConfig, NodeOptions, run_node};
use signal_hook::consts::{SIGINT, SIGTERM};

/// Run the robot as a ROS 2 node: instructions arrive as goals of the action
/// navheads_msgs/action/NavigateWithInstruction (default name /navigate_with_instruction; the
/// interface package is ros/navheads_msgs), each driven as one episode: VLA steps from the
/// server over HTTP, the RL policy between them, the smoother and rollback.
///
/// Between goals the robot is held at zero on /cmd_vel. A goal gets feedback at its start, at
/// each VLA step and at each rollback phase, and a result: stopped (the model said stop),
/// canceled, preempted (a newer goal replaced it) or aborted with the reason (an input stale too
/// long, the server lost, a rollback that did not come back, the start timed out). A cancel
/// commands zero at once and finishes the episode on the server. While an input is missing or
/// stale the node says once a second, on stderr and in the status topic, which one and what the
/// domain offers that could be meant. It publishes the driven path and the path a rollback would
/// retrace (nav_msgs/Path), /diagnostics, the costmap and the status as `drive` does; stdout
/// stays empty. The config file is drive's, with a `node` section (action name, service mapping,
/// paths, limits). SIGINT/SIGTERM abort the running goal, publish a last zero and exit 0.
#[derive(clap::Args)]
pub struct Args {
    /// Serve over ROS 2 (the only robot interface so far; required, so a future interface cannot
    /// be picked by accident).
    #[arg(long, required = true)]
    ros2: bool,
    /// The config (JSON: sections ros2, node, pilot, policy, motion, rollback, recorder,
    /// watchdog; each optional, unknown fields refused); default: the built-in defaults.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The navheads server, e.g. http://192.168.1.10:8080.
    #[arg(long, value_name = "URL")]
    server: String,
    /// Bearer key for the server's /v1 routes.
    #[arg(long, env = "NAVHEADS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// The actor: a safetensors file with the paper's tensor names; default: the shipped actor,
    /// embedded in this binary.
    #[arg(long, value_name = "FILE")]
    policy: Option<PathBuf>,
    /// Abort a goal whose server is not ready, or whose inputs have not arrived, within this
    /// many seconds (the robot is held at zero meanwhile); the result names what was missing.
    #[arg(long, default_value_t = 60.0)]
    start_timeout_s: f64,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    if !(args.start_timeout_s.is_finite() && args.start_timeout_s > 0.0) {
        bail!(
            "--start-timeout-s must be a positive number of seconds, got {}",
            args.start_timeout_s
        );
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
    // A signal stops the node (`shutdown`) and interrupts the goal or the wait (`wake`).
    let shutdown = Arc::new(AtomicBool::new(false));
    let wake = Arc::new(AtomicBool::new(false));
    for signal in [SIGINT, SIGTERM] {
        for flag in [&shutdown, &wake] {
            signal_hook::flag::register(signal, flag.clone())
                .with_context(|| format!("installing the handler of signal {signal}"))?;
        }
    }
    let opts = NodeOptions {
        client: ClientConfig {
            base_url: args.server.clone(),
            api_key: args.api_key.clone(),
            ..ClientConfig::default()
        },
        start_timeout_s: args.start_timeout_s,
    };
    eprintln!(
        "navheads-robot: ROS 2 node {}/{} on domain {}, action {} ({:?} service mapping); server {}",
        cfg.ros2.namespace.trim_end_matches('/'),
        cfg.ros2.node_name,
        cfg.ros2
            .domain(std::env::var("ROS_DOMAIN_ID").ok().as_deref())?,
        cfg.node.action_name,
        cfg.node.service_mapping,
        args.server
    );
    run_node(
        &cfg,
        &opts,
        &actor,
        shutdown,
        wake,
        Arc::new(MonotonicClock::new()),
    )?;
    eprintln!("navheads-robot: stopped");
    Ok(())
}
