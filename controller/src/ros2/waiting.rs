//! What the robot waits for, in words a ROS user can act on: for each watched input that has no
//! message yet or has gone stale, its topic and type, and what DDS discovery shows on the domain
//! that could be meant: writers of the same kind of message on other topics (`no message on
//! /camera/color/image_raw; on the domain: /camera/image_raw (sensor_msgs/msg/Image)`), a writer
//! on the very topic with another type, and a writer whose QoS the subscription cannot match,
//! which leaves it silent (a best-effort driver under a reliable `sensor_qos`). The robot prints
//! this once a second while it waits and puts it in the status topic; a start that times out and
//! an aborted goal quote it.

use std::fmt;

use ros2_client::dds::rustdds::QosPolicies;
use ros2_client::dds::rustdds::policy::{Durability, Reliability};
use serde::Serialize;

use super::config::QosConfig;
use super::inputs::InputType;

/// A writer that discovery reports on the domain (another participant's).
#[derive(Debug, Clone)]
pub struct SeenWriter {
    /// The ROS topic name (`/camera/image_raw`).
    pub topic: String,
    /// The ROS type name (`sensor_msgs/msg/Image`).
    pub type_name: String,
    /// What it offers.
    pub qos: QosPolicies,
}

impl SeenWriter {
    /// A discovered DDS writer as ROS names it: topics under `rt/`, types `pkg::msg::dds_::T_`;
    /// none for DDS topics outside the ROS mapping (services' `rq/`/`rr/`, DDS's own).
    pub fn from_dds(topic: &str, type_name: &str, qos: QosPolicies) -> Option<Self> {
        let topic = topic.strip_prefix("rt")?;
        topic.starts_with('/').then(|| Self {
            topic: topic.to_string(),
            type_name: ros_type_name(type_name),
            qos,
        })
    }
}

/// `sensor_msgs::msg::dds_::Image_` → `sensor_msgs/msg/Image`; other spellings as they are.
pub fn ros_type_name(dds: &str) -> String {
    let parts: Vec<&str> = dds.split("::").collect();
    match parts.as_slice() {
        [package, kind, "dds_", name] if name.ends_with('_') => {
            format!("{package}/{kind}/{}", &name[..name.len() - 1])
        }
        _ => dds.to_string(),
    }
}

/// Why an input holds the robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum Silence {
    /// Nothing usable has arrived since the robot started.
    NoMessage,
    /// The last usable message is older than the input's limit.
    Stale { age_s: f64, limit_s: f64 },
}

/// One watched input the robot waits for.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Waiting {
    /// The input (`odom`, `points`, `scan`, `camera`).
    pub input: &'static str,
    /// What it feeds (`odometry`, `points`, `camera`), the name in the hold reasons.
    pub feeds: &'static str,
    pub topic: String,
    #[serde(rename = "type")]
    pub type_name: String,
    #[serde(flatten)]
    pub silence: Silence,
    /// Messages received on it that did not decode.
    pub refused: u64,
    /// Writers of the same kind of message on other topics, `topic (type)`.
    pub on_the_domain: Vec<String>,
    /// Writers on this topic with another type.
    pub other_types: Vec<String>,
    /// Writers on this topic whose QoS the subscription cannot match, and the policy at fault.
    pub qos_mismatch: Vec<String>,
}

impl fmt::Display for Waiting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.silence {
            Silence::NoMessage => write!(f, "no message on {} ({})", self.topic, self.type_name)?,
            Silence::Stale { age_s, limit_s } => write!(
                f,
                "{} ({}) is stale: last message {age_s:.1} s ago (limit {limit_s} s)",
                self.topic, self.type_name
            )?,
        }
        if self.refused > 0 {
            write!(f, "; {} message(s) refused (undecodable)", self.refused)?;
        }
        for other in &self.other_types {
            write!(f, "; a writer on {} publishes {other}", self.topic)?;
        }
        for mismatch in &self.qos_mismatch {
            write!(f, "; {mismatch}")?;
        }
        if self.on_the_domain.is_empty() {
            let no_writer = self.other_types.is_empty() && self.qos_mismatch.is_empty();
            if no_writer && matches!(self.silence, Silence::NoMessage) {
                write!(f, "; nothing on the domain publishes {}", self.type_name)?;
            }
        } else {
            write!(f, "; on the domain: {}", self.on_the_domain.join(", "))?;
        }
        Ok(())
    }
}

