//! Detector configuration in the HTTP wire form, head identifiers, and the config-file loader.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::HeadsError;

/// A head as (layer, head), both 0-based, as in the paper's "[L, H]".
pub type HeadId = (usize, usize);

/// The heads the paper deploys (supplementary table "Deviation Detection Selected Heads ([L, H])").
/// Its public code ships no head list (§0.2), so these are the paper's numbers, not a code default.
pub const PAPER_HEADS: [HeadId; 3] = [(21, 12), (16, 1), (14, 1)];
/// W of the paper's ablation centre (Fig. 7 caption, supplementary table; CLI default `ab_w` in §0.2).
pub const PAPER_WINDOW: usize = 10;
/// P of the paper's ablation centre (same sources).
pub const PAPER_PATIENCE: usize = 9;
/// τ of the paper's ablation centre (same sources).
pub const PAPER_THRESHOLD: f64 = 0.95;

/// `"l,h"`: the head key of the paper's `metrics_per_head` and of our logs.
pub fn head_key(head: HeadId) -> String {
    format!("{},{}", head.0, head.1)
}

/// Parses `"l,h"` (spaces allowed around the numbers).
pub fn parse_head_key(key: &str) -> Result<HeadId, HeadsError> {
    let bad = || HeadsError::Data(format!("head key {key:?} is not \"layer,head\""));
    let (l, h) = key.split_once(',').ok_or_else(bad)?;
    Ok((
        l.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    ))
}

/// Parses the command-line list form `"21:12,16:1,14:1"` (LAYER:HEAD pairs, 0-based); empty
/// entries are skipped, so `""` is the empty list.
pub fn parse_head_list(text: &str) -> Result<Vec<HeadId>, HeadsError> {
    text.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|pair| {
            let bad = || HeadsError::Data(format!("head {pair:?} is not LAYER:HEAD (e.g. 21:12)"));
            let (l, h) = pair.split_once(':').ok_or_else(bad)?;
            Ok((
                l.trim().parse().map_err(|_| bad())?,
                h.trim().parse().map_err(|_| bad())?,
            ))
        })
        .collect()
}

/// Serde adapter that writes a [`HeadId`] as `"l,h"` (the form of `heads.json` and `htmp.json`).
pub mod head_str {
    use super::{HeadId, head_key, parse_head_key};
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(head: &HeadId, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&head_key(*head))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<HeadId, D::Error> {
        let key = String::deserialize(d)?;
        parse_head_key(&key).map_err(serde::de::Error::custom)
    }
}

/// Which side of τ counts as suspicious.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// R_t > τ: attention disperses relative to recent history (the reading of Eq. 5 in §3.4).
    #[default]
    Above,
    /// R_t < τ: attention sharpens relative to recent history.
    Below,
}

impl Direction {
    /// Whether R_t is on the suspicious side of τ (strict, as `grid_search.py`).
    #[inline]
    pub fn holds(self, r_t: f64, tau: f64) -> bool {
        match self {
            Direction::Above => r_t > tau,
            Direction::Below => r_t < tau,
        }
    }

