//! The planner link and its watchdog: HTTP calls run on a worker thread so the control loop never
//! blocks; an answer that is late is abandoned and the request retried with exponential backoff;
//! an answer that is stale (for an abandoned request, or for a pose the robot has since left) is
//! dropped, never executed. While anything is outstanding the loop holds zero through the smoother.
//!
//! Timeouts and backoff are read from an injected [`Clock`]. The server's latency is real, so a
//! robot and the simulator's end-to-end runs use the monotonic clock; the watchdog's own tests use
//! a [`crate::clock::ManualClock`] and move it by exact amounts.

use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, Sender};
use std::thread;
use std::time::Duration;

use nalgebra::Isometry3;
use navheads_api::{RollbackResponse, StepResponse};
use serde::{Deserialize, Serialize};

use crate::client::{ClientError, PlannerClient, step_request};
use crate::clock::{Clock, MonotonicClock};
use crate::config::{Check, ConfigError};
use crate::geometry::{Pose2, planar, wrap_angle, yaw};
use crate::robot::CameraFrame;

/// Watchdog limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WatchdogConfig {
    /// An answer not in by then is abandoned and the request retried (s). Default 20 (a NaVILA
    /// step is ~4 s on the robot, more under load).
    pub answer_timeout_s: f64,
    /// First retry delay (s). Default 0.5.
    pub backoff_initial_s: f64,
    /// Growth of the delay per consecutive failure (unitless, ≥ 1). Default 2.
    pub backoff_factor: f64,
    /// Longest retry delay (s). Default 8.
    pub backoff_max_s: f64,
    /// A step answer is stale if the robot moved farther than this since its frame (m).
    /// Default 0.10.
    pub max_drift_m: f64,
    /// ... or turned more than this (rad). Default 0.10.
    pub max_drift_rad: f64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            answer_timeout_s: 20.0,
            backoff_initial_s: 0.5,
            backoff_factor: 2.0,
            backoff_max_s: 8.0,
            max_drift_m: 0.10,
            max_drift_rad: 0.10,
        }
    }
}

impl WatchdogConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("WatchdogConfig");
        c.positive("answer_timeout_s", self.answer_timeout_s)?;
        c.positive("backoff_initial_s", self.backoff_initial_s)?;
        c.positive("backoff_factor", self.backoff_factor)?;
        if self.backoff_factor < 1.0 {
            return Err(ConfigError::new(
                "WatchdogConfig",
                "backoff_factor",
                self.backoff_factor,
                "must be at least 1",
            ));
        }
        c.positive("backoff_max_s", self.backoff_max_s)?;
        c.positive("max_drift_m", self.max_drift_m)?;
        c.positive("max_drift_rad", self.max_drift_rad)?;
        Ok(())
    }

    /// The delay before retry number `failures` (1-based).
    pub fn backoff(&self, failures: u32) -> Duration {
        let exp = self
            .backoff_factor
            .powi(failures.saturating_sub(1).min(64) as i32);
        Duration::from_secs_f64((self.backoff_initial_s * exp).min(self.backoff_max_s))
    }
}

/// Which call a link event is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CallKind {
    /// `POST …/steps`.
    Step,
    /// `POST …/rollback`.
    Rollback,
}

/// What [`PlannerLink::poll`] saw this tick.
#[derive(Debug)]
pub enum LinkEvent {
    /// Nothing outstanding and no retry pending: a request may be made.
    Idle,
    /// A request is in flight.
    Waiting,
    /// A call failed or timed out; it may be made again (with a fresh frame) after the delay.
    Retry { kind: CallKind, error: String },
    /// A fresh step answer.
    Step(Box<StepResponse>),
    /// A rollback answer.
    Rollback(Box<RollbackResponse>),
    /// A call failed in a way retrying cannot fix (bad request, unknown episode).
    Failed { kind: CallKind, error: ClientError },
}

