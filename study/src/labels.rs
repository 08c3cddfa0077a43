//! Ground-truth phase labels (§3.2; `docs/conventions.md#phase-labeler-details`): waypoint tracking, Δd, the one-way state machine with
//! patience, truncation, episode categories, and the `labels.jsonl` file.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::StudyError;
use navheads_heads::ActionKind;

/// P_gt of the labeler: consecutive deviated (or, in 𝒜, on-track) steps that switch state (`docs/conventions.md#phase-labeler-details`).
pub const LABEL_PATIENCE: usize = 3;
/// Δd above this (metres) marks a step deviated (0.0, `docs/conventions.md#phase-labeler-details`).
pub const DIST_DELTA_THRESHOLD_M: f64 = 0.0;

/// The labeler's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LabelerConfig {
    /// P_gt: consecutive steps that switch the state machine, steps. Default 3.
    pub patience: usize,
    /// Δd threshold for "deviated", metres. Default 0.0.
    pub dist_delta_threshold: f64,
}

impl Default for LabelerConfig {
    fn default() -> Self {
        LabelerConfig {
            patience: LABEL_PATIENCE,
            dist_delta_threshold: DIST_DELTA_THRESHOLD_M,
        }
    }
}

impl LabelerConfig {
    /// `patience` ≥ 1, `dist_delta_threshold` finite.
    pub fn validate(&self) -> Result<(), StudyError> {
        if self.patience == 0 {
            return Err(StudyError::config("patience", "must be at least 1 step"));
        }
        if !self.dist_delta_threshold.is_finite() {
            return Err(StudyError::config("dist_delta_threshold", "must be finite"));
        }
        Ok(())
    }
}

/// A step's ground truth. Serialized as 0 (normal), 1 (anomaly) or −1 (unlabelled: a rotation in
/// the normal phase, or a step at or after the truncation point).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GtLabel {
    Normal,
    Anomaly,
    Unlabelled,
}

impl GtLabel {
    /// 0, 1 or −1.
    pub fn code(self) -> i8 {
        match self {
            GtLabel::Normal => 0,
            GtLabel::Anomaly => 1,
            GtLabel::Unlabelled => -1,
        }
    }
}

impl Serialize for GtLabel {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_i8(self.code())
    }
}

impl<'de> Deserialize<'de> for GtLabel {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match i8::deserialize(d)? {
            0 => Ok(GtLabel::Normal),
            1 => Ok(GtLabel::Anomaly),
            -1 => Ok(GtLabel::Unlabelled),
            other => Err(serde::de::Error::custom(format!(
                "gt_label {other} is not 0, 1 or -1"
            ))),
        }
    }
}

/// The three episode categories of §3.2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeCategory {
    OnlyNormal,
    OnlyAnomaly,
    NormalToAnomaly,
}

impl EpisodeCategory {
    /// The labeler's rule (`docs/conventions.md#episode-categories`): no anomaly → only_normal; the first anomaly among the labelled
    /// steps at index ≤ 1 → only_anomaly; otherwise normal_to_anomaly. (`grid_search.py` re-derives
    /// the category from the set of labels instead (`docs/conventions.md#episode-categories`); EDR and FER only use "has an anomaly",
    /// which both agree on, so we keep this one everywhere.)
    pub fn from_labels(labels: impl IntoIterator<Item = GtLabel>) -> Self {
        let first = labels
            .into_iter()
            .filter(|l| *l != GtLabel::Unlabelled)
            .position(|l| l == GtLabel::Anomaly);
        match first {
            None => EpisodeCategory::OnlyNormal,
            Some(i) if i <= 1 => EpisodeCategory::OnlyAnomaly,
            Some(_) => EpisodeCategory::NormalToAnomaly,
        }
    }

    /// "N", "A" or "N→A".
    pub fn short(self) -> &'static str {
        match self {
            EpisodeCategory::OnlyNormal => "N",
            EpisodeCategory::OnlyAnomaly => "A",
            EpisodeCategory::NormalToAnomaly => "N→A",
        }
    }
}

