//! One navigation environment: the MDP of `docs/conventions.md#mdp-step-order-and-resets` on the 2-D world.
//!
//! A control step (15 Hz) is, in the paper code's order: the costmap is updated with the scan
//! taken *before* the action (so the visual observation lags the goal observation by one step,
//! as in `nav_task.py:452-454`), the action drives 4 physics steps of 1/60 s, the episode
//! counter advances, the terminations are tested (the stall test sees the previous step's timer),
//! then the reward runs and updates the stall bookkeeping.
//!
//! One deliberate difference: a reset clears the observed costmap too (the paper code keeps the
//! previous episode's inflated map for the first observation).

use std::sync::Arc;

use nalgebra::{Point3, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::lidar::{Lidar, LidarConfig};
use super::shapes::Polygon;
use super::terrain::Terrain;
use crate::reward::{GOAL_THRESHOLD_M, LidarFeatures, RewardTerms, StepState};
use navheads_controller::config::{Check, ConfigError};
use navheads_controller::costmap::{Costmap, CostmapConfig};
use navheads_controller::geometry::{Pose2, pose2, wrap_angle};
use navheads_controller::policy::PolicyConfig;

/// Environment parameters; defaults are the training environment (`nav_env.py`, Table 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Robot footprint length along x (m). Default 1.06.
    pub robot_length_m: f64,
    /// Robot footprint width along y (m). Default 0.90.
    pub robot_width_m: f64,
    /// Physics rate (Hz). Default 60.
    pub physics_hz: f64,
    /// Physics steps per control step (15 Hz control). Default 4.
    pub decimation: usize,
    /// Success radius around the goal (m). Default 0.5.
    pub goal_threshold_m: f64,
    /// Episode length (s). Default 150 (2250 control steps).
    pub timeout_s: f64,
    /// Movement that resets the stall timer (m). Default 0.2.
    pub stall_distance_m: f64,
    /// Stall timer that ends the episode (s). Default 3.0.
    pub stall_time_s: f64,
    /// Control steps after a reset during which overlaps do not count. Default 20.
    pub collision_grace_steps: usize,
    /// Length of the 8 clearance probes around a sampled goal (m). Default 0.8.
    pub goal_probe_m: f64,
    /// Resampling rounds for invalid goals. Default 20.
    pub goal_resample_rounds: usize,
    /// The LiDAR.
    pub lidar: LidarConfig,
    /// The costmap (training self-mask 1.10 × 0.80 m).
    pub costmap: CostmapConfig,
    /// Goal encoding and action scaling (the simulation values: ω = a₁·1.0 rad/s).
    pub policy: PolicyConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            robot_length_m: 1.06,
            robot_width_m: 0.90,
            physics_hz: 60.0,
            decimation: 4,
            goal_threshold_m: GOAL_THRESHOLD_M,
            timeout_s: 150.0,
            stall_distance_m: 0.2,
            stall_time_s: 3.0,
            collision_grace_steps: 20,
            goal_probe_m: 0.8,
            goal_resample_rounds: 20,
            lidar: LidarConfig::default(),
            costmap: CostmapConfig::default(),
            policy: PolicyConfig::simulation(),
        }
    }
}

impl EnvConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("EnvConfig");
        c.positive("robot_length_m", self.robot_length_m)?;
        c.positive("robot_width_m", self.robot_width_m)?;
        c.positive("physics_hz", self.physics_hz)?;
        c.positive("decimation", self.decimation as f64)?;
        c.positive("goal_threshold_m", self.goal_threshold_m)?;
        c.positive("timeout_s", self.timeout_s)?;
        c.positive("stall_distance_m", self.stall_distance_m)?;
        c.positive("stall_time_s", self.stall_time_s)?;
        c.non_negative("goal_probe_m", self.goal_probe_m)?;
        self.lidar.validate()?;
        self.costmap.validate()?;
        self.policy.validate()
    }

    /// The control period (s): 1/15 with the defaults.
    pub fn dt(&self) -> f64 {
        self.decimation as f64 / self.physics_hz
    }

    /// Control steps per episode: 2250 with the defaults.
    pub fn max_steps(&self) -> usize {
        (self.timeout_s / self.dt()).round() as usize
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outcome {
    /// Within the goal radius.
    Success,
    /// Footprint overlap after the grace period.
    Collision,
    /// Less than 0.2 m of movement for over 3 s.
    Stall,
    /// 150 s elapsed.
    Timeout,
}

/// What one control step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// r_t: the reward terms summed and scaled by dt.
    pub reward: f64,
    /// The unscaled terms.
    pub terms: RewardTerms,
    /// Set when the episode ended at this step.
    pub outcome: Option<Outcome>,
    /// Distance to the goal before the step (m).
    pub distance_before: f64,
    /// Planar distance driven during the step (m).
    pub step_disp: f64,
}

