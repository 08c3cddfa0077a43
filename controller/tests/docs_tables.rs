//! The parameter tables of `controller/README.md`, rendered from the configs' own defaults (the
//! units and sources are written beside each row here) and checked against the file;
//! `NAVHEADS_BLESS=1 cargo test -p navheads-controller --test docs_tables` rewrites them.
#![cfg(feature = "ros2")]

use std::fmt::Display;
use std::path::Path;

use navheads_controller::kinematics::SkidSteerConfig;
use navheads_controller::ros2::config::{DurabilityKind, Mount, QosConfig, ReliabilityKind};
use navheads_controller::ros2::{NodeConfig, Ros2Config};
use navheads_controller::{
    ClientConfig, CostmapConfig, MotionConfig, PilotConfig, PolicyConfig, RecorderConfig,
    RollbackConfig, SmootherConfig, WatchdogConfig,
};
use navheads_doctables::{check_or_bless, table};
use serde::Serialize;

const BLESS: &str = "cargo test -p navheads-controller --test docs_tables";

/// Values joined as the README writes several fields in one row: `0.1 / 1`.
fn all<T: Display>(values: &[T]) -> String {
    values
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(" / ")
}

/// An optional value, `none` when absent.
fn opt<T: Display>(value: Option<T>) -> String {
    value.map_or("none".into(), |v| v.to_string())
}

