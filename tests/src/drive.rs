//! The robot side of a test: the episode runner of the robot runtime
//! (`navheads_controller::runner`) on the simulated robot, driving the pursuit actor (or the actor
//! file named by `NAVHEADS_TEST_ACTOR`, to drive the same scenarios with a trained policy), on
//! simulated time (each tick advances a `ManualClock` by the control period, however long it
//! took), with every tick recorded.

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use navheads_api::CreateEpisodeRequest;
use navheads_controller::clock::{Clock, ManualClock};
use navheads_controller::geometry::Pose2;
use navheads_controller::navigator::{NavigatorError, NavigatorStats};
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::recording::RecordingRobot;
use navheads_controller::runner::RunOptions;
use navheads_controller::watchdog::LinkStats;
use navheads_controller::{
    IdlePace, NavigatorConfig, NetworkWeights, PURSUIT_GAIN, RollbackPhase, Runner, Simulated,
    TickOutcome, Twist,
};
use navheads_sim::SimRobot;

use crate::HarnessError;
use crate::server::{WALL_LIMIT, client};

/// Wall-clock pause of a tick that only holds (waiting for the server), so the loop does not
/// starve the server's threads on a 2-core machine; simulated time is unaffected.
const HOLD_PAUSE: Duration = Duration::from_millis(1);

/// One recorded control tick.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    /// Simulated time at the end of the tick (s).
    pub t_s: f64,
    /// Ground-truth pose after the tick.
    pub pose: Pose2,
    /// The command the tick applied.
    pub cmd: Twist,
    pub phase: RollbackPhase,
    pub stats: NavigatorStats,
    pub link: LinkStats,
    pub outcome: TickOutcome,
}

/// Names an actor safetensors file to drive with instead of the pursuit actor.
pub const ACTOR_VAR: &str = "NAVHEADS_TEST_ACTOR";

/// The pursuit actor, or `$NAVHEADS_TEST_ACTOR`.
pub fn actor() -> Result<NetworkWeights, HarnessError> {
    Ok(match std::env::var_os(ACTOR_VAR) {
        Some(path) => NetworkWeights::load(std::path::Path::new(&path), "", ACTION_DIM)?,
        None => NetworkWeights::pursuit(PURSUIT_GAIN),
    })
}

/// The runner of a new episode for `request` on the server at `url`: the test actor, every config
/// at its simulation default, timed on `clock`.
pub fn open(
    url: &str,
    request: &CreateEpisodeRequest,
    clock: &ManualClock,
) -> Result<Runner, HarnessError> {
    Ok(Runner::open(
        client(url)?,
        request,
        &actor()?,
        &NavigatorConfig::simulation(),
        Arc::new(clock.clone()),
        RunOptions::default(),
    )?)
}

/// An episode's runner driving the simulated robot, with the simulated clock and the tick record.
pub struct Drive {
    pub runner: Runner,
    pub robot: RecordingRobot<Simulated<SimRobot>>,
    pub clock: ManualClock,
    pub samples: Vec<Sample>,
    never: AtomicBool,
}

impl Drive {
    /// Opens an episode for `request` on the server at `url`, driving `sim`.
    pub fn open(
        url: &str,
        request: &CreateEpisodeRequest,
        sim: SimRobot,
    ) -> Result<Self, HarnessError> {
        let clock = ManualClock::new();
        Ok(Self {
            runner: open(url, request, &clock)?,
            robot: RecordingRobot::unrecorded(Simulated::new(
                sim,
                clock.clone(),
                IdlePace::Pause(HOLD_PAUSE),
            )),
            clock,
            samples: Vec::new(),
            never: AtomicBool::new(false),
        })
    }

    /// The episode's id on the server.
    pub fn episode_id(&self) -> &str {
        &self.runner.episode().episode_id
    }

    /// The simulated robot.
    pub fn sim(&self) -> &SimRobot {
        self.robot.inner().robot()
    }

    /// Simulated time (s).
    pub fn clock_s(&self) -> f64 {
        self.clock.now().as_secs_f64()
    }

    /// Opens another episode (on the same or another server) from where the robot stands; the
    /// robot, clock and record carry on.
    pub fn reopen(
        &mut self,
        url: &str,
        request: &CreateEpisodeRequest,
    ) -> Result<(), HarnessError> {
        self.runner = open(url, request, &self.clock)?;
        Ok(())
    }

    /// One control tick and the wait for the next, recorded.
    pub fn tick(&mut self) -> Result<Sample, NavigatorError<Infallible>> {
        let tick = self.runner.tick(&mut self.robot)?;
        self.runner
            .wait_next_tick(&mut self.robot, &tick, &self.never);
        let nav = self.runner.navigator();
        let sample = Sample {
            t_s: self.clock_s(),
            pose: self.sim().pose(),
            cmd: tick.cmd,
            phase: nav.rollback_phase(),
            stats: nav.stats(),
            link: nav.link_stats(),
            outcome: tick.outcome,
        };
        self.samples.push(sample);
        Ok(sample)
    }

    /// Ticks until `done` holds for a sample; fails on a navigator error or after [`WALL_LIMIT`].
    pub fn run_until(
        &mut self,
        what: &str,
        mut done: impl FnMut(&Sample) -> bool,
    ) -> Result<Sample, HarnessError> {
        let started = Instant::now();
        loop {
            let sample = self.tick()?;
            if done(&sample) {
                return Ok(sample);
            }
            if started.elapsed() > WALL_LIMIT {
                return Err(HarnessError::Timeout {
                    what: what.to_string(),
                    limit: WALL_LIMIT,
                });
            }
        }
    }
}
