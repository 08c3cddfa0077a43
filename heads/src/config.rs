//! Head identifiers and keys, and the detector config-file loader (the type is `navheads-api`'s
//! [`DetectorConfig`]).

use std::path::Path;

use serde::Deserialize;

use crate::{DetectorConfig, Direction, HeadId, HeadsError};

/// `"l,h"`: the head key of the paper's `metrics_per_head` and of our logs.
pub fn head_key(head: HeadId) -> String {
    format!("{},{}", head.0, head.1)
}

/// Parses `"l,h"` (spaces allowed around the numbers).
pub fn parse_head_key(key: &str) -> Result<HeadId, HeadsError> {
    split_pair(key, ',').ok_or_else(|| HeadsError::HeadKey { key: key.into() })
}

/// `"a<sep>b"` as two integers, spaces allowed around them.
fn split_pair(text: &str, sep: char) -> Option<HeadId> {
    let (l, h) = text.split_once(sep)?;
    Some((l.trim().parse().ok()?, h.trim().parse().ok()?))
}

/// Parses the command-line list form `"21:12,16:1,14:1"` (LAYER:HEAD pairs, 0-based); empty
/// entries are skipped, so `""` is the empty list.
pub fn parse_head_list(text: &str) -> Result<Vec<HeadId>, HeadsError> {
    text.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|entry| {
            split_pair(entry, ':').ok_or_else(|| HeadsError::HeadList {
                entry: entry.into(),
            })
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

/// The detector config files this crate reads (`navheads serve --detector`, `--detector` of the
/// study and benches).
pub trait DetectorConfigFile: Sized {
    /// Loads and validates a config from JSON: either the wire form, or the `best_config.json`
    /// that `navheads study sweep` writes (and the paper's own, `{K, W, P, tau, heads, …}`, whose
    /// missing `direction` defaults to `above`). From a best config the first `K` heads are used.
    /// Unknown keys in the wire form are refused (a typo in a file is an error, not a default).
    fn from_json_file(path: impl AsRef<Path>) -> Result<Self, HeadsError>;

    /// [`DetectorConfigFile::from_json_file`] on a string (errors carry an empty path).
    fn from_json_str(text: &str) -> Result<Self, HeadsError>;
}

impl DetectorConfigFile for DetectorConfig {
    fn from_json_file(path: impl AsRef<Path>) -> Result<Self, HeadsError> {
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

    fn from_json_str(text: &str) -> Result<Self, HeadsError> {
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
            if let Some(key) = value.as_object().and_then(|o| {
                o.keys()
                    .find(|k| !DetectorConfig::FIELDS.contains(&k.as_str()))
            }) {
                return Err(HeadsError::config(
                    "detector",
                    format!(
                        "unknown field `{key}`, expected one of {}",
                        DetectorConfig::FIELDS.join(", ")
                    ),
                ));
            }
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
                HeadSpec::Key(k) => split_pair(&k, ',').ok_or_else(|| {
                    HeadsError::config("heads", format!("head key {k:?} is not \"layer,head\""))
                })?,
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