/// The ROS type names an input could be fed by under another setting: the camera's two formats,
/// the cloud and the scan.
fn family(kind: InputType) -> &'static [InputType] {
    match kind {
        InputType::Odometry => &[InputType::Odometry],
        InputType::PointCloud2 | InputType::LaserScan => {
            &[InputType::PointCloud2, InputType::LaserScan]
        }
        InputType::Image | InputType::CompressedImage => {
            &[InputType::Image, InputType::CompressedImage]
        }
    }
}

/// A policy as the config file spells it; an unannounced one is the DDS default of a writer
/// (reliable, volatile).
fn reliability(r: Option<Reliability>) -> &'static str {
    match r {
        Some(Reliability::BestEffort) => "best effort",
        None | Some(Reliability::Reliable { .. }) => "reliable",
    }
}

fn durability(d: Option<Durability>) -> &'static str {
    match d {
        None | Some(Durability::Volatile) => "volatile",
        _ => "transient local",
    }
}

/// What an input waits for, given what discovery shows.
pub struct Diagnosis<'a> {
    pub input: &'static str,
    pub kind: InputType,
    /// The topic as the robot subscribed to it (resolved, `/odom`).
    pub topic: &'a str,
    pub silence: Silence,
    pub refused: u64,
    /// The subscription's QoS, and the config field it comes from.
    pub qos: (&'static str, &'a QosConfig),
}

impl Diagnosis<'_> {
    /// The report on this input among `writers`.
    pub fn against(&self, writers: &[SeenWriter]) -> Waiting {
        let type_name = self.kind.ros_type();
        let requested = QosPolicies::from(&self.qos.1.profile());
        let mut on_the_domain = Vec::new();
        let mut other_types = Vec::new();
        let mut qos_mismatch = Vec::new();
        let kin: Vec<String> = family(self.kind).iter().map(|k| k.ros_type()).collect();
        for w in writers {
            if w.topic == self.topic {
                if w.type_name != type_name {
                    push_once(&mut other_types, w.type_name.clone());
                } else if let Some(policy) = w.qos.compliance_failure_wrt(&requested) {
                    push_once(
                        &mut qos_mismatch,
                        format!(
                            "a writer on {} offers {}, {} QoS that the subscription cannot match \
                             ({policy:?}; Ros2Config.{} asks {}, {})",
                            self.topic,
                            reliability(w.qos.reliability()),
                            durability(w.qos.durability()),
                            self.qos.0,
                            reliability(requested.reliability()),
                            durability(requested.durability()),
                        ),
                    );
                }
            } else if kin.contains(&w.type_name) {
                push_once(&mut on_the_domain, format!("{} ({})", w.topic, w.type_name));
            }
        }
        Waiting {
            input: self.input,
            feeds: self.kind.feed().as_str(),
            topic: self.topic.to_string(),
            type_name,
            silence: self.silence,
            refused: self.refused,
            on_the_domain,
            other_types,
            qos_mismatch,
        }
    }
}

fn push_once(list: &mut Vec<String>, item: String) {
    if !list.contains(&item) {
        list.push(item);
    }
}

