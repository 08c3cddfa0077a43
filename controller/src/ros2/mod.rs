//! The robot on ROS 2 without a ROS installation (feature `ros2`): [`Ros2Robot`] implements the
//! runtime's [`Robot`](crate::robot::Robot) trait over DDS with the pure-Rust `ros2-client`
//! (RustDDS), and [`drive()`] runs the episode loop on it, which is `navheads-robot drive --ros2`;
//! [`run_node`] is the long-lived node that takes instructions as a ROS 2 action
//! (`navheads-robot node --ros2`).
//!
//! - [`msg`]: the ROS 2 messages used, as serde structs in CDR field order.
//! - [`convert`]: messages to the runtime's types and back, refusing malformed ones.
//! - [`config`]: the drive config file (topics, frames, QoS, rates, domain, mounts, limits).
//! - [`inputs`]: the list of inputs (topic, type, staleness limit, decoder), Nav2's observation
//!   sources.
//! - [`safety`]: input staleness, a reason to hold at zero.
//! - [`robot`]: the DDS readers and writers behind the `Robot` trait.
//! - [`waiting`]: what the robot waits for, from DDS discovery (topics of the same kind elsewhere,
//!   another type on the topic, a QoS the subscription cannot match).
//! - [`drive`]: [`Ros2Robot`] as the station of the episode loop (`crate::runner`).
//! - [`navigate`]: the action `navheads_msgs/action/NavigateWithInstruction`'s messages and what a
//!   goal asks of the episode.
//! - [`goals`]: the action server's book of goals (states, cancel rules, results).
//! - [`action`]: the action on DDS, served without blocking from the node's poll.
//! - [`diagnostics`]: `/diagnostics` (`diagnostic_msgs/msg/DiagnosticArray`).
//! - [`node`]: [`run_node`], `navheads-robot node --ros2`: goals as episodes of the runner.
pub mod action;
pub mod config;
pub mod convert;
pub mod diagnostics;
pub mod drive;
pub mod goals;
pub mod inputs;
pub mod msg;
pub mod navigate;
pub mod node;
pub mod robot;
pub mod safety;
pub mod waiting;

pub use config::{DriveConfig, NodeConfig, Ros2Config};
pub use drive::{DriveOptions, DriveSummary, drive};
pub use node::{NodeOptions, run_node};
pub use robot::Ros2Robot;
