//! The offline study as pipeline stages on plain types (§3.2–3.4; `docs/method.md`). Each stage streams the
//! logs it needs once; the `navheads study …` subcommands are a thin layer over these functions.
//!
//! label → htmp (optional, needs matrices) → select → sweep → compare → report

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::baselines::{
    BASELINE_RULE, action_failure_scores, stagnation_scores, step_count_scores, uncertainty_scores,
};
use crate::dataset::{StudySet, detect, r_t_series};
use crate::error::StudyError;
use crate::evaluate::DetectionMetrics;
use crate::labels::{EpisodeCategory, GtLabel, LabelRow, LabelerConfig, Labels, label_episode};
use crate::r2r::R2rIndex;
use crate::select::{HeadRanking, HtmpAccumulator, HtmpRanking, SelectionAccumulator};
use navheads_heads::log::LoggedEpisode;
use navheads_heads::{AlarmRule, DetectorConfig, HeadId, HeadsError};

pub use crate::report::{ReportFiles, report};
pub use crate::sweep::run_sweep as sweep;

/// Episode and step counts of a labelling run (cf. Table 1).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LabelCounts {
    pub only_normal: usize,
    pub only_anomaly: usize,
    pub normal_to_anomaly: usize,
    pub normal_steps: usize,
    pub anomaly_steps: usize,
    pub unlabelled_steps: usize,
}

/// What [`label`] returns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabelOutput {
    /// One row per logged step of every labelled episode.
    pub rows: Vec<LabelRow>,
    pub counts: LabelCounts,
    /// Log episodes whose reference path was not found (skipped, as the paper's labeler does).
    pub missing: Vec<String>,
}

/// Stage 1: labels every logged episode against its R2R reference path.
pub fn label(
    r2r: &R2rIndex,
    logs: impl IntoIterator<Item = Result<LoggedEpisode, HeadsError>>,
    cfg: &LabelerConfig,
) -> Result<LabelOutput, StudyError> {
    cfg.validate()?;
    let mut out = LabelOutput::default();
    for ep in logs {
        let ep = ep?;
        let Some(reference) = r2r
            .get(ep.reference_id())
            .filter(|r| !r.reference_path.is_empty())
        else {
            out.missing.push(ep.episode_id);
            continue;
        };
        let traj: Vec<_> = ep.steps.iter().map(|s| (s.action, s.position)).collect();
        let labelled = label_episode(&reference.reference_path, &traj, cfg).map_err(|e| {
            StudyError::Episode {
                episode: ep.episode_id.clone(),
                source: Box::new(e),
            }
        })?;
        match labelled.category {
            EpisodeCategory::OnlyNormal => out.counts.only_normal += 1,
            EpisodeCategory::OnlyAnomaly => out.counts.only_anomaly += 1,
            EpisodeCategory::NormalToAnomaly => out.counts.normal_to_anomaly += 1,
        }
        for ((s, l), p) in ep
            .steps
            .iter()
            .zip(&labelled.labels)
            .zip(&labelled.progress)
        {
            match l {
                GtLabel::Normal => out.counts.normal_steps += 1,
                GtLabel::Anomaly => out.counts.anomaly_steps += 1,
                GtLabel::Unlabelled => out.counts.unlabelled_steps += 1,
            }
            out.rows.push(LabelRow {
                episode_id: ep.episode_id.clone(),
                step: s.step,
                gt_label: *l,
                category: labelled.category,
                progress: *p,
            });
        }
    }
    Ok(out)
}

/// Stage 2 (optional): the I_diag ranking over SPL = 1 episodes; the logs must hold matrices.
pub fn htmp(
    logs: impl IntoIterator<Item = Result<LoggedEpisode, HeadsError>>,
    top_ratio: f64,
) -> Result<HtmpRanking, StudyError> {
    if !(top_ratio > 0.0 && top_ratio <= 1.0) {
        return Err(StudyError::config(
            "top_ratio",
            format!("must be in (0, 1], got {top_ratio}"),
        ));
    }
    let mut acc = HtmpAccumulator::default();
    for ep in logs {
        acc.add_episode(&ep?);
    }
    let ranking = acc.finish(top_ratio);
    if ranking.episodes == 0 {
        return Err(StudyError::Data(
            "no episode with SPL = 1 (needs summary records)".into(),
        ));
    }
    if ranking.ranking.is_empty() {
        return Err(StudyError::Data(
            "no head passed the I_diag gates: the logs hold no matrices".into(),
        ));
    }
    Ok(ranking)
}

/// Stage 3: ranks heads by Cohen's d of `s_peak` (anomaly vs normal steps), keeps the top `top`
/// (20 in the paper), and picks K by the elbow rule. `candidates` restricts the heads (e.g. H_tmp).
pub fn select(
    logs: impl IntoIterator<Item = Result<LoggedEpisode, HeadsError>>,
    labels: &Labels,
    candidates: Option<&BTreeSet<HeadId>>,
    top: usize,
) -> Result<HeadRanking, StudyError> {
    let mut acc = SelectionAccumulator::default();
    for ep in logs {
        let ep = ep?;
        for s in &ep.steps {
            let Some(label) = labels.get(&ep.episode_id, s.step) else {
                continue;
            };
            for (head, obs) in &s.heads {
                if candidates.is_none_or(|c| c.contains(head)) {
                    acc.add(*head, obs.metrics.s_peak, label);
                }
            }
        }
    }
    let ranking = acc.finish(top);
    if ranking.ranking.is_empty() {
        return Err(StudyError::Data(
            "no labelled step matched the logs (check episode ids and steps)".into(),
        ));
    }
    Ok(ranking)
}