/// One simulated robot in a shared terrain.
pub struct NavEnv {
    cfg: EnvConfig,
    terrain: Arc<Terrain>,
    lidar: Arc<Lidar>,
    costmap: Costmap,
    rng: ChaCha8Rng,
    origin: Vector2<f64>,
    pose: Pose2,
    goal: Vector2<f64>,
    steps: usize,
    stall_timer: f64,
    motion_accum: f64,
    abs_psi_prev: f64,
    scan: Vec<Point3<f32>>,
}

impl NavEnv {
    /// An environment spawning at tile `origin_index`, its random stream `(seed, stream)`.
    pub fn new(
        cfg: EnvConfig,
        terrain: Arc<Terrain>,
        origin_index: usize,
        seed: u64,
        stream: u64,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let origins = terrain.origins();
        let Some(&origin) = origins.get(origin_index % origins.len().max(1)) else {
            return Err(ConfigError::new(
                "EnvConfig",
                "origin_index",
                origin_index,
                "the terrain has no tiles",
            ));
        };
        let lidar = Arc::new(Lidar::new(cfg.lidar.clone())?);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        let costmap = Costmap::new(cfg.costmap.clone())?;
        let mut env = Self {
            cfg,
            terrain,
            lidar,
            costmap,
            rng,
            origin,
            pose: pose2(origin.x, origin.y, 0.0),
            goal: origin,
            steps: 0,
            stall_timer: 0.0,
            motion_accum: 0.0,
            abs_psi_prev: 0.0,
            scan: Vec::new(),
        };
        env.reset_to(env.pose, origin);
        Ok(env)
    }

    /// The configuration in use.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The shared terrain.
    pub fn terrain(&self) -> &Arc<Terrain> {
        &self.terrain
    }

    /// The robot pose in the world (m, rad).
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// The goal in the world (m).
    pub fn goal(&self) -> Vector2<f64> {
        self.goal
    }

    /// The spawn point of this environment's tile.
    pub fn origin(&self) -> Vector2<f64> {
        self.origin
    }

    /// Control steps since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The stall timer (s).
    pub fn stall_timer(&self) -> f64 {
        self.stall_timer
    }

    /// The costmap as the observation shows it.
    pub fn costmap(&self) -> &Costmap {
        &self.costmap
    }

    /// The latest scan (robot frame, z above the ground).
    pub fn scan(&self) -> &[Point3<f32>] {
        &self.scan
    }

    /// The goal in the robot frame (m).
    pub fn goal_in_robot(&self) -> Vector2<f64> {
        self.pose.inverse_transform_point(&self.goal.into()).coords
    }

    /// Writes the observation: the policy-orientation costmap and the encoded goal.
    pub fn observe(&self, visual: &mut [f32], state: &mut [f32]) {
        visual.copy_from_slice(self.costmap.policy_input());
        state.copy_from_slice(&self.cfg.policy.encode_goal(self.goal_in_robot()));
    }

    /// Starts an episode at `pose` with `goal`: clears the costmap, the stall and yaw-error
    /// bookkeeping, and scans once.
    pub fn reset_to(&mut self, pose: Pose2, goal: Vector2<f64>) {
        self.pose = pose;
        self.goal = goal;
        self.steps = 0;
        self.stall_timer = 0.0;
        self.motion_accum = 0.0;
        self.abs_psi_prev = self.psi_err().abs();
        self.costmap.reset();
        self.lidar.scan(&self.terrain, &self.pose, &mut self.scan);
    }

    /// Starts an episode at the tile centre with a random yaw and a goal at a distance drawn
    /// from `goal_range` (m), resampled while it is invalid (`docs/conventions.md#curriculum`).
    pub fn reset_random(&mut self, goal_range: (f64, f64)) {
        let yaw = self
            .rng
            .random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let mut goal = self.sample_goal(goal_range);
        for _ in 0..self.cfg.goal_resample_rounds {
            if self.goal_valid(goal) {
                break;
            }
            goal = self.sample_goal(goal_range);
        }
        self.reset_to(pose2(self.origin.x, self.origin.y, yaw), goal);
    }

