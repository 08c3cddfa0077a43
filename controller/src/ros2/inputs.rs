//! The robot's ROS 2 inputs as one list, after Nav2's observation sources: each [`Input`] names its
//! topic, its message type, the staleness limit that holds the robot at zero and its mount; the
//! type brings the decoder. `Ros2Config::inputs` makes the list from the sensors of the config
//! file; the robot subscribes to every entry, and the safety holds and the counters of the status
//! topic iterate over it (the config's checks iterate over the same sensors). So a sensor of a type
//! listed here is one more entry in `Ros2Config`'s sensor list, beside its fields, and a new type
//! is one more [`InputType`] (its message in `msg.rs`, its decoder in `convert.rs`).

use std::time::Duration;

use nalgebra::{Isometry3, Point3};
use ros2_client::dds::rustdds::mio1::{Interest, Registry, Token};
use ros2_client::{Message, Node, Subscription};
use serde::Serialize;
use serde::ser::SerializeMap;

use super::config::QosConfig;
use super::convert::{
    DecodeError, cloud_points, compressed_frame, image_frame, odometry_pose, scan_points,
};
use super::msg::{CompressedImage, Image, LaserScan, Odometry, PointCloud2, RosType, Time};
use super::robot::{Ros2Error, subscribe};
use crate::robot::CameraFrame;

/// What the control loop reads from an input, which is also its name in the hold reasons.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feed {
    /// The pose of [`Robot::odometry`](crate::robot::Robot::odometry).
    Odometry,
    /// Points of [`Robot::lidar`](crate::robot::Robot::lidar): every points input, merged.
    Points,
    /// The frame of [`Robot::camera`](crate::robot::Robot::camera).
    Camera,
}

impl Feed {
    /// Its name in the hold reasons (`odometry stale`) and the start-up messages.
    pub fn as_str(self) -> &'static str {
        match self {
            Feed::Odometry => "odometry",
            Feed::Points => "points",
            Feed::Camera => "camera",
        }
    }
}

/// A message type the robot reads, with its decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputType {
    /// `nav_msgs/msg/Odometry`: its `pose.pose`.
    Odometry,
    /// `sensor_msgs/msg/PointCloud2`: the x, y, z float32 fields, through the mount.
    PointCloud2,
    /// `sensor_msgs/msg/LaserScan`: the valid returns in the scanner's plane, through the mount.
    LaserScan,
    /// `sensor_msgs/msg/Image`, rgb8 or bgr8.
    Image,
    /// `sensor_msgs/msg/CompressedImage`, JPEG or PNG.
    CompressedImage,
}

impl InputType {
    /// What the loop reads from it.
    pub fn feed(self) -> Feed {
        match self {
            InputType::Odometry => Feed::Odometry,
            InputType::PointCloud2 | InputType::LaserScan => Feed::Points,
            InputType::Image | InputType::CompressedImage => Feed::Camera,
        }
    }

    /// Its ROS type name, `sensor_msgs/msg/Image`.
    pub fn ros_type(self) -> String {
        let (package, name) = match self {
            InputType::Odometry => (Odometry::PACKAGE, Odometry::NAME),
            InputType::PointCloud2 => (PointCloud2::PACKAGE, PointCloud2::NAME),
            InputType::LaserScan => (LaserScan::PACKAGE, LaserScan::NAME),
            InputType::Image => (Image::PACKAGE, Image::NAME),
            InputType::CompressedImage => (CompressedImage::PACKAGE, CompressedImage::NAME),
        };
        format!("{package}/msg/{name}")
    }

    /// A reader of `topic` that decodes this type.
    fn subscribe(
        self,
        node: &mut Node,
        topic: &str,
        qos: &QosConfig,
    ) -> Result<Box<dyn Source>, Ros2Error> {
        Ok(match self {
            InputType::Odometry => Reader::<Odometry>::boxed(node, topic, qos, |m, _, reading| {
                *reading = Reading::Pose {
                    pose: odometry_pose(m)?,
                    stamp: m.header.stamp,
                    frame: m.header.frame_id.clone(),
                };
                Ok(())
            })?,
            InputType::PointCloud2 => {
                Reader::<PointCloud2>::boxed(node, topic, qos, |m, mount, reading| {
                    let mut points = reading.take_points();
                    let decoded = cloud_points(m, mount, &mut points);
                    *reading = Reading::Points(points);
                    decoded.map(drop)
                })?
            }
            InputType::LaserScan => {
                Reader::<LaserScan>::boxed(node, topic, qos, |m, mount, reading| {
                    let mut points = reading.take_points();
                    let decoded = scan_points(m, mount, &mut points);
                    *reading = Reading::Points(points);
                    decoded.map(drop)
                })?
            }
            InputType::Image => Reader::<Image>::boxed(node, topic, qos, |m, _, reading| {
                *reading = Reading::Frame(image_frame(m)?);
                Ok(())
            })?,
            InputType::CompressedImage => {
                Reader::<CompressedImage>::boxed(node, topic, qos, |m, _, reading| {
                    *reading = Reading::Frame(compressed_frame(m)?);
                    Ok(())
                })?
            }
        })
    }
}

