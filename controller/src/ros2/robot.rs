//! [`Ros2Robot`]: the [`Robot`] trait over ROS 2 topics, on the pure-Rust `ros2-client`
//! (RustDDS), so the robot needs no ROS installation. It keeps the newest odometry, cloud or scan
//! and camera frame, publishes the commands on `/cmd_vel`, and refuses to publish anything but
//! zero while an input is stale. A message that does not decode (bad CDR, or a layout the
//! decoders refuse) is counted per topic and skipped.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use nalgebra::{Isometry3, Point3};
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::{
    Context, ContextOptions, Message, Name, Node, NodeName, NodeOptions, Publisher, Subscription,
};
use serde::Serialize;

use super::config::{CameraFormat, QosConfig, Ros2Config};
use super::convert::{
    cloud_points, compressed_frame, image_frame, occupancy_grid, odometry_pose, scan_points,
    twist_msg,
};
use super::msg::{
    CompressedImage, Header, Image, LaserScan, Odometry, PointCloud2, RosType, StringMsg, Time,
};
use super::msg::{OccupancyGrid, Twist as TwistMsg};
use super::safety::{Freshness, Sensor};
use crate::clock::Clock;
use crate::costmap::Costmap;
use crate::kinematics::Twist;
use crate::robot::{CameraFrame, Robot};

/// A failure of the ROS 2 side.
#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    /// The participant, a topic, a reader or a writer could not be created.
    #[error("ROS 2 set-up, {what}: {message}")]
    Setup { what: String, message: String },
    /// The loop asked for an input that has never arrived.
    #[error("no {0} has arrived yet")]
    NoData(&'static str),
}

fn setup(what: impl Into<String>) -> impl FnOnce(String) -> Ros2Error {
    let what = what.into();
    move |message| Ros2Error::Setup { what, message }
}

/// Messages per input topic: taken from DDS, and of those refused (undecodable CDR or a
/// layout the decoders reject).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TopicCounts {
    pub received: u64,
    pub refused: u64,
}

/// The input counters, as the status topic reports them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct InputCounts {
    pub odom: TopicCounts,
    pub points: TopicCounts,
    pub scan: TopicCounts,
    pub camera: TopicCounts,
    /// Writes to an output topic that failed (the base's own command timeout then stops it).
    pub publish_failures: u64,
}

enum CameraSub {
    Raw(Subscription<Image>),
    Compressed(Subscription<CompressedImage>),
}

const ODOM: Token = Token(0);
const POINTS: Token = Token(1);
const SCAN: Token = Token(2);
const CAMERA: Token = Token(3);

/// Samples taken from one reader per drain at most, so a flood cannot starve the loop.
const MAX_TAKE: usize = 256;

/// The robot on ROS 2.
pub struct Ros2Robot {
    clock: Arc<dyn Clock>,
    base_frame: String,
    // Field order is drop order: the readers and writers go before the node and the context.
    odom_sub: Subscription<Odometry>,
    points_sub: Option<Subscription<PointCloud2>>,
    scan_sub: Option<Subscription<LaserScan>>,
    camera_sub: CameraSub,
    cmd_pub: Publisher<TwistMsg>,
    costmap_pub: Publisher<OccupancyGrid>,
    status_pub: Publisher<StringMsg>,
    _node: Node,
    _context: Context,
    poll: Poll,
    events: Events,
    points_extrinsic: Isometry3<f32>,
    scan_extrinsic: Isometry3<f32>,
    odom: Option<(Isometry3<f64>, Time)>,
    odom_used: Option<Time>,
    cloud: Vec<Point3<f32>>,
    scan: Vec<Point3<f32>>,
    frame: Option<CameraFrame>,
    freshness: Freshness,
    counts: InputCounts,
}

