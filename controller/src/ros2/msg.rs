//! The ROS 2 messages the robot reads and writes, as serde structs in the field order of their
//! `.msg` definitions, so the CDR that DDS carries maps onto them one to one. Only the types the
//! robot uses are here; each struct's doc names its ROS type. Byte arrays go through
//! `serde_bytes`, so a 1 MB point cloud is one copy, not a million one-byte visits.

use ros2_client::{Message, MessageTypeName};
use serde::de::{self, SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The DDS type of a ROS message, e.g. `nav_msgs::msg::dds_::Odometry_` for `("nav_msgs",
/// "Odometry")`.
pub trait RosType {
    const PACKAGE: &'static str;
    const NAME: &'static str;

    fn type_name() -> MessageTypeName {
        MessageTypeName::new(Self::PACKAGE, Self::NAME)
    }
}

macro_rules! ros_type {
    ($t:ty, $package:literal, $name:literal) => {
        impl RosType for $t {
            const PACKAGE: &'static str = $package;
            const NAME: &'static str = $name;
        }
        impl Message for $t {}
    };
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Seconds since the clock's epoch.
    pub fn as_secs_f64(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }

    /// The ROS time of `secs` since the epoch (saturating outside `i32` seconds).
    pub fn from_secs_f64(secs: f64) -> Self {
        let whole = secs.floor();
        let sec = whole.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        let nanosec = (((secs - whole) * 1e9) as u32).min(999_999_999);
        Self { sec, nanosec }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/msg/Point`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion` (the ROS default is the identity, w = 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}
ros_type!(Twist, "geometry_msgs", "Twist");

/// A row-major 6 × 6 covariance, `float64[36]`: a fixed-size CDR array (no length prefix), which
/// serde's derive does not cover beyond 32 elements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Self([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Fixed;
        impl<'de> Visitor<'de> for Fixed {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Covariance, A::Error> {
                let mut out = [0.0; 36];
                for (k, slot) in out.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| de::Error::invalid_length(k, &self))?;
                }
                Ok(Covariance(out))
            }
        }
        d.deserialize_tuple(36, Fixed)
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/msg/Odometry`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}
ros_type!(Odometry, "nav_msgs", "Odometry");

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

impl PointField {
    /// `PointField.FLOAT32`.
    pub const FLOAT32: u8 = 7;
    /// `PointField.FLOAT64`.
    pub const FLOAT64: u8 = 8;
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    pub is_dense: bool,
}
ros_type!(PointCloud2, "sensor_msgs", "PointCloud2");

/// `sensor_msgs/msg/LaserScan`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}
ros_type!(LaserScan, "sensor_msgs", "LaserScan");

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_type!(Image, "sensor_msgs", "Image");

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_type!(CompressedImage, "sensor_msgs", "CompressedImage");

/// `nav_msgs/msg/MapMetaData`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MapMetaData {
    pub map_load_time: Time,
    pub resolution: f32,
    pub width: u32,
    pub height: u32,
    pub origin: Pose,
}

/// `nav_msgs/msg/OccupancyGrid`: row-major from the origin cell, -1 unknown, 0..=100 occupied.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct OccupancyGrid {
    pub header: Header,
    pub info: MapMetaData,
    pub data: Vec<i8>,
}
ros_type!(OccupancyGrid, "nav_msgs", "OccupancyGrid");

/// `std_msgs/msg/String`: the status topic carries one JSON object per message.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}
ros_type!(StringMsg, "std_msgs", "String");

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// `nav_msgs/msg/Path`: what RViz's and Foxglove's path displays draw.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Path {
    pub header: Header,
    pub poses: Vec<PoseStamped>,
}
ros_type!(Path, "nav_msgs", "Path");

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// [`DiagnosticStatus::OK`], `WARN`, `ERROR` or `STALE`.
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// `diagnostic_msgs/msg/DiagnosticArray`, the `/diagnostics` topic.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}
ros_type!(DiagnosticArray, "diagnostic_msgs", "DiagnosticArray");

#[cfg(test)]
mod tests {
    use super::*;

    /// CDR bodies (after the 4-byte encapsulation header) that Cyclone DDS's Python binding wrote
    /// for these messages (`IdlStruct.serialize`, tests/ros2_peer/peer.py's types): an Odometry
    /// at (1.5, -2, 0), quaternion (0, 0, 0.5, 0.75), covariance 0..35, twist (0.25, -0.5); a
    /// two-point cloud with bytes 0..23.
    const CYCLONE_ODOMETRY: &str = concat!(
        "0c000000f4010000050000006f646f6d000000000a000000626173655f6c696e6b00000000000000000000000000f83f",
        "00000000000000c0000000000000000000000000000000000000000000000000000000000000e03f000000000000e83f",
        "0000000000000000000000000000f03f0000000000000040000000000000084000000000000010400000000000001440",
        "00000000000018400000000000001c400000000000002040000000000000224000000000000024400000000000002640",
        "00000000000028400000000000002a400000000000002c400000000000002e4000000000000030400000000000003140",
        "000000000000324000000000000033400000000000003440000000000000354000000000000036400000000000003740",
        "000000000000384000000000000039400000000000003a400000000000003b400000000000003c400000000000003d40",
        "0000000000003e400000000000003f400000000000004040000000000080404000000000000041400000000000804140",
        "000000000000d03f0000000000000000000000000000000000000000000000000000000000000000000000000000e0bf",
        "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
        "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
        "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
        "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
        "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
        "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    );
    const CYCLONE_CLOUD: &str = concat!(
        "0100000002000000060000006c6964617200000001000000020000000300000002000000780000000000000007000000",
        "010000000200000079000000040000000700000001000000020000007a00000008000000070000000100000000000000",
        "0c0000001800000018000000000102030405060708090a0b0c0d0e0f101112131415161701",
    );

    fn unhex(text: &str) -> Vec<u8> {
        (0..text.len())
            .step_by(2)
            .map(|k| u8::from_str_radix(&text[k..k + 2], 16).unwrap())
            .collect()
    }

    fn decode<T: serde::de::DeserializeOwned + Serialize>(bytes: &[u8]) -> T {
        let (value, used) = ros2_client::dds::rustdds::cdr_encoding::from_bytes::<
            T,
            byteorder::LittleEndian,
        >(bytes)
        .unwrap();
        assert_eq!(used, bytes.len(), "the whole body is read");
        // And written back byte for byte.
        let again =
            ros2_client::dds::rustdds::cdr_encoding::to_vec::<T, byteorder::LittleEndian>(&value)
                .unwrap();
        assert_eq!(again, bytes);
        value
    }

    #[test]
    fn cyclone_odometry_decodes_and_reencodes_identically() {
        let odom: Odometry = decode(&unhex(CYCLONE_ODOMETRY));
        assert_eq!(
            odom.header.stamp,
            Time {
                sec: 12,
                nanosec: 500
            }
        );
        assert_eq!(
            (odom.header.frame_id.as_str(), odom.child_frame_id.as_str()),
            ("odom", "base_link")
        );
        assert_eq!(
            odom.pose.pose.position,
            Point {
                x: 1.5,
                y: -2.0,
                z: 0.0
            }
        );
        assert_eq!(
            odom.pose.pose.orientation,
            Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.5,
                w: 0.75
            }
        );
        assert_eq!(odom.pose.covariance.0[35], 35.0);
        assert_eq!(
            (odom.twist.twist.linear.x, odom.twist.twist.angular.z),
            (0.25, -0.5)
        );
    }

    #[test]
    fn cyclone_cloud_decodes_and_reencodes_identically() {
        let cloud: PointCloud2 = decode(&unhex(CYCLONE_CLOUD));
        assert_eq!(
            (cloud.height, cloud.width, cloud.point_step, cloud.row_step),
            (1, 2, 12, 24)
        );
        let names: Vec<&str> = cloud.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["x", "y", "z"]);
        assert_eq!(cloud.fields[2].offset, 8);
        assert_eq!(cloud.data, (0u8..24).collect::<Vec<_>>());
        assert!(cloud.is_dense && !cloud.is_bigendian);
    }

    #[test]
    fn a_truncated_body_is_an_error_not_a_panic() {
        let bytes = unhex(CYCLONE_CLOUD);
        for cut in [0, 3, 17, bytes.len() / 2, bytes.len() - 1] {
            let r = ros2_client::dds::rustdds::cdr_encoding::from_bytes::<
                PointCloud2,
                byteorder::LittleEndian,
            >(&bytes[..cut]);
            assert!(r.is_err(), "cut at {cut}");
        }
        // A length prefix far beyond the body.
        let mut huge = bytes.clone();
        let at = bytes
            .windows(8)
            .position(|w| w == [24, 0, 0, 0, 0, 1, 2, 3])
            .unwrap();
        huge[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(
            ros2_client::dds::rustdds::cdr_encoding::from_bytes::<
                PointCloud2,
                byteorder::LittleEndian,
            >(&huge)
            .is_err()
        );
    }

    #[test]
    fn time_round_trips_and_saturates() {
        let t = Time::from_secs_f64(12.25);
        assert_eq!(
            t,
            Time {
                sec: 12,
                nanosec: 250_000_000
            }
        );
        assert!((t.as_secs_f64() - 12.25).abs() < 1e-9);
        assert_eq!(Time::from_secs_f64(1e12).sec, i32::MAX);
    }

    #[test]
    fn type_names_follow_the_ros2_dds_mapping() {
        assert_eq!(
            Odometry::type_name().dds_msg_type(),
            "nav_msgs::msg::dds_::Odometry_"
        );
        assert_eq!(
            StringMsg::type_name().dds_msg_type(),
            "std_msgs::msg::dds_::String_"
        );
    }
}