    fn sample_goal(&mut self, (lo, hi): (f64, f64)) -> Vector2<f64> {
        let d = if hi > lo {
            self.rng.random_range(lo..hi)
        } else {
            lo
        };
        let a = self.rng.random_range(0.0..std::f64::consts::TAU);
        self.origin + d * Vector2::new(a.cos(), a.sin())
    }

    /// A goal is valid outside every obstacle and with the 8 clearance probes free.
    pub fn goal_valid(&self, goal: Vector2<f64>) -> bool {
        probe_free(&self.terrain, goal, self.cfg.goal_probe_m)
    }

    /// ψ_err: bearing of the goal minus the yaw, wrapped (rad).
    pub fn psi_err(&self) -> f64 {
        let d = self.goal - self.pose.translation.vector;
        wrap_angle(d.y.atan2(d.x) - self.pose.rotation.angle())
    }

    /// The robot footprint at `pose`.
    pub fn footprint(&self, pose: &Pose2) -> Polygon {
        Polygon::rectangle(
            pose.translation.vector,
            pose.rotation.angle(),
            self.cfg.robot_length_m,
            self.cfg.robot_width_m,
        )
    }

    /// True when the footprint overlaps an obstacle now.
    pub fn overlapping(&self) -> bool {
        self.terrain.overlaps(&self.footprint(&self.pose))
    }

    /// One control step with the raw action `a` (clamped to [−1, 1] and scaled).
    pub fn step(&mut self, action: [f32; 2]) -> StepResult {
        let dt = self.cfg.dt();
        self.costmap.update(&self.pose, &self.scan);
        let before = self.pose;
        let d_prev = (self.goal - before.translation.vector).norm();
        let twist = self.cfg.policy.scale_action(action);
        let sub = 1.0 / self.cfg.physics_hz;
        let (mut x, mut y, mut th) = (
            before.translation.x,
            before.translation.y,
            before.rotation.angle(),
        );
        for _ in 0..self.cfg.decimation {
            x += twist.v * th.cos() * sub;
            y += twist.v * th.sin() * sub;
            th += twist.omega * sub;
        }
        self.pose = pose2(x, y, th);
        self.steps += 1;
        self.lidar.scan(&self.terrain, &self.pose, &mut self.scan);

        let d = (self.goal - self.pose.translation.vector).norm();
        let colliding = self.steps >= self.cfg.collision_grace_steps && self.overlapping();
        let reached = d < self.cfg.goal_threshold_m;
        let timed_out = self.steps >= self.cfg.max_steps();
        let stalled = self.stall_timer > self.cfg.stall_time_s;

        let step_disp = (self.pose.translation.vector - before.translation.vector).norm();
        self.motion_accum += step_disp;
        if self.motion_accum > self.cfg.stall_distance_m {
            self.stall_timer = 0.0;
            self.motion_accum = 0.0;
        } else {
            self.stall_timer += dt;
        }
        let psi_err = self.psi_err();
        let state = StepState {
            d,
            d_prev,
            psi_err,
            abs_psi_prev: self.abs_psi_prev,
            v_x: twist.v,
            omega_z: twist.omega,
            step_disp,
            colliding,
            stall_timer: self.stall_timer,
            lidar: LidarFeatures::from_points(&self.scan, self.cfg.lidar.mount_height_m as f32),
        };
        self.abs_psi_prev = psi_err.abs();
        let terms = RewardTerms::compute(&state);
        let outcome = if reached {
            Some(Outcome::Success)
        } else if timed_out {
            Some(Outcome::Timeout)
        } else if stalled {
            Some(Outcome::Stall)
        } else if colliding {
            Some(Outcome::Collision)
        } else {
            None
        };
        StepResult {
            reward: terms.total(dt),
            terms,
            outcome,
            distance_before: d_prev,
            step_disp,
        }
    }
}

/// Outside every obstacle, with 8 horizontal probes of `probe` metres free (`docs/conventions.md#curriculum`, goal check).
pub fn probe_free(terrain: &Terrain, p: Vector2<f64>, probe: f64) -> bool {
    if terrain.occupied(p) {
        return false;
    }
    (0..8).all(|k| {
        let a = std::f64::consts::FRAC_PI_4 * k as f64;
        terrain
            .cast(p, Vector2::new(a.cos(), a.sin()), probe)
            .is_none()
    })
}
