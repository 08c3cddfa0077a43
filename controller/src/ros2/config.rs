//! The drive configuration: one JSON file with the ROS 2 side (domain, topics, frames, QoS, rates,
//! sensor mounts, staleness limits) and the runtime's own configs. Every struct rejects unknown
//! fields and validates at load, with an error naming the struct and the field. The defaults are
//! the paper's robot: an AgileX Scout Mini whose base publishes `/odom`, a LiDAR 0.63 m up on
//! `/points`, an RGB camera, driven through `/cmd_vel` (`controller/config/scout_mini.json`).

use std::path::Path;
use std::time::Duration;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use ros2_client::Name;
use ros2_client::qos::{Durability, History, QosProfile, Reliability, WhenFull};
use serde::{Deserialize, Serialize};

use super::inputs::{Feed, Input, InputType};
use crate::config::{Check, ConfigError};
use crate::motion::MotionConfig;
use crate::navigator::NavigatorConfig;
use crate::pilot::PilotConfig;
use crate::policy::PolicyConfig;
use crate::recorder::RecorderConfig;
use crate::rollback::RollbackConfig;
use crate::watchdog::WatchdogConfig;

/// Whether samples are resent until acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReliabilityKind {
    /// Lost samples stay lost; a best-effort reader matches every writer.
    BestEffort,
    /// Lost samples are resent.
    Reliable,
}

/// Whether a late-joining reader gets the last samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DurabilityKind {
    /// Only samples written after the reader joined.
    Volatile,
    /// The last `depth` samples too (what RViz's map display asks for).
    TransientLocal,
}

/// One topic's QoS: the three policies ROS 2 profiles set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QosConfig {
    pub reliability: ReliabilityKind,
    pub durability: DurabilityKind,
    /// History depth (samples, ≥ 1).
    pub depth: usize,
}

impl QosConfig {
    /// `rclcpp::SensorDataQoS`: best effort, volatile, depth 5.
    pub fn sensor_data() -> Self {
        Self {
            reliability: ReliabilityKind::BestEffort,
            durability: DurabilityKind::Volatile,
            depth: 5,
        }
    }

    /// The ROS 2 default profile: reliable, volatile, depth 10.
    pub fn default_profile() -> Self {
        Self {
            reliability: ReliabilityKind::Reliable,
            durability: DurabilityKind::Volatile,
            depth: 10,
        }
    }

    /// A latched topic (`nav2_map_server`'s map profile): reliable, transient local, depth 1.
    pub fn latched() -> Self {
        Self {
            reliability: ReliabilityKind::Reliable,
            durability: DurabilityKind::TransientLocal,
            depth: 1,
        }
    }

    /// The profile as `ros2-client` takes it.
    pub fn profile(&self) -> QosProfile {
        let reliability = match self.reliability {
            ReliabilityKind::BestEffort => Reliability::BestEffort,
            // Never block the control loop on a slow reader: a full history drops the oldest.
            ReliabilityKind::Reliable => Reliability::Reliable {
                when_full: WhenFull::Fail,
            },
        };
        let durability = match self.durability {
            DurabilityKind::Volatile => Durability::Volatile,
            DurabilityKind::TransientLocal => Durability::TransientLocal,
        };
        QosProfile::subscription_default()
            .reliability(reliability)
            .durability(durability)
            .history(History::KeepLast { depth: self.depth })
    }
}

/// A sensor's mounting pose on the robot: sensor frame → robot frame, with z the height above
/// the ground (the costmap's z band is measured from the ground).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Mount {
    /// Forward offset (m).
    pub x_m: f64,
    /// Leftward offset (m).
    pub y_m: f64,
    /// Height above the ground (m).
    pub z_m: f64,
    /// Roll about x (rad).
    pub roll_rad: f64,
    /// Pitch about y (rad).
    pub pitch_rad: f64,
    /// Yaw about z (rad).
    pub yaw_rad: f64,
}

impl Default for Mount {
    fn default() -> Self {
        Self {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: 0.0,
        }
    }
}

impl Mount {
    /// A sensor `z_m` above the ground over the robot's centre, level and facing forward.
    pub fn at_height(z_m: f64) -> Self {
        Self {
            z_m,
            ..Self::default()
        }
    }

