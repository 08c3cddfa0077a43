//! One episode's control tick (`docs/architecture.md#one-step-end-to-end`), which the episode
//! runner (`crate::runner`) calls at the control rate: ask the planner, turn its action into
//! motion, drive it through the pilot, and on `anomaly.fired` roll back to the checkpoint and have
//! the server restore its history. Any tick without an action to execute holds zero through the
//! smoother.

use nalgebra::Point2;
use navheads_api::StepResponse;

use crate::client::{ClientError, PlannerClient, motion_command, planar_pose};
use crate::config::{Check, ConfigError};
use crate::geometry::Pose2;
use crate::motion::{Directive, Motion, MotionConfig, Outcome, Progress};
use crate::pilot::{Pilot, PilotConfig, PilotError};
use crate::policy::{NetworkWeights, Policy, PolicyConfig, PolicyError};
use crate::recorder::{RecorderConfig, TrajectoryRecorder};
use crate::robot::Robot;
use crate::rollback::{Rollback, RollbackConfig, RollbackPhase, RollbackStep};
use crate::watchdog::{CallKind, LinkEvent, LinkStats, PlannerLink, WatchdogConfig};

/// Everything a navigator is built from besides the actor, the server and the episode: the
/// runtime sections of a drive config file, each at its defaults unless set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NavigatorConfig {
    /// Control period, costmap and smoother.
    pub pilot: PilotConfig,
    pub policy: PolicyConfig,
    /// How actions become motion; the rollback drives with it too.
    pub motion: MotionConfig,
    pub rollback: RollbackConfig,
    pub recorder: RecorderConfig,
    pub watchdog: WatchdogConfig,
}

impl NavigatorConfig {
    /// The defaults with the simulation's policy config ([`PolicyConfig::simulation`]), what the
    /// pursuit actor and the trained actor in the simulator drive with.
    pub fn simulation() -> Self {
        Self {
            policy: PolicyConfig::simulation(),
            ..Self::default()
        }
    }

    /// Validates every section; the error names the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        Check("PilotConfig").positive("dt_s", self.pilot.dt_s)?;
        self.pilot.costmap.validate()?;
        self.pilot.smoother.validate()?;
        self.policy.validate()?;
        self.motion.validate()?;
        self.rollback.validate()?;
        self.watchdog.validate()?;
        // The recorder validates at construction only; build one to check.
        TrajectoryRecorder::new(self.recorder.clone())?;
        Ok(())
    }
}

/// Why a navigator could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// A failure that ends the episode.
#[derive(Debug, thiserror::Error)]
pub enum NavigatorError<E: std::error::Error + 'static> {
    /// Sensing or driving failed.
    #[error(transparent)]
    Pilot(#[from] PilotError<E>),
    /// The server refused a request in a way retrying cannot fix.
    #[error("planner: {0}")]
    Planner(#[from] ClientError),
    /// The planner's answer broke the contract.
    #[error("planner answer at step {step}: {reason}")]
    Answer { step: u64, reason: &'static str },
}

/// What the episode has done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NavigatorStats {
    /// Control ticks run.
    pub ticks: u64,
    /// Ticks that held zero because no action was available.
    pub held_ticks: u64,
    /// Step answers executed.
    pub actions: u64,
    /// Rollbacks started on `anomaly.fired`.
    pub rollbacks: u64,
    /// Motions abandoned for taking too long.
    pub motion_timeouts: u64,
}

/// Whether the episode goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickOutcome {
    /// Keep ticking.
    Running,
    /// The planner said `stop` and the robot has stopped.
    Stopped,
}

enum Task {
    NeedPlan,
    AwaitingPlan,
    Moving(Motion),
    Done,
}

/// One episode's loop state.
pub struct Navigator {
    pilot: Pilot,
    link: PlannerLink,
    episode: String,
    motion: MotionConfig,
    rollback: Rollback,
    recorder: TrajectoryRecorder,
    task: Task,
    rollback_call_pending: bool,
    stats: NavigatorStats,
    last_answer: Option<Box<StepResponse>>,
}