/// A unit enum as the config file spells it.
fn spelled(value: impl Serialize) -> String {
    serde_json::to_value(value)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// The default, and the simulation's value when it differs.
fn with_simulation(default: String, simulation: String) -> String {
    if default == simulation {
        default
    } else {
        format!("{default} (simulation: {simulation})")
    }
}

fn row(field: &str, unit: &str, default: String, source: &str) -> Vec<String> {
    vec![field.into(), unit.into(), default, source.into()]
}

fn parameters() -> String {
    let costmap = CostmapConfig::default();
    let (policy, sim) = (PolicyConfig::default(), PolicyConfig::simulation());
    let smoother = SmootherConfig::default();
    let skid = SkidSteerConfig::default();
    let motion = MotionConfig::default();
    let rollback = RollbackConfig::default();
    let recorder = RecorderConfig::default();
    let client = ClientConfig::default();
    let watchdog = WatchdogConfig::default();
    let inflation = 2 * costmap.inflation_cells + 1;
    let rows = vec![
        row(
            "CostmapConfig.resolution_m",
            "m",
            all(&[costmap.resolution_m]),
            "Appendix B.2",
        ),
        row(
            "CostmapConfig.z_min_m / z_max_m",
            "m",
            all(&[costmap.z_min_m, costmap.z_max_m]),
            "Appendix B.2",
        ),
        row(
            "CostmapConfig.self_mask_length_m / width_m",
            "m",
            all(&[costmap.self_mask_length_m, costmap.self_mask_width_m]),
            "Appendix B.2, training (the paper's robot: 1.06 / 0.90)",
        ),
        row(
            "CostmapConfig.decay",
            "–",
            all(&[costmap.decay]),
            "γ, Appendix B.2",
        ),
        row(
            "CostmapConfig.inflation_cells",
            "cells",
            format!("{} ({inflation} × {inflation})", costmap.inflation_cells),
            "Appendix B.2",
        ),
        row(
            "PolicyConfig.goal_scale_m",
            "m",
            all(&[policy.goal_scale_m]),
            "the paper's code ([goal encoding](../docs/conventions.md#goal-encoding-and-its-025-floor))",
        ),
        row(
            "PolicyConfig.min_goal_norm",
            "–",
            with_simulation(opt(policy.min_goal_norm), opt(sim.min_goal_norm)),
            "the paper's robot code",
        ),
        row(
            "PolicyConfig.max_linear_velocity",
            "m/s",
            with_simulation(
                policy.max_linear_velocity.to_string(),
                sim.max_linear_velocity.to_string(),
            ),
            "Appendix B.1",
        ),
        row(
            "PolicyConfig.max_angular_velocity",
            "rad/s",
            with_simulation(
                policy.max_angular_velocity.to_string(),
                sim.max_angular_velocity.to_string(),
            ),
            "the paper's robot code / training ([scaling](../docs/conventions.md#action-scaling-and-the-angular-dead-zone))",
        ),
        row(
            "PolicyConfig.angular_dead_zone",
            "–",
            with_simulation(opt(policy.angular_dead_zone), opt(sim.angular_dead_zone)),
            "the paper's robot code",
        ),
        row(
            "SmootherConfig.max_linear_velocity / max_angular_velocity",
            "m/s, rad/s",
            all(&[smoother.max_linear_velocity, smoother.max_angular_velocity]),
            "Table 11",
        ),
        row(
            "SmootherConfig.max_linear_accel / max_linear_decel",
            "m/s²",
            all(&[smoother.max_linear_accel, smoother.max_linear_decel]),
            "Table 11",
        ),
        row(
            "SmootherConfig.max_angular_accel / max_angular_decel",
            "rad/s²",
            all(&[smoother.max_angular_accel, smoother.max_angular_decel]),
            "Table 11",
        ),
        row(
            "SmootherConfig.dead_zone",
            "m/s, rad/s",
            all(&[smoother.dead_zone]),
            "ε, Eq. 10",
        ),
        row(
            "SmootherConfig.command_timeout_s",
            "s",
            all(&[smoother.command_timeout_s]),
            "ros2_controllers' `cmd_vel_timeout`",
        ),
        row(
            "SmootherConfig.nominal_dt_s",
            "s",
            all(&[smoother.nominal_dt_s]),
            "the paper's robot code",
        ),
        row(
            "SmootherConfig.mode",
            "–",
            format!("{} (or synchronized)", spelled(smoother.mode)),
            "([smoother](../docs/conventions.md#velocity-smoother))",
        ),
        row(
            "SkidSteerConfig.track_width_m / wheel_radius_m",
            "m",
            all(&[skid.track_width_m, skid.wheel_radius_m]),
            "Table 5",
        ),
        row(
            "MotionConfig.arrival_tolerance_m",
            "m",
            all(&[motion.arrival_tolerance_m]),
            "the paper's robot code",
        ),
        row(
            "MotionConfig.turn_tolerance_rad",
            "rad",
            all(&[motion.turn_tolerance_rad]),
            "",
        ),
        row(
            "MotionConfig.turn_max_speed / turn_min_speed",
            "rad/s",
            all(&[motion.turn_max_speed, motion.turn_min_speed]),
            "",
        ),
        row(
            "MotionConfig.turn_decel",
            "rad/s²",
            all(&[motion.turn_decel]),
            "Nav2 Spin profile",
        ),
        row("MotionConfig.timeout_s", "s", all(&[motion.timeout_s]), ""),
        row(
            "RollbackConfig.path",
            "–",
            format!("{} (or direct, the paper's)", spelled(rollback.path)),
            "([rollback](#rollback-length))",
        ),
        row(
            "RollbackConfig.position_tolerance_m",
            "m",
            all(&[rollback.position_tolerance_m]),
            "the paper's robot code",
        ),
        row(
            "RollbackConfig.heading_tolerance_rad",
            "rad",
            all(&[rollback.heading_tolerance_rad]),
            "the paper's robot code",
        ),
        row(
            "RollbackConfig.retrace_spacing_m / retrace_tolerance_m",
            "m",
            all(&[rollback.retrace_spacing_m, rollback.retrace_tolerance_m]),
            "",
        ),
        row(
            "RollbackConfig.turn_in_place_rad",
            "rad",
            all(&[rollback.turn_in_place_rad]),
            "([rollback](#rollback-length))",
        ),
        row(
            "RecorderConfig.min_spacing_m / min_turn_rad / capacity",
            "m / rad / poses",
            format!(
                "{} / {}",
                all(&[recorder.min_spacing_m, recorder.min_turn_rad]),
                recorder.capacity
            ),
            "",
        ),
        row(
            "PilotConfig.dt_s",
            "s",
            all(&[PilotConfig::default().dt_s]),
            "10 Hz robot",
        ),
        row("ClientConfig.base_url", "–", client.base_url.clone(), ""),
        row(
            "ClientConfig.api_key",
            "–",
            opt(client.api_key.as_ref()),
            "",
        ),
        row(
            "ClientConfig.request_timeout_s / connect_timeout_s",
            "s",
            all(&[client.request_timeout_s, client.connect_timeout_s]),
            "",
        ),
        row(
            "WatchdogConfig.answer_timeout_s",
            "s",
            format!("{} (≥ request_timeout_s)", watchdog.answer_timeout_s),
            "",
        ),
        row(
            "WatchdogConfig.backoff_initial_s / backoff_factor / backoff_max_s",
            "s / – / s",
            all(&[
                watchdog.backoff_initial_s,
                watchdog.backoff_factor,
                watchdog.backoff_max_s,
            ]),
            "",
        ),
        row(
            "WatchdogConfig.max_drift_m / max_drift_rad",
            "m / rad",
            all(&[watchdog.max_drift_m, watchdog.max_drift_rad]),
            "stale-answer rule",
        ),
    ];
    table(&["config.field", "unit", "default", "source"], &rows)
}

/// A topic as the table writes it: in backticks, `none` when off.
fn topic(name: Option<&String>) -> String {
    name.map_or("none".into(), |t| format!("`{t}`"))
}

fn qos(q: &QosConfig) -> String {
    let reliability = match q.reliability {
        ReliabilityKind::BestEffort => "best effort",
        ReliabilityKind::Reliable => "reliable",
    };
    let durability = match q.durability {
        DurabilityKind::Volatile => "volatile",
        DurabilityKind::TransientLocal => "transient local",
    };
    format!("{reliability}, {durability}, depth {}", q.depth)
}

/// A mount as its height when it is level, forward and over the centre.
fn mount(m: &Mount) -> String {
    if *m == Mount::at_height(m.z_m) {
        format!("{} m up", m.z_m)
    } else {
        format!(
            "x {} m, y {} m, z {} m, roll {} rad, pitch {} rad, yaw {} rad",
            m.x_m, m.y_m, m.z_m, m.roll_rad, m.pitch_rad, m.yaw_rad
        )
    }
}

fn ros2() -> String {
    let r = Ros2Config::default();
    let row = |field: &str, default: String, what: &str| vec![field.into(), default, what.into()];
    let rows = vec![
        row(
            "domain_id",
            match r.domain_id {
                Some(id) => id.to_string(),
                None => "none: `ROS_DOMAIN_ID`, else 0".into(),
            },
            "DDS domain, 0–232",
        ),
        row(
            "namespace / node_name",
            format!("`{}` / `{}`", r.namespace, r.node_name),
            "",
        ),
        row(
            "odom_topic, points_topic, scan_topic, camera_topic",
            [
                topic(Some(&r.odom_topic)),
                topic(r.points_topic.as_ref()),
                topic(r.scan_topic.as_ref()),
                topic(Some(&r.camera_topic)),
            ]
            .join(", "),
            "inputs (relative names resolve in the namespace)",
        ),
        row(
            "camera_format",
            format!("`{}`", spelled(r.camera_format)),
            "`raw` (Image) or `compressed` (CompressedImage)",
        ),
        row(
            "cmd_vel_topic, costmap_topic, status_topic",
            [&r.cmd_vel_topic, &r.costmap_topic, &r.status_topic]
                .map(|t| topic(Some(t)))
                .join(", "),
            "outputs",
        ),
        row(
            "base_frame",
            format!("`{}`", r.base_frame),
            "the costmap's `frame_id`",
        ),
        row(
            "points_mount, scan_mount",
            format!(
                "{} / {}, level, forward",
                mount(&r.points_mount),
                mount(&r.scan_mount)
            ),
            "sensor → robot frame: `x_m y_m z_m roll_rad pitch_rad yaw_rad`, z the height above the ground",
        ),
        row(
            "sensor_qos",
            format!("{} (`SensorDataQoS`)", qos(&r.sensor_qos)),
            "matches reliable and best-effort drivers alike",
        ),
        row("cmd_vel_qos, status_qos", qos(&r.cmd_vel_qos), ""),
        row(
            "costmap_qos",
            qos(&r.costmap_qos),
            "what map displays ask for",
        ),
        row(
            "costmap_rate_hz",
            r.costmap_rate_hz.to_string(),
            "at most the control rate",
        ),
        row(
            "odom_timeout_s / points_timeout_s / camera_timeout_s",
            all(&[r.odom_timeout_s, r.points_timeout_s, r.camera_timeout_s]),
            "the safety holds above",
        ),
        row(
            "server_timeout_s / heartbeat_period_s",
            all(&[r.server_timeout_s, r.heartbeat_period_s]),
            "",
        ),
    ];
    // One row covers both, so they must agree.
    assert_eq!(r.cmd_vel_qos, r.status_qos);
    table(&["Ros2Config.field", "default", "what"], &rows)
}

fn node() -> String {
    let n = NodeConfig::default();
    let row = |field: &str, default: String, what: &str| vec![field.into(), default, what.into()];
    let rows = vec![
        row(
            "action_name",
            format!("`{}`", n.action_name),
            "`navheads_msgs/action/NavigateWithInstruction`; a relative name resolves in the namespace",
        ),
        row(
            "service_mapping",
            format!("`{}`", spelled(n.service_mapping)),
            "`enhanced` for clients on `rmw_fastrtps_cpp` (ROS 2's default RMW), `cyclone` for `rmw_cyclonedds_cpp`",
        ),
        row(
            "driven_path_topic, retrace_path_topic",
            [&n.driven_path_topic, &n.retrace_path_topic]
                .map(|t| topic(Some(t)))
                .join(", "),
            "`nav_msgs/msg/Path` in the odometry frame",
        ),
        row(
            "path_qos",
            qos(&n.path_qos),
            "a display that joins late draws the last path",
        ),
        row("path_rate_hz", n.path_rate_hz.to_string(), ""),
        row(
            "diagnostics_topic / diagnostics_period_s",
            format!(
                "{} / {} s",
                topic(Some(&n.diagnostics_topic)),
                n.diagnostics_period_s
            ),
            "`diagnostic_msgs/msg/DiagnosticArray`",
        ),
        row(
            "max_stale_s / max_server_lost_s / rollback_timeout_s",
            all(&[n.max_stale_s, n.max_server_lost_s, n.rollback_timeout_s]),
            "a goal held this long by one stale input, by a silent server, or in a rollback is aborted",
        ),
    ];
    table(&["NodeConfig.field", "default", "what"], &rows)
}

#[test]
fn the_parameter_tables_match_the_code() {
    let readme = Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md");
    check_or_bless(&readme, "parameters", &parameters(), BLESS);
    check_or_bless(&readme, "ros2-parameters", &ros2(), BLESS);
    check_or_bless(&readme, "node-parameters", &node(), BLESS);
}

#[test]
fn the_tables_hold_the_defaults() {
    let p = parameters();
    assert!(
        p.contains("| PolicyConfig.max_angular_velocity | rad/s | 0.5 (simulation: 1) |"),
        "{p}"
    );
    assert!(
        p.contains("| CostmapConfig.inflation_cells | cells | 1 (3 × 3) |"),
        "{p}"
    );
    assert!(
        p.contains("| SmootherConfig.mode | – | independent (or synchronized) |"),
        "{p}"
    );
    let r = ros2();
    assert!(
        r.contains("| sensor_qos | best effort, volatile, depth 5 (`SensorDataQoS`) |"),
        "{r}"
    );
    assert!(
        r.contains("`/odom`, `/points`, none, `/camera/color/image_raw`"),
        "{r}"
    );
    assert!(
        r.contains("| points_mount, scan_mount | 0.63 m up / 0.3 m up, level, forward |"),
        "{r}"
    );
}