/// One entry of the input list.
#[derive(Debug, Clone, PartialEq)]
pub struct Input {
    /// Its key in the status topic's counters (`odom`, `points`, `scan`, `camera`).
    pub name: &'static str,
    pub topic: String,
    pub kind: InputType,
    /// Older than this (or never arrived) holds the robot at zero; `None`: not watched (a scan
    /// merged into a watched cloud).
    pub timeout: Option<Duration>,
    /// Sensor frame → robot frame, for points; the identity for the others.
    pub mount: Isometry3<f32>,
}

/// What an input last delivered that decoded.
#[derive(Debug, Clone, Default)]
pub enum Reading {
    #[default]
    Nothing,
    Pose {
        pose: Isometry3<f64>,
        stamp: Time,
        /// The odometry frame (`header.frame_id`), the frame of the paths the node publishes.
        frame: String,
    },
    Points(Vec<Point3<f32>>),
    Frame(CameraFrame),
}

impl Reading {
    /// The point buffer, emptied, for the next scan: the last one's allocation when there was one.
    fn take_points(&mut self) -> Vec<Point3<f32>> {
        match std::mem::take(self) {
            Reading::Points(mut points) => {
                points.clear();
                points
            }
            // A 57,632-point scan fits without growing.
            _ => Vec::with_capacity(64 * 1024),
        }
    }
}

/// Messages per input topic: taken from DDS, and of those refused (undecodable CDR or a layout the
/// decoders reject).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TopicCounts {
    pub received: u64,
    pub refused: u64,
}

/// The input counters, as the status topic reports them: one entry per input (`{"odom":
/// {"received": …, "refused": …}, …}`) and the failed writes.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InputCounts {
    /// By input name, in the list's order.
    pub topics: Vec<(&'static str, TopicCounts)>,
    /// Writes to an output topic that failed (the base's own command timeout then stops it).
    pub publish_failures: u64,
}

impl InputCounts {
    /// The counters of input `name`.
    pub fn topic(&self, name: &str) -> Option<TopicCounts> {
        self.topics
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, c)| *c)
    }
}

impl Serialize for InputCounts {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.topics.len() + 1))?;
        for (name, counts) in &self.topics {
            map.serialize_entry(name, counts)?;
        }
        map.serialize_entry("publish_failures", &self.publish_failures)?;
        map.end()
    }
}

/// A subscribed input, whatever its message type.
pub(super) trait Source {
    fn register(&mut self, registry: &Registry, token: Token) -> std::io::Result<()>;

    /// Takes what has arrived and decodes the newest sample into `reading`; true if it decoded.
    fn drain(
        &mut self,
        mount: &Isometry3<f32>,
        reading: &mut Reading,
        counts: &mut TopicCounts,
    ) -> bool;
}

/// Decodes a message into the input's reading, through the input's mount.
type Decoder<M> = fn(&M, &Isometry3<f32>, &mut Reading) -> Result<(), DecodeError>;

struct Reader<M: Message + 'static> {
    sub: Subscription<M>,
    decode: Decoder<M>,
}

impl<M: RosType + Message + 'static> Reader<M> {
    fn boxed(
        node: &mut Node,
        topic: &str,
        qos: &QosConfig,
        decode: Decoder<M>,
    ) -> Result<Box<dyn Source>, Ros2Error> {
        Ok(Box::new(Reader {
            sub: subscribe::<M>(node, topic, qos)?,
            decode,
        }))
    }
}

impl<M: Message + 'static> Source for Reader<M> {
    fn register(&mut self, registry: &Registry, token: Token) -> std::io::Result<()> {
        registry.register(&mut self.sub, token, Interest::READABLE)
    }

    fn drain(
        &mut self,
        mount: &Isometry3<f32>,
        reading: &mut Reading,
        counts: &mut TopicCounts,
    ) -> bool {
        let Some(message) = take_newest(&self.sub, counts) else {
            return false;
        };
        let decoded = (self.decode)(&message, mount, reading).is_ok();
        if !decoded {
            counts.refused += 1;
        }
        decoded
    }
}

/// Samples taken from one reader per drain at most, so a flood cannot starve the loop.
const MAX_TAKE: usize = 256;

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

/// An input subscribed, with what it last delivered.
pub(super) struct Subscribed {
    pub input: Input,
    pub source: Box<dyn Source>,
    pub reading: Reading,
}

impl Subscribed {
    pub fn new(node: &mut Node, input: Input, qos: &QosConfig) -> Result<Self, Ros2Error> {
        Ok(Self {
            source: input.kind.subscribe(node, &input.topic, qos)?,
            input,
            reading: Reading::Nothing,
        })
    }

    /// Takes what has arrived; true if a sample decoded.
    pub fn drain(&mut self, counts: &mut TopicCounts) -> bool {
        self.source
            .drain(&self.input.mount, &mut self.reading, counts)
    }
}
