//! The 12-term dense reward of the paper code (`docs/conventions.md#reward`, `nav_task.py:95-324`), with the
//! LiDAR corridor and side-zone features it reads. Where the paper's Table 6 differs from the
//! code (collision −30 vs −50, the goal shaping, the danger radius), the code wins: it is what
//! trained the published policy. IsaacLab scales the sum by the control period (×1/15).

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Points below this height are ground (m).
const GROUND_Z: f32 = 0.15;
/// Points above this height are ceiling (m).
const CEILING_Z: f32 = 1.5;
/// Self-mask half-length and half-width of the reward (m; the Jetson costmap box).
const SELF_HALF: (f32, f32) = (0.53, 0.45);
/// Forward corridor: x in (0.53, 2.03), |y| < 0.80 (m).
const CORRIDOR: (f32, f32, f32) = (0.53, 2.03, 0.80);
/// The corridor is blocked when its nearest return is closer than this (m).
const BLOCKED_M: f32 = 0.8;
/// Side zones: x in (−0.2, 0.8), |y| in (0.45, 1.45) (m).
const SIDE: (f32, f32, f32, f32) = (-0.2, 0.8, 0.45, 1.45);
/// Tightness = clamp(1 − d/1.3, 0, 1).
const SIDE_SCALE_M: f32 = 1.3;
/// An empty zone reports this distance (m).
const EMPTY_M: f32 = 100.0;
/// √(2.03² + 0.80²): the corridor's far corner, the danger term's radius (m).
const DANGER_RADIUS_M: f64 = 2.1819;

/// What the reward reads from one LiDAR scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LidarFeatures {
    /// Nearest 3-D range in the forward corridor, or 100 (m).
    pub min_corridor: f32,
    /// I_blk: the corridor's nearest return is within 0.8 m.
    pub blocked: bool,
    /// τ_L, left tightness in [0, 1].
    pub left_tight: f32,
    /// τ_R, right tightness in [0, 1].
    pub right_tight: f32,
}

impl LidarFeatures {
    /// Features from robot-frame points (z above the ground) of a sensor at `sensor_height`.
    pub fn from_points(points: &[Point3<f32>], sensor_height: f32) -> Self {
        let (mut corridor, mut left, mut right) = (EMPTY_M, EMPTY_M, EMPTY_M);
        for p in points {
            if p.z < GROUND_Z
                || p.z > CEILING_Z
                || (p.x.abs() < SELF_HALF.0 && p.y.abs() < SELF_HALF.1)
            {
                continue;
            }
            let range = (p.x * p.x + p.y * p.y + (p.z - sensor_height).powi(2)).sqrt();
            if p.x > CORRIDOR.0 && p.x < CORRIDOR.1 && p.y.abs() < CORRIDOR.2 {
                corridor = corridor.min(range);
            }
            if p.x > SIDE.0 && p.x < SIDE.1 {
                if p.y > SIDE.2 && p.y < SIDE.3 {
                    left = left.min(range);
                } else if p.y < -SIDE.2 && p.y > -SIDE.3 {
                    right = right.min(range);
                }
            }
        }
        let tight = |d: f32| (1.0 - d / SIDE_SCALE_M).clamp(0.0, 1.0);
        Self {
            min_corridor: corridor,
            blocked: corridor < BLOCKED_M,
            left_tight: tight(left),
            right_tight: tight(right),
        }
    }

    /// τ_side = max(τ_L, τ_R).
    pub fn side(&self) -> f32 {
        self.left_tight.max(self.right_tight)
    }
}

