//! The robot on ROS 2 without a ROS installation (feature `ros2`): [`Ros2Robot`] implements the
//! runtime's [`Robot`](crate::robot::Robot) trait over DDS with the pure-Rust `ros2-client`
//! (RustDDS), and [`drive()`] runs the episode loop on it, which is `navheads-robot drive --ros2`.
//!
//! - [`msg`]: the ROS 2 messages used, as serde structs in CDR field order.
//! - [`convert`]: messages to the runtime's types and back, refusing malformed ones.
//! - [`config`]: the drive config file (topics, frames, QoS, rates, domain, mounts, limits).
//! - [`inputs`]: the list of inputs (topic, type, staleness limit, decoder), Nav2's observation
//!   sources.
//! - [`safety`]: input staleness, a reason to hold at zero.
//! - [`robot`]: the DDS readers and writers behind the `Robot` trait.
//! - [`drive`]: [`Ros2Robot`] as the station of the episode loop (`crate::runner`).
pub mod config;
pub mod convert;
pub mod drive;
pub mod inputs;
pub mod msg;
pub mod robot;
pub mod safety;

pub use config::{DriveConfig, Ros2Config};
pub use drive::{DriveOptions, DriveSummary, drive};
pub use robot::Ros2Robot;