/// Joins labelled steps with the logs over `heads` (the input of the sweep, the comparison and
/// the report). Read the logs with `ReadOptions { heads: Some(heads), .. }` to keep memory small.
pub fn study_set(
    logs: impl IntoIterator<Item = Result<LoggedEpisode, HeadsError>>,
    labels: &Labels,
    heads: &[HeadId],
) -> Result<StudySet, StudyError> {
    let mut set = StudySet::new(heads.to_vec());
    for ep in logs {
        set.push(&ep?, labels);
    }
    if set.episodes.is_empty() {
        return Err(StudyError::Data(
            "no labelled step matched the logs (check episode ids and steps)".into(),
        ));
    }
    Ok(set)
}

/// One detector's line of the comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComparisonRow {
    /// "Stagnation", "Act.Failure", "Uncertainty", "Step count" or "Ours".
    pub method: String,
    /// The rule it alarms by.
    pub rule: AlarmRule,
    /// All episodes.
    pub all: DetectionMetrics,
    /// Per category (`only_normal`, `only_anomaly`, `normal_to_anomaly`).
    pub by_category: BTreeMap<String, DetectionMetrics>,
}

/// The Table-2-style comparison: episode level over all episodes, step level (latched) on N→A.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub config: DetectorConfig,
    pub episodes: usize,
    pub steps: usize,
    pub rows: Vec<ComparisonRow>,
}

impl Comparison {
    /// Markdown table in the layout of Table 2.
    pub fn to_markdown(&self) -> String {
        let pct = |x: f64| format!("{:.1} %", 100.0 * x);
        let mut s = String::from(
            "| Method | EDR ↑ | FER ↓ | Gap ↑ | Prec. ↑ | Rec. ↑ | F1 ↑ |\n|---|---|---|---|---|---|---|\n",
        );
        for r in &self.rows {
            let step = r
                .by_category
                .get("normal_to_anomaly")
                .map(|m| m.latched)
                .unwrap_or_default();
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                r.method,
                pct(r.all.edr),
                pct(r.all.fer),
                pct(r.all.gap),
                pct(step.precision),
                pct(step.recall),
                pct(step.f1)
            );
        }
        s += &format!(
            "\nEDR/FER/Gap: all {} episodes; precision/recall/F1: labelled steps of N→A episodes, latched \
             scoring. Ours: K = {}, W = {}, P = {}, τ = {}, direction {}.\n",
            self.episodes,
            self.config.heads.len(),
            self.config.window,
            self.config.patience,
            self.config.threshold,
            self.config.direction.symbol()
        );
        s
    }
}

/// Stage 5: ours (with `config`), the three baselines and the step-count control on the same
/// labelled steps. `set` must have been built over `config.heads` (its K = all its heads).
pub fn compare(set: &StudySet, config: &DetectorConfig) -> Result<Comparison, StudyError> {
    config.validate()?;
    if set.heads != config.heads {
        return Err(StudyError::config(
            "heads",
            "the study set must be built over the config's heads, in order",
        ));
    }
    let ours: Vec<Vec<f64>> = set
        .signal(set.heads.len())
        .iter()
        .map(|s| r_t_series(s, config.window))
        .collect();
    let stagnation: Vec<Vec<f64>> = set
        .episodes
        .iter()
        .map(|e| stagnation_scores(&e.positions))
        .collect();
    let failure: Vec<Vec<f64>> = set
        .episodes
        .iter()
        .map(|e| action_failure_scores(&e.actions, &e.positions))
        .collect();
    let uncertainty: Vec<Vec<f64>> = set
        .episodes
        .iter()
        .map(|e| uncertainty_scores(&e.action_probs))
        .collect();
    let ours_rule = AlarmRule::from(config);
    let step_count = step_count_scores(&ours, &ours_rule);
    let methods: [(&str, &[Vec<f64>], AlarmRule); 5] = [
        ("Stagnation", &stagnation, BASELINE_RULE),
        ("Act.Failure", &failure, BASELINE_RULE),
        ("Uncertainty", &uncertainty, BASELINE_RULE),
        ("Step count", &step_count, ours_rule),
        ("Ours", &ours, ours_rule),
    ];
    let rows = methods
        .into_iter()
        .map(|(name, scores, rule)| {
            let by_category = [
                ("only_normal", EpisodeCategory::OnlyNormal),
                ("only_anomaly", EpisodeCategory::OnlyAnomaly),
                ("normal_to_anomaly", EpisodeCategory::NormalToAnomaly),
            ]
            .into_iter()
            .map(|(key, c)| (key.to_string(), detect(set, scores, rule, Some(c))))
            .collect();
            ComparisonRow {
                method: name.into(),
                rule,
                all: detect(set, scores, rule, None),
                by_category,
            }
        })
        .collect();
    Ok(Comparison {
        config: config.clone(),
        episodes: set.episodes.len(),
        steps: set.steps(),
        rows,
    })
}
