//! The robot side of a test: a navigator whose pilot runs the pursuit actor (or the actor file
//! named by `NAVHEADS_TEST_ACTOR`, to drive the same scenarios with a trained policy), ticked on
//! simulated time (each tick advances the clock by the control period, however long it took), with
//! every tick recorded.

use std::convert::Infallible;
use std::time::{Duration, Instant};

use navheads_controller::geometry::Pose2;
use navheads_controller::motion::MotionConfig;
use navheads_controller::navigator::{NavigatorError, NavigatorStats};
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::watchdog::LinkStats;
use navheads_controller::{
    Navigator, NetworkWeights, Pilot, PilotConfig, PlannerLink, Policy, PolicyConfig,
    RecorderConfig, Rollback, RollbackConfig, RollbackPhase, TickOutcome, TrajectoryRecorder,
    Twist, WatchdogConfig,
};
use navheads_sim::SimRobot;

use crate::HarnessError;
use crate::server::{WALL_LIMIT, client};

/// Gain of the pursuit actor: a = tanh(40 · d / 20 m) = tanh(2 · d/m), so full speed from about a
/// metre out and a gentle arrival inside the 0.10–0.15 m tolerances.
pub const PURSUIT_GAIN: f32 = 40.0;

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

/// A navigator on the pursuit actor (or `$NAVHEADS_TEST_ACTOR`) for episode `episode` at `url`,
/// every other config at its default.
pub fn navigator(url: &str, episode: &str) -> Result<Navigator, HarnessError> {
    let actor = match std::env::var_os(ACTOR_VAR) {
        Some(path) => NetworkWeights::load(std::path::Path::new(&path), "", ACTION_DIM)?,
        None => NetworkWeights::pursuit(PURSUIT_GAIN),
    };
    let policy = Policy::new(&actor, PolicyConfig::simulation())?;
    Ok(Navigator::new(
        Pilot::new(PilotConfig::default(), policy)?,
        PlannerLink::new(client(url)?, WatchdogConfig::default())?,
        episode,
        MotionConfig::default(),
        Rollback::new(RollbackConfig::default(), MotionConfig::default())?,
        TrajectoryRecorder::new(RecorderConfig::default())?,
    )?)
}

/// A navigator driving the simulated robot, with the simulated clock and the tick record.
pub struct Drive {
    pub nav: Navigator,
    pub robot: SimRobot,
    /// Simulated time (s).
    pub clock_s: f64,
    pub samples: Vec<Sample>,
}

impl Drive {
    pub fn new(nav: Navigator, robot: SimRobot) -> Self {
        Self {
            nav,
            robot,
            clock_s: 0.0,
            samples: Vec::new(),
        }
    }

    /// Swaps in a navigator for another episode; the robot, clock and record carry on.
    pub fn replace_navigator(&mut self, nav: Navigator) {
        self.nav = nav;
    }

    /// One control tick, recorded.
    pub fn tick(&mut self) -> Result<Sample, NavigatorError<Infallible>> {
        let held_before = self.nav.stats().held_ticks;
        let outcome = self.nav.tick(&mut self.robot)?;
        self.clock_s += self.nav.pilot().dt();
        let sample = Sample {
            t_s: self.clock_s,
            pose: self.robot.pose(),
            cmd: self.nav.pilot().last_command(),
            phase: self.nav.rollback_phase(),
            stats: self.nav.stats(),
            link: self.nav.link_stats(),
            outcome,
        };
        self.samples.push(sample);
        if sample.stats.held_ticks > held_before && sample.cmd == Twist::ZERO {
            std::thread::sleep(HOLD_PAUSE);
        }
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
            let sample = self
                .tick()
                .map_err(|e| HarnessError::Navigator(e.to_string()))?;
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