/// The state after one control step that the reward reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepState {
    /// d_t, 2-D distance to the goal after the step (m).
    pub d: f64,
    /// d_{t−1}, distance before the step (m).
    pub d_prev: f64,
    /// ψ_err after the step, wrapped to [−π, π] (rad).
    pub psi_err: f64,
    /// |ψ_err| before the step (rad).
    pub abs_psi_prev: f64,
    /// Body-frame forward velocity v_x (m/s).
    pub v_x: f64,
    /// Yaw rate ω_z (rad/s).
    pub omega_z: f64,
    /// Planar displacement during the step (m).
    pub step_disp: f64,
    /// The collision test of the termination (footprint overlap after the grace period).
    pub colliding: bool,
    /// Stall timer after this step's bookkeeping (s).
    pub stall_timer: f64,
    /// LiDAR features after the step.
    pub lidar: LidarFeatures,
}

/// The 12 terms, before the ×dt scaling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    /// 10·(d_{t−1} − d_t) + 50·(e^{−0.25 d_t} − e^{−0.25 d_{t−1}}).
    pub goal: f64,
    /// +20 once d_t < 0.5 m.
    pub success: f64,
    /// 3·v_x·cos ψ_err·(1 − 0.85 τ_side) unless blocked.
    pub velocity: f64,
    /// 1 − |ψ_err|/π when v_x > 0.1 and not blocked.
    pub heading: f64,
    /// −50 on collision.
    pub collision: f64,
    /// −3·(1 − clamp(d_corridor/2.1819, 0, 1))².
    pub danger: f64,
    /// −|ω_z|·(1 − τ_side) unless blocked.
    pub angular: f64,
    /// 2.5·(τ_R − τ_L)·ω_z.
    pub centering: f64,
    /// max(−0.5·max(t_stall − 1, 0)², −2).
    pub stall: f64,
    /// 0.2·tanh(Δs/0.03).
    pub movement: f64,
    /// 2·(|ψ_err|_{t−1} − |ψ_err|_t).
    pub yaw: f64,
    /// −0.05 per step.
    pub time: f64,
}

/// Goal-reached radius of the success term (m).
pub const GOAL_THRESHOLD_M: f64 = 0.5;

impl RewardTerms {
    /// Every term for one step.
    pub fn compute(s: &StepState) -> Self {
        let free = !s.lidar.blocked;
        let side = f64::from(s.lidar.side());
        let potential = |d: f64| (-0.25 * d).exp();
        let corridor = (f64::from(s.lidar.min_corridor) / DANGER_RADIUS_M).clamp(0.0, 1.0);
        Self {
            goal: 10.0 * (s.d_prev - s.d) + 50.0 * (potential(s.d) - potential(s.d_prev)),
            success: if s.d < GOAL_THRESHOLD_M { 20.0 } else { 0.0 },
            velocity: if free {
                s.v_x * s.psi_err.cos() * 3.0 * (1.0 - 0.85 * side)
            } else {
                0.0
            },
            heading: if free && s.v_x > 0.1 {
                1.0 - s.psi_err.abs() / std::f64::consts::PI
            } else {
                0.0
            },
            collision: if s.colliding { -50.0 } else { 0.0 },
            danger: -3.0 * (1.0 - corridor).powi(2),
            angular: if free {
                -s.omega_z.abs() * (1.0 - side)
            } else {
                0.0
            },
            centering: f64::from(s.lidar.right_tight - s.lidar.left_tight) * s.omega_z * 2.5,
            stall: (-0.5 * (s.stall_timer - 1.0).max(0.0).powi(2)).max(-2.0),
            movement: 0.2 * (s.step_disp / 0.03).tanh(),
            yaw: 2.0 * (s.abs_psi_prev - s.psi_err.abs()),
            time: -0.05,
        }
    }

    /// The sum of the terms.
    pub fn sum(&self) -> f64 {
        self.goal
            + self.success
            + self.velocity
            + self.heading
            + self.collision
            + self.danger
            + self.angular
            + self.centering
            + self.stall
            + self.movement
            + self.yaw
            + self.time
    }

    /// r_t: the sum scaled by the control period `dt` (IsaacLab's weight·dt).
    pub fn total(&self, dt: f64) -> f64 {
        self.sum() * dt
    }
}
