//! [`Ros2Robot`]: the [`Robot`] trait over ROS 2 topics, on the pure-Rust `ros2-client`
//! (RustDDS), so the robot needs no ROS installation. It subscribes to every entry of the input
//! list (`super::inputs`), keeps the newest reading of each, publishes the commands on `/cmd_vel`,
//! and refuses to publish anything but zero while a watched input is stale. A message that does
//! not decode (bad CDR, or a layout the decoders refuse) is counted per topic and skipped.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use nalgebra::{Isometry3, Point3};
use ros2_client::dds::rustdds::RTPSEntity;
use ros2_client::dds::rustdds::mio1::{Events, Poll, Registry, Token};
use ros2_client::names::NameError;
use ros2_client::{
    Context, ContextOptions, CreateError, Message, Name, Node, NodeCreateError, NodeName,
    NodeOptions, Publisher, Subscription,
};
use serde::Serialize;

use super::config::{QosConfig, Ros2Config, resolve};
use super::convert::{occupancy_grid, twist_msg};
use super::inputs::{Feed, InputCounts, Reading, Subscribed, TopicCounts};
use super::msg::{Header, OccupancyGrid, RosType, StringMsg, Time, Twist as TwistMsg};
use super::safety::Freshness;
use super::waiting::{Diagnosis, SeenWriter, Waiting, summary};
use crate::clock::Clock;
use crate::costmap::Costmap;
use crate::kinematics::Twist;
use crate::robot::{CameraFrame, Robot};

/// A failure of the ROS 2 side.
#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    /// The participant, a topic, a reader or a writer could not be created.
    #[error("ROS 2 set-up, {what}: {source}")]
    Setup {
        what: String,
        #[source]
        source: SetupError,
    },
    /// The loop asked for an input that has never arrived.
    #[error("no {0} has arrived yet")]
    NoData(&'static str),
}