    /// The extrinsic that [`crate::robot::to_robot_frame`] applies.
    pub fn isometry(&self) -> Isometry3<f32> {
        Isometry3::from_parts(
            Translation3::new(self.x_m as f32, self.y_m as f32, self.z_m as f32),
            UnitQuaternion::from_euler_angles(
                self.roll_rad as f32,
                self.pitch_rad as f32,
                self.yaw_rad as f32,
            ),
        )
    }

    fn validate(&self, check: &Check, parameter: &'static str) -> Result<(), ConfigError> {
        let all = [
            self.x_m,
            self.y_m,
            self.z_m,
            self.roll_rad,
            self.pitch_rad,
            self.yaw_rad,
        ];
        if all.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(ConfigError::new(
                check.0,
                parameter,
                format!("{self:?}"),
                "every offset and angle must be finite",
            ))
        }
    }
}

/// How the camera's frames arrive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraFormat {
    /// `sensor_msgs/msg/Image`, rgb8 or bgr8.
    Raw,
    /// `sensor_msgs/msg/CompressedImage`, JPEG or PNG (`image_transport`'s `compressed`).
    Compressed,
}

/// The ROS 2 side of the robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2Config {
    /// DDS domain (0–232); default none: `ROS_DOMAIN_ID` from the environment, else 0, as
    /// every ROS 2 node does.
    pub domain_id: Option<u16>,
    /// Node namespace. Default `/`.
    pub namespace: String,
    /// Node name. Default `navheads_robot`.
    pub node_name: String,
    /// `nav_msgs/msg/Odometry` in. Default `/odom` (the Scout Mini base driver's topic).
    pub odom_topic: String,
    /// `sensor_msgs/msg/PointCloud2` in (x, y, z float32 fields). Default `/points`; `null`
    /// turns it off (then `scan_topic` must be set).
    pub points_topic: Option<String>,
    /// `sensor_msgs/msg/LaserScan` in, merged with the cloud when both are set. Default none.
    pub scan_topic: Option<String>,
    /// Camera frames in. Default `/camera/color/image_raw`.
    pub camera_topic: String,
    /// The camera topic's type. Default `raw`.
    pub camera_format: CameraFormat,
    /// `geometry_msgs/msg/Twist` out. Default `/cmd_vel`.
    pub cmd_vel_topic: String,
    /// `nav_msgs/msg/OccupancyGrid` out, the policy's inflated costmap. Default
    /// `/navheads/costmap`.
    pub costmap_topic: String,
    /// `std_msgs/msg/String` out, one JSON object of episode state per control tick. Default
    /// `/navheads/status`.
    pub status_topic: String,
    /// The robot's base frame: the costmap's `frame_id` (the map is ego-centric). Default
    /// `base_link`.
    pub base_frame: String,
    /// The LiDAR cloud's mounting pose. Default 0.63 m up, level, forward (the simulator's
    /// LiDAR and the training data).
    pub points_mount: Mount,
    /// The laser scanner's mounting pose. Default 0.30 m up, level, forward.
    pub scan_mount: Mount,
    /// QoS of the sensor subscriptions. Default `SensorDataQoS` (best effort, depth 5), which
    /// matches reliable and best-effort drivers alike.
    pub sensor_qos: QosConfig,
    /// QoS of `/cmd_vel`. Default reliable, volatile, depth 10.
    pub cmd_vel_qos: QosConfig,
    /// QoS of the costmap. Default reliable, transient local, depth 1.
    pub costmap_qos: QosConfig,
    /// QoS of the status topic. Default reliable, volatile, depth 10.
    pub status_qos: QosConfig,
    /// Costmap publication rate (Hz, at most the control rate). Default 2.
    pub costmap_rate_hz: f64,
    /// Odometry older than this holds the robot at zero (s). Default 0.2 (ten periods of the
    /// Scout Mini base's 50 Hz odometry).
    pub odom_timeout_s: f64,
    /// A point cloud (or scan) older than this holds the robot at zero (s). Default 0.25 (a
    /// 10 Hz LiDAR may drop one scan).
    pub points_timeout_s: f64,
    /// A camera frame older than this holds the robot at zero (s). Default 0.25.
    pub camera_timeout_s: f64,
    /// No answer from the server's `/healthz` for this long holds the robot at zero (s).
    /// Default 0.3.
    pub server_timeout_s: f64,
    /// How often `/healthz` is asked (s). Default 0.1.
    pub heartbeat_period_s: f64,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Self {
            domain_id: None,
            namespace: "/".into(),
            node_name: "navheads_robot".into(),
            odom_topic: "/odom".into(),
            points_topic: Some("/points".into()),
            scan_topic: None,
            camera_topic: "/camera/color/image_raw".into(),
            camera_format: CameraFormat::Raw,
            cmd_vel_topic: "/cmd_vel".into(),
            costmap_topic: "/navheads/costmap".into(),
            status_topic: "/navheads/status".into(),
            base_frame: "base_link".into(),
            points_mount: Mount::at_height(0.63),
            scan_mount: Mount::at_height(0.30),
            sensor_qos: QosConfig::sensor_data(),
            cmd_vel_qos: QosConfig::default_profile(),
            costmap_qos: QosConfig::latched(),
            status_qos: QosConfig::default_profile(),
            costmap_rate_hz: 2.0,
            odom_timeout_s: 0.2,
            points_timeout_s: 0.25,
            camera_timeout_s: 0.25,
            server_timeout_s: 0.3,
            heartbeat_period_s: 0.1,
        }
    }
}

