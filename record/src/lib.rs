//! navheads-record: an episode as an MCAP file, the log format Foxglove, the ROS 2 bag tools
//! (`ros2 bag` with the MCAP storage plugin) and the `mcap` Python package read.
//!
//! Messages are JSON on JSON Schemas (`jsonschema`), one channel per kind of message:
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/navheads/pose` | `foxglove.PoseInFrame` | the robot's odometry pose, frame `odom` |
//! | `/navheads/camera` | `foxglove.CompressedImage` | the frame posted with each VLA step (PNG or JPEG) |
//! | `/navheads/costmap` | `foxglove.Grid` | the ego-centric costmap, one `cost` byte per cell (0 free … 255 occupied), placed in `odom` |
//! | `/navheads/action` | `navheads.Action` | the VLA's action at each step |
//! | `/navheads/detector` | `navheads.Detector` | R_t, E_t, τ and the suspicious run at each step |
//! | `/navheads/anomaly` | `navheads.Anomaly` | the steps the alarm fired at, with the checkpoint |
//! | `/navheads/rollback` | `navheads.Rollback` | each rollback the server completed |
//!
//! A channel appears once it has a message. The writer depends on the wire types
//! (`navheads-api`) and the `mcap` crate only, so the robot runtime records without linking any
//! server code. Chunks are not compressed (the `mcap` crate's zstd and lz4 are C libraries).
//!
//! - [`Recorder`] (`recorder.rs`) writes an episode: [`Recorder::pose`], [`Recorder::camera`],
//!   [`Recorder::costmap`] (a [`Grid`]), [`Recorder::step`] (action and detector),
//!   [`Recorder::rollback`], then [`Recorder::finish`];
//! - [`Topic`] (`topic.rs`) names each channel and its schema; [`schemas`] holds the JSON Schemas;
//! - `messages.rs` is each message's JSON as it goes on the wire;
//! - [`RecordError`] (`error.rs`) says why a recording failed;
//! - `pypi` (feature `pypi-check`) reads a file back with the PyPI reader, for the tests of the
//!   crates that record.

mod error;
mod messages;
#[cfg(any(test, feature = "pypi-check"))]
pub mod pypi;
mod recorder;
pub mod schemas;
mod topic;

pub use error::RecordError;
pub use recorder::{Grid, ImageFormat, Nanos, Recorder};
pub use topic::Topic;
