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

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use base64::Engine;
use navheads_api::{Action, Anomaly, AnomalyState, Checkpoint, Pose, StepResponse};
use serde::Serialize;

#[cfg(feature = "pypi-check")]
pub mod pypi;
pub mod schemas;

/// Why a recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("creating {path}: {source}")]
    Create {
        path: String,
        source: std::io::Error,
    },
    #[error("writing the MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("encoding a {topic} message: {source}")]
    Encode {
        topic: &'static str,
        source: serde_json::Error,
    },
    #[error("a costmap of {cells} cells is not {columns} columns × {rows} rows")]
    GridShape {
        cells: usize,
        columns: u32,
        rows: u32,
    },
}

/// One kind of message: its topic and schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Topic {
    Pose,
    Camera,
    Costmap,
    Action,
    Detector,
    Anomaly,
    Rollback,
}

impl Topic {
    pub const ALL: [Topic; 7] = [
        Topic::Pose,
        Topic::Camera,
        Topic::Costmap,
        Topic::Action,
        Topic::Detector,
        Topic::Anomaly,
        Topic::Rollback,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Topic::Pose => "/navheads/pose",
            Topic::Camera => "/navheads/camera",
            Topic::Costmap => "/navheads/costmap",
            Topic::Action => "/navheads/action",
            Topic::Detector => "/navheads/detector",
            Topic::Anomaly => "/navheads/anomaly",
            Topic::Rollback => "/navheads/rollback",
        }
    }

    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Pose => "foxglove.PoseInFrame",
            Topic::Camera => "foxglove.CompressedImage",
            Topic::Costmap => "foxglove.Grid",
            Topic::Action => "navheads.Action",
            Topic::Detector => "navheads.Detector",
            Topic::Anomaly => "navheads.Anomaly",
            Topic::Rollback => "navheads.Rollback",
        }
    }

    fn schema(self) -> String {
        match self {
            Topic::Pose => schemas::pose_in_frame(),
            Topic::Camera => schemas::compressed_image(),
            Topic::Costmap => schemas::grid(),
            Topic::Action => schemas::action(),
            Topic::Detector => schemas::detector(),
            Topic::Anomaly => schemas::anomaly(),
            Topic::Rollback => schemas::rollback(),
        }
    }
}

/// A costmap to record: `cells` row-major, `columns × rows`, values in [0, 1], row 0 at the
/// grid's lowest y. The grid's frame is the robot's (x forward, y left), centred on `robot`.
#[derive(Debug, Clone, Copy)]
pub struct Grid<'a> {
    pub robot: Pose,
    pub columns: u32,
    pub rows: u32,
    pub resolution_m: f64,
    pub cells: &'a [f32],
}

/// Image encodings `foxglove.CompressedImage` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpeg,
}

/// Nanoseconds since the Unix epoch (MCAP's log time).
pub type Nanos = u64;

/// Writes one episode into an MCAP file.
pub struct Recorder<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: BTreeMap<Topic, u16>,
    sequence: u32,
    counts: BTreeMap<Topic, u64>,
}

impl Recorder<BufWriter<File>> {
    /// Creates (or truncates) `path`.
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Create {
            path: path.display().to_string(),
            source,
        })?;
        Self::new(BufWriter::new(file))
    }
}

#[derive(Serialize)]
struct Time {
    sec: u64,
    nsec: u32,
}

fn time(t: Nanos) -> Time {
    Time {
        sec: t / 1_000_000_000,
        nsec: (t % 1_000_000_000) as u32,
    }
}

#[derive(Serialize)]
struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
struct FoxglovePose {
    position: Vector3,
    orientation: Quaternion,
}

/// A planar pose (yaw about +z) as Foxglove's position and quaternion.
fn foxglove_pose(x: f64, y: f64, z: f64, yaw: f64) -> FoxglovePose {
    let (s, c) = (yaw / 2.0).sin_cos();
    FoxglovePose {
        position: Vector3 { x, y, z },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        },
    }
}

#[derive(Serialize)]
struct PoseInFrame<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: FoxglovePose,
}

#[derive(Serialize)]
struct CompressedImage<'a> {
    timestamp: Time,
    frame_id: &'a str,
    data: String,
    format: &'a str,
}

#[derive(Serialize)]
struct CellSize {
    x: f64,
    y: f64,
}

#[derive(Serialize)]
struct PackedElementField<'a> {
    name: &'a str,
    offset: u32,
    #[serde(rename = "type")]
    kind: u8,
}

#[derive(Serialize)]
struct GridMessage<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: FoxglovePose,
    column_count: u32,
    cell_size: CellSize,
    row_stride: u32,
    cell_stride: u32,
    fields: [PackedElementField<'a>; 1],
    data: String,
}