impl Ros2Robot {
    /// Joins DDS domain `domain` and creates every reader and writer of `cfg` (validated by the
    /// caller).
    pub fn new(cfg: &Ros2Config, domain: u16, clock: Arc<dyn Clock>) -> Result<Self, Ros2Error> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| setup(format!("joining domain {domain}"))(e.to_string()))?;
        let name = NodeName::new(&cfg.namespace, &cfg.node_name)
            .map_err(|e| setup("node name")(format!("{e:?}")))?;
        let mut node = context
            .new_node(name, NodeOptions::new().enable_rosout(false))
            .map_err(|e| setup("node")(e.to_string()))?;

        let odom_sub = subscribe::<Odometry>(&mut node, &cfg.odom_topic, &cfg.sensor_qos)?;
        let points_sub = cfg
            .points_topic
            .as_ref()
            .map(|t| subscribe::<PointCloud2>(&mut node, t, &cfg.sensor_qos))
            .transpose()?;
        let scan_sub = cfg
            .scan_topic
            .as_ref()
            .map(|t| subscribe::<LaserScan>(&mut node, t, &cfg.sensor_qos))
            .transpose()?;
        let camera_sub = match cfg.camera_format {
            CameraFormat::Raw => {
                CameraSub::Raw(subscribe(&mut node, &cfg.camera_topic, &cfg.sensor_qos)?)
            }
            CameraFormat::Compressed => {
                CameraSub::Compressed(subscribe(&mut node, &cfg.camera_topic, &cfg.sensor_qos)?)
            }
        };
        let cmd_pub = advertise(&mut node, &cfg.cmd_vel_topic, &cfg.cmd_vel_qos)?;
        let costmap_pub = advertise(&mut node, &cfg.costmap_topic, &cfg.costmap_qos)?;
        let status_pub = advertise(&mut node, &cfg.status_topic, &cfg.status_qos)?;

        let poll = Poll::new().map_err(|e| setup("poll")(e.to_string()))?;
        let mut robot = Self {
            clock,
            base_frame: cfg.base_frame.clone(),
            odom_sub,
            points_sub,
            scan_sub,
            camera_sub,
            cmd_pub,
            costmap_pub,
            status_pub,
            _node: node,
            _context: context,
            poll,
            events: Events::with_capacity(16),
            points_extrinsic: cfg.points_mount.isometry(),
            scan_extrinsic: cfg.scan_mount.isometry(),
            odom: None,
            odom_used: None,
            // A 57,632-point scan fits without growing.
            cloud: Vec::with_capacity(64 * 1024),
            scan: Vec::new(),
            frame: None,
            freshness: Freshness::new(
                secs(cfg.odom_timeout_s),
                secs(cfg.points_timeout_s),
                secs(cfg.camera_timeout_s),
            ),
            counts: InputCounts::default(),
        };
        robot.register()?;
        Ok(robot)
    }

    fn register(&mut self) -> Result<(), Ros2Error> {
        let registry = self.poll.registry();
        let err = |e: std::io::Error| setup("poll registration")(e.to_string());
        registry
            .register(&mut self.odom_sub, ODOM, Interest::READABLE)
            .map_err(err)?;
        if let Some(s) = &mut self.points_sub {
            registry
                .register(s, POINTS, Interest::READABLE)
                .map_err(err)?;
        }
        if let Some(s) = &mut self.scan_sub {
            registry
                .register(s, SCAN, Interest::READABLE)
                .map_err(err)?;
        }
        match &mut self.camera_sub {
            CameraSub::Raw(s) => registry.register(s, CAMERA, Interest::READABLE),
            CameraSub::Compressed(s) => registry.register(s, CAMERA, Interest::READABLE),
        }
        .map_err(err)
    }

    /// Takes what has arrived and waits for more until `deadline` (on the robot's clock) or until
    /// `stop` is set. This is where the control loop waits for its next tick.
    pub fn pump_until(&mut self, deadline: Duration, stop: &AtomicBool) {
        loop {
            self.drain();
            let now = self.clock.now();
            if now >= deadline || stop.load(Ordering::Relaxed) {
                return;
            }
            // A signal interrupts the wait (EINTR), which is what lets Ctrl-C act at once; the
            // loop then re-checks `stop`. Other poll errors mean the same: look again.
            let _ = self.poll.poll(&mut self.events, Some(deadline - now));
        }
    }

    /// Takes everything that has arrived and decodes the newest of each input.
    pub fn drain(&mut self) {
        let now = self.clock.now();
        if let Some(odom) = take_newest(&self.odom_sub, &mut self.counts.odom) {
            match odometry_pose(&odom) {
                Ok(pose) => {
                    self.odom = Some((pose, odom.header.stamp));
                    self.freshness.saw(Sensor::Odometry, now);
                }
                Err(_) => self.counts.odom.refused += 1,
            }
        }
        if let Some(sub) = &self.points_sub
            && let Some(cloud) = take_newest(sub, &mut self.counts.points)
        {
            self.cloud.clear();
            match cloud_points(&cloud, &self.points_extrinsic, &mut self.cloud) {
                Ok(_) => self.freshness.saw(Sensor::Points, now),
                Err(_) => self.counts.points.refused += 1,
            }
        }
        if let Some(sub) = &self.scan_sub
            && let Some(scan) = take_newest(sub, &mut self.counts.scan)
        {
            self.scan.clear();
            match scan_points(&scan, &self.scan_extrinsic, &mut self.scan) {
                // Without a cloud topic the scan alone feeds the costmap.
                Ok(_) if self.points_sub.is_none() => self.freshness.saw(Sensor::Points, now),
                Ok(_) => {}
                Err(_) => self.counts.scan.refused += 1,
            }
        }
        let frame = match &self.camera_sub {
            CameraSub::Raw(sub) => {
                take_newest(sub, &mut self.counts.camera).map(|img| image_frame(&img))
            }
            CameraSub::Compressed(sub) => {
                take_newest(sub, &mut self.counts.camera).map(|img| compressed_frame(&img))
            }
        };
        match frame {
            Some(Ok(f)) => {
                self.frame = Some(f);
                self.freshness.saw(Sensor::Camera, now);
            }
            Some(Err(_)) => self.counts.camera.refused += 1,
            None => {}
        }
    }

    /// The first input that is stale now, if any.
    pub fn stale(&self) -> Option<Sensor> {
        self.freshness.stale(self.clock.now())
    }

    /// Seconds since `sensor` last delivered a usable message.
    pub fn age_s(&self, sensor: Sensor) -> Option<f64> {
        self.freshness.age_s(sensor, self.clock.now())
    }

    /// The input counters.
    pub fn counts(&self) -> InputCounts {
        self.counts
    }

    /// The newest odometry pose, without marking it as used.
    pub fn pose(&self) -> Option<Isometry3<f64>> {
        self.odom.map(|(pose, _)| pose)
    }

    /// The header stamp of the odometry last handed to the loop (by [`Robot::odometry`]).
    pub fn odometry_stamp(&self) -> Option<Time> {
        self.odom_used
    }

    /// Publishes zero on `/cmd_vel`.
    pub fn publish_zero(&mut self) {
        self.publish_twist(Twist::ZERO);
    }

    fn publish_twist(&mut self, cmd: Twist) {
        if self.cmd_pub.publish(twist_msg(cmd)).is_err() {
            self.counts.publish_failures += 1;
        }
    }

    /// Publishes the costmap as an `OccupancyGrid` in the base frame, stamped `stamp`.
    pub fn publish_costmap(&mut self, costmap: &Costmap, stamp: Time) {
        let header = Header {
            stamp,
            frame_id: self.base_frame.clone(),
        };
        if self
            .costmap_pub
            .publish(occupancy_grid(costmap, header))
            .is_err()
        {
            self.counts.publish_failures += 1;
        }
    }

    /// Publishes one status object as JSON.
    pub fn publish_status(&mut self, status: &impl Serialize) {
        let data =
            serde_json::to_string(status).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
        if self.status_pub.publish(StringMsg { data }).is_err() {
            self.counts.publish_failures += 1;
        }
    }
}