/// Waypoint-tracking numbers of one step (§3.2 (i)–(ii)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepProgress {
    /// Index of the target waypoint w*_t in the reference path (non-decreasing, starts at 1).
    pub target_wp: usize,
    /// d_t: Euclidean distance to the target, metres.
    pub dist_to_target: f64,
    /// Δd_t, metres: 0 when the target advanced or on the first step, else d_t − d_{t−1}.
    pub dist_delta: f64,
    /// The target index moved forward on this step.
    pub advanced: bool,
    /// Δd_t > threshold.
    pub is_deviated: bool,
}

/// The labeler's output for one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeLabels {
    /// One label per input step.
    pub labels: Vec<GtLabel>,
    /// One progress record per input step.
    pub progress: Vec<StepProgress>,
    /// The category from the labelled steps.
    pub category: EpisodeCategory,
    /// Index of the first dropped step when P on-track steps in 𝒜 truncated the episode.
    pub truncated_at: Option<usize>,
}

/// Labels one trajectory: `steps[t]` = (action of step t, agent position after it), in the frame
/// of `reference_path` (any frame works as long as both agree; distances are 3-D).
///
/// The labeler of `docs/conventions.md#phase-labeler-details`, in order: the target starts at waypoint 1 (or the last one for 1-point paths) and moves to
/// the nearest waypoint at or after it (strictly closer wins); in 𝒩 rotations are skipped, an
/// on-track step flushes the pending deviated steps as 0, and the P-th consecutive deviated step
/// switches to 𝒜 labelling all pending ones 1; in 𝒜 rotations and deviated steps are 1 (flushing
/// pending on-track steps as 1), and P consecutive on-track steps (STOP included) truncate the
/// episode there. Leftovers at the end: pending deviated steps in 𝒩 are 0, pending on-track in 𝒜 are 1.
pub fn label_episode(
    reference_path: &[[f64; 3]],
    steps: &[(ActionKind, [f64; 3])],
    cfg: &LabelerConfig,
) -> Result<EpisodeLabels, StudyError> {
    cfg.validate()?;
    if reference_path.is_empty() {
        return Err(StudyError::Data("reference path is empty".into()));
    }
    let progress = track_progress(reference_path, steps, cfg.dist_delta_threshold);
    let mut labels = vec![GtLabel::Unlabelled; steps.len()];
    let mut in_anomaly = false;
    let mut pending: Vec<usize> = Vec::new();
    let mut truncated_at = None;
    for (i, ((action, _), prog)) in steps.iter().zip(&progress).enumerate() {
        let rotation = action.is_rotation();
        let deviated = prog.is_deviated;
        if in_anomaly {
            if rotation || deviated {
                pending.drain(..).for_each(|p| labels[p] = GtLabel::Anomaly);
                labels[i] = GtLabel::Anomaly;
            } else {
                pending.push(i);
                if pending.len() == cfg.patience {
                    truncated_at = Some(pending[0]);
                    pending.clear();
                    break;
                }
            }
        } else if rotation {
            continue;
        } else if !deviated {
            pending.drain(..).for_each(|p| labels[p] = GtLabel::Normal);
            labels[i] = GtLabel::Normal;
        } else {
            pending.push(i);
            if pending.len() == cfg.patience {
                in_anomaly = true;
                pending.drain(..).for_each(|p| labels[p] = GtLabel::Anomaly);
            }
        }
    }
    let leftover = if in_anomaly {
        GtLabel::Anomaly
    } else {
        GtLabel::Normal
    };
    pending.into_iter().for_each(|p| labels[p] = leftover);
    let category = EpisodeCategory::from_labels(labels.iter().copied());
    Ok(EpisodeLabels {
        labels,
        progress,
        category,
        truncated_at,
    })
}

/// Target tracking and Δd for every step (rotations included, `docs/conventions.md#phase-labeler-details`), `compute_step_metrics`.
fn track_progress(
    path: &[[f64; 3]],
    steps: &[(ActionKind, [f64; 3])],
    threshold: f64,
) -> Vec<StepProgress> {
    let mut target = 1usize.min(path.len() - 1);
    let mut prev_dist: Option<f64> = None;
    steps
        .iter()
        .map(|(_, pos)| {
            let old = target;
            let mut best = (target, distance(pos, &path[target]));
            for (j, wp) in path.iter().enumerate().skip(target + 1) {
                let d = distance(pos, wp);
                if d < best.1 {
                    best = (j, d);
                }
            }
            target = best.0;
            let advanced = target > old;
            let dist_delta = match prev_dist {
                Some(prev) if !advanced => best.1 - prev,
                _ => 0.0,
            };
            prev_dist = Some(best.1);
            StepProgress {
                target_wp: target,
                dist_to_target: best.1,
                dist_delta,
                advanced,
                is_deviated: dist_delta > threshold,
            }
        })
        .collect()
}

