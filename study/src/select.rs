//! Head selection (§3.3): H_tmp candidates by I_diag over ideal episodes (`docs/method.md#candidates-by-i_diag`), then H_nav by
//! Cohen's d of the current-frame `s_peak` between normal and anomaly steps, with the elbow rule
//! for K (`docs/method.md#choosing-k-with-the-elbow-rule`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::labels::GtLabel;
use navheads_heads::log::LoggedEpisode;
use navheads_heads::scores::alignment_scores;
use navheads_heads::stats::{RunningStats, cohens_d};
use navheads_heads::{HeadId, config::head_str};

/// Share of ranked heads kept as H_tmp candidates (`RATIO` = 0.1, `docs/method.md#candidates-by-i_diag`): 102 of 1,024.
pub const HTMP_TOP_RATIO: f64 = 0.1;
/// Episodes with SPL at or above this are "ideal" (`SPL_THRESHOLD` = 1.0, `docs/method.md#candidates-by-i_diag`).
pub const IDEAL_SPL: f64 = 1.0;
/// Length of the H_nav list (`head_importance.csv` keeps the top 20, `docs/method.md#ranking-by-cohens-d`).
pub const TOP_HEADS: usize = 20;
/// Elbow rule: a head whose share of the cumulative d is above this (%) extends K (`docs/method.md#choosing-k-with-the-elbow-rule`).
pub const ELBOW_EXTEND_PCT: f64 = 25.0;
/// Elbow rule: the scan stops at the first share below this (%) (`docs/method.md#choosing-k-with-the-elbow-rule`).
pub const ELBOW_STOP_PCT: f64 = 15.0;

/// One head's mean I_diag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HtmpEntry {
    /// The head, `"l,h"`.
    #[serde(with = "head_str")]
    pub head: HeadId,
    /// Mean of the per-step I_diag over the steps where the head passed the gates.
    pub score: f64,
    /// Number of those steps.
    pub steps: usize,
}

/// The I_diag ranking (`htmp.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HtmpRanking {
    /// All heads seen, best first.
    pub ranking: Vec<HtmpEntry>,
    /// Ideal episodes used.
    pub episodes: usize,
    /// max(1, ⌊ratio · heads⌋): how many of `ranking` are candidates.
    pub top_k: usize,
}

impl HtmpRanking {
    /// The H_tmp candidates: the first `top_k` heads.
    pub fn candidates(&self) -> Vec<HeadId> {
        self.ranking
            .iter()
            .take(self.top_k)
            .map(|e| e.head)
            .collect()
    }
}

/// Accumulates I_diag per head over ideal episodes, one episode at a time.
#[derive(Debug, Clone, Default)]
pub struct HtmpAccumulator {
    sums: BTreeMap<HeadId, (f64, usize)>,
    episodes: usize,
}

impl HtmpAccumulator {
    /// Adds an episode if it is ideal (SPL ≥ 1); returns whether it was used. Needs matrices.
    pub fn add_episode(&mut self, ep: &LoggedEpisode) -> bool {
        if ep.spl.is_none_or(|spl| spl < IDEAL_SPL) {
            return false;
        }
        self.episodes += 1;
        for step in &ep.steps {
            for (head, obs) in &step.heads {
                if let Some(s) = obs.matrix.as_ref().and_then(alignment_scores) {
                    let e = self.sums.entry(*head).or_default();
                    e.0 += s.i_diag;
                    e.1 += 1;
                }
            }
        }
        true
    }

    /// Ranks by mean score, descending (ties by head id).
    pub fn finish(self, top_ratio: f64) -> HtmpRanking {
        let mut ranking: Vec<HtmpEntry> = self
            .sums
            .into_iter()
            .map(|(head, (sum, steps))| HtmpEntry {
                head,
                score: sum / steps as f64,
                steps,
            })
            .collect();
        ranking.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.head.cmp(&b.head)));
        let top_k = ((top_ratio * ranking.len() as f64) as usize)
            .max(1)
            .min(ranking.len());
        HtmpRanking {
            ranking,
            episodes: self.episodes,
            top_k,
        }
    }
}

/// One head's separation between phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadScore {
    /// The head, `"l,h"`.
    #[serde(with = "head_str")]
    pub head: HeadId,
    /// Cohen's d of `s_peak`, anomaly vs normal steps.
    pub d: f64,
    pub n_normal: usize,
    pub n_anomaly: usize,
    pub mean_normal: f64,
    pub mean_anomaly: f64,
}

/// The H_nav ranking (`heads.json`): `{"ranking": [{"head": "l,h", "d": …}, …], "k": K}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadRanking {
    /// The top heads by d, best first (at most [`TOP_HEADS`]).
    pub ranking: Vec<HeadScore>,
    /// K chosen by the elbow rule.
    pub k: usize,
}