impl Robot for Ros2Robot {
    type Error = Ros2Error;

    fn odometry(&mut self) -> Result<Isometry3<f64>, Ros2Error> {
        let (pose, stamp) = self.odom.ok_or(Ros2Error::NoData("odometry"))?;
        self.odom_used = Some(stamp);
        Ok(pose)
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Ros2Error> {
        points.clear();
        points.extend_from_slice(&self.cloud);
        points.extend_from_slice(&self.scan);
        Ok(())
    }

    fn camera(&mut self) -> Result<CameraFrame, Ros2Error> {
        self.frame.clone().ok_or(Ros2Error::NoData("camera frame"))
    }

    /// Publishes `cmd` at once, or zero while an input is stale; the drive loop waits for the
    /// next tick with [`Ros2Robot::pump_until`], after publishing the tick's status.
    fn apply(&mut self, cmd: Twist, _dt: f64) -> Result<(), Ros2Error> {
        let cmd = if self.stale().is_some() {
            Twist::ZERO
        } else {
            cmd
        };
        self.publish_twist(cmd);
        Ok(())
    }
}

fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s)
}

fn topic<M: RosType>(
    node: &mut Node,
    name: &str,
    qos: &QosConfig,
) -> Result<ros2_client::dds::rustdds::Topic, Ros2Error> {
    let parsed = Name::parse(name).map_err(|e| setup(format!("topic {name}"))(format!("{e:?}")))?;
    node.create_topic(&parsed, M::type_name(), &qos.profile())
        .map_err(|e| setup(format!("topic {name}"))(e.to_string()))
}

fn subscribe<M: RosType + Message + 'static>(
    node: &mut Node,
    name: &str,
    qos: &QosConfig,
) -> Result<Subscription<M>, Ros2Error> {
    let t = topic::<M>(node, name, qos)?;
    node.create_subscription(&t, None)
        .map_err(|e| setup(format!("reader of {name}"))(e.to_string()))
}

fn advertise<M: RosType + Message>(
    node: &mut Node,
    name: &str,
    qos: &QosConfig,
) -> Result<Publisher<M>, Ros2Error> {
    let t = topic::<M>(node, name, qos)?;
    node.create_publisher(&t, None)
        .map_err(|e| setup(format!("writer of {name}"))(e.to_string()))
}

/// Takes up to [`MAX_TAKE`] samples and returns the newest that decoded; every sample that did
/// not decode is counted as refused. RustDDS moves past an undecodable sample, so the next take
/// reads the one after it.
fn take_newest<M: Message + 'static>(sub: &Subscription<M>, counts: &mut TopicCounts) -> Option<M> {
    let mut newest = None;
    for _ in 0..MAX_TAKE {
        match sub.take() {
            Ok(Some((m, _info))) => {
                counts.received += 1;
                newest = Some(m);
            }
            Ok(None) => break,
            Err(_) => {
                counts.received += 1;
                counts.refused += 1;
            }
        }
    }
    newest
}
