//! One row of the paper's public JSONL (`anomaly_metrics_chunk*.jsonl`, `docs/conventions.md#log-formats`).

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::{ActionKind, HeadMetrics};

/// `{episode_id, step, action_name, action_prob, agent_x, agent_y, agent_z, metrics_per_head}`.
/// Positions are Habitat coordinates (y up) taken after the first primitive of the step's action.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct HivlaRow {
    /// A string in the paper's files; integers are accepted too.
    pub episode_id: serde_json::Value,
    /// 0-based VLA step.
    pub step: usize,
    /// STOP, MOVE_FORWARD, TURN_LEFT or TURN_RIGHT.
    pub action_name: ActionKind,
    /// Probability of the action token, or null.
    #[serde(default)]
    pub action_prob: Option<f64>,
    pub agent_x: f64,
    pub agent_y: f64,
    pub agent_z: f64,
    /// `{"l,h": {e_system, s_peak, entropy_list}}`.
    #[serde(default)]
    pub metrics_per_head: BTreeMap<String, HeadMetrics>,
}

impl HivlaRow {
    /// The episode id as a string (integers in decimal).
    pub fn episode_key(&self) -> Option<String> {
        match &self.episode_id {
            serde_json::Value::String(s) => Some(s.clone()),
            serde_json::Value::Number(n) => Some(n.to_string()),
            _ => None,
        }
    }
}
