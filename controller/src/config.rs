//! Validation shared by every config struct: one error type that names the bad parameter.

use std::fmt::Display;

/// A config field that failed validation at construction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid {config}.{parameter} = {value}: {reason}")]
pub struct ConfigError {
    /// The config struct, e.g. `SmootherConfig`.
    pub config: &'static str,
    /// The field, e.g. `max_linear_accel`.
    pub parameter: &'static str,
    /// The rejected value, formatted.
    pub value: String,
    /// What the value must satisfy.
    pub reason: &'static str,
}

impl ConfigError {
    pub fn new(
        config: &'static str,
        parameter: &'static str,
        value: impl Display,
        reason: &'static str,
    ) -> Self {
        Self {
            config,
            parameter,
            value: value.to_string(),
            reason,
        }
    }
}

/// Checks one struct's fields; each method returns the first failure.
pub struct Check(pub &'static str);

impl Check {
    pub fn positive(&self, parameter: &'static str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(ConfigError::new(
                self.0,
                parameter,
                value,
                "must be finite and > 0",
            ))
        }
    }

    pub fn non_negative(&self, parameter: &'static str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value >= 0.0 {
            Ok(())
        } else {
            Err(ConfigError::new(
                self.0,
                parameter,
                value,
                "must be finite and >= 0",
            ))
        }
    }

    pub fn fraction(&self, parameter: &'static str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value > 0.0 && value <= 1.0 {
            Ok(())
        } else {
            Err(ConfigError::new(
                self.0,
                parameter,
                value,
                "must lie in (0, 1]",
            ))
        }
    }

    pub fn less(
        &self,
        parameter: &'static str,
        value: f64,
        bound_name: &'static str,
        bound: f64,
    ) -> Result<(), ConfigError> {
        if value < bound {
            Ok(())
        } else {
            Err(ConfigError::new(
                self.0,
                parameter,
                format!("{value} (>= {bound_name} = {bound})"),
                "must be below the named bound",
            ))
        }
    }
}
