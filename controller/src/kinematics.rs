//! Velocity commands and the skid-steer wheel model of the robot (paper §4.1 "Robot Configuration").

use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError};

/// A planar velocity command: linear `v` along the robot's x axis (m/s), angular `omega` about z
/// (rad/s, counter-clockwise positive).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    /// Linear velocity (m/s).
    pub v: f64,
    /// Angular velocity (rad/s).
    pub omega: f64,
}

impl Twist {
    /// Standing still.
    pub const ZERO: Twist = Twist { v: 0.0, omega: 0.0 };

    /// A command from its two components.
    pub const fn new(v: f64, omega: f64) -> Self {
        Self { v, omega }
    }

    /// True when both components are finite numbers.
    pub fn is_finite(&self) -> bool {
        self.v.is_finite() && self.omega.is_finite()
    }
}

/// Skid-steer geometry; defaults are the Scout 2.0 values of the paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkidSteerConfig {
    /// Distance between the left and right wheel contact lines, L (m). Default 0.582.
    pub track_width_m: f64,
    /// Wheel radius, R (m). Default 0.165.
    pub wheel_radius_m: f64,
}

impl Default for SkidSteerConfig {
    fn default() -> Self {
        Self {
            track_width_m: 0.582,
            wheel_radius_m: 0.165,
        }
    }
}

/// Left and right wheel angular speeds (rad/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelSpeeds {
    /// Both left wheels (rad/s).
    pub left: f64,
    /// Both right wheels (rad/s).
    pub right: f64,
}

/// Converts body twists to wheel speeds and back.
#[derive(Debug, Clone)]
pub struct SkidSteer {
    cfg: SkidSteerConfig,
}

impl SkidSteer {
    /// Fails if a dimension is not positive.
    pub fn new(cfg: SkidSteerConfig) -> Result<Self, ConfigError> {
        let c = Check("SkidSteerConfig");
        c.positive("track_width_m", cfg.track_width_m)?;
        c.positive("wheel_radius_m", cfg.wheel_radius_m)?;
        Ok(Self { cfg })
    }

    /// v_left = (v − ω·L/2)/R, v_right = (v + ω·L/2)/R.
    pub fn wheel_speeds(&self, cmd: Twist) -> WheelSpeeds {
        let half = cmd.omega * self.cfg.track_width_m / 2.0;
        WheelSpeeds {
            left: (cmd.v - half) / self.cfg.wheel_radius_m,
            right: (cmd.v + half) / self.cfg.wheel_radius_m,
        }
    }

    /// The body twist that the given wheel speeds produce (the inverse of [`Self::wheel_speeds`]).
    pub fn twist(&self, wheels: WheelSpeeds) -> Twist {
        let r = self.cfg.wheel_radius_m;
        Twist {
            v: r * (wheels.left + wheels.right) / 2.0,
            omega: r * (wheels.right - wheels.left) / self.cfg.track_width_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wheel_speeds_match_the_paper_formula() {
        let s = SkidSteer::new(SkidSteerConfig::default()).unwrap();
        let w = s.wheel_speeds(Twist::new(0.5, 0.5));
        assert!((w.left - (0.5 - 0.5 * 0.291) / 0.165).abs() < 1e-12);
        assert!((w.right - (0.5 + 0.5 * 0.291) / 0.165).abs() < 1e-12);
        let back = s.twist(w);
        assert!((back.v - 0.5).abs() < 1e-12 && (back.omega - 0.5).abs() < 1e-12);
        // Turning in place spins the sides in opposite directions.
        let spin = s.wheel_speeds(Twist::new(0.0, 1.0));
        assert!((spin.left + spin.right).abs() < 1e-12 && spin.right > 0.0);
    }

    #[test]
    fn rejects_zero_radius() {
        let cfg = SkidSteerConfig {
            wheel_radius_m: 0.0,
            ..SkidSteerConfig::default()
        };
        assert_eq!(SkidSteer::new(cfg).unwrap_err().parameter, "wheel_radius_m");
    }
}