/// Counters for the closing report and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Requests sent, retries included.
    pub sent: u64,
    /// Requests abandoned for being late.
    pub timeouts: u64,
    /// Retryable failures (no answer, 429, 503, busy).
    pub retryable_errors: u64,
    /// Answers dropped as stale.
    pub stale: u64,
}

enum Job {
    Step(String, Box<navheads_api::StepRequest>),
    Rollback(String),
}

enum Reply {
    Step(Box<Result<StepResponse, ClientError>>),
    Rollback(Box<Result<RollbackResponse, ClientError>>),
}

struct Outstanding {
    id: u64,
    kind: CallKind,
    /// Clock time the request was sent.
    sent: Duration,
    pose: Pose2,
}

/// The worker thread and the watchdog state around it.
pub struct PlannerLink {
    cfg: WatchdogConfig,
    jobs: Sender<(u64, Job)>,
    replies: Receiver<(u64, Reply)>,
    outstanding: Option<Outstanding>,
    next_id: u64,
    failures: u32,
    /// Clock time after which a retry may go out.
    retry_at: Option<Duration>,
    stats: LinkStats,
    clock: Arc<dyn Clock>,
    /// The episode of the last step sent and the `seq` its next step carries: it moves on once an
    /// answer arrives (even one dropped as stale, since the server applied it) and stays while
    /// none has, so a resent step is answered once ([`navheads_api::StepRequest::seq`]).
    seq: (String, u64),
}

impl PlannerLink {
    /// Starts the worker, timing answers and backoff on the process's monotonic clock.
    /// Fails if `cfg` does not validate, or if its answer timeout is shorter than the client's
    /// request timeout (the single worker would still be blocked on the abandoned call).
    pub fn new(client: PlannerClient, cfg: WatchdogConfig) -> Result<Self, ConfigError> {
        Self::with_clock(client, cfg, Arc::new(MonotonicClock::new()))
    }

