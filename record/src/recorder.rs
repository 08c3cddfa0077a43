//! The writer: one episode into an MCAP file, a channel per topic added with its first message.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use base64::Engine;
use navheads_api::{Action, Anomaly, AnomalyState, Checkpoint, Pose, StepResponse};
use serde::Serialize;

use crate::error::RecordError;
use crate::messages::{
    ActionMessage, AnomalyMessage, CellSize, CompressedImage, DetectorMessage, GridMessage, ODOM,
    PackedElementField, PoseInFrame, RollbackMessage, UINT8, foxglove_pose, time,
};
use crate::topic::Topic;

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

    /// A recording with a message of every topic, each optional field both set and unset.
    fn every_kind_of_message(rec: &mut Recorder<impl Write + Seek>) {
        let pose = Pose {
            x: 1.0,
            y: -2.0,
            z: 0.0,
            yaw: 0.3,
        };
        rec.pose(1_000, &pose).unwrap();
        rec.camera(1_500, ImageFormat::Png, b"\x89PNG").unwrap();
        rec.camera(1_600, ImageFormat::Jpeg, b"\xff\xd8").unwrap();
        let grid = Grid {
            robot: pose,
            columns: 2,
            rows: 3,
            resolution_m: 0.05,
            cells: &[0.0, 0.2, 0.4, 0.6, 0.8, 1.0],
        };
        rec.costmap(2_000, &grid).unwrap();
        let checkpoint = Checkpoint {
            step: 1,
            pose,
            frames: 2,
        };
        for (step, kind) in ActionKind::ALL.into_iter().enumerate() {
            let action = Action {
                kind,
                distance_m: (kind == ActionKind::Forward).then_some(0.5),
                angle_deg: kind.is_rotation().then_some(30.0),
                raw_text: format!("the answer of step {step}"),
                fallback: step == 0,
            };
            rec.action(3_000 + step as u64, step as u64, &action)
                .unwrap();
        }
        for (step, fired) in [(4, false), (5, true)] {
            let anomaly = Anomaly {
                state: if fired {
                    AnomalyState::Anomaly
                } else {
                    AnomalyState::Normal
                },
                fired,
                r_t: fired.then_some(1.2),
                e_t: 0.9,
                consecutive: step - 3,
            };
            let threshold = fired.then_some(1.05);
            let at = fired.then_some(&checkpoint);
            rec.detector(4_000 + step as u64, step as u64, &anomaly, threshold, at)
                .unwrap();
        }
        rec.rollback(5_000, 1, &pose, Some(2)).unwrap();
        rec.rollback(5_100, 1, &pose, None).unwrap();
    }

    #[test]
    fn every_message_matches_its_embedded_schema() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("every.mcap");
        let mut rec = Recorder::create(&file).unwrap();
        every_kind_of_message(&mut rec);
        let counts = rec.finish().unwrap();
        assert_eq!(counts.keys().copied().collect::<Vec<_>>(), Topic::ALL);
        let read = crate::pypi::read_back(&file);
        let channels = read["channels"].as_array().unwrap();
        assert_eq!(channels.len(), Topic::ALL.len(), "{read:#}");
        for c in channels {
            let topic = Topic::ALL
                .into_iter()
                .find(|t| t.name() == c["topic"])
                .unwrap_or_else(|| panic!("unknown topic in {c}"));
            assert_eq!(c["schema"], topic.schema_name());
            assert_eq!(c["count"], counts[&topic], "{c}");
            assert_eq!(c["validated"], c["count"], "{c}");
        }
    }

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
            replayed: false,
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
}