/// A sensor of the config file and the fields it comes from (`(field, value)` pairs), so the
/// checks name the field at fault.
struct Sensor<'a> {
    /// Its name in the input list and the status counters.
    name: &'static str,
    kind: InputType,
    /// Off when `None`.
    topic: (&'static str, Option<&'a String>),
    timeout_s: (&'static str, f64),
    /// Whether `timeout_s` holds the robot.
    watched: bool,
    /// Sensor → robot frame, for points.
    mount: Option<(&'static str, &'a Mount)>,
}

/// `name` resolved in `namespace` as `rcl` resolves it: an absolute name as it is, a relative one
/// under the namespace (`odom` in `/` is `/odom`, in `/robot1` it is `/robot1/odom`).
/// `ros2-client` would put a relative name in the root namespace under `rt//odom`, which no
/// other ROS 2 node reads, so the robot resolves every name itself.
pub fn resolve(namespace: &str, name: &str) -> String {
    if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{}/{name}", namespace.trim_end_matches('/'))
    }
}

/// The highest domain id whose ports the DDS port mapping keeps below 65535.
pub const MAX_DOMAIN_ID: u16 = 232;

impl Ros2Config {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("Ros2Config");
        if let Some(id) = self.domain_id
            && id > MAX_DOMAIN_ID
        {
            return Err(ConfigError::new(
                c.0,
                "domain_id",
                id,
                "must be at most 232",
            ));
        }
        if ros2_client::NodeName::new(&self.namespace, &self.node_name).is_err() {
            return Err(ConfigError::new(
                c.0,
                "node_name",
                format!("{}/{}", self.namespace, self.node_name),
                "must be a ROS node name (letters, digits, _) in an absolute namespace",
            ));
        }
        let sensors = self.sensors();
        let topics = sensors
            .iter()
            .filter_map(|s| Some((s.topic.0, s.topic.1?)))
            .chain([
                ("cmd_vel_topic", &self.cmd_vel_topic),
                ("costmap_topic", &self.costmap_topic),
                ("status_topic", &self.status_topic),
            ]);
        for (parameter, topic) in topics {
            if Name::parse(topic).is_err() {
                return Err(ConfigError::new(
                    c.0,
                    parameter,
                    topic,
                    "must be a ROS topic name such as /odom",
                ));
            }
        }
        let points = |s: &Sensor| s.kind.feed() == Feed::Points && s.topic.1.is_some();
        if !sensors.iter().any(points) {
            return Err(ConfigError::new(
                c.0,
                "points_topic",
                "null",
                "a point cloud or a laser scan is needed (set points_topic or scan_topic)",
            ));
        }
        if self.base_frame.is_empty() {
            return Err(ConfigError::new(
                c.0,
                "base_frame",
                "\"\"",
                "must not be empty",
            ));
        }
        for (parameter, mount) in sensors.iter().filter_map(|s| s.mount) {
            mount.validate(&c, parameter)?;
        }
        for (parameter, qos) in [
            ("sensor_qos", &self.sensor_qos),
            ("cmd_vel_qos", &self.cmd_vel_qos),
            ("costmap_qos", &self.costmap_qos),
            ("status_qos", &self.status_qos),
        ] {
            if qos.depth == 0 {
                return Err(ConfigError::new(
                    c.0,
                    parameter,
                    "depth 0",
                    "depth must be at least 1",
                ));
            }
        }
        c.positive("costmap_rate_hz", self.costmap_rate_hz)?;
        for (parameter, timeout_s) in sensors.iter().map(|s| s.timeout_s) {
            c.positive(parameter, timeout_s)?;
        }
        c.positive("server_timeout_s", self.server_timeout_s)?;
        c.positive("heartbeat_period_s", self.heartbeat_period_s)?;
        c.less(
            "heartbeat_period_s",
            self.heartbeat_period_s,
            "server_timeout_s",
            self.server_timeout_s,
        )?;
        Ok(())
    }

    /// The sensors of the config file, one entry each, with the fields they come from: the list
    /// that [`Ros2Config::inputs`] and the checks of [`Ros2Config::validate`] iterate over. A
    /// sensor of a type `super::inputs` decodes is one more entry here, beside its fields.
    fn sensors(&self) -> Vec<Sensor<'_>> {
        vec![
            Sensor {
                name: "odom",
                kind: InputType::Odometry,
                topic: ("odom_topic", Some(&self.odom_topic)),
                timeout_s: ("odom_timeout_s", self.odom_timeout_s),
                watched: true,
                mount: None,
            },
            Sensor {
                name: "points",
                kind: InputType::PointCloud2,
                topic: ("points_topic", self.points_topic.as_ref()),
                timeout_s: ("points_timeout_s", self.points_timeout_s),
                watched: true,
                mount: Some(("points_mount", &self.points_mount)),
            },
            // Beside a cloud the scan is merged into the costmap but not watched; alone, it is
            // watched as the points.
            Sensor {
                name: "scan",
                kind: InputType::LaserScan,
                topic: ("scan_topic", self.scan_topic.as_ref()),
                timeout_s: ("points_timeout_s", self.points_timeout_s),
                watched: self.points_topic.is_none(),
                mount: Some(("scan_mount", &self.scan_mount)),
            },
            Sensor {
                name: "camera",
                kind: match self.camera_format {
                    CameraFormat::Raw => InputType::Image,
                    CameraFormat::Compressed => InputType::CompressedImage,
                },
                topic: ("camera_topic", Some(&self.camera_topic)),
                timeout_s: ("camera_timeout_s", self.camera_timeout_s),
                watched: true,
                mount: None,
            },
        ]
    }

    /// The robot's inputs (`super::inputs`), one per sensor whose topic is set: the robot
    /// subscribes to each, and the safety holds and the status counters iterate over them.
    pub fn inputs(&self) -> Vec<Input> {
        self.sensors()
            .into_iter()
            .filter_map(|s| {
                Some(Input {
                    name: s.name,
                    topic: s.topic.1?.clone(),
                    kind: s.kind,
                    // Validation refuses a limit that is not a number of seconds; until then
                    // the input is not watched.
                    timeout: Duration::try_from_secs_f64(s.timeout_s.1)
                        .ok()
                        .filter(|_| s.watched),
                    mount: s.mount.map_or(Isometry3::identity(), |(_, m)| m.isometry()),
                })
            })
            .collect()
    }

    /// The domain to join: the configured one, else `ROS_DOMAIN_ID` (`env`), else 0. A
    /// `ROS_DOMAIN_ID` that is not a number in 0–232 is an error, as in `rcl`.
    pub fn domain(&self, env: Option<&str>) -> Result<u16, ConfigError> {
        if let Some(id) = self.domain_id {
            return Ok(id);
        }
        match env.map(str::trim) {
            None | Some("") => Ok(0),
            Some(text) => text
                .parse::<u16>()
                .ok()
                .filter(|&id| id <= MAX_DOMAIN_ID)
                .ok_or_else(|| {
                    ConfigError::new(
                        "ROS_DOMAIN_ID",
                        "value",
                        text,
                        "must be a whole number in 0–232",
                    )
                }),
        }
    }
}