/// The reports as one line, `; `-joined per input and prefixed by the input (`camera: …`).
pub fn summary(waiting: &[Waiting]) -> String {
    waiting
        .iter()
        .map(|w| format!("{}: {w}", w.input))
        .collect::<Vec<_>>()
        .join(" | ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use ros2_client::dds::rustdds::QosPolicyBuilder;
    use ros2_client::dds::rustdds::policy;

    fn writer(topic: &str, type_name: &str, best_effort: bool) -> SeenWriter {
        let reliability = if best_effort {
            policy::Reliability::BestEffort
        } else {
            policy::Reliability::Reliable {
                max_blocking_time: ros2_client::dds::rustdds::Duration::from_millis(100),
            }
        };
        SeenWriter {
            topic: topic.into(),
            type_name: type_name.into(),
            qos: QosPolicyBuilder::new().reliability(reliability).build(),
        }
    }

    #[test]
    fn dds_names_map_to_ros_names() {
        assert_eq!(
            ros_type_name("sensor_msgs::msg::dds_::Image_"),
            "sensor_msgs/msg/Image"
        );
        assert_eq!(ros_type_name("odd"), "odd");
        let w = SeenWriter::from_dds(
            "rt/camera/image_raw",
            "x::msg::dds_::Y_",
            QosPolicies::qos_none(),
        )
        .unwrap();
        assert_eq!(
            (w.topic.as_str(), w.type_name.as_str()),
            ("/camera/image_raw", "x/msg/Y")
        );
        assert!(
            SeenWriter::from_dds(
                "rq/a/_action/send_goalRequest",
                "t",
                QosPolicies::qos_none()
            )
            .is_none()
        );
        assert!(SeenWriter::from_dds("DCPSParticipant", "t", QosPolicies::qos_none()).is_none());
    }

    #[test]
    fn a_camera_on_another_topic_is_named() {
        let sensor = QosConfig::sensor_data();
        let d = Diagnosis {
            input: "camera",
            kind: InputType::Image,
            topic: "/camera/color/image_raw",
            silence: Silence::NoMessage,
            refused: 0,
            qos: ("sensor_qos", &sensor),
        };
        let writers = [
            writer("/camera/image_raw", "sensor_msgs/msg/Image", false),
            writer(
                "/camera/image_raw/compressed",
                "sensor_msgs/msg/CompressedImage",
                false,
            ),
            writer("/odom", "nav_msgs/msg/Odometry", false),
            writer("/camera/image_raw", "sensor_msgs/msg/Image", true),
        ];
        let w = d.against(&writers);
        assert_eq!(
            w.to_string(),
            "no message on /camera/color/image_raw (sensor_msgs/msg/Image); on the domain: \
             /camera/image_raw (sensor_msgs/msg/Image), /camera/image_raw/compressed \
             (sensor_msgs/msg/CompressedImage)"
        );
        assert_eq!(
            summary(&[w]),
            "camera: no message on /camera/color/image_raw (sensor_msgs/msg/Image); on the domain: \
             /camera/image_raw (sensor_msgs/msg/Image), /camera/image_raw/compressed \
             (sensor_msgs/msg/CompressedImage)"
        );
        let nothing = d.against(&[]).to_string();
        assert!(
            nothing.ends_with("nothing on the domain publishes sensor_msgs/msg/Image"),
            "{nothing}"
        );
    }

    #[test]
    fn a_qos_mismatch_and_a_wrong_type_on_the_topic_are_named() {
        let reliable = QosConfig::default_profile();
        let d = Diagnosis {
            input: "points",
            kind: InputType::PointCloud2,
            topic: "/points",
            silence: Silence::Stale {
                age_s: 1.3,
                limit_s: 0.25,
            },
            refused: 2,
            qos: ("sensor_qos", &reliable),
        };
        let w = d.against(&[
            writer("/points", "sensor_msgs/msg/PointCloud2", true),
            writer("/points", "sensor_msgs/msg/LaserScan", false),
        ]);
        assert_eq!(w.qos_mismatch.len(), 1);
        assert!(
            w.qos_mismatch[0].contains("offers best effort"),
            "{:?}",
            w.qos_mismatch
        );
        assert!(w.qos_mismatch[0].contains("Ros2Config.sensor_qos asks reliable"));
        assert_eq!(w.other_types, ["sensor_msgs/msg/LaserScan"]);
        let text = w.to_string();
        assert!(text.starts_with("/points (sensor_msgs/msg/PointCloud2) is stale: last message 1.3 s ago (limit 0.25 s); 2 message(s) refused"), "{text}");
        // A writer is there, only unmatched: not "nothing on the domain".
        let silent = Diagnosis {
            silence: Silence::NoMessage,
            ..d
        };
        let text = silent
            .against(&[writer("/points", "sensor_msgs/msg/PointCloud2", true)])
            .to_string();
        assert!(!text.contains("nothing on the domain"), "{text}");
        // A best-effort subscription matches a reliable writer.
        let sensor = QosConfig::sensor_data();
        let d = Diagnosis {
            qos: ("sensor_qos", &sensor),
            ..silent
        };
        assert!(
            d.against(&[writer("/points", "sensor_msgs/msg/PointCloud2", false)])
                .qos_mismatch
                .is_empty()
        );
    }
}
