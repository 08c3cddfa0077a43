//! The detector's configuration (K heads, W, P, τ): one type for the wire, the config files and the
//! detector itself (`docs/method.md#the-detector`).

use serde::{Deserialize, Serialize};

/// A head as (layer, head), both 0-based, as in the paper's "[L, H]"; `[l, h]` in JSON.
pub type HeadId = (usize, usize);

/// The heads the paper deploys on NaVILA-8B (arXiv 2603.13782, supplementary table "Deviation
/// Detection Selected Heads ([L, H])"). The paper's code ships no head list, so these are the
/// paper's numbers, not a code default.
pub const PAPER_HEADS: [HeadId; 3] = [(21, 12), (16, 1), (14, 1)];
/// W of the paper's ablation centre (Fig. 7 caption and supplementary table).
pub const PAPER_WINDOW: usize = 10;
/// P of the paper's ablation centre (same sources).
pub const PAPER_PATIENCE: usize = 9;
/// τ of the paper's ablation centre (same sources).
pub const PAPER_THRESHOLD: f64 = 0.95;

/// Which side of τ counts as suspicious.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// R_t > τ: attention disperses relative to recent history (the paper's reading of Eq. 5).
    #[default]
    Above,
    /// R_t < τ: attention sharpens relative to recent history.
    Below,
}

impl Direction {
    /// Whether R_t is on the suspicious side of τ; strict, as the paper's grid search compares.
    #[inline]
    pub fn holds(self, r_t: f64, tau: f64) -> bool {
        match self {
            Direction::Above => r_t > tau,
            Direction::Below => r_t < tau,
        }
    }

    /// ">" or "<", for tables.
    pub fn symbol(self) -> &'static str {
        match self {
            Direction::Above => ">",
            Direction::Below => "<",
        }
    }
}

/// A configuration field out of range; `field` is its wire name (`window`, `heads`, …).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid config field `{field}`: {message}")]
pub struct FieldError {
    pub field: &'static str,
    pub message: String,
}

impl FieldError {
    pub fn new(field: &'static str, message: impl Into<String>) -> Self {
        FieldError {
            field,
            message: message.into(),
        }
    }
}

/// The detector's settings:
/// `{"heads": [[l,h],…], "window": W, "patience": P, "threshold": τ, "direction"?: "above"|"below"}`.
///
/// Deserializing does not validate; [`DetectorConfig::validate`] does (the detector and the config
/// loader call it; the server adds the checks that need the model's shape).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DetectorConfig {
    /// H_nav: the heads whose entropy is averaged into E_t, as `[layer, head]` pairs (0-based);
    /// K = their number. Default: the paper's [21,12], [16,1], [14,1] for NaVILA-8B.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<[usize; 2]>))]
    pub heads: Vec<HeadId>,
    /// W: number of past E values in the rolling mean of Eq. 5, VLA steps. Default 10.
    pub window: usize,
    /// P: consecutive suspicious steps before the alarm fires, VLA steps. Default 9.
    pub patience: usize,
    /// τ: threshold on R_t (dimensionless ratio, ≥ 0). Default 0.95.
    pub threshold: f64,
    /// Which side of τ is suspicious; `above` when omitted. The paper's code derives the direction
    /// from data per (K, W) but never stores it; Eq. 5's text ("a high R_t indicates a sudden
    /// dispersion") and Fig. 7c (EDR and FER fall as τ rises past 1.0) both mean `above`.
    #[serde(default)]
    pub direction: Direction,
}

impl Default for DetectorConfig {
    /// The paper's ablation centre: K = 3 heads [21,12], [16,1], [14,1], W = 10, P = 9, τ = 0.95, above.
    fn default() -> Self {
        DetectorConfig {
            heads: PAPER_HEADS.to_vec(),
            window: PAPER_WINDOW,
            patience: PAPER_PATIENCE,
            threshold: PAPER_THRESHOLD,
            direction: Direction::Above,
        }
    }
}

impl DetectorConfig {
    /// The field names of the wire form, for loaders that refuse unknown keys.
    pub const FIELDS: [&'static str; 5] = ["heads", "window", "patience", "threshold", "direction"];

    /// Checks every field; the error names the field (`heads`, `window`, `patience`, `threshold`).
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.heads.is_empty() {
            return Err(FieldError::new("heads", "needs at least one [layer, head]"));
        }
        for (i, h) in self.heads.iter().enumerate() {
            if self.heads[..i].contains(h) {
                return Err(FieldError::new(
                    "heads",
                    format!("head [{}, {}] is listed twice", h.0, h.1),
                ));
            }
        }
        if self.window == 0 {
            return Err(FieldError::new("window", "must be at least 1 step"));
        }
        if self.patience == 0 {
            return Err(FieldError::new("patience", "must be at least 1 step"));
        }
        // τ = 0 is allowed: with `above` every scored step is suspicious, the way to force an alarm.
        if !self.threshold.is_finite() || self.threshold < 0.0 {
            return Err(FieldError::new(
                "threshold",
                format!("must be a finite ratio ≥ 0, got {}", self.threshold),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_form_round_trips_and_defaults_direction() {
        let cfg: DetectorConfig = serde_json::from_str(
            r#"{"heads": [[21,12],[16,1]], "window": 5, "patience": 2, "threshold": 1.02}"#,
        )
        .unwrap();
        assert_eq!(cfg.direction, Direction::Above);
        assert_eq!(cfg.heads, vec![(21, 12), (16, 1)]);
        let json = serde_json::to_value(&cfg).unwrap();
        assert_eq!(json["heads"], serde_json::json!([[21, 12], [16, 1]]));
        assert_eq!(json["direction"], "above");
        let below: DetectorConfig = serde_json::from_str(
            r#"{"heads": [[21, 12]], "window": 10, "patience": 9, "threshold": 0.95, "direction": "below"}"#,
        )
        .unwrap();
        assert_eq!(below.direction, Direction::Below);
    }

    #[test]
    fn validation_names_the_field() {
        let base = DetectorConfig::default();
        assert!(base.validate().is_ok());
        let cases: [(DetectorConfig, &str); 5] = [
            (
                DetectorConfig {
                    heads: vec![],
                    ..base.clone()
                },
                "heads",
            ),
            (
                DetectorConfig {
                    heads: vec![(1, 1), (1, 1)],
                    ..base.clone()
                },
                "heads",
            ),
            (
                DetectorConfig {
                    window: 0,
                    ..base.clone()
                },
                "window",
            ),
            (
                DetectorConfig {
                    patience: 0,
                    ..base.clone()
                },
                "patience",
            ),
            (
                DetectorConfig {
                    threshold: f64::NAN,
                    ..base.clone()
                },
                "threshold",
            ),
        ];
        for (cfg, field) in cases {
            assert_eq!(cfg.validate().unwrap_err().field, field);
        }
    }

    #[test]
    fn direction_is_strict() {
        assert!(Direction::Above.holds(1.0, 0.95) && !Direction::Above.holds(0.95, 0.95));
        assert!(Direction::Below.holds(0.9, 0.95) && !Direction::Below.holds(0.95, 0.95));
    }
}
