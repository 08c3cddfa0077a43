//! The kinematic action smoother (Appendix C.2, Eq. 7–10, Table 11) with what Nav2's
//! `velocity_smoother` adds (`docs/conventions.md#velocity-smoother`): sign-aware accel/decel, a command timeout that
//! ramps to zero under the limits, NaN/Inf rejection, limits validated at construction, and a
//! synchronized mode that keeps the commanded curvature v/ω while limiting.
//!
//! The dead-zone (Eq. 10) zeroes the published command only; the internal state keeps the
//! un-deadbanded value, so a ramp can rise through the dead-zone (Nav2 practice; the paper caches
//! the deadbanded value, which differs only inside ±ε).

use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};
use crate::kinematics::Twist;

/// How the two axes are limited together.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LimitMode {
    /// Each axis on its own (Eq. 8–9), as in the paper.
    Independent,
    /// The output stays on the commanded (v, ω) ray, i.e. keeps the commanded curvature, as far
    /// as the limits allow; when no point of that ray is reachable this tick (e.g. braking from
    /// a straight line into a sharp turn) both changes are scaled by one factor (Nav2's eta).
    Synchronized,
}

/// Smoother limits; defaults are Table 11 of the paper and Nav2's timeout practice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SmootherConfig {
    /// |v| saturation, v_max (m/s). Default 0.5.
    pub max_linear_velocity: f64,
    /// |ω| saturation, ω_max (rad/s). Default 0.5.
    pub max_angular_velocity: f64,
    /// Linear rate limit while |v| grows in its direction, a_max (m/s²). Default 1.0.
    pub max_linear_accel: f64,
    /// Linear rate limit while |v| shrinks or v crosses zero (m/s²). Default 1.0 (the paper's
    /// limits are symmetric).
    pub max_linear_decel: f64,
    /// Angular rate limit while |ω| grows, a_max^ω (rad/s²). Default 5.0.
    pub max_angular_accel: f64,
    /// Angular rate limit while |ω| shrinks or ω crosses zero (rad/s²). Default 5.0.
    pub max_angular_decel: f64,
    /// Output dead-zone ε, applied to v (m/s) and ω (rad/s) alike. Default 0.02.
    pub dead_zone: f64,
    /// With no new command for this long, the target becomes zero and the output ramps down
    /// under the decel limits (s). Default 0.5 (ros2_controllers' `cmd_vel_timeout`).
    pub command_timeout_s: f64,
    /// Period used when a step's dt is not finite or below 1 ms (s). Default 0.1 (10 Hz).
    pub nominal_dt_s: f64,
    /// Axis coupling. Default `independent` (the paper).
    pub mode: LimitMode,
}

impl Default for SmootherConfig {
    fn default() -> Self {
        Self {
            max_linear_velocity: 0.5,
            max_angular_velocity: 0.5,
            max_linear_accel: 1.0,
            max_linear_decel: 1.0,
            max_angular_accel: 5.0,
            max_angular_decel: 5.0,
            dead_zone: 0.02,
            command_timeout_s: 0.5,
            nominal_dt_s: 0.1,
            mode: LimitMode::Independent,
        }
    }
}

impl SmootherConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("SmootherConfig");
        c.positive("max_linear_velocity", self.max_linear_velocity)?;
        c.positive("max_angular_velocity", self.max_angular_velocity)?;
        c.positive("max_linear_accel", self.max_linear_accel)?;
        c.positive("max_linear_decel", self.max_linear_decel)?;
        c.positive("max_angular_accel", self.max_angular_accel)?;
        c.positive("max_angular_decel", self.max_angular_decel)?;
        c.non_negative("dead_zone", self.dead_zone)?;
        c.less(
            "dead_zone",
            self.dead_zone,
            "max_angular_velocity",
            self.max_angular_velocity,
        )?;
        c.less(
            "dead_zone",
            self.dead_zone,
            "max_linear_velocity",
            self.max_linear_velocity,
        )?;
        c.positive("command_timeout_s", self.command_timeout_s)?;
        c.positive("nominal_dt_s", self.nominal_dt_s)?;
        Ok(())
    }
}

/// A command the smoother refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("velocity command ({v}, {omega}) is not finite; keeping the previous target")]
pub struct NonFiniteCommand {
    /// The rejected linear part.
    pub v: f64,
    /// The rejected angular part.
    pub omega: f64,
}