impl Navigator {
    /// Drives episode `episode` (already created on the server). Fails if `motion` does not
    /// validate.
    pub fn new(
        pilot: Pilot,
        link: PlannerLink,
        episode: impl Into<String>,
        motion: MotionConfig,
        rollback: Rollback,
        recorder: TrajectoryRecorder,
    ) -> Result<Self, ConfigError> {
        motion.validate()?;
        Ok(Self {
            pilot,
            link,
            episode: episode.into(),
            motion,
            rollback,
            recorder,
            task: Task::NeedPlan,
            rollback_call_pending: false,
            stats: NavigatorStats::default(),
            last_answer: None,
        })
    }

    /// The navigator of episode `episode` (already created on the server at `client`) driving
    /// `actor` with `cfg`: the one place a pilot, a planner link, a rollback and a recorder are
    /// put together.
    pub fn build(
        actor: &NetworkWeights,
        cfg: &NavigatorConfig,
        client: PlannerClient,
        episode: impl Into<String>,
    ) -> Result<Self, BuildError> {
        let policy = Policy::new(actor, cfg.policy.clone())?;
        Ok(Self::new(
            Pilot::new(cfg.pilot.clone(), policy)?,
            PlannerLink::new(client, cfg.watchdog.clone())?,
            episode,
            cfg.motion.clone(),
            Rollback::new(cfg.rollback.clone(), cfg.motion.clone())?,
            TrajectoryRecorder::new(cfg.recorder.clone())?,
        )?)
    }

    /// The episode's id on the server.
    pub fn episode(&self) -> &str {
        &self.episode
    }

    /// Counters of the loop.
    pub fn stats(&self) -> NavigatorStats {
        self.stats
    }

    /// Counters of the planner link.
    pub fn link_stats(&self) -> LinkStats {
        self.link.stats()
    }

    /// The rollback phase.
    pub fn rollback_phase(&self) -> RollbackPhase {
        self.rollback.phase()
    }

    /// The recorded trajectory.
    pub fn recorder(&self) -> &TrajectoryRecorder {
        &self.recorder
    }

    /// The pilot (costmap, last command).
    pub fn pilot(&self) -> &Pilot {
        &self.pilot
    }

    /// The last step answer the navigator acted on (an action, or an alarm that started a
    /// rollback).
    pub fn last_answer(&self) -> Option<&StepResponse> {
        self.last_answer.as_deref()
    }

    /// The subgoal (odometry frame) of the forward motion being driven, if any.
    pub fn subgoal(&self) -> Option<Point2<f64>> {
        match &self.task {
            Task::Moving(motion) => motion.subgoal(),
            _ => None,
        }
    }

    /// A safety hold stopped the robot outside the loop: the smoother restarts from rest. The
    /// task, the rollback and the planner link are kept, so the episode goes on when the hold
    /// ends.
    pub fn halt(&mut self) {
        self.pilot.halt();
    }

    /// One control tick.
    pub fn tick<R: Robot>(
        &mut self,
        robot: &mut R,
    ) -> Result<TickOutcome, NavigatorError<R::Error>> {
        self.stats.ticks += 1;
        let pose = self.pilot.sense(robot)?;
        self.recorder.record(&pose);
        self.handle_link(&pose)?;
        let directive = match self.rollback.step(&pose) {
            RollbackStep::Act(d) => d,
            RollbackStep::CallServer => {
                self.rollback_call_pending = true;
                Directive::Hold
            }
            RollbackStep::Idle => self.navigate(robot, &pose)?,
        };
        if self.rollback_call_pending && self.link.request_rollback(&self.episode, &pose) {
            self.rollback_call_pending = false;
        }
        if directive == Directive::Hold {
            self.stats.held_ticks += 1;
        }
        self.pilot.drive(robot, directive)?;
        let stopped =
            matches!(self.task, Task::Done) && self.pilot.last_command() == crate::Twist::ZERO;
        Ok(if stopped {
            TickOutcome::Stopped
        } else {
            TickOutcome::Running
        })
    }

