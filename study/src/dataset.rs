//! The study's working set: the labelled steps of every episode joined with their logged data, and
//! the detection signals computed from it (E_t over the first K heads, R_t over a window W).

use crate::evaluate::{DetectionMetrics, Scratch, Tally, score_episode_patiences};
use crate::labels::{EpisodeCategory, GtLabel, Labels};
use navheads_heads::detector::relative_entropy;
use navheads_heads::log::LoggedEpisode;
use navheads_heads::{ActionKind, AlarmRule, Direction, HeadId};

/// One episode's labelled steps, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct StudyEpisode {
    /// The log's episode id.
    pub episode_id: String,
    /// Category from the labels file.
    pub category: EpisodeCategory,
    /// Logged step index of each labelled step.
    pub steps: Vec<usize>,
    /// True for anomaly (label 1).
    pub anomaly: Vec<bool>,
    /// Position after the step's action, metres.
    pub positions: Vec<[f64; 3]>,
    /// The step's action.
    pub actions: Vec<ActionKind>,
    /// The action's probability, if logged.
    pub action_probs: Vec<Option<f64>>,
    /// `e_system` of each head of [`StudySet::heads`] per step, row-major `[step][head]`; NaN where
    /// the log lacks the head.
    pub e_system: Vec<f64>,
}

/// All labelled episodes and the head order their `e_system` columns follow.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StudySet {
    /// Column order of [`StudyEpisode::e_system`] (the H_nav ranking, best first).
    pub heads: Vec<HeadId>,
    /// Episodes with at least one labelled step.
    pub episodes: Vec<StudyEpisode>,
}

impl StudySet {
    /// An empty set over these heads.
    pub fn new(heads: Vec<HeadId>) -> Self {
        StudySet {
            heads,
            episodes: Vec::new(),
        }
    }

    /// Joins one logged episode with its labels; episodes without labelled steps are skipped.
    pub fn push(&mut self, ep: &LoggedEpisode, labels: &Labels) {
        let Some(category) = labels.category(&ep.episode_id) else {
            return;
        };
        let mut out = StudyEpisode {
            episode_id: ep.episode_id.clone(),
            category,
            steps: Vec::new(),
            anomaly: Vec::new(),
            positions: Vec::new(),
            actions: Vec::new(),
            action_probs: Vec::new(),
            e_system: Vec::new(),
        };
        for s in &ep.steps {
            let Some(label) = labels.get(&ep.episode_id, s.step) else {
                continue;
            };
            out.steps.push(s.step);
            out.anomaly.push(label == GtLabel::Anomaly);
            out.positions.push(s.position);
            out.actions.push(s.action);
            out.action_probs.push(s.action_prob);
            out.e_system.extend(
                self.heads
                    .iter()
                    .map(|h| s.heads.get(h).map_or(f64::NAN, |o| o.metrics.e_system)),
            );
        }
        if !out.steps.is_empty() {
            self.episodes.push(out);
        }
    }

    /// Number of labelled steps.
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }

    /// E_t per episode and step: the NaN-skipping mean `e_system` of the first `k` heads (`docs/method.md#signal-and-r_t-per-k-and-w`),
    /// NaN where none of them was logged.
    pub fn signal(&self, k: usize) -> Vec<Vec<f64>> {
        let h = self.heads.len();
        let k = k.min(h);
        self.episodes
            .iter()
            .map(|ep| {
                ep.e_system
                    .chunks_exact(h.max(1))
                    .map(|row| {
                        let (sum, n) = row[..k]
                            .iter()
                            .filter(|v| !v.is_nan())
                            .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
                        if n == 0 { f64::NAN } else { sum / n as f64 }
                    })
                    .collect()
            })
            .collect()
    }
}

/// R_t (Eq. 5) along one episode's signal: NaN for steps without a signal (they are not buffered)
/// and for the first `w` buffered steps.
pub fn r_t_series(signal: &[f64], w: usize) -> Vec<f64> {
    let mut buf: Vec<f64> = Vec::with_capacity(signal.len());
    signal
        .iter()
        .map(|&e| {
            if e.is_nan() {
                return f64::NAN;
            }
            let r = if buf.len() >= w {
                // Summed oldest first, as the online detector does, so both give identical bits.
                let mean = buf[buf.len() - w..].iter().sum::<f64>() / w as f64;
                relative_entropy(e, mean)
            } else {
                f64::NAN
            };
            buf.push(e);
            r
        })
        .collect()
}

/// The natural threshold (`docs/method.md#natural-threshold-and-direction`): the midpoint of the mean score on normal and on anomaly steps,
/// with the direction pointing at the anomaly side. `None` (and `Below`, as `grid_search.py`
/// returns) when either class has no scored step.
pub fn natural_threshold(set: &StudySet, scores: &[Vec<f64>]) -> (Option<f64>, Direction) {
    let (mut n, mut a) = ((0.0, 0usize), (0.0, 0usize));
    for (ep, sc) in set.episodes.iter().zip(scores) {
        for (&anom, &s) in ep.anomaly.iter().zip(sc) {
            if s.is_nan() {
                continue;
            }
            let acc = if anom { &mut a } else { &mut n };
            acc.0 += s;
            acc.1 += 1;
        }
    }
    if n.1 == 0 || a.1 == 0 {
        return (None, Direction::Below);
    }
    let (nm, am) = (n.0 / n.1 as f64, a.0 / a.1 as f64);
    // The paper's grid search: `above` when the anomaly mean of R_t is larger than the normal mean.
    let direction = if am > nm {
        Direction::Above
    } else {
        Direction::Below
    };
    (Some((nm + am) / 2.0), direction)
}

/// Scores the rule over every episode (or one category's) of the set.
pub fn detect(
    set: &StudySet,
    scores: &[Vec<f64>],
    rule: AlarmRule,
    only: Option<EpisodeCategory>,
) -> DetectionMetrics {
    detect_patiences(
        set,
        scores,
        rule.threshold,
        rule.direction,
        &[rule.patience],
        only,
    )
    .pop()
    .expect("one patience gives one result")
}

/// [`detect`] for several patience values in one pass over the set.
pub fn detect_patiences(
    set: &StudySet,
    scores: &[Vec<f64>],
    threshold: f64,
    direction: Direction,
    patiences: &[usize],
    only: Option<EpisodeCategory>,
) -> Vec<DetectionMetrics> {
    let mut tallies = vec![Tally::default(); patiences.len()];
    let mut scratch = Scratch::default();
    for (ep, sc) in set.episodes.iter().zip(scores) {
        if only.is_none_or(|c| c == ep.category) {
            score_episode_patiences(
                &ep.anomaly,
                sc,
                threshold,
                direction,
                patiences,
                &mut scratch,
                |j, o| tallies[j].add(&o),
            );
        }
    }
    tallies.iter().map(Tally::metrics).collect()
}
