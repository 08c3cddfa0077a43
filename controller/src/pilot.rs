//! The per-tick control stack: sense (odometry, LiDAR → costmap), decide (a [`Directive`] through
//! the policy or a rotation), smooth, apply. Everything the robot does between two VLA answers
//! goes through here, so a late planner only ever means "hold zero through the smoother".

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::costmap::{Costmap, CostmapConfig};
use crate::geometry::{Pose2, planar};
use crate::kinematics::Twist;
use crate::motion::Directive;
use crate::policy::{Policy, PolicyError};
use crate::robot::Robot;
use crate::smoother::{Smoother, SmootherConfig};

/// Control-loop parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PilotConfig {
    /// Control period (s). Default 0.1 (10 Hz, the robot; training ran at 1/15 s).
    pub dt_s: f64,
    /// The costmap.
    pub costmap: CostmapConfig,
    /// The smoother.
    pub smoother: SmootherConfig,
}

impl Default for PilotConfig {
    fn default() -> Self {
        Self {
            dt_s: 0.1,
            costmap: CostmapConfig::default(),
            smoother: SmootherConfig::default(),
        }
    }
}

/// A failure of one control tick.
#[derive(Debug, thiserror::Error)]
pub enum PilotError<E: std::error::Error + 'static> {
    /// The robot driver failed.
    #[error("robot: {0}")]
    Robot(#[source] E),
    /// The policy failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Costmap, policy and smoother with the scan buffer they share.
pub struct Pilot {
    dt_s: f64,
    costmap: Costmap,
    policy: Policy,
    smoother: Smoother,
    scan: Vec<Point3<f32>>,
    last_command: Twist,
}

impl Pilot {
    /// Fails if a config does not validate.
    pub fn new(cfg: PilotConfig, policy: Policy) -> Result<Self, ConfigError> {
        Check("PilotConfig").positive("dt_s", cfg.dt_s)?;
        Ok(Self {
            dt_s: cfg.dt_s,
            costmap: Costmap::new(cfg.costmap)?,
            smoother: Smoother::new(cfg.smoother)?,
            policy,
            // A 57,632-ray scan fits without growing.
            scan: Vec::with_capacity(64 * 1024),
            last_command: Twist::ZERO,
        })
    }

    /// The control period (s).
    pub fn dt(&self) -> f64 {
        self.dt_s
    }

    /// The costmap as of the last [`Pilot::sense`].
    pub fn costmap(&self) -> &Costmap {
        &self.costmap
    }

    /// The command last sent to the robot.
    pub fn last_command(&self) -> Twist {
        self.last_command
    }

    /// Reads odometry and the scan, updates the costmap, returns the planar pose.
    pub fn sense<R: Robot>(&mut self, robot: &mut R) -> Result<Pose2, PilotError<R::Error>> {
        let pose = planar(&robot.odometry().map_err(PilotError::Robot)?);
        robot.lidar(&mut self.scan).map_err(PilotError::Robot)?;
        self.costmap.update(&pose, &self.scan);
        Ok(pose)
    }

    /// Turns `directive` into a target, smooths it and applies it for one period.
    pub fn drive<R: Robot>(
        &mut self,
        robot: &mut R,
        directive: Directive,
    ) -> Result<Twist, PilotError<R::Error>> {
        let target = match directive {
            Directive::Goal(goal) => self.policy.act(self.costmap.policy_input(), goal)?,
            Directive::Rotate(omega) => Twist::new(0.0, omega),
            Directive::Hold => Twist::ZERO,
        };
        // The policy and rotations produce finite numbers; a refusal keeps the previous target
        // and the smoother's timeout still brings the robot to rest.
        let _ = self.smoother.command(target);
        let cmd = self.smoother.step(self.dt_s);
        robot.apply(cmd, self.dt_s).map_err(PilotError::Robot)?;
        self.last_command = cmd;
        Ok(cmd)
    }

    /// Zero at once, without the deceleration ramp: for a robot that a safety hold has already
    /// stopped, so that the next command ramps up from rest instead of from the speed before the
    /// hold. The costmap is kept.
    pub fn halt(&mut self) {
        self.smoother.reset();
        self.last_command = Twist::ZERO;
    }

    /// Forgets the costmap and the motion state (a new episode).
    pub fn reset(&mut self) {
        self.costmap.reset();
        self.smoother.reset();
        self.last_command = Twist::ZERO;
    }
}