    fn handle_link<E: std::error::Error + 'static>(
        &mut self,
        pose: &Pose2,
    ) -> Result<(), NavigatorError<E>> {
        match self.link.poll(pose) {
            LinkEvent::Idle | LinkEvent::Waiting => {}
            LinkEvent::Retry { kind, .. } => match kind {
                CallKind::Step => self.task = Task::NeedPlan,
                CallKind::Rollback => self.rollback_call_pending = true,
            },
            LinkEvent::Step(resp) => self.on_step(&resp, pose)?,
            LinkEvent::Rollback(_) => {
                // Only a state machine waiting in Restoring asked for this; anything else would be
                // a bug in the link's bookkeeping, which drops answers it did not ask for.
                if self.rollback.server_restored(&mut self.recorder).is_ok() {
                    self.task = Task::NeedPlan;
                }
            }
            LinkEvent::Failed { error, .. } => return Err(NavigatorError::Planner(error)),
        }
        // An answer for a request that was superseded is dropped by the link; one that arrives
        // while nothing awaits it (e.g. after a timeout) never reaches here.
        if matches!(self.task, Task::AwaitingPlan) && self.link.ready() {
            self.task = Task::NeedPlan;
        }
        Ok(())
    }

    fn on_step<E: std::error::Error + 'static>(
        &mut self,
        resp: &StepResponse,
        pose: &Pose2,
    ) -> Result<(), NavigatorError<E>> {
        if !matches!(self.task, Task::AwaitingPlan) {
            return Ok(());
        }
        self.last_answer = Some(Box::new(resp.clone()));
        let fired = resp.anomaly.as_ref().is_some_and(|a| a.fired);
        if fired {
            let checkpoint = resp.checkpoint.as_ref().ok_or(NavigatorError::Answer {
                step: resp.step,
                reason: "anomaly fired without a checkpoint",
            })?;
            // The paper's bridge sends the robot back instead of executing the action.
            if self
                .rollback
                .begin(planar_pose(&checkpoint.pose), &self.recorder)
                .is_ok()
            {
                self.stats.rollbacks += 1;
            }
            self.task = Task::NeedPlan;
            return Ok(());
        }
        let action = resp.action.as_ref().ok_or(NavigatorError::Answer {
            step: resp.step,
            reason: "an inference step answered without an action",
        })?;
        self.stats.actions += 1;
        // Validated at construction, so starting a motion cannot fail here.
        self.task = match Motion::start(motion_command(action), pose, &self.motion) {
            Ok(m) => Task::Moving(m),
            Err(_) => Task::NeedPlan,
        };
        Ok(())
    }

    fn navigate<R: Robot>(
        &mut self,
        robot: &mut R,
        pose: &Pose2,
    ) -> Result<Directive, NavigatorError<R::Error>> {
        let dt = self.pilot.dt();
        match &mut self.task {
            Task::Moving(motion) => match motion.step(pose, dt) {
                Progress::Active(d) => return Ok(d),
                Progress::Finished(Outcome::Stopped) => self.task = Task::Done,
                Progress::Finished(outcome) => {
                    if outcome == Outcome::TimedOut {
                        self.stats.motion_timeouts += 1;
                    }
                    self.task = Task::NeedPlan;
                }
            },
            Task::NeedPlan => {
                if self.link.ready() {
                    let frame = robot
                        .camera()
                        .map_err(|e| NavigatorError::Pilot(PilotError::Robot(e)))?;
                    let odometry = robot
                        .odometry()
                        .map_err(|e| NavigatorError::Pilot(PilotError::Robot(e)))?;
                    if self.link.request_step(&self.episode, &frame, &odometry)? {
                        self.task = Task::AwaitingPlan;
                    }
                }
            }
            Task::AwaitingPlan | Task::Done => {}
        }
        Ok(Directive::Hold)
    }
}
