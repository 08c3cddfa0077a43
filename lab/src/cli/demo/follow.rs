//! What the demo keeps of the episode as it runs, tick by tick: the poses and phases it draws,
//! the rollbacks, the server's trace printed as it grows; and where the demo's own limits end the
//! episode.

use std::ops::ControlFlow;

use anyhow::Context;
use navheads_controller::geometry::{Pose2, pose2};
use navheads_controller::{Navigator, PlannerClient, RollbackPhase, Simulated, Twist, runner};
use navheads_sim::SimRobot;

use super::Args;
use super::trace::{Reporter, recorded_since};

/// Why the demo ended the episode, besides the runner's own reasons (the model's `stop`, and
/// `--max-sim-s` as the runner's time limit).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Limit {
    MaxSteps,
    MaxRollbacks,
    RollbackStuck,
}

/// A rollback the navigator started: when, and the checkpoint it drives back to.
pub(super) struct Attempt {
    pub(super) from_tick: usize,
    pub(super) started_s: f64,
    pub(super) checkpoint: Pose2,
}

/// One control tick as drawn on the map.
pub(super) struct Tick {
    pub(super) pose: Pose2,
    pub(super) phase: RollbackPhase,
}

/// What the demo keeps of the episode as it runs: every tick's pose and phase, the rollbacks, and
/// the server's trace printed as it grows; and its own limits.
pub(super) struct Follow<'a> {
    args: &'a Args,
    client: &'a PlannerClient,
    id: &'a str,
    pub(super) ticks: Vec<Tick>,
    pub(super) attempts: Vec<Attempt>,
    pub(super) reporter: Reporter,
    /// Actions, rollbacks and phase when the trace was last read.
    seen: (u64, u64, RollbackPhase),
    /// Simulated time at the end of the last tick (s).
    pub(super) clock_s: f64,
}

impl<'a> Follow<'a> {
    pub(super) fn new(
        args: &'a Args,
        client: &'a PlannerClient,
        id: &'a str,
        start: Pose2,
        patience: usize,
    ) -> Self {
        Self {
            args,
            client,
            id,
            ticks: vec![Tick {
                pose: start,
                phase: RollbackPhase::Navigating,
            }],
            attempts: Vec::new(),
            reporter: Reporter {
                patience,
                ..Reporter::default()
            },
            seen: (0, 0, RollbackPhase::Navigating),
            clock_s: 0.0,
        }
    }

    /// After each tick: records it, reads and prints the trace when the navigator's state
    /// changed, and ends the episode at one of the demo's limits.
    pub(super) fn after(
        &mut self,
        tick: &runner::Tick,
        nav: &Navigator,
        sim: &Simulated<SimRobot>,
    ) -> ControlFlow<anyhow::Result<Limit>> {
        match self.record(tick, nav, sim) {
            Ok(None) => ControlFlow::Continue(()),
            Ok(Some(limit)) => ControlFlow::Break(Ok(limit)),
            Err(e) => ControlFlow::Break(Err(e)),
        }
    }

    fn record(
        &mut self,
        tick: &runner::Tick,
        nav: &Navigator,
        sim: &Simulated<SimRobot>,
    ) -> anyhow::Result<Option<Limit>> {
        self.clock_s = tick.elapsed.as_secs_f64();
        let phase = nav.rollback_phase();
        self.ticks.push(Tick {
            pose: sim.robot().pose(),
            phase,
        });
        let stats = nav.stats();
        let now = (stats.actions, stats.rollbacks, phase);
        if now != self.seen {
            let view = self
                .client
                .episode(self.id)
                .with_context(|| format!("reading episode {}", self.id))?;
            if stats.rollbacks > self.seen.1 {
                let cp = view
                    .checkpoint
                    .as_ref()
                    .context("the detector fired but the server reports no checkpoint")?;
                let checkpoint = pose2(cp.pose.x, cp.pose.y, cp.pose.yaw);
                self.attempts.push(Attempt {
                    from_tick: self.ticks.len() - 1,
                    started_s: self.clock_s,
                    checkpoint,
                });
                self.reporter.rollback_from = self.ticks.len() - 1;
                self.reporter.recorded_m = recorded_since(&self.ticks, &checkpoint);
            }
            self.seen = now;
            self.reporter
                .catch_up(&view.trace, self.clock_s, &self.ticks);
        }
        Ok(if stats.rollbacks > self.args.max_rollbacks {
            Some(Limit::MaxRollbacks)
        } else if self.reporter.steps >= self.args.max_steps && tick.cmd == Twist::ZERO {
            Some(Limit::MaxSteps)
        } else if phase != RollbackPhase::Navigating
            && self
                .attempts
                .last()
                .is_some_and(|a| self.clock_s - a.started_s > self.args.rollback_timeout_s)
        {
            Some(Limit::RollbackStuck)
        } else {
            None
        })
    }
}

/// The length of the path through the ticks (m).
pub(super) fn path_length(ticks: &[Tick]) -> f64 {
    ticks
        .windows(2)
        .map(|w| (w[1].pose.translation.vector - w[0].pose.translation.vector).norm())
        .sum()
}