/// How the action's requests and replies are framed on DDS. Services, unlike topics, differ
/// between ROS 2's middlewares, and one server speaks one framing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ServiceMappingKind {
    /// `rmw_fastrtps_cpp` (the default RMW of Humble and Jazzy): the bare request, its id in
    /// the sample's `related_sample_identity`.
    Enhanced,
    /// `rmw_cyclonedds_cpp` (`RMW_IMPLEMENTATION=rmw_cyclonedds_cpp`): a 16-byte header (the
    /// client's id and a sequence number) before the request, echoed before the reply.
    Cyclone,
}

impl ServiceMappingKind {
    /// As `ros2-client` takes it.
    pub fn mapping(self) -> ros2_client::ServiceMapping {
        match self {
            ServiceMappingKind::Enhanced => ros2_client::ServiceMapping::Enhanced,
            ServiceMappingKind::Cyclone => ros2_client::ServiceMapping::Cyclone,
        }
    }
}

/// What `navheads-robot node --ros2` adds to the ROS 2 side: the action, the paths, the
/// diagnostics, and when a goal is given up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    /// The action `navheads_msgs/action/NavigateWithInstruction`; a relative name resolves in the
    /// node's namespace. Default `navigate_with_instruction`.
    pub action_name: String,
    /// The framing of the action's services: `enhanced` for clients on `rmw_fastrtps_cpp`,
    /// `cyclone` for clients on `rmw_cyclonedds_cpp`. Default `enhanced`, ROS 2's default RMW.
    pub service_mapping: ServiceMappingKind,
    /// `nav_msgs/msg/Path` out: the odometry path driven during the goal. Default
    /// `/navheads/driven_path`.
    pub driven_path_topic: String,
    /// `nav_msgs/msg/Path` out: the recorded path a rollback would retrace to the last
    /// checkpoint. Default `/navheads/retrace_path`.
    pub retrace_path_topic: String,
    /// QoS of both paths. Default reliable, transient local, depth 1, so a display that joins
    /// late draws the last one.
    pub path_qos: QosConfig,
    /// How often the paths go out during a goal (Hz). Default 2.
    pub path_rate_hz: f64,
    /// `diagnostic_msgs/msg/DiagnosticArray` out, once a period. Default `/diagnostics`.
    pub diagnostics_topic: String,
    /// Default 1 s, `diagnostic_updater`'s period.
    pub diagnostics_period_s: f64,
    /// A goal held this long by one stale input is aborted, naming it (s). Default 10.
    pub max_stale_s: f64,
    /// A goal held this long by a server that does not answer `/healthz` is aborted (s).
    /// Default 10.
    pub max_server_lost_s: f64,
    /// A rollback not back to navigating within this is aborted as failed (s). Default 120.
    pub rollback_timeout_s: f64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        Self {
            action_name: "navigate_with_instruction".into(),
            service_mapping: ServiceMappingKind::Enhanced,
            driven_path_topic: "/navheads/driven_path".into(),
            retrace_path_topic: "/navheads/retrace_path".into(),
            path_qos: QosConfig::latched(),
            path_rate_hz: 2.0,
            diagnostics_topic: "/diagnostics".into(),
            diagnostics_period_s: 1.0,
            max_stale_s: 10.0,
            max_server_lost_s: 10.0,
            rollback_timeout_s: 120.0,
        }
    }
}

