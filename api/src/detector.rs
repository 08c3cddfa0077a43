//! The detector's configuration (K heads, W, P, τ): one type for the wire, the config files and the
//! detector itself (`docs/method.md#the-detector`).

use serde::de::{self, Deserializer, IgnoredAny, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};

use crate::limits::MAX_WINDOW_OR_PATIENCE;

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
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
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
    #[serde(deserialize_with = "head_pairs")]
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::heads))]
    pub heads: Vec<HeadId>,
    /// W: number of past E values in the rolling mean of Eq. 5, VLA steps, 1 ..=
    /// [`MAX_WINDOW_OR_PATIENCE`]. Default 10.
    #[serde(deserialize_with = "whole_number")]
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::window))]
    pub window: usize,
    /// P: consecutive suspicious steps before the alarm fires, VLA steps, 1 ..=
    /// [`MAX_WINDOW_OR_PATIENCE`]. Default 9.
    #[serde(deserialize_with = "whole_number")]
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::patience))]
    pub patience: usize,
    /// τ: threshold on R_t (dimensionless ratio, ≥ 0). Default 0.95.
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::schema::threshold))]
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

    /// Checks every field that needs no model (at least one head and none twice, W and P in 1 ..=
    /// [`MAX_WINDOW_OR_PATIENCE`], τ finite and ≥ 0); the error names the field (`heads`, `window`,
    /// `patience`, `threshold`).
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
        for (field, value) in [("window", self.window), ("patience", self.patience)] {
            if !(1..=MAX_WINDOW_OR_PATIENCE).contains(&value) {
                return Err(FieldError::new(
                    field,
                    format!("{value} steps, it must be 1 to {MAX_WINDOW_OR_PATIENCE}"),
                ));
            }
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

/// Reads `heads` as `[layer, head]` pairs. Serde's own tuple reader reports a longer array as
/// trailing characters, which a JSON parser classes as a syntax error; this one names the shape
/// (`invalid length 13, expected a [layer, head] pair`), so a wrong shape is a schema error of the
/// field.
fn head_pairs<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<HeadId>, D::Error> {
    struct Pair(HeadId);

    impl<'de> Deserialize<'de> for Pair {
        fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
            deserializer.deserialize_seq(PairVisitor)
        }
    }

    struct PairVisitor;

    impl<'de> Visitor<'de> for PairVisitor {
        type Value = Pair;

        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a [layer, head] pair of non-negative integers")
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Pair, A::Error> {
            let WholeNumber(layer) = seq
                .next_element()?
                .ok_or_else(|| de::Error::invalid_length(0, &self))?;
            let WholeNumber(head) = seq
                .next_element()?
                .ok_or_else(|| de::Error::invalid_length(1, &self))?;
            let mut len = 2;
            while seq.next_element::<IgnoredAny>()?.is_some() {
                len += 1;
            }
            if len != 2 {
                return Err(de::Error::invalid_length(len, &self));
            }
            Ok(Pair((layer, head)))
        }
    }

    let pairs = Vec::<Pair>::deserialize(deserializer)?;
    Ok(pairs.into_iter().map(|Pair(h)| h).collect())
}

/// A count or index: a non-negative integer, which JSON may also spell with a zero fraction (`2.0`
/// is the integer 2 to JSON Schema, so a client that writes it sends a valid document).
struct WholeNumber(usize);

impl<'de> Deserialize<'de> for WholeNumber {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct V;