/// What `ros2-client` or the poll refused while the robot was being set up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error(transparent)]
    Create(#[from] CreateError),
    #[error(transparent)]
    Node(#[from] NodeCreateError),
    #[error(transparent)]
    Name(#[from] NameError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

pub(super) fn setup<E: Into<SetupError>>(what: impl Into<String>) -> impl FnOnce(E) -> Ros2Error {
    let what = what.into();
    move |e| Ros2Error::Setup {
        what,
        source: e.into(),
    }
}

/// One input as `/diagnostics` reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct InputHealth {
    pub name: &'static str,
    pub topic: String,
    pub type_name: String,
    pub counts: TopicCounts,
    pub age_s: Option<f64>,
    /// The staleness limit; none when the input is not watched.
    pub limit_s: Option<f64>,
    /// Watched and missing or older than its limit.
    pub stale: bool,
}

/// The robot on ROS 2.
pub struct Ros2Robot {
    clock: Arc<dyn Clock>,
    base_frame: String,
    // Field order is drop order: the readers and writers go before the node and the context.
    inputs: Vec<Subscribed>,
    cmd_pub: Publisher<TwistMsg>,
    costmap_pub: Publisher<OccupancyGrid>,
    status_pub: Publisher<StringMsg>,
    node: Node,
    context: Context,
    poll: Poll,
    events: Events,
    odom_used: Option<Time>,
    freshness: Freshness,
    counts: InputCounts,
    /// Each input's topic as subscribed (resolved in the namespace, `/odom`).
    resolved: Vec<String>,
    sensor_qos: QosConfig,
    /// What the robot waits for, as last reported ([`WAIT_REPORT_PERIOD`]).
    waiting: Vec<Waiting>,
    next_report: Duration,
}

/// How often the robot says what it waits for while an input is missing or stale.
pub const WAIT_REPORT_PERIOD: Duration = Duration::from_secs(1);

impl Ros2Robot {
    /// Joins DDS domain `domain` and creates a reader for every input of `cfg` and every writer
    /// (`cfg` validated by the caller).
    pub fn new(cfg: &Ros2Config, domain: u16, clock: Arc<dyn Clock>) -> Result<Self, Ros2Error> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(setup(format!("joining domain {domain}")))?;
        let name = NodeName::new(&cfg.namespace, &cfg.node_name).map_err(setup("node name"))?;
        let mut node = context
            .new_node(name, NodeOptions::new().enable_rosout(false))
            .map_err(setup("node"))?;

        let inputs = cfg
            .inputs()
            .into_iter()
            .map(|input| Subscribed::new(&mut node, input, &cfg.sensor_qos))
            .collect::<Result<Vec<_>, _>>()?;
        let cmd_pub = advertise(&mut node, &cfg.cmd_vel_topic, &cfg.cmd_vel_qos)?;
        let costmap_pub = advertise(&mut node, &cfg.costmap_topic, &cfg.costmap_qos)?;
        let status_pub = advertise(&mut node, &cfg.status_topic, &cfg.status_qos)?;

        let poll = Poll::new().map_err(setup("poll"))?;
        let freshness = Freshness::new(inputs.iter().map(|s| s.input.timeout).collect());
        let resolved = inputs
            .iter()
            .map(|s| resolve(&cfg.namespace, &s.input.topic))
            .collect();
        let counts = InputCounts {
            topics: inputs
                .iter()
                .map(|s| (s.input.name, TopicCounts::default()))
                .collect(),
            publish_failures: 0,
        };
        // Discovery takes a moment: the first report comes a period after the start.
        let next_report = clock.now() + WAIT_REPORT_PERIOD;
        let mut robot = Self {
            clock,
            base_frame: cfg.base_frame.clone(),
            inputs,
            cmd_pub,
            costmap_pub,
            status_pub,
            node,
            context,
            poll,
            events: Events::with_capacity(16),
            odom_used: None,
            freshness,
            counts,
            resolved,
            sensor_qos: cfg.sensor_qos.clone(),
            waiting: Vec::new(),
            next_report,
        };
        robot.register()?;
        Ok(robot)
    }

    fn register(&mut self) -> Result<(), Ros2Error> {
        let registry = self.poll.registry();
        for (k, subscribed) in self.inputs.iter_mut().enumerate() {
            subscribed
                .source
                .register(registry, Token(k))
                .map_err(setup(format!(
                    "poll registration of {}",
                    subscribed.input.topic
                )))?;
        }
        Ok(())
    }

    /// Takes what has arrived and waits for more until `deadline` (on the robot's clock) or until
    /// `stop` is set. This is where the control loop waits for its next tick.
    pub fn pump_until(&mut self, deadline: Duration, stop: &AtomicBool) {
        self.pump_until_with(deadline, stop, || {});
    }

    /// [`Ros2Robot::pump_until`], calling `on_wake` each time the wait wakes (an input, another
    /// source registered with [`Ros2Robot::registry`], or the deadline) before `stop` is checked.
    pub fn pump_until_with(
        &mut self,
        deadline: Duration,
        stop: &AtomicBool,
        mut on_wake: impl FnMut(),
    ) {
        loop {
            self.drain();
            self.report_if_due();
            on_wake();
            let now = self.clock.now();
            if now >= deadline || stop.load(Ordering::Relaxed) {
                return;
            }
            // A signal interrupts the wait (EINTR), which is what lets Ctrl-C act at once; the
            // loop then re-checks `stop`. Other poll errors mean the same: look again.
            let wait = (deadline - now).min(self.next_report.saturating_sub(now));
            let _ = self
                .poll
                .poll(&mut self.events, Some(wait.max(Duration::from_millis(1))));
        }
    }

    /// The poll's registry, for more sources to wake the wait (tokens from
    /// [`Ros2Robot::FIRST_FREE_TOKEN`] on).
    pub fn registry(&self) -> &Registry {
        self.poll.registry()
    }

    /// The first poll token the inputs leave free.
    pub const FIRST_FREE_TOKEN: usize = 1 << 16;

    /// The node, for more readers and writers (which must be dropped before the robot).
    pub fn node_mut(&mut self) -> &mut Node {
        &mut self.node
    }

    /// Once a [`WAIT_REPORT_PERIOD`]: what the robot waits for, on stderr while an input is
    /// missing or stale, and a line when everything has arrived after a wait.
    fn report_if_due(&mut self) {
        let now = self.clock.now();
        if now < self.next_report {
            return;
        }
        self.next_report = now + WAIT_REPORT_PERIOD;
        let waiting = self.diagnose();
        if !waiting.is_empty() {
            eprintln!("navheads-robot: waiting for {}", summary(&waiting));
        } else if !self.waiting.is_empty() {
            eprintln!("navheads-robot: every input is arriving");
        }
        self.waiting = waiting;
    }

    /// What the robot waits for, as last reported (once a second): empty while every watched input
    /// is fresh.
    pub fn waiting(&self) -> &[Waiting] {
        &self.waiting
    }

    /// What the robot waits for now, against what discovery shows on the domain.
    pub fn diagnose(&self) -> Vec<Waiting> {
        let now = self.clock.now();
        let silent: Vec<_> = (0..self.inputs.len())
            .filter_map(|k| Some((k, self.freshness.silence(k, now)?)))
            .collect();
        if silent.is_empty() {
            return Vec::new();
        }
        let participant = self.context.domain_participant();
        let ours = participant.guid().prefix;
        let writers: Vec<SeenWriter> = participant
            .discovered_writers()
            .into_iter()
            .filter(|w| w.publication_topic_data.key.prefix != ours)
            .filter_map(|w| {
                let p = &w.publication_topic_data;
                SeenWriter::from_dds(&p.topic_name, &p.type_name, p.qos())
            })
            .collect();
        silent
            .into_iter()
            .map(|(k, silence)| {
                let input = &self.inputs[k].input;
                Diagnosis {
                    input: input.name,
                    kind: input.kind,
                    topic: &self.resolved[k],
                    silence,
                    refused: self.counts.topics[k].1.refused,
                    qos: ("sensor_qos", &self.sensor_qos),
                }
                .against(&writers)
            })
            .collect()
    }

    /// Takes everything that has arrived and decodes the newest sample of each input.
    pub fn drain(&mut self) {
        let now = self.clock.now();
        for (k, (subscribed, (_, counts))) in self
            .inputs
            .iter_mut()
            .zip(&mut self.counts.topics)
            .enumerate()
        {
            if subscribed.drain(counts) {
                self.freshness.saw(k, now);
            }
        }
    }

    /// What the first watched input that is stale now feeds (its name in the hold reasons), if
    /// any.
    pub fn stale_input(&self) -> Option<&'static str> {
        self.freshness
            .stale(self.clock.now())
            .and_then(|k| self.inputs.get(k))
            .map(|s| s.input.kind.feed().as_str())
    }

    /// What the watched inputs feed, each once, in the list's order: the names [`Self::stale_input`]
    /// can give.
    pub fn watched_inputs(&self) -> Vec<&'static str> {
        let mut names: Vec<&'static str> = Vec::new();
        for s in self.inputs.iter().filter(|s| s.input.timeout.is_some()) {
            let name = s.input.kind.feed().as_str();
            if !names.contains(&name) {
                names.push(name);
            }
        }
        names
    }

    /// Seconds since input `name` (`odom`, `points`, …) last delivered a usable message.
    pub fn age_s(&self, name: &str) -> Option<f64> {
        let k = self.inputs.iter().position(|s| s.input.name == name)?;
        self.freshness.age_s(k, self.clock.now())
    }

    /// The input counters.
    pub fn counts(&self) -> InputCounts {
        self.counts.clone()
    }

    /// The newest odometry pose, without marking it as used.
    pub fn pose(&self) -> Option<Isometry3<f64>> {
        self.odom().map(|(pose, _)| pose)
    }

    fn odom(&self) -> Option<(Isometry3<f64>, Time)> {
        self.inputs.iter().find_map(|s| match s.reading {
            Reading::Pose { pose, stamp, .. } => Some((pose, stamp)),
            _ => None,
        })
    }

    /// The odometry frame (`header.frame_id` of the newest odometry), if any has arrived.
    pub fn odom_frame(&self) -> Option<&str> {
        self.inputs.iter().find_map(|s| match &s.reading {
            Reading::Pose { frame, .. } => Some(frame.as_str()),
            _ => None,
        })
    }

    /// Each input's name, topic as subscribed, type, and counters, with its age (s) if it has
    /// arrived and its staleness limit if it is watched: what `/diagnostics` reports.
    pub fn input_health(&self) -> Vec<InputHealth> {
        let now = self.clock.now();
        self.inputs
            .iter()
            .enumerate()
            .map(|(k, s)| InputHealth {
                name: s.input.name,
                topic: self.resolved[k].clone(),
                type_name: s.input.kind.ros_type(),
                counts: self.counts.topics[k].1,
                age_s: self.freshness.age_s(k, now),
                limit_s: s.input.timeout.map(|t| t.as_secs_f64()),
                stale: self.freshness.silence(k, now).is_some(),
            })
            .collect()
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
    pub fn publish_costmap_at(&mut self, costmap: &Costmap, stamp: Time) {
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
        self.publish_status_text(data);
    }

    /// Publishes one status text (a JSON object) as it is.
    pub fn publish_status_text(&mut self, data: String) {
        if self.status_pub.publish(StringMsg { data }).is_err() {
            self.counts.publish_failures += 1;
        }
    }
}