#[derive(Serialize)]
struct ActionMessage<'a> {
    timestamp: Time,
    step: u64,
    #[serde(flatten)]
    action: &'a Action,
}

#[derive(Serialize)]
struct DetectorMessage {
    timestamp: Time,
    step: u64,
    r_t: Option<f64>,
    e_t: f64,
    threshold: Option<f64>,
    consecutive: usize,
    anomaly: bool,
    fired: bool,
}

#[derive(Serialize)]
struct AnomalyMessage<'a> {
    timestamp: Time,
    step: u64,
    r_t: Option<f64>,
    consecutive: usize,
    checkpoint: Option<&'a Checkpoint>,
}

#[derive(Serialize)]
struct RollbackMessage<'a> {
    timestamp: Time,
    /// The step rolled back to; the steps after it were undone.
    to_step: u64,
    /// Where the robot drove back to.
    pose: &'a Pose,
    /// The history length restored, when known (an episode log does not say).
    frames: Option<usize>,
}

/// `foxglove.NumericType` UINT8.
const UINT8: u8 = 1;
const ODOM: &str = "odom";

impl<W: Write + Seek> Recorder<W> {
    pub fn new(w: W) -> Result<Self, RecordError> {
        let writer = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library(concat!("navheads-record ", env!("CARGO_PKG_VERSION")))
            .create(w)?;
        Ok(Recorder {
            writer,
            channels: BTreeMap::new(),
            sequence: 0,
            counts: BTreeMap::new(),
        })
    }

    /// Messages written so far, per topic.
    pub fn counts(&self) -> &BTreeMap<Topic, u64> {
        &self.counts
    }

    fn write(
        &mut self,
        topic: Topic,
        t: Nanos,
        message: &impl Serialize,
    ) -> Result<(), RecordError> {
        let data = serde_json::to_vec(message).map_err(|source| RecordError::Encode {
            topic: topic.name(),
            source,
        })?;
        let channel = match self.channels.get(&topic) {
            Some(&id) => id,
            None => {
                let schema = self.writer.add_schema(
                    topic.schema_name(),
                    "jsonschema",
                    topic.schema().as_bytes(),
                )?;
                let id = self
                    .writer
                    .add_channel(schema, topic.name(), "json", &BTreeMap::new())?;
                self.channels.insert(topic, id);
                id
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: self.sequence,
                log_time: t,
                publish_time: t,
            },
            &data,
        )?;
        *self.counts.entry(topic).or_default() += 1;
        Ok(())
    }

    /// The robot's pose in the odometry frame.
    pub fn pose(&mut self, t: Nanos, pose: &Pose) -> Result<(), RecordError> {
        let message = PoseInFrame {
            timestamp: time(t),
            frame_id: ODOM,
            pose: foxglove_pose(pose.x, pose.y, pose.z, pose.yaw),
        };
        self.write(Topic::Pose, t, &message)
    }

    /// A camera frame, as the bytes of its image file.
    pub fn camera(
        &mut self,
        t: Nanos,
        format: ImageFormat,
        bytes: &[u8],
    ) -> Result<(), RecordError> {
        let message = CompressedImage {
            timestamp: time(t),
            frame_id: "camera",
            data: base64::engine::general_purpose::STANDARD.encode(bytes),
            format: match format {
                ImageFormat::Png => "png",
                ImageFormat::Jpeg => "jpeg",
            },
        };
        self.write(Topic::Camera, t, &message)
    }

    /// The costmap around the robot, placed in the odometry frame.
    pub fn costmap(&mut self, t: Nanos, grid: &Grid) -> Result<(), RecordError> {
        if grid.cells.len() != grid.columns as usize * grid.rows as usize {
            return Err(RecordError::GridShape {
                cells: grid.cells.len(),
                columns: grid.columns,
                rows: grid.rows,
            });
        }
        // The grid's pose is its corner (cell 0, 0), the robot at its centre, its axes the
        // robot's.
        let r = &grid.robot;
        let (hx, hy) = (
            -f64::from(grid.columns) * grid.resolution_m / 2.0,
            -f64::from(grid.rows) * grid.resolution_m / 2.0,
        );
        let (s, c) = r.yaw.sin_cos();
        let corner = (r.x + c * hx - s * hy, r.y + s * hx + c * hy);
        let bytes: Vec<u8> = grid
            .cells
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        let message = GridMessage {
            timestamp: time(t),
            frame_id: ODOM,
            pose: foxglove_pose(corner.0, corner.1, 0.0, r.yaw),
            column_count: grid.columns,
            cell_size: CellSize {
                x: grid.resolution_m,
                y: grid.resolution_m,
            },
            row_stride: grid.columns,
            cell_stride: 1,
            fields: [PackedElementField {
                name: "cost",
                offset: 0,
                kind: UINT8,
            }],
            data: base64::engine::general_purpose::STANDARD.encode(bytes),
        };
        self.write(Topic::Costmap, t, &message)
    }