    /// [`PlannerLink::new`] with answer timeouts and backoff measured on `clock`.
    pub fn with_clock(
        client: PlannerClient,
        cfg: WatchdogConfig,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        if cfg.answer_timeout_s < client.request_timeout_s() {
            return Err(ConfigError::new(
                "WatchdogConfig",
                "answer_timeout_s",
                format!(
                    "{} (< ClientConfig.request_timeout_s = {})",
                    cfg.answer_timeout_s,
                    client.request_timeout_s()
                ),
                "must be at least the client's request timeout",
            ));
        }
        let (jobs, job_rx) = mpsc::channel::<(u64, Job)>();
        let (reply_tx, replies) = mpsc::channel();
        // The worker ends when the link (the job sender) is dropped; a call in progress then
        // finishes within the client's timeout and its answer goes nowhere.
        thread::Builder::new()
            .name("planner-link".into())
            .spawn(move || {
                for (id, job) in job_rx {
                    let reply = match job {
                        Job::Step(episode, req) => {
                            Reply::Step(Box::new(client.step(&episode, &req)))
                        }
                        Job::Rollback(episode) => {
                            Reply::Rollback(Box::new(client.rollback(&episode)))
                        }
                    };
                    if reply_tx.send((id, reply)).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| {
                ConfigError::new("PlannerLink", "worker", e, "the worker thread must start")
            })?;
        Ok(Self {
            cfg,
            jobs,
            replies,
            outstanding: None,
            next_id: 0,
            failures: 0,
            retry_at: None,
            stats: LinkStats::default(),
            clock,
            seq: (String::new(), 0),
        })
    }

    /// Counters so far.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// True when a request may be made now (nothing outstanding, no backoff running).
    pub fn ready(&self) -> bool {
        self.outstanding.is_none() && self.retry_at.is_none_or(|t| self.clock.now() >= t)
    }

    /// Sends a step for `frame` taken at `odometry`. Does nothing unless [`Self::ready`].
    pub fn request_step(
        &mut self,
        episode: &str,
        frame: &CameraFrame,
        odometry: &Isometry3<f64>,
    ) -> Result<bool, ClientError> {
        if !self.ready() {
            return Ok(false);
        }
        let mut req = step_request(frame, odometry)?;
        if self.seq.0 != episode {
            self.seq = (episode.to_string(), 0);
        }
        req.seq = Some(self.seq.1);
        self.send(
            CallKind::Step,
            planar(odometry),
            Job::Step(episode.to_string(), Box::new(req)),
        );
        Ok(true)
    }

    /// Asks the server to roll back. Does nothing unless [`Self::ready`].
    pub fn request_rollback(&mut self, episode: &str, pose: &Pose2) -> bool {
        if !self.ready() {
            return false;
        }
        self.send(
            CallKind::Rollback,
            *pose,
            Job::Rollback(episode.to_string()),
        );
        true
    }

    fn send(&mut self, kind: CallKind, pose: Pose2, job: Job) {
        let id = self.next_id;
        self.next_id += 1;
        self.retry_at = None;
        self.stats.sent += 1;
        // A dead worker shows up as a timeout and retry, like an unreachable server.
        let _ = self.jobs.send((id, job));
        self.outstanding = Some(Outstanding {
            id,
            kind,
            sent: self.clock.now(),
            pose,
        });
    }

    fn schedule_retry(&mut self, kind: CallKind, error: String) -> LinkEvent {
        self.outstanding = None;
        self.failures += 1;
        self.retry_at = Some(self.clock.now() + self.cfg.backoff(self.failures));
        LinkEvent::Retry { kind, error }
    }

    /// Collects what arrived; `pose` is where the robot is now (for the staleness check).
    pub fn poll(&mut self, pose: &Pose2) -> LinkEvent {
        while let Ok((id, reply)) = self.replies.try_recv() {
            let Some(out) = self.outstanding.as_ref().filter(|o| o.id == id) else {
                // The answer to an abandoned request: whatever it says, it is stale.
                self.stats.stale += 1;
                continue;
            };
            let kind = out.kind;
            let drift = (pose.translation.vector - out.pose.translation.vector).norm();
            let turn = wrap_angle(yaw(pose) - yaw(&out.pose)).abs();
            if matches!(&reply, Reply::Step(r) if r.is_ok()) {
                self.seq.1 += 1;
            }
            let result = match reply {
                Reply::Step(r) => match *r {
                    Ok(_) if drift > self.cfg.max_drift_m || turn > self.cfg.max_drift_rad => {
                        self.stats.stale += 1;
                        self.outstanding = None;
                        return LinkEvent::Idle;
                    }
                    Ok(resp) => Ok(LinkEvent::Step(Box::new(resp))),
                    Err(e) => Err(e),
                },
                Reply::Rollback(r) => (*r).map(|resp| LinkEvent::Rollback(Box::new(resp))),
            };
            return match result {
                Ok(event) => {
                    self.outstanding = None;
                    self.failures = 0;
                    event
                }
                Err(e) if e.is_retryable() => {
                    self.stats.retryable_errors += 1;
                    self.schedule_retry(kind, e.to_string())
                }
                Err(error) => {
                    self.outstanding = None;
                    self.failures = 0;
                    LinkEvent::Failed { kind, error }
                }
            };
        }
        match &self.outstanding {
            Some(out)
                if (self.clock.now().saturating_sub(out.sent)).as_secs_f64()
                    > self.cfg.answer_timeout_s =>
            {
                let kind = out.kind;
                self.stats.timeouts += 1;
                let limit = self.cfg.answer_timeout_s;
                self.schedule_retry(kind, format!("no answer within {limit} s"))
            }
            Some(_) => LinkEvent::Waiting,
            None => LinkEvent::Idle,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_grows_and_saturates() {
        let cfg = WatchdogConfig::default();
        let secs: Vec<f64> = (1..=6).map(|k| cfg.backoff(k).as_secs_f64()).collect();
        assert_eq!(secs, vec![0.5, 1.0, 2.0, 4.0, 8.0, 8.0]);
        let bad = WatchdogConfig {
            backoff_factor: 0.5,
            ..WatchdogConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().parameter, "backoff_factor");
    }
}