impl Robot for Ros2Robot {
    type Error = Ros2Error;

    fn odometry(&mut self) -> Result<Isometry3<f64>, Ros2Error> {
        let (pose, stamp) = self.odom().ok_or(Ros2Error::NoData("odometry"))?;
        self.odom_used = Some(stamp);
        Ok(pose)
    }

    /// Every points input, merged in the list's order.
    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Ros2Error> {
        points.clear();
        for s in &self.inputs {
            if let Reading::Points(p) = &s.reading {
                points.extend_from_slice(p);
            }
        }
        Ok(())
    }

    fn camera(&mut self) -> Result<CameraFrame, Ros2Error> {
        self.inputs
            .iter()
            .find_map(|s| match (&s.reading, s.input.kind.feed()) {
                (Reading::Frame(f), Feed::Camera) => Some(f.clone()),
                _ => None,
            })
            .ok_or(Ros2Error::NoData("camera frame"))
    }

    /// Publishes `cmd` at once, or zero while an input is stale; the episode loop waits for the
    /// next tick with [`Ros2Robot::pump_until`], after publishing the tick's status.
    fn apply(&mut self, cmd: Twist, _dt: f64) -> Result<(), Ros2Error> {
        let cmd = if self.stale_input().is_some() {
            Twist::ZERO
        } else {
            cmd
        };
        self.publish_twist(cmd);
        Ok(())
    }
}

fn topic<M: RosType>(
    node: &mut Node,
    name: &str,
    qos: &QosConfig,
) -> Result<ros2_client::dds::rustdds::Topic, Ros2Error> {
    let parsed =
        Name::parse(&resolve(node.namespace(), name)).map_err(setup(format!("topic {name}")))?;
    node.create_topic(&parsed, M::type_name(), &qos.profile())
        .map_err(setup(format!("topic {name}")))
}

/// A reader of topic `name`.
pub(super) fn subscribe<M: RosType + Message + 'static>(
    node: &mut Node,
    name: &str,
    qos: &QosConfig,
) -> Result<Subscription<M>, Ros2Error> {
    let t = topic::<M>(node, name, qos)?;
    node.create_subscription(&t, None)
        .map_err(setup(format!("reader of {name}")))
}

pub(super) fn advertise<M: RosType + Message>(
    node: &mut Node,
    name: &str,
    qos: &QosConfig,
) -> Result<Publisher<M>, Ros2Error> {
    let t = topic::<M>(node, name, qos)?;
    node.create_publisher(&t, None)
        .map_err(setup(format!("writer of {name}")))
}
