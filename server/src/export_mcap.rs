//! `navheads study export-mcap`: a server episode log (`--log-dir`, our JSONL) as an MCAP
//! recording in `navheads-record`'s format, for Foxglove, ROS 2 bag tools or the `mcap` package.
//!
//! The log holds what the server saw: each inference step's pose, action and verdict, and each
//! rollback. It holds no camera frames or costmaps (those are the robot's; `navheads-robot` and
//! `navheads-lab demo` record them with `--record`) and no clock, so its records are laid out
//! `step_s` apart in the order they were written, from the Unix epoch.

use std::io::{BufRead, BufReader};
use std::path::Path;

use anyhow::{Context, Result, bail};
use navheads_heads::log::LogRecord;
use navheads_model::answer_action;
use navheads_record::{Recorder, Topic};
use navheads_server::api::Pose;

/// What one export wrote.
#[derive(Debug)]
pub struct Exported {
    pub episode_id: String,
    pub counts: std::collections::BTreeMap<Topic, u64>,
}

/// Writes the episode logged in `log` (one episode, our JSONL) to `out`.
pub fn export(log: &Path, out: &Path, step_s: f64) -> Result<Exported> {
    if !(step_s.is_finite() && step_s > 0.0) {
        bail!("--step-s must be a positive number of seconds, got {step_s}");
    }
    let file = std::fs::File::open(log).with_context(|| format!("opening {}", log.display()))?;
    let mut recorder =
        Recorder::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut episode: Option<String> = None;
    let mut threshold = None;
    // Pose of each step index of the current history, for the rollback's checkpoint pose.
    let mut poses: Vec<(usize, Pose)> = Vec::new();
    let mut written = 0u64;
    for (n, line) in BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {} line {}", log.display(), n + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        let record: LogRecord = serde_json::from_str(&line).with_context(|| {
            format!(
                "{} line {}: not a navheads log record (the paper's format holds no poses to export)",
                log.display(),
                n + 1
            )
        })?;
        let t = (written as f64 * step_s * 1e9) as u64;
        match record {
            LogRecord::Header(h) => {
                if let Some(other) = &episode {
                    bail!(
                        "{} holds more than one episode ({other}, {}); export one log file per episode",
                        log.display(),
                        h.episode_id
                    );
                }
                threshold = h.detector.as_ref().map(|d| d.threshold);
                episode = Some(h.episode_id);
                continue;
            }
            LogRecord::Step(s) => {
                recorder.pose(t, &s.pose)?;
                // The log keeps the action's kind and the answer; the server's action is the
                // answer read by the one rule, whose kind the log must agree with.
                let action = answer_action(s.raw_text.as_deref().unwrap_or_default());
                if action.kind != s.action {
                    bail!(
                        "{} line {}: the logged action `{}` is not what its answer {:?} reads as (`{}`)",
                        log.display(),
                        n + 1,
                        s.action.as_str(),
                        action.raw_text,
                        action.kind.as_str()
                    );
                }
                recorder.action(t, s.step as u64, &action)?;
                if let Some(anomaly) = &s.anomaly {
                    recorder.detector(t, s.step as u64, anomaly, threshold, None)?;
                }
                poses.retain(|(step, _)| *step < s.step);
                poses.push((s.step, s.pose));
            }
            LogRecord::Rollback(r) => {
                let pose = poses
                    .iter()
                    .find(|(step, _)| *step == r.to_step)
                    .map(|(_, p)| *p)
                    .with_context(|| {
                        format!(
                            "{} line {}: a rollback to step {}, which the log never reached",
                            log.display(),
                            n + 1,
                            r.to_step
                        )
                    })?;
                recorder.rollback(t, r.to_step as u64, &pose, None)?;
                poses.retain(|(step, _)| *step <= r.to_step);
            }
            LogRecord::Summary(_) => continue,
        }
        written += 1;
    }
    let Some(episode_id) = episode else {
        bail!(
            "{} has no header record: not a navheads episode log",
            log.display()
        );
    };
    let counts = recorder
        .finish()
        .with_context(|| format!("finishing {}", out.display()))?;
    Ok(Exported { episode_id, counts })
}