impl HeadRanking {
    /// The ranked heads, best first (the sweep's head order).
    pub fn head_order(&self) -> Vec<HeadId> {
        self.ranking.iter().map(|h| h.head).collect()
    }
}

/// Accumulates `s_peak` per head and phase.
#[derive(Debug, Clone, Default)]
pub struct SelectionAccumulator {
    stats: BTreeMap<HeadId, [RunningStats; 2]>,
}

impl SelectionAccumulator {
    /// Adds one head's `s_peak` on a labelled step (unlabelled steps are ignored).
    pub fn add(&mut self, head: HeadId, s_peak: f64, label: GtLabel) {
        let slot = match label {
            GtLabel::Normal => 0,
            GtLabel::Anomaly => 1,
            GtLabel::Unlabelled => return,
        };
        self.stats.entry(head).or_default()[slot].push(s_peak);
    }

    /// Ranks heads seen on normal steps (as `hnav_selection.py` does) by d, keeps the top `top`,
    /// and applies the elbow rule.
    pub fn finish(self, top: usize) -> HeadRanking {
        let mut ranking: Vec<HeadScore> = self
            .stats
            .into_iter()
            .filter(|(_, [n, _])| n.count() > 0)
            .map(|(head, [n, a])| HeadScore {
                head,
                d: cohens_d(&a, &n),
                n_normal: n.count(),
                n_anomaly: a.count(),
                mean_normal: n.mean(),
                mean_anomaly: a.mean(),
            })
            .collect();
        ranking.sort_by(|a, b| b.d.total_cmp(&a.d).then(a.head.cmp(&b.head)));
        ranking.truncate(top);
        let k = elbow_k(&ranking.iter().map(|h| h.d).collect::<Vec<_>>());
        HeadRanking { ranking, k }
    }
}

/// The elbow rule (`docs/method.md#choosing-k-with-the-elbow-rule`) over d values sorted descending: walking down the list with a running sum,
/// each head whose share d_i/Σ exceeds 25 % sets K = i+1, and the walk stops at the first share
/// below 15 %. At least 1; stops when the running sum is not positive.
pub fn elbow_k(ds: &[f64]) -> usize {
    let mut cumul = 0.0;
    let mut k = 1;
    for (i, d) in ds.iter().enumerate() {
        cumul += d;
        if cumul <= 0.0 {
            break;
        }
        let pct = d / cumul * 100.0;
        if pct > ELBOW_EXTEND_PCT {
            k = i + 1;
        }
        if pct < ELBOW_STOP_PCT {
            break;
        }
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elbow_by_hand() {
        // d = 2, 1.5, 1.2, 0.4:  shares 100 %, 1.5/3.5 = 42.9 %, 1.2/4.7 = 25.5 %, 0.4/5.1 = 7.8 % (stop).
        assert_eq!(elbow_k(&[2.0, 1.5, 1.2, 0.4, 5.0]), 3);
        // d = 2, 0.5: share 0.5/2.5 = 20 %: neither extends nor stops; 0.45/2.95 = 15.3 %; 0.1/3.05 = 3.3 % stop.
        assert_eq!(elbow_k(&[2.0, 0.5, 0.45, 0.1]), 1);
        assert_eq!(elbow_k(&[]), 1);
        assert_eq!(elbow_k(&[0.0, 0.0]), 1);
    }

    #[test]
    fn ranking_uses_cohens_d_and_keeps_the_top() {
        let mut acc = SelectionAccumulator::default();
        // head (1,1): normal 1,2,3 (mean 2, var 1); anomaly 3,4,5 (mean 4, var 1): pooled 1, d = 2.
        for (v, l) in [
            (1.0, GtLabel::Normal),
            (2.0, GtLabel::Normal),
            (3.0, GtLabel::Normal),
        ] {
            acc.add((1, 1), v, l);
            acc.add((2, 2), v, l);
        }
        for v in [3.0, 4.0, 5.0] {
            acc.add((1, 1), v, GtLabel::Anomaly);
        }
        // head (2,2): anomaly 1,2,3 as normal: d = 0.
        for v in [1.0, 2.0, 3.0] {
            acc.add((2, 2), v, GtLabel::Anomaly);
        }
        acc.add((3, 3), 9.0, GtLabel::Unlabelled);
        let r = acc.finish(TOP_HEADS);
        assert_eq!(r.head_order(), vec![(1, 1), (2, 2)]);
        assert!((r.ranking[0].d - 2.0).abs() < 1e-12);
        assert_eq!(r.ranking[1].d, 0.0);
        assert_eq!(r.k, 1);
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["ranking"][0]["head"], "1,1");
    }
}