/// Euclidean distance in 3-D, metres.
pub fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// One row of `labels.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRow {
    /// The log's episode id.
    pub episode_id: String,
    /// The logged step index.
    pub step: usize,
    /// 0, 1 or −1.
    pub gt_label: GtLabel,
    /// The episode's category.
    pub category: EpisodeCategory,
    /// Waypoint tracking for this step.
    #[serde(flatten)]
    pub progress: StepProgress,
}

/// Writes label rows as JSONL.
pub fn write_label_rows(path: impl AsRef<Path>, rows: &[LabelRow]) -> Result<(), StudyError> {
    let path = path.as_ref();
    let file = std::fs::File::create(path).map_err(|e| StudyError::io(path, e))?;
    let mut w = std::io::BufWriter::new(file);
    for row in rows {
        let line = serde_json::to_string(row).map_err(|source| StudyError::Json {
            path: path.into(),
            line: 0,
            source,
        })?;
        writeln!(w, "{line}").map_err(|e| StudyError::io(path, e))?;
    }
    w.flush().map_err(|e| StudyError::io(path, e))
}

/// The labelled steps of a `labels.jsonl`: what head selection, the sweep and the comparison join on.
#[derive(Debug, Clone, Default)]
pub struct Labels {
    steps: HashMap<String, HashMap<usize, GtLabel>>,
    categories: HashMap<String, EpisodeCategory>,
}

impl Labels {
    /// Reads `labels.jsonl` (rows with `gt_label` −1 are kept out).
    pub fn read(path: impl AsRef<Path>) -> Result<Self, StudyError> {
        let path = path.as_ref();
        let file = std::fs::File::open(path).map_err(|e| StudyError::io(path, e))?;
        let mut labels = Labels::default();
        for (i, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(|e| StudyError::io(path, e))?;
            if line.trim().is_empty() {
                continue;
            }
            let row: LabelRow = serde_json::from_str(&line).map_err(|source| StudyError::Json {
                path: path.into(),
                line: i + 1,
                source,
            })?;
            labels.insert(&row);
        }
        Ok(labels)
    }