/// One axis: its reachable interval this tick.
struct Axis {
    current: f64,
    lo: f64,
    hi: f64,
}

impl Axis {
    fn new(current: f64, accel: f64, decel: f64, limit: f64, dt: f64) -> Self {
        // Moving toward zero (or through it) is deceleration; away from zero is acceleration.
        let up = if current >= 0.0 { accel } else { decel } * dt;
        let down = if current > 0.0 { decel } else { accel } * dt;
        Self {
            current,
            lo: (current - down).max(-limit),
            hi: (current + up).min(limit),
        }
    }

    /// The parameters s for which s·target lies in [lo, hi], or `None`.
    fn ray(&self, target: f64) -> Option<(f64, f64)> {
        if target == 0.0 {
            return (self.lo <= 0.0 && self.hi >= 0.0)
                .then_some((f64::NEG_INFINITY, f64::INFINITY));
        }
        let (a, b) = (self.lo / target, self.hi / target);
        Some((a.min(b), a.max(b)))
    }

    /// The largest fraction of the step toward `target` that this axis allows.
    fn eta(&self, target: f64) -> f64 {
        let d = target - self.current;
        let room = if d > 0.0 {
            self.hi - self.current
        } else {
            self.current - self.lo
        };
        if d.abs() <= room { 1.0 } else { room / d.abs() }
    }
}

/// The stateful smoother; call [`Smoother::command`] when a new target arrives and
/// [`Smoother::step`] once per control tick.
#[derive(Debug, Clone)]
pub struct Smoother {
    cfg: SmootherConfig,
    target: Twist,
    since_command_s: f64,
    state: Twist,
}