impl NodeConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("NodeConfig");
        for (parameter, name) in [
            ("action_name", &self.action_name),
            ("driven_path_topic", &self.driven_path_topic),
            ("retrace_path_topic", &self.retrace_path_topic),
            ("diagnostics_topic", &self.diagnostics_topic),
        ] {
            if Name::parse(name).is_err() {
                return Err(ConfigError::new(
                    c.0,
                    parameter,
                    name,
                    "must be a ROS name such as navigate_with_instruction or /diagnostics",
                ));
            }
        }
        if self.path_qos.depth == 0 {
            return Err(ConfigError::new(
                c.0,
                "path_qos",
                "depth 0",
                "depth must be at least 1",
            ));
        }
        c.positive("path_rate_hz", self.path_rate_hz)?;
        c.positive("diagnostics_period_s", self.diagnostics_period_s)?;
        c.positive("max_stale_s", self.max_stale_s)?;
        c.positive("max_server_lost_s", self.max_server_lost_s)?;
        c.positive("rollback_timeout_s", self.rollback_timeout_s)?;
        for (parameter, s) in [
            ("path_rate_hz", 1.0 / self.path_rate_hz),
            ("diagnostics_period_s", self.diagnostics_period_s),
            ("max_stale_s", self.max_stale_s),
            ("max_server_lost_s", self.max_server_lost_s),
            ("rollback_timeout_s", self.rollback_timeout_s),
        ] {
            if Duration::try_from_secs_f64(s).is_err() {
                return Err(ConfigError::new(
                    c.0,
                    parameter,
                    s,
                    "must be a number of seconds a Duration holds",
                ));
            }
        }
        Ok(())
    }
}