    /// A step's action and detector verdict; the anomaly too when the alarm fired. `threshold`
    /// is the episode's τ, when known.
    pub fn step(
        &mut self,
        t: Nanos,
        answer: &StepResponse,
        threshold: Option<f64>,
    ) -> Result<(), RecordError> {
        if let Some(action) = &answer.action {
            self.action(t, answer.step, action)?;
        }
        if let Some(anomaly) = &answer.anomaly {
            self.detector(
                t,
                answer.step,
                anomaly,
                threshold,
                answer.checkpoint.as_ref(),
            )?;
        }
        Ok(())
    }

    pub fn action(&mut self, t: Nanos, step: u64, action: &Action) -> Result<(), RecordError> {
        let message = ActionMessage {
            timestamp: time(t),
            step,
            action,
        };
        self.write(Topic::Action, t, &message)
    }

    /// The detector's verdict at `step`; a fired one also goes to `/navheads/anomaly`.
    pub fn detector(
        &mut self,
        t: Nanos,
        step: u64,
        anomaly: &Anomaly,
        threshold: Option<f64>,
        checkpoint: Option<&Checkpoint>,
    ) -> Result<(), RecordError> {
        let message = DetectorMessage {
            timestamp: time(t),
            step,
            r_t: anomaly.r_t,
            e_t: anomaly.e_t,
            threshold,
            consecutive: anomaly.consecutive,
            anomaly: anomaly.state == AnomalyState::Anomaly,
            fired: anomaly.fired,
        };
        self.write(Topic::Detector, t, &message)?;
        if anomaly.fired {
            let message = AnomalyMessage {
                timestamp: time(t),
                step,
                r_t: anomaly.r_t,
                consecutive: anomaly.consecutive,
                checkpoint,
            };
            self.write(Topic::Anomaly, t, &message)?;
        }
        Ok(())
    }

    /// The episode returned to step `to_step`, taken at `pose`, with `frames` frames of history.
    pub fn rollback(
        &mut self,
        t: Nanos,
        to_step: u64,
        pose: &Pose,
        frames: Option<usize>,
    ) -> Result<(), RecordError> {
        let message = RollbackMessage {
            timestamp: time(t),
            to_step,
            pose,
            frames,
        };
        self.write(Topic::Rollback, t, &message)
    }

    /// Writes the summary and index and flushes: the file is complete only after this.
    pub fn finish(mut self) -> Result<BTreeMap<Topic, u64>, RecordError> {
        self.writer.finish()?;
        Ok(self.counts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navheads_api::{ActionKind, TimingMs};

    #[test]
    fn channels_appear_with_their_first_message_and_the_file_is_whole() {
        let mut rec = Recorder::new(std::io::Cursor::new(Vec::new())).unwrap();
        rec.pose(1_000, &Pose::default()).unwrap();
        let answer = StepResponse {
            step: 2,
            frames: 3,
            action: Some(Action {
                kind: ActionKind::Forward,
                distance_m: Some(0.5),
                angle_deg: None,
                raw_text: "The next action is move forward 50 cm.".into(),
                fallback: false,
            }),
            anomaly: Some(Anomaly {
                state: AnomalyState::Anomaly,
                fired: true,
                r_t: Some(1.2),
                e_t: 0.9,
                consecutive: 2,
            }),
            checkpoint: None,
            banned_answer: None,
            timing_ms: TimingMs::default(),
            attention: None,
        };
        rec.step(2_000, &answer, Some(1.05)).unwrap();
        let grid = Grid {
            robot: Pose::default(),
            columns: 2,
            rows: 3,
            resolution_m: 0.05,
            cells: &[0.0; 5],
        };
        assert!(matches!(
            rec.costmap(3_000, &grid),
            Err(RecordError::GridShape { cells: 5, .. })
        ));
        let counts = rec.finish().unwrap();
        let got: Vec<(&str, u64)> = counts.iter().map(|(t, n)| (t.name(), *n)).collect();
        assert_eq!(
            got,
            [
                ("/navheads/pose", 1),
                ("/navheads/action", 1),
                ("/navheads/detector", 1),
                ("/navheads/anomaly", 1)
            ]
        );
    }

    #[test]
    fn a_yaw_is_a_rotation_about_z() {
        let p = foxglove_pose(1.0, 2.0, 0.0, std::f64::consts::FRAC_PI_2);
        let q = p.orientation;
        assert!((q.z - 0.5f64.sqrt()).abs() < 1e-12 && (q.w - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!((q.x, q.y), (0.0, 0.0));
    }
}