impl Smoother {
    /// A smoother at rest with a zero target; fails if `cfg` does not validate.
    pub fn new(cfg: SmootherConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            target: Twist::ZERO,
            since_command_s: 0.0,
            state: Twist::ZERO,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &SmootherConfig {
        &self.cfg
    }

    /// Sets a new target; a non-finite one is refused and the timeout keeps running.
    pub fn command(&mut self, target: Twist) -> Result<(), NonFiniteCommand> {
        if !target.is_finite() {
            return Err(NonFiniteCommand {
                v: target.v,
                omega: target.omega,
            });
        }
        self.target = target;
        self.since_command_s = 0.0;
        Ok(())
    }

    /// True once the last command is older than the timeout (the target is then zero).
    pub fn timed_out(&self) -> bool {
        self.since_command_s >= self.cfg.command_timeout_s
    }

    /// The velocity the smoother believes the robot has (before the dead-zone).
    pub fn state(&self) -> Twist {
        self.state
    }

    /// Forgets the motion state, e.g. after an emergency stop.
    pub fn reset(&mut self) {
        self.state = Twist::ZERO;
        self.target = Twist::ZERO;
        self.since_command_s = 0.0;
    }

    /// Advances one tick of `dt` seconds and returns the command to publish.
    pub fn step(&mut self, dt: f64) -> Twist {
        let dt = if dt.is_finite() && dt >= 1e-3 {
            dt
        } else {
            self.cfg.nominal_dt_s
        };
        let target = if self.timed_out() {
            Twist::ZERO
        } else {
            self.target
        };
        self.since_command_s += dt;
        let c = &self.cfg;
        // Eq. 7: saturation.
        let v_hat = target
            .v
            .clamp(-c.max_linear_velocity, c.max_linear_velocity);
        let w_hat = target
            .omega
            .clamp(-c.max_angular_velocity, c.max_angular_velocity);
        let v_axis = Axis::new(
            self.state.v,
            c.max_linear_accel,
            c.max_linear_decel,
            c.max_linear_velocity,
            dt,
        );
        let w_axis = Axis::new(
            self.state.omega,
            c.max_angular_accel,
            c.max_angular_decel,
            c.max_angular_velocity,
            dt,
        );
        // Eq. 8–9 (or their curvature-keeping variant).
        self.state = match c.mode {
            LimitMode::Independent => Twist::new(
                v_hat.clamp(v_axis.lo, v_axis.hi),
                w_hat.clamp(w_axis.lo, w_axis.hi),
            ),
            LimitMode::Synchronized => synchronized(&v_axis, &w_axis, v_hat, w_hat),
        };
        // Eq. 10: dead-zone on the output.
        let dz = |x: f64| if x.abs() < c.dead_zone { 0.0 } else { x };
        Twist::new(dz(self.state.v), dz(self.state.omega))
    }
}

fn synchronized(v: &Axis, w: &Axis, v_hat: f64, w_hat: f64) -> Twist {
    let on_ray = if v_hat == 0.0 && w_hat == 0.0 {
        // Stopping has no commanded curvature: brake along the current one (eta below).
        None
    } else {
        v.ray(v_hat)
            .zip(w.ray(w_hat))
            .map(|((a0, a1), (b0, b1))| (a0.max(b0), a1.min(b1)))
            .filter(|(lo, hi)| lo <= hi)
    };
    match on_ray {
        Some((lo, hi)) => {
            let s = 1.0f64.clamp(lo, hi);
            Twist::new(s * v_hat, s * w_hat)
        }
        None => {
            let eta = v.eta(v_hat).min(w.eta(w_hat));
            Twist::new(
                v.current + eta * (v_hat - v.current),
                w.current + eta * (w_hat - w.current),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn smoother(mode: LimitMode) -> Smoother {
        Smoother::new(SmootherConfig {
            mode,
            ..SmootherConfig::default()
        })
        .unwrap()
    }

    /// Runs until the output reaches `target` (within 1e-9), returning the outputs.
    fn ramp(s: &mut Smoother, target: Twist, max_steps: usize) -> Vec<Twist> {
        let mut out = Vec::new();
        for _ in 0..max_steps {
            s.command(target).unwrap();
            let t = s.step(0.1);
            out.push(t);
            if (t.v - target.v).abs() < 1e-9 && (t.omega - target.omega).abs() < 1e-9 {
                break;
            }
        }
        out
    }

    #[test]
    fn linear_stop_from_full_speed_takes_exactly_five_steps() {
        let mut s = smoother(LimitMode::Independent);
        assert_eq!(ramp(&mut s, Twist::new(0.5, 0.0), 20).len(), 5);
        let stop = ramp(&mut s, Twist::ZERO, 20);
        let v: Vec<f64> = stop.iter().map(|t| t.v).collect();
        assert_eq!(v.len(), 5, "{v:?}");
        for (k, expected) in [0.4, 0.3, 0.2, 0.1, 0.0].iter().enumerate() {
            assert!((v[k] - expected).abs() < 1e-12, "{v:?}");
        }
    }

    #[test]
    fn angular_reversal_takes_two_steps() {
        let mut s = smoother(LimitMode::Independent);
        ramp(&mut s, Twist::new(0.0, 0.5), 20);
        let rev = ramp(&mut s, Twist::new(0.0, -0.5), 20);
        assert_eq!(rev.len(), 2);
        assert!(rev[0].omega.abs() < 1e-12 && (rev[1].omega + 0.5).abs() < 1e-12);
    }

    #[test]
    fn saturation_and_dead_zone() {
        let mut s = smoother(LimitMode::Independent);
        let out = ramp(&mut s, Twist::new(3.0, -9.0), 50);
        let last = out.last().unwrap();
        assert!((last.v - 0.5).abs() < 1e-12 && (last.omega + 0.5).abs() < 1e-12);
        let mut s = smoother(LimitMode::Independent);
        s.command(Twist::new(0.015, 0.01)).unwrap();
        assert_eq!(s.step(0.1), Twist::ZERO);
        // The state keeps the sub-threshold value; only the output is zeroed.
        assert!((s.state().v - 0.015).abs() < 1e-12);
    }

    #[test]
    fn sign_aware_decel() {
        let cfg = SmootherConfig {
            max_linear_accel: 0.5,
            max_linear_decel: 2.0,
            ..SmootherConfig::default()
        };
        let mut s = Smoother::new(cfg).unwrap();
        // Reversing is accelerating backward: the 0.5 m/s² limit, 0.05 per tick.
        s.command(Twist::new(-0.5, 0.0)).unwrap();
        assert!((s.step(0.1).v + 0.05).abs() < 1e-12);
        for _ in 0..20 {
            s.step(0.1);
            s.command(Twist::new(-0.5, 0.0)).unwrap();
        }
        assert!((s.state().v + 0.5).abs() < 1e-12);
        // Braking from −0.5 toward +0.5 uses the 2 m/s² decel limit, also through zero.
        s.command(Twist::new(0.5, 0.0)).unwrap();
        assert!((s.step(0.1).v + 0.3).abs() < 1e-12);
        s.command(Twist::new(0.5, 0.0)).unwrap();
        assert!((s.step(0.1).v + 0.1).abs() < 1e-12);
        s.command(Twist::new(0.5, 0.0)).unwrap();
        assert!((s.step(0.1).v - 0.1).abs() < 1e-12);
        // Now moving forward and speeding up: back to the accel limit.
        s.command(Twist::new(0.5, 0.0)).unwrap();
        assert!((s.step(0.1).v - 0.15).abs() < 1e-12);
    }

    #[test]
    fn timeout_ramps_to_zero_under_the_decel_limit() {
        let mut s = Smoother::new(SmootherConfig {
            command_timeout_s: 0.45,
            ..SmootherConfig::default()
        })
        .unwrap();
        ramp(&mut s, Twist::new(0.5, 0.0), 20);
        s.command(Twist::new(0.5, 0.0)).unwrap();
        // No further commands: five ticks (0.0–0.4 s old) at the target, then the timeout turns
        // it to zero and the output decelerates at 1 m/s², never jumping.
        let v: Vec<f64> = (0..12).map(|_| s.step(0.1).v).collect();
        assert!(v[..5].iter().all(|x| (x - 0.5).abs() < 1e-12), "{v:?}");
        assert!(s.timed_out());
        for (k, expected) in [0.4, 0.3, 0.2, 0.1, 0.0, 0.0, 0.0].iter().enumerate() {
            assert!((v[5 + k] - expected).abs() < 1e-9, "{v:?}");
        }
        // A fresh command revives it.
        s.command(Twist::new(0.2, 0.0)).unwrap();
        assert!(!s.timed_out());
        assert!((s.step(0.1).v - 0.1).abs() < 1e-12);
    }

    #[test]
    fn non_finite_commands_are_refused() {
        let mut s = smoother(LimitMode::Independent);
        s.command(Twist::new(0.3, 0.0)).unwrap();
        assert!(s.command(Twist::new(f64::NAN, 0.0)).is_err());
        assert!(s.command(Twist::new(0.1, f64::INFINITY)).is_err());
        let t = s.step(0.1);
        assert!((t.v - 0.1).abs() < 1e-12 && t.omega == 0.0);
        // A bad dt falls back to the nominal period instead of producing NaN.
        assert!((s.step(f64::NAN).v - 0.2).abs() < 1e-12);
    }

    #[test]
    fn synchronized_keeps_the_commanded_curvature() {
        let target = Twist::new(0.5, 0.25);
        let mut s = smoother(LimitMode::Synchronized);
        let out = ramp(&mut s, target, 20);
        assert_eq!(out.len(), 5);
        for t in &out {
            assert!((t.omega - 0.5 * t.v).abs() < 1e-12, "{t:?}");
        }
        // Braking to zero keeps the arc too.
        let stop = ramp(&mut s, Twist::ZERO, 20);
        for t in &stop {
            assert!((t.omega - 0.5 * t.v).abs() < 1e-12, "{t:?}");
        }
        // Independent limiting would change the curvature on the way up.
        let mut i = smoother(LimitMode::Independent);
        let first = ramp(&mut i, target, 20)[0];
        assert!((first.omega - 0.5 * first.v).abs() > 0.1);
    }

    #[test]
    fn synchronized_falls_back_to_one_scale_factor() {
        let mut s = smoother(LimitMode::Synchronized);
        ramp(&mut s, Twist::new(0.5, 0.0), 20);
        // A sharp turn while fast: the (0.25, 0.5) ray is out of reach this tick.
        s.command(Twist::new(0.25, 0.5)).unwrap();
        let t = s.step(0.1);
        assert!(
            (t.v - 0.4).abs() < 1e-12 && (t.omega - 0.2).abs() < 1e-12,
            "{t:?}"
        );
    }

    #[test]
    fn limits_are_validated_by_name() {
        for (cfg, name) in [
            (
                SmootherConfig {
                    max_linear_decel: -1.0,
                    ..SmootherConfig::default()
                },
                "max_linear_decel",
            ),
            (
                SmootherConfig {
                    dead_zone: 0.6,
                    ..SmootherConfig::default()
                },
                "dead_zone",
            ),
            (
                SmootherConfig {
                    command_timeout_s: f64::NAN,
                    ..SmootherConfig::default()
                },
                "command_timeout_s",
            ),
        ] {
            assert_eq!(Smoother::new(cfg).unwrap_err().parameter, name);
        }
    }
}