/// Everything `navheads-robot drive --ros2` and `node --ros2` read from `--config`: the ROS 2
/// side, the node's additions and the runtime's configs, each section optional and defaulted.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriveConfig {
    pub ros2: Ros2Config,
    /// What `navheads-robot node --ros2` adds; `drive` ignores it.
    pub node: NodeConfig,
    /// Control period, costmap (z band, self-mask) and smoother.
    pub pilot: PilotConfig,
    pub policy: PolicyConfig,
    pub motion: MotionConfig,
    pub rollback: RollbackConfig,
    pub recorder: RecorderConfig,
    pub watchdog: WatchdogConfig,
}

/// Why a drive config could not be used.
#[derive(Debug, thiserror::Error)]
pub enum DriveConfigError {
    #[error("reading {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Not JSON, an unknown field, or a value of the wrong type; serde's message names the field
    /// and the line.
    #[error("{path}: {source}")]
    Parse {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {source}")]
    Invalid {
        path: String,
        #[source]
        source: ConfigError,
    },
}

impl DriveConfig {
    /// Reads and validates a config file.
    pub fn load(path: &Path) -> Result<Self, DriveConfigError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| DriveConfigError::Read {
            path: shown.clone(),
            source,
        })?;
        let cfg: Self = serde_json::from_str(&text).map_err(|source| DriveConfigError::Parse {
            path: shown.clone(),
            source,
        })?;
        cfg.validate().map_err(|source| DriveConfigError::Invalid {
            path: shown,
            source,
        })?;
        Ok(cfg)
    }

    /// The runtime sections, as the navigator is built from them.
    pub fn navigator(&self) -> NavigatorConfig {
        NavigatorConfig {
            pilot: self.pilot.clone(),
            policy: self.policy.clone(),
            motion: self.motion.clone(),
            rollback: self.rollback.clone(),
            recorder: self.recorder.clone(),
            watchdog: self.watchdog.clone(),
        }
    }

    /// Validates every section; the error names the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.ros2.validate()?;
        self.node.validate()?;
        self.navigator().validate()?;
        let control_hz = 1.0 / self.pilot.dt_s;
        if self.ros2.costmap_rate_hz > control_hz * (1.0 + 1e-9) {
            return Err(ConfigError::new(
                "Ros2Config",
                "costmap_rate_hz",
                format!(
                    "{} (> 1 / PilotConfig.dt_s = {control_hz})",
                    self.ros2.costmap_rate_hz
                ),
                "must not exceed the control rate",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> String {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scout_mini.json");
        std::fs::read_to_string(path).unwrap()
    }

    #[test]
    fn the_shipped_file_is_the_defaults() {
        let file: DriveConfig = serde_json::from_str(&shipped()).unwrap();
        assert_eq!(file, DriveConfig::default());
        file.validate().unwrap();
    }

    #[test]
    fn unknown_fields_and_bad_values_name_the_field() {
        let typo = r#"{"ros2": {"odom_topik": "/odom"}}"#;
        let err = serde_json::from_str::<DriveConfig>(typo)
            .unwrap_err()
            .to_string();
        assert!(err.contains("odom_topik"), "{err}");

        let bad = |json: &str| {
            serde_json::from_str::<DriveConfig>(json)
                .unwrap()
                .validate()
                .unwrap_err()
        };
        let e = bad(r#"{"ros2": {"cmd_vel_topic": "cmd vel!"}}"#);
        assert_eq!((e.config, e.parameter), ("Ros2Config", "cmd_vel_topic"));
        let e = bad(r#"{"ros2": {"domain_id": 233}}"#);
        assert_eq!(e.parameter, "domain_id");
        let e = bad(r#"{"ros2": {"points_topic": null}}"#);
        assert_eq!(e.parameter, "points_topic");
        let e = bad(r#"{"ros2": {"odom_timeout_s": 0}}"#);
        assert_eq!(e.parameter, "odom_timeout_s");
        let e = bad(
            r#"{"ros2": {"sensor_qos": {"reliability": "reliable", "durability": "volatile", "depth": 0}}}"#,
        );
        assert_eq!(e.parameter, "sensor_qos");
        // JSON has no NaN, but a config built in code can.
        let mut nan = DriveConfig::default();
        nan.ros2.points_mount.z_m = f64::NAN;
        assert_eq!(nan.validate().unwrap_err().parameter, "points_mount");
        let e = bad(r#"{"ros2": {"costmap_rate_hz": 20}}"#);
        assert_eq!(e.parameter, "costmap_rate_hz");
        let e = bad(r#"{"pilot": {"costmap": {"decay": 2}}}"#);
        assert_eq!((e.config, e.parameter), ("CostmapConfig", "decay"));
        let e = bad(r#"{"node": {"action_name": "two words"}}"#);
        assert_eq!((e.config, e.parameter), ("NodeConfig", "action_name"));
        let e = bad(r#"{"node": {"max_stale_s": 0}}"#);
        assert_eq!(e.parameter, "max_stale_s");
        let typo = r#"{"node": {"service_mapping": "fastdds"}}"#;
        let err = serde_json::from_str::<DriveConfig>(typo)
            .unwrap_err()
            .to_string();
        assert!(err.contains("enhanced") && err.contains("cyclone"), "{err}");
        let e = bad(r#"{"rollback": {"position_tolerance_m": -1}}"#);
        assert_eq!(
            (e.config, e.parameter),
            ("RollbackConfig", "position_tolerance_m")
        );
    }

    #[test]
    fn the_input_list_follows_the_topics_and_watches_what_feeds_the_loop() {
        let ms = Duration::from_millis;
        let summary = |cfg: &Ros2Config| {
            cfg.inputs()
                .into_iter()
                .map(|i| (i.name, i.topic, i.kind, i.timeout))
                .collect::<Vec<_>>()
        };
        let mut cfg = Ros2Config::default();
        assert_eq!(
            summary(&cfg),
            [
                ("odom", "/odom".into(), InputType::Odometry, Some(ms(200))),
                (
                    "points",
                    "/points".into(),
                    InputType::PointCloud2,
                    Some(ms(250))
                ),
                (
                    "camera",
                    "/camera/color/image_raw".into(),
                    InputType::Image,
                    Some(ms(250))
                ),
            ]
        );
        // A scan beside the cloud is merged but not watched; alone it is watched as the points.
        cfg.scan_topic = Some("/scan".into());
        cfg.camera_format = CameraFormat::Compressed;
        let inputs = cfg.inputs();
        assert_eq!(
            (inputs[2].name, inputs[2].kind, inputs[2].timeout),
            ("scan", InputType::LaserScan, None)
        );
        assert_eq!(inputs[2].mount, Mount::at_height(0.30).isometry());
        assert_eq!(inputs[3].kind, InputType::CompressedImage);
        cfg.points_topic = None;
        let inputs = cfg.inputs();
        assert_eq!(
            inputs.iter().map(|i| i.name).collect::<Vec<_>>(),
            ["odom", "scan", "camera"]
        );
        assert_eq!(inputs[1].timeout, Some(ms(250)));
        assert_eq!(inputs[1].kind.feed(), Feed::Points);
        cfg.validate().unwrap();
        // A bad input topic is named by its field.
        cfg.scan_topic = Some("no spaces".into());
        assert_eq!(cfg.validate().unwrap_err().parameter, "scan_topic");
    }

    #[test]
    fn the_domain_comes_from_the_file_then_the_environment() {
        let mut cfg = Ros2Config::default();
        assert_eq!(cfg.domain(None).unwrap(), 0);
        assert_eq!(cfg.domain(Some("42")).unwrap(), 42);
        assert_eq!(cfg.domain(Some("")).unwrap(), 0);
        assert_eq!(cfg.domain(Some("300")).unwrap_err().config, "ROS_DOMAIN_ID");
        assert!(cfg.domain(Some("seven")).is_err());
        cfg.domain_id = Some(7);
        assert_eq!(cfg.domain(Some("42")).unwrap(), 7);
    }

    #[test]
    fn relative_names_resolve_in_the_namespace() {
        assert_eq!(resolve("/", "odom"), "/odom");
        assert_eq!(resolve("/robot1", "odom"), "/robot1/odom");
        assert_eq!(resolve("/robot1", "/odom"), "/odom");
        assert_eq!(
            resolve("/", "navigate_with_instruction"),
            "/navigate_with_instruction"
        );
    }

    #[test]
    fn mounts_lift_points_to_the_ground_frame() {
        let p = Mount::at_height(0.63)
            .isometry()
            .transform_point(&nalgebra::Point3::new(1.0, 0.0, -0.5));
        assert!((p - nalgebra::Point3::new(1.0, 0.0, 0.13)).norm() < 1e-6);
    }
}