    /// §C.5: `Above` when the anomaly mean of R_t is larger than the normal mean, else `Below`.
    pub fn from_means(normal_mean: f64, anomaly_mean: f64) -> Self {
        if anomaly_mean > normal_mean {
            Direction::Above
        } else {
            Direction::Below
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

/// The detector's settings, in exactly the wire form of the HTTP contract:
/// `{"heads": [[l,h],…], "window": W, "patience": P, "threshold": τ, "direction"?: "above"|"below"}`.
///
/// Deserializing does not validate; [`DetectorConfig::validate`] does, and [`crate::Detector::new`]
/// and [`DetectorConfig::from_json_file`] call it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorConfig {
    /// H_nav: the heads whose entropy is averaged into E_t, as (layer, head). Default: the paper's
    /// [21,12], [16,1], [14,1] for NaVILA-8B (supplementary table).
    pub heads: Vec<HeadId>,
    /// W: number of past E values in the rolling mean of Eq. 5, in VLA steps. Default 10.
    pub window: usize,
    /// P: consecutive suspicious steps before the alarm, in VLA steps. Default 9.
    pub patience: usize,
    /// τ: threshold on R_t (dimensionless ratio, ≥ 0). Default 0.95.
    pub threshold: f64,
    /// Which side of τ is suspicious. Default `above`: the paper's code derives the direction from
    /// data per (K, W) (§C.5) but never stores it; Eq. 5's text ("a high R_t indicates a sudden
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
    /// Checks every field; the error names the field (`heads`, `window`, `patience`, `threshold`).
    pub fn validate(&self) -> Result<(), HeadsError> {
        if self.heads.is_empty() {
            return Err(HeadsError::config(
                "heads",
                "needs at least one [layer, head]",
            ));
        }
        for (i, h) in self.heads.iter().enumerate() {
            if self.heads[..i].contains(h) {
                return Err(HeadsError::config(
                    "heads",
                    format!("head [{}, {}] is listed twice", h.0, h.1),
                ));
            }
        }
        if self.window == 0 {
            return Err(HeadsError::config("window", "must be at least 1 step"));
        }
        if self.patience == 0 {
            return Err(HeadsError::config("patience", "must be at least 1 step"));
        }
        // τ = 0 is allowed: with `above` every scored step is suspicious, the way to force an alarm.
        if !self.threshold.is_finite() || self.threshold < 0.0 {
            return Err(HeadsError::config(
                "threshold",
                format!("must be a finite ratio ≥ 0, got {}", self.threshold),
            ));
        }
        Ok(())
    }

    /// Loads and validates a config from JSON: either the wire form above, or the `best_config.json`
    /// that `navheads study sweep` writes (and the paper's own, `{K, W, P, tau, heads, …}`, whose
    /// missing `direction` defaults to `above`). From a best config the first `K` heads are used.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, HeadsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| HeadsError::io(path, e))?;
        Self::from_json_str(&text).map_err(|e| match e {
            HeadsError::Json { line, source, .. } => HeadsError::Json {
                path: path.into(),
                line,
                source,
            },
            other => other,
        })
    }

    /// [`DetectorConfig::from_json_file`] on a string (errors carry an empty path).
    pub fn from_json_str(text: &str) -> Result<Self, HeadsError> {
        let json_err = |source| HeadsError::Json {
            path: Default::default(),
            line: 0,
            source,
        };
        let value: serde_json::Value = serde_json::from_str(text).map_err(json_err)?;
        let cfg = if value.get("W").is_some() || value.get("tau").is_some() {
            let best: BestConfigFile = serde_json::from_value(value).map_err(json_err)?;
            best.into_config()?
        } else {
            serde_json::from_value(value).map_err(json_err)?
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The fields of a best-config file that a detector needs; everything else in it is ignored.
#[derive(Deserialize)]
struct BestConfigFile {
    #[serde(rename = "K")]
    k: Option<usize>,
    #[serde(rename = "W")]
    w: usize,
    #[serde(rename = "P")]
    p: usize,
    tau: f64,
    heads: Vec<HeadSpec>,
    #[serde(default)]
    direction: Option<Direction>,
}

/// Heads appear as `[l, h]` (ours and the paper's best_config) or `"l,h"` (its head_order).
#[derive(Deserialize)]
#[serde(untagged)]
enum HeadSpec {
    Pair(usize, usize),
    Key(String),
}

impl BestConfigFile {
    fn into_config(self) -> Result<DetectorConfig, HeadsError> {
        let mut heads = Vec::with_capacity(self.heads.len());
        for h in self.heads {
            heads.push(match h {
                HeadSpec::Pair(l, h) => (l, h),
                HeadSpec::Key(k) => {
                    parse_head_key(&k).map_err(|e| HeadsError::config("heads", e.to_string()))?
                }
            });
        }
        if let Some(k) = self.k {
            if k > heads.len() {
                return Err(HeadsError::config(
                    "K",
                    format!("K = {k} but only {} heads are listed", heads.len()),
                ));
            }
            heads.truncate(k);
        }
        Ok(DetectorConfig {
            heads,
            window: self.w,
            patience: self.p,
            threshold: self.tau,
            direction: self.direction.unwrap_or_default(),
        })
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
            match cfg.validate() {
                Err(HeadsError::Config { field: f, .. }) => assert_eq!(f, field),
                other => panic!("expected error on {field}, got {other:?}"),
            }
        }
    }

    #[test]
    fn loads_best_config_forms() {
        let ours = r#"{"K": 2, "W": 7, "P": 3, "tau": 0.97, "direction": "below",
                       "heads": [[3,4],[5,6],[7,8]], "EDR": 0.5, "FER": 0.07, "Gap": 0.43}"#;
        let cfg = DetectorConfig::from_json_str(ours).unwrap();
        assert_eq!(cfg.heads, vec![(3, 4), (5, 6)]);
        assert_eq!(
            (cfg.window, cfg.patience, cfg.threshold, cfg.direction),
            (7, 3, 0.97, Direction::Below)
        );
        let paper = r#"{"K": 1, "W": 10, "P": 9, "tau": 0.95, "heads": ["21,12"], "EDR": null}"#;
        let cfg = DetectorConfig::from_json_str(paper).unwrap();
        assert_eq!((cfg.heads[0], cfg.direction), ((21, 12), Direction::Above));
        assert!(
            DetectorConfig::from_json_str(
                r#"{"K": 4, "W": 1, "P": 1, "tau": 1.0, "heads": [[1,1]]}"#
            )
            .is_err()
        );
        assert!(
            DetectorConfig::from_json_str(
                r#"{"heads": [[1,1]], "window": 0, "patience": 1, "threshold": 1.0}"#
            )
            .is_err()
        );
    }

    #[test]
    fn head_keys() {
        assert_eq!(head_key((21, 12)), "21,12");
        assert_eq!(parse_head_key(" 3, 4").unwrap(), (3, 4));
        assert!(parse_head_key("3;4").is_err());
    }

    #[test]
    fn head_lists_parse_and_bad_pairs_are_named() {
        assert_eq!(
            parse_head_list("21:12,16:1, 14:1").unwrap(),
            vec![(21, 12), (16, 1), (14, 1)]
        );
        assert!(parse_head_list("").unwrap().is_empty());
        assert!(
            parse_head_list("21-12")
                .unwrap_err()
                .to_string()
                .contains("21-12")
        );
        assert!(
            parse_head_list("a:1")
                .unwrap_err()
                .to_string()
                .contains("a:1")
        );
    }
}
