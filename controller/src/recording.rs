//! Recording an episode as it is driven (`--record FILE.mcap`): a [`RecordingRobot`] wraps any
//! [`Robot`] and writes what the loop reads from it (every odometry pose, every camera frame the
//! navigator posts to the planner), and after each tick what the navigator made of it (each
//! planner answer, each completed rollback, the costmap once per [`COSTMAP_PERIOD_S`]). The file
//! format is `navheads-record`'s (MCAP on Foxglove's schemas).
//!
//! A recording never stops the robot: the first write that fails ends the recording, and the
//! error is kept for [`RecordingRobot::finish`] to report.

use std::fs::File;
use std::io::{BufWriter, Cursor};
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use nalgebra::{Isometry3, Point3};
use navheads_api::{Checkpoint, Pose};
use navheads_record::{Grid, ImageFormat, Nanos, RecordError, Recorder, Topic};

use crate::client::wire_pose;
use crate::navigator::Navigator;
use crate::robot::{CameraFrame, Robot};
use crate::rollback::RollbackPhase;
use crate::{Twist, costmap};

/// Simulated or robot seconds between two recorded costmaps: enough to follow the map, small
/// next to the camera frames (a 128 × 128 costmap is 16 KiB).
pub const COSTMAP_PERIOD_S: f64 = 1.0;

/// Nanoseconds since the Unix epoch now: the time stamps of a real robot's recording.
pub fn unix_now() -> Nanos {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as Nanos)
}

/// A robot whose readings are recorded.
pub struct RecordingRobot<R: Robot> {
    inner: R,
    recorder: Option<Recorder<BufWriter<File>>>,
    failed: Option<RecordError>,
    now: Nanos,
    threshold: Option<f64>,
    answers_seen: u64,
    phase: RollbackPhase,
    /// The checkpoint of the alarm being rolled back from.
    rolling_back_to: Option<Checkpoint>,
    last_costmap: Option<Nanos>,
    /// The latest odometry pose: where the costmap is centred.
    pose: Option<Pose>,
}

impl<R: Robot> RecordingRobot<R> {
    /// Records `inner` into `path` (created or truncated); `threshold` is the episode's τ, kept
    /// beside each R_t.
    pub fn create(inner: R, path: &Path, threshold: Option<f64>) -> Result<Self, RecordError> {
        let mut robot = Self::unrecorded(inner);
        robot.recorder = Some(Recorder::create(path)?);
        robot.threshold = threshold;
        Ok(robot)
    }

    /// `inner` as it is, recording nothing (a driver that records only on request).
    pub fn unrecorded(inner: R) -> Self {
        RecordingRobot {
            inner,
            recorder: None,
            failed: None,
            now: unix_now(),
            threshold: None,
            answers_seen: 0,
            phase: RollbackPhase::Navigating,
            rolling_back_to: None,
            last_costmap: None,
            pose: None,
        }
    }

    /// The robot being recorded.
    pub fn inner(&self) -> &R {
        &self.inner
    }

    /// The robot being recorded, for calls the recorder does not see (a driver's own output).
    pub fn inner_mut(&mut self) -> &mut R {
        &mut self.inner
    }

    /// The time stamp of what is recorded next (the simulator's clock, or [`unix_now`]).
    pub fn set_time(&mut self, now: Nanos) {
        self.now = now;
    }

    fn record(
        &mut self,
        write: impl FnOnce(&mut Recorder<BufWriter<File>>, Nanos) -> Result<(), RecordError>,
    ) {
        if let Some(recorder) = self.recorder.as_mut()
            && let Err(e) = write(recorder, self.now)
        {
            self.failed = Some(e);
            self.recorder = None;
        }
    }

    /// What the navigator did in the tick that just ran: a new answer (an action or an alarm),
    /// a rollback the server completed, and the costmap when one is due.
    pub fn after_tick(&mut self, nav: &Navigator) {
        let stats = nav.stats();
        let answers = stats.actions + stats.rollbacks;
        if answers > self.answers_seen {
            self.answers_seen = answers;
            if let Some(answer) = nav.last_answer() {
                if answer.anomaly.is_some_and(|a| a.fired) {
                    self.rolling_back_to = answer.checkpoint.clone();
                }
                let threshold = self.threshold;
                self.record(|r, t| r.step(t, answer, threshold));
            }
        }
        let phase = nav.rollback_phase();
        if phase == RollbackPhase::Navigating
            && self.phase != RollbackPhase::Navigating
            && let Some(checkpoint) = self.rolling_back_to.take()
        {
            self.record(|r, t| {
                r.rollback(
                    t,
                    checkpoint.step,
                    &checkpoint.pose,
                    Some(checkpoint.frames),
                )
            });
        }
        self.phase = phase;
        let due = self
            .last_costmap
            .is_none_or(|last| self.now.saturating_sub(last) as f64 >= COSTMAP_PERIOD_S * 1e9);
        if due && let Some(robot) = self.pose {
            self.last_costmap = Some(self.now);
            let map = nav.pilot().costmap();
            self.record(|r, t| r.costmap(t, &costmap_grid(map, robot)));
        }
    }

    /// Closes the file (summary and index written); the first failure, if one ended it early.
    pub fn finish(self) -> Result<std::collections::BTreeMap<Topic, u64>, RecordError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        match self.recorder {
            Some(recorder) => recorder.finish(),
            None => Ok(Default::default()),
        }
    }
}

/// The stored map (row = +y, column = +x of the robot frame, robot at the centre, before
/// inflation) as a grid.
fn costmap_grid(map: &costmap::Costmap, robot: Pose) -> Grid<'_> {
    let cells = map.stored();
    let side = (cells.len() as f64).sqrt() as u32;
    Grid {
        robot,
        columns: side,
        rows: side,
        // The f32 as the decimal it was written as (0.05, not 0.0500000007).
        resolution_m: map
            .config()
            .resolution_m
            .to_string()
            .parse()
            .unwrap_or(f64::from(map.config().resolution_m)),
        cells,
    }
}

fn png(frame: &CameraFrame) -> Option<Vec<u8>> {
    let image = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())?;
    let mut bytes = Cursor::new(Vec::new());
    image.write_to(&mut bytes, image::ImageFormat::Png).ok()?;
    Some(bytes.into_inner())
}

impl<R: Robot> Robot for RecordingRobot<R> {
    type Error = R::Error;

    fn odometry(&mut self) -> Result<Isometry3<f64>, R::Error> {
        let pose = self.inner.odometry()?;
        let wire = wire_pose(&pose);
        self.pose = Some(wire);
        self.record(|r, t| r.pose(t, &wire));
        Ok(pose)
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), R::Error> {
        self.inner.lidar(points)
    }

    /// The navigator reads the camera only to post a frame to the planner, so each frame recorded
    /// here is one the VLA saw.
    fn camera(&mut self) -> Result<CameraFrame, R::Error> {
        let frame = self.inner.camera()?;
        if let Some(bytes) = png(&frame) {
            self.record(|r, t| r.camera(t, ImageFormat::Png, &bytes));
        }
        Ok(frame)
    }

    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), R::Error> {
        self.inner.apply(cmd, dt)
    }
}
