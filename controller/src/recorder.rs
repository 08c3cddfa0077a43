//! The trajectory recorder (`docs/conventions.md#trajectory-recorder`): the odometry path the robot has driven, so a rollback
//! can retrace it (known to be free) or find the recorded pose nearest a checkpoint.

use std::collections::VecDeque;

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::geometry::{Pose2, wrap_angle, yaw};

/// Recorder parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderConfig {
    /// A pose is kept once it is this far from the last kept one (m). Default 0.05 (one cell).
    pub min_spacing_m: f64,
    /// ... or has turned this much since it (rad). Default 0.1.
    pub min_turn_rad: f64,
    /// Poses kept at most; the oldest are dropped beyond it (poses). Default 100,000 (5 km at
    /// the default spacing).
    pub capacity: usize,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            min_spacing_m: 0.05,
            min_turn_rad: 0.1,
            capacity: 100_000,
        }
    }
}

/// Thinned odometry poses in driving order, in a buffer allocated once.
#[derive(Debug, Clone)]
pub struct TrajectoryRecorder {
    cfg: RecorderConfig,
    poses: VecDeque<Pose2>,
}

impl TrajectoryRecorder {
    /// An empty recorder; fails if `cfg` does not validate.
    pub fn new(cfg: RecorderConfig) -> Result<Self, ConfigError> {
        let c = Check("RecorderConfig");
        c.non_negative("min_spacing_m", cfg.min_spacing_m)?;
        c.non_negative("min_turn_rad", cfg.min_turn_rad)?;
        if cfg.capacity < 2 {
            return Err(ConfigError::new(
                "RecorderConfig",
                "capacity",
                cfg.capacity,
                "must be at least 2",
            ));
        }
        Ok(Self {
            poses: VecDeque::with_capacity(cfg.capacity),
            cfg,
        })
    }

    /// Offers a pose; returns whether it was kept.
    pub fn record(&mut self, pose: &Pose2) -> bool {
        if let Some(last) = self.poses.back() {
            let moved = (pose.translation.vector - last.translation.vector).norm();
            let turned = wrap_angle(yaw(pose) - yaw(last)).abs();
            if moved < self.cfg.min_spacing_m && turned < self.cfg.min_turn_rad {
                return false;
            }
        }
        if self.poses.len() == self.cfg.capacity {
            self.poses.pop_front();
        }
        self.poses.push_back(*pose);
        true
    }

    /// Poses kept.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True when nothing was kept.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// The kept poses, oldest first.
    pub fn poses(&self) -> impl Iterator<Item = &Pose2> {
        self.poses.iter()
    }

    /// The index of the kept pose nearest to `point` (the latest of equals).
    pub fn nearest(&self, point: &Point2<f64>) -> Option<usize> {
        self.poses
            .iter()
            .enumerate()
            .map(|(k, p)| (k, (p.translation.vector - point.coords).norm()))
            .fold(None, |best: Option<(usize, f64)>, (k, d)| match best {
                Some((_, bd)) if bd < d => best,
                _ => Some((k, d)),
            })
            .map(|(k, _)| k)
    }

    /// The way back along the recorded path to the kept pose nearest `checkpoint`: positions at
    /// least `spacing` apart, newest first, ending at the checkpoint position itself.
    pub fn retrace(&self, checkpoint: &Pose2, spacing: f64) -> Vec<Point2<f64>> {
        let target = Point2::from(checkpoint.translation.vector);
        let mut path = Vec::new();
        if let Some(start) = self.nearest(&target) {
            let mut last: Option<Point2<f64>> = None;
            for pose in self.poses.iter().skip(start + 1).rev() {
                let p = Point2::from(pose.translation.vector);
                if last.is_none_or(|l| (p - l).norm() >= spacing) {
                    path.push(p);
                    last = Some(p);
                }
            }
            // The first retrace point is where the robot already stands.
            if !path.is_empty() {
                path.remove(0);
            }
            while path
                .last()
                .is_some_and(|p| (p - target).norm() < spacing / 2.0)
            {
                path.pop();
            }
        }
        path.push(target);
        path
    }

    /// Keeps the first `len` poses only (drops the branch abandoned by a rollback).
    pub fn truncate(&mut self, len: usize) {
        self.poses.truncate(len);
    }

    /// Forgets everything (a new episode).
    pub fn clear(&mut self) {
        self.poses.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;

    fn recorder() -> TrajectoryRecorder {
        TrajectoryRecorder::new(RecorderConfig::default()).unwrap()
    }

    #[test]
    fn thins_by_distance_and_turn() {
        let mut r = recorder();
        assert!(r.record(&pose2(0.0, 0.0, 0.0)));
        assert!(!r.record(&pose2(0.02, 0.0, 0.0)));
        assert!(r.record(&pose2(0.06, 0.0, 0.0)));
        assert!(r.record(&pose2(0.06, 0.0, 0.2)));
        assert_eq!(r.len(), 3);
    }

    #[test]
    fn capacity_drops_the_oldest() {
        let mut r = TrajectoryRecorder::new(RecorderConfig {
            capacity: 3,
            ..RecorderConfig::default()
        })
        .unwrap();
        for k in 0..5 {
            r.record(&pose2(k as f64, 0.0, 0.0));
        }
        let xs: Vec<f64> = r.poses().map(|p| p.translation.x).collect();
        assert_eq!(xs, vec![2.0, 3.0, 4.0]);
    }

    #[test]
    fn retrace_goes_back_along_the_path() {
        let mut r = TrajectoryRecorder::new(RecorderConfig {
            min_spacing_m: 0.01,
            ..RecorderConfig::default()
        })
        .unwrap();
        // An L: 2 m along x, then 1 m along y.
        for k in 0..=40 {
            r.record(&pose2(k as f64 / 20.0, 0.0, 0.0));
        }
        for k in 1..=20 {
            r.record(&pose2(2.0, k as f64 / 20.0, 1.57));
        }
        let back = r.retrace(&pose2(1.0, 0.0, 0.0), 0.5);
        // Down the y leg, round the corner, back along x to the checkpoint.
        let expect = [(2.0, 0.5), (2.0, 0.0), (1.5, 0.0), (1.0, 0.0)];
        assert_eq!(back.len(), expect.len(), "{back:?}");
        for (p, (x, y)) in back.iter().zip(expect) {
            assert!((p.x - x).abs() < 1e-9 && (p.y - y).abs() < 1e-9, "{back:?}");
        }
        assert_eq!(r.nearest(&Point2::new(1.01, 0.02)), Some(20));
        r.truncate(21);
        assert_eq!(r.len(), 21);
    }
}