        impl Visitor<'_> for V {
            type Value = WholeNumber;

            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a non-negative integer")
            }

            fn visit_u64<E: de::Error>(self, v: u64) -> Result<WholeNumber, E> {
                usize::try_from(v)
                    .map(WholeNumber)
                    .map_err(|_| E::invalid_value(de::Unexpected::Unsigned(v), &self))
            }

            fn visit_i64<E: de::Error>(self, v: i64) -> Result<WholeNumber, E> {
                u64::try_from(v)
                    .map_err(|_| E::invalid_value(de::Unexpected::Signed(v), &self))
                    .and_then(|v| self.visit_u64(v))
            }

            fn visit_f64<E: de::Error>(self, v: f64) -> Result<WholeNumber, E> {
                // Below 2^53 every integral f64 is exact, and no count here comes near it.
                if v.fract() == 0.0 && (0.0..9_007_199_254_740_992.0).contains(&v) {
                    Ok(WholeNumber(v as usize))
                } else {
                    Err(E::invalid_value(de::Unexpected::Float(v), &self))
                }
            }
        }

        deserializer.deserialize_any(V)
    }
}

fn whole_number<'de, D: Deserializer<'de>>(deserializer: D) -> Result<usize, D::Error> {
    WholeNumber::deserialize(deserializer).map(|WholeNumber(n)| n)
}

/// An optional count (absent or `null`: `None`), spelled as [`WholeNumber`] allows.
pub(crate) fn optional_whole_number<'de, D: Deserializer<'de>>(
    deserializer: D,
) -> Result<Option<u64>, D::Error> {
    Option::<WholeNumber>::deserialize(deserializer).map(|n| n.map(|WholeNumber(n)| n as u64))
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
    fn a_head_of_the_wrong_shape_is_a_schema_error_that_names_the_shape() {
        let long = format!(
            r#"{{"heads": [[{}]], "window": 5, "patience": 2, "threshold": 1.0}}"#,
            ["1"; 13].join(", ")
        );
        for (text, says) in [
            (
                long.as_str(),
                "invalid length 13, expected a [layer, head] pair",
            ),
            (
                r#"{"heads": [[1]], "window": 5, "patience": 2, "threshold": 1.0}"#,
                "invalid length 1",
            ),
            (
                r#"{"heads": [[1, -2]], "window": 5, "patience": 2, "threshold": 1.0}"#,
                "invalid value: integer `-2`, expected a non-negative integer",
            ),
        ] {
            let err = serde_json::from_str::<DetectorConfig>(text).unwrap_err();
            assert!(err.is_data(), "{text}: {err}");
            assert!(err.to_string().contains(says), "{text}: {err}");
        }
    }

    #[test]
    fn counts_may_be_written_with_a_zero_fraction_but_not_a_real_one() {
        let cfg: DetectorConfig = serde_json::from_str(
            r#"{"heads": [[1.0, 0]], "window": 198.0, "patience": 2, "threshold": 1}"#,
        )
        .unwrap();
        assert_eq!((cfg.heads[0], cfg.window, cfg.patience), ((1, 0), 198, 2));
        for bad in [
            r#""window": 2.5"#,
            r#""window": -1"#,
            r#""window": 1e300"#,
            r#""window": "3""#,
        ] {
            let text = format!(r#"{{"heads": [[1, 0]], {bad}, "patience": 2, "threshold": 1}}"#);
            let err = serde_json::from_str::<DetectorConfig>(&text).unwrap_err();
            assert!(err.is_data(), "{bad}: {err}");
            assert!(
                err.to_string().contains("a non-negative integer"),
                "{bad}: {err}"
            );
        }
    }

    #[test]
    fn window_and_patience_are_bounded() {
        let cfg = DetectorConfig {
            window: MAX_WINDOW_OR_PATIENCE,
            patience: MAX_WINDOW_OR_PATIENCE,
            ..DetectorConfig::default()
        };
        assert!(cfg.validate().is_ok());
        let err = DetectorConfig {
            patience: MAX_WINDOW_OR_PATIENCE + 1,
            ..cfg
        }
        .validate()
        .unwrap_err();
        assert_eq!(err.field, "patience");
        assert!(err.message.contains("1 to 1000"), "{}", err.message);
    }

    #[test]
    fn direction_is_strict() {
        assert!(Direction::Above.holds(1.0, 0.95) && !Direction::Above.holds(0.95, 0.95));
        assert!(Direction::Below.holds(0.9, 0.95) && !Direction::Below.holds(0.95, 0.95));
    }
}