    /// Builds the index from rows in memory.
    pub fn from_rows<'a>(rows: impl IntoIterator<Item = &'a LabelRow>) -> Self {
        let mut labels = Labels::default();
        rows.into_iter().for_each(|r| labels.insert(r));
        labels
    }

    fn insert(&mut self, row: &LabelRow) {
        self.categories.insert(row.episode_id.clone(), row.category);
        if row.gt_label != GtLabel::Unlabelled {
            self.steps
                .entry(row.episode_id.clone())
                .or_default()
                .insert(row.step, row.gt_label);
        }
    }

    /// The control for head selection: the same labelled steps with their labels permuted among
    /// them (a ChaCha shuffle seeded by `seed`), so the counts of normal and anomaly steps and the
    /// categories stay and any link between a step's label and its attention is gone. Cohen's d of
    /// heads ranked on these labels is what selection finds by chance.
    pub fn shuffled(&self, seed: u64) -> Labels {
        self.permuted(seed, |_| 0)
    }

    /// [`Labels::shuffled`] within each step index: labels move only between steps of the same
    /// index in different episodes, so a head whose attention merely drifts with the step (as the
    /// history fills, while anomalies come late in episodes) keeps its d, and what d the real
    /// labels add beyond that is the heads' own.
    pub fn shuffled_within_step(&self, seed: u64) -> Labels {
        self.permuted(seed, |step| step)
    }

    fn permuted(&self, seed: u64, stratum: impl Fn(usize) -> usize) -> Labels {
        use rand::SeedableRng;
        use rand::seq::SliceRandom;
        let mut keys: Vec<(usize, &String, usize)> = self
            .steps
            .iter()
            .flat_map(|(e, steps)| steps.keys().map(move |&t| (e, t)))
            .map(|(e, t)| (stratum(t), e, t))
            .collect();
        keys.sort();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut out = Labels {
            steps: HashMap::new(),
            categories: self.categories.clone(),
        };
        for group in keys.chunk_by(|a, b| a.0 == b.0) {
            let mut values: Vec<GtLabel> =
                group.iter().map(|&(_, e, t)| self.steps[e][&t]).collect();
            values.shuffle(&mut rng);
            for (&(_, e, t), label) in group.iter().zip(values) {
                out.steps.entry(e.clone()).or_default().insert(t, label);
            }
        }
        out
    }

    /// The label of a logged step, `None` when unlabelled or unknown.
    pub fn get(&self, episode_id: &str, step: usize) -> Option<GtLabel> {
        self.steps.get(episode_id)?.get(&step).copied()
    }

    /// The category of an episode.
    pub fn category(&self, episode_id: &str) -> Option<EpisodeCategory> {
        self.categories.get(episode_id).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(episode: &str, step: usize, label: GtLabel) -> LabelRow {
        LabelRow {
            episode_id: episode.into(),
            step,
            gt_label: label,
            category: EpisodeCategory::NormalToAnomaly,
            progress: StepProgress {
                target_wp: 1,
                dist_to_target: 1.0,
                dist_delta: 0.0,
                advanced: false,
                is_deviated: false,
            },
        }
    }

    #[test]
    fn shuffled_labels_keep_the_counts_and_move_the_labels() {
        let rows: Vec<_> = (0..200)
            .map(|t| {
                let label = match t % 10 {
                    0..=2 => GtLabel::Anomaly,
                    9 => GtLabel::Unlabelled,
                    _ => GtLabel::Normal,
                };
                row(if t < 100 { "a" } else { "b" }, t, label)
            })
            .collect();
        let labels = Labels::from_rows(&rows);
        let count = |l: &Labels, want: GtLabel| {
            rows.iter()
                .filter(|r| l.get(&r.episode_id, r.step) == Some(want))
                .count()
        };
        let shuffled = labels.shuffled(7);
        for want in [GtLabel::Normal, GtLabel::Anomaly] {
            assert_eq!(count(&labels, want), count(&shuffled, want));
        }
        // Unlabelled steps stay unlabelled; the labelled ones get other labels in places.
        assert!(
            rows.iter()
                .all(|r| (labels.get(&r.episode_id, r.step).is_none())
                    == (shuffled.get(&r.episode_id, r.step).is_none()))
        );
        let moved = rows
            .iter()
            .filter(|r| labels.get(&r.episode_id, r.step) != shuffled.get(&r.episode_id, r.step))
            .count();
        assert!(moved > 20, "{moved} labels moved");
        assert_eq!(shuffled.category("a"), labels.category("a"));
        // Seeded: the same seed, the same permutation; another seed, another.
        let again = labels.shuffled(7);
        let other = labels.shuffled(8);
        let same = |x: &Labels, y: &Labels| {
            rows.iter()
                .all(|r| x.get(&r.episode_id, r.step) == y.get(&r.episode_id, r.step))
        };
        assert!(same(&shuffled, &again));
        assert!(!same(&shuffled, &other));

        // Within a step: every step index keeps its own counts of each label.
        let rows: Vec<_> = (0..40)
            .flat_map(|e| {
                (0..6).map(move |t| {
                    let label = if t >= 3 && e % 2 == 0 {
                        GtLabel::Anomaly
                    } else {
                        GtLabel::Normal
                    };
                    row(&format!("e{e}"), t, label)
                })
            })
            .collect();
        let labels = Labels::from_rows(&rows);
        let within = labels.shuffled_within_step(3);
        for t in 0..6 {
            let at = |l: &Labels| {
                rows.iter()
                    .filter(|r| {
                        r.step == t && l.get(&r.episode_id, r.step) == Some(GtLabel::Anomaly)
                    })
                    .count()
            };
            assert_eq!(at(&labels), at(&within), "step {t}");
        }
        assert!(!same_rows(&rows, &labels, &within));
    }

    fn same_rows(rows: &[LabelRow], x: &Labels, y: &Labels) -> bool {
        rows.iter()
            .all(|r| x.get(&r.episode_id, r.step) == y.get(&r.episode_id, r.step))
    }
}
