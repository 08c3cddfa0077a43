//! Scoring a detector against ground truth (`docs/conventions.md#step-level-scoring`): the patience
//! rule ([`AlarmRule`], `navheads-heads`' one definition) over whole episodes, episode-level
//! EDR / FER / Gap / latency, and step-level precision / recall / F1 in both of the paper's scorings.
//!
//! All inputs are the *labelled* steps of an episode in order (unlabelled steps never enter).
//! - **Instant** scoring (`grid_search.py`): a step is alarmed when its suspicious count ≥ P;
//!   warm-up steps are not alarmed; nothing is latched.
//! - **Latched** scoring (`compare_from_gt.py`): from the first alarm, the P steps that led to it
//!   and every later step of the episode are alarmed.
//! - Episode level: the first step with count ≥ P fires. An anomalous episode (one with a label 1;
//!   onset = its first) counts as detected when it fires at or after onset, as neither when it fires
//!   before; a normal episode that fires is a false episode.

use serde::{Deserialize, Serialize};

use navheads_heads::{AlarmRule, Direction};

/// Step confusion counts: `tt` = anomaly step alarmed, `tf` = anomaly not alarmed,
/// `ft` = normal alarmed, `ff` = normal not alarmed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Confusion {
    pub tt: usize,
    pub tf: usize,
    pub ft: usize,
    pub ff: usize,
}

impl Confusion {
    fn add(&mut self, o: &Confusion) {
        self.tt += o.tt;
        self.tf += o.tf;
        self.ft += o.ft;
        self.ff += o.ff;
    }

    /// Precision, recall and F1 (each 0 when undefined).
    pub fn metrics(&self) -> StepMetrics {
        let ratio = |a: usize, b: usize| {
            if a + b > 0 {
                a as f64 / (a + b) as f64
            } else {
                0.0
            }
        };
        let precision = ratio(self.tt, self.ft);
        let recall = ratio(self.tt, self.tf);
        let f1 = if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        };
        StepMetrics {
            precision,
            recall,
            f1,
            counts: *self,
        }
    }
}

/// Step-level metrics of one scoring.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// The counts they come from.
    pub counts: Confusion,
}

/// What one episode contributed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    /// Index of the first anomaly step, if any.
    pub onset: Option<usize>,
    /// Index of the step that fired, if any.
    pub fire: Option<usize>,
    /// Instant scoring counts.
    pub instant: Confusion,
    /// Latched scoring counts.
    pub latched: Confusion,
}

/// Runs the patience rule ([`AlarmRule::step`]) over one episode. `anomaly[i]` is the label of
/// labelled step i and `scores[i]` its detector score, NaN where there is none (warm-up); a NaN
/// step leaves the suspicious count as it is and is never alarmed. Patience 0 acts as 1.
pub fn score_episode(anomaly: &[bool], scores: &[f64], rule: AlarmRule) -> EpisodeOutcome {
    let mut out = None;
    score_episode_patiences(
        anomaly,
        scores,
        rule.threshold,
        rule.direction,
        &[rule.patience],
        &mut Scratch::default(),
        |_, o| out = Some(o),
    );
    out.expect("one patience gives one outcome")
}

/// Reusable buffers of [`score_episode_patiences`].
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    /// Steps per (label, suspicious count capped at the largest P).
    hist: [Vec<usize>; 2],
    /// First step at which the suspicious count reached each value.
    first: Vec<Option<usize>>,
    /// Anomaly steps before each index.
    prefix: Vec<usize>,
}

/// [`score_episode`] for several patience values at once: the suspicious counts
/// ([`AlarmRule::count`]) do not depend on P, so one pass serves them all (the sweep's inner loop).
/// Calls `each(j, outcome)` for `patiences[j]`. `study/tests/detector.rs` holds this form equal to
/// [`AlarmRule::step`] on every step, for every P and both directions.
pub fn score_episode_patiences(
    anomaly: &[bool],
    scores: &[f64],
    threshold: f64,
    direction: Direction,
    patiences: &[usize],
    scratch: &mut Scratch,
    mut each: impl FnMut(usize, EpisodeOutcome),
) {
    let n = anomaly.len().min(scores.len());
    let cap = patiences.iter().copied().max().unwrap_or(1).max(1);
    let Scratch {
        hist,
        first,
        prefix,
    } = scratch;
    for h in hist.iter_mut() {
        h.clear();
        h.resize(cap + 1, 0);
    }
    first.clear();
    first.resize(cap + 1, None);
    prefix.clear();
    prefix.push(0);
    let rule = AlarmRule {
        threshold,
        direction,
        patience: cap,
    };
    let mut consec = 0usize;
    for i in 0..n {
        let a = anomaly[i];
        let score = (!scores[i].is_nan()).then_some(scores[i]);
        consec = rule.count(consec, score);
        // Level 0 = not alarmed for any P ≥ 1 (unscored steps and counts of 0).
        let level = if score.is_none() {
            0
        } else {
            if consec <= cap && first[consec].is_none() {
                first[consec] = Some(i);
            }
            consec.min(cap)
        };
        hist[usize::from(a)][level] += 1;
        prefix.push(prefix[i] + usize::from(a));
    }
    let onset = anomaly[..n].iter().position(|a| *a);
    let (n_anom, n_norm) = (prefix[n], n - prefix[n]);
    for (j, &p) in patiences.iter().enumerate() {
        let p = p.max(1);
        let tt: usize = hist[1][p..].iter().sum();
        let ft: usize = hist[0][p..].iter().sum();
        let instant = Confusion {
            tt,
            tf: n_anom - tt,
            ft,
            ff: n_norm - ft,
        };
        let fire = first[p];
        let from = fire.map_or(n, |f| (f + 1).saturating_sub(p));
        let (la, ln) = (n_anom - prefix[from], (n - from) - (n_anom - prefix[from]));
        let latched = Confusion {
            tt: la,
            tf: n_anom - la,
            ft: ln,
            ff: n_norm - ln,
        };
        each(
            j,
            EpisodeOutcome {
                onset,
                fire,
                instant,
                latched,
            },
        );
    }
}

/// Sums episode outcomes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Tally {
    n_anom: usize,
    n_norm: usize,
    n_det: usize,
    n_fp: usize,
    latency_sum: usize,
    instant: Confusion,
    latched: Confusion,
}

impl Tally {
    /// Adds one episode.
    pub fn add(&mut self, o: &EpisodeOutcome) {
        match (o.onset, o.fire) {
            (Some(onset), Some(fire)) if fire >= onset => {
                self.n_anom += 1;
                self.n_det += 1;
                self.latency_sum += fire - onset;
            }
            (Some(_), _) => self.n_anom += 1,
            (None, fire) => {
                self.n_norm += 1;
                self.n_fp += usize::from(fire.is_some());
            }
        }
        self.instant.add(&o.instant);
        self.latched.add(&o.latched);
    }

    /// The rates.
    pub fn metrics(&self) -> DetectionMetrics {
        let rate = |a: usize, b: usize| if b > 0 { a as f64 / b as f64 } else { 0.0 };
        let edr = rate(self.n_det, self.n_anom);
        let fer = rate(self.n_fp, self.n_norm);
        DetectionMetrics {
            edr,
            fer,
            gap: edr - fer,
            latency_mean: (self.n_det > 0).then(|| self.latency_sum as f64 / self.n_det as f64),
            n_det: self.n_det,
            n_anom: self.n_anom,
            n_fp: self.n_fp,
            n_norm: self.n_norm,
            instant: self.instant.metrics(),
            latched: self.latched.metrics(),
        }
    }
}

/// Episode- and step-level results of one detector setting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DetectionMetrics {
    /// Episode detection rate: detected / anomalous episodes.
    pub edr: f64,
    /// False episode rate: fired / normal episodes.
    pub fer: f64,
    /// EDR − FER.
    pub gap: f64,
    /// Mean of (fire − onset) over detected episodes, in labelled steps; `None` when none detected.
    pub latency_mean: Option<f64>,
    pub n_det: usize,
    pub n_anom: usize,
    pub n_fp: usize,
    pub n_norm: usize,
    /// Instant step scoring (the sweep's).
    pub instant: StepMetrics,
    /// Latched step scoring (the comparison's).
    pub latched: StepMetrics,
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAN: f64 = f64::NAN;

    #[test]
    fn alarm_rule_counts_and_latches() {
        // labels N N A A A A, scores: warm-up, then 0.5 1.5 1.5 1.5 0.5; rule > 1.0 with P = 2.
        let anomaly = [false, false, true, true, true, true];
        let scores = [NAN, 0.5, 1.5, 1.5, 1.5, 0.5];
        let o = score_episode(
            &anomaly,
            &scores,
            AlarmRule {
                threshold: 1.0,
                direction: Direction::Above,
                patience: 2,
            },
        );
        // consec: -,0,1,2,3,0 -> instant alarms at 3 and 4; fire at 3 (onset 2, latency 1).
        assert_eq!((o.onset, o.fire), (Some(2), Some(3)));
        assert_eq!(
            o.instant,
            Confusion {
                tt: 2,
                tf: 2,
                ft: 0,
                ff: 2
            }
        );
        // latched from 3 - 2 + 1 = 2 to the end: steps 2..=5 alarmed.
        assert_eq!(
            o.latched,
            Confusion {
                tt: 4,
                tf: 0,
                ft: 0,
                ff: 2
            }
        );
        let mut t = Tally::default();
        t.add(&o);
        // a normal episode that fires, and an anomalous one that fires before onset (neither).
        t.add(&score_episode(
            &[false; 3],
            &[2.0; 3],
            AlarmRule {
                threshold: 1.0,
                direction: Direction::Above,
                patience: 1,
            },
        ));
        t.add(&score_episode(
            &[false, true],
            &[2.0, 0.0],
            AlarmRule {
                threshold: 1.0,
                direction: Direction::Above,
                patience: 1,
            },
        ));
        let m = t.metrics();
        assert_eq!((m.n_anom, m.n_det, m.n_norm, m.n_fp), (2, 1, 1, 1));
        assert_eq!((m.edr, m.fer, m.gap), (0.5, 1.0, -0.5));
        assert_eq!(m.latency_mean, Some(1.0));
    }

    #[test]
    fn nan_scores_do_not_reset_the_count() {
        let o = score_episode(
            &[true; 4],
            &[2.0, NAN, 2.0, 0.0],
            AlarmRule {
                threshold: 1.0,
                direction: Direction::Above,
                patience: 2,
            },
        );
        assert_eq!(o.fire, Some(2));
    }

    /// The rule stepped one step at a time, and the outcome counted the way `compare_from_gt.py`
    /// counts it.
    fn naive(anomaly: &[bool], scores: &[f64], rule: AlarmRule) -> EpisodeOutcome {
        let (mut consec, mut fire) = (0, None);
        let mut alarms = vec![false; anomaly.len()];
        for (i, s) in scores.iter().enumerate() {
            let verdict = rule.step(consec, (!s.is_nan()).then_some(*s));
            consec = verdict.consecutive;
            if verdict.alarmed {
                alarms[i] = true;
                fire.get_or_insert(i);
            }
        }
        let count = |alarmed: &dyn Fn(usize) -> bool| {
            let mut c = Confusion::default();
            for (i, a) in anomaly.iter().enumerate() {
                match (*a, alarmed(i)) {
                    (true, true) => c.tt += 1,
                    (true, false) => c.tf += 1,
                    (false, true) => c.ft += 1,
                    (false, false) => c.ff += 1,
                }
            }
            c
        };
        let from = fire.map_or(usize::MAX, |f: usize| (f + 1).saturating_sub(rule.patience));
        EpisodeOutcome {
            onset: anomaly.iter().position(|a| *a),
            fire,
            instant: count(&|i| alarms[i]),
            latched: count(&|i| i >= from),
        }
    }

    #[test]
    fn one_pass_over_all_patiences_matches_the_step_by_step_rule() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let patiences: Vec<usize> = (1..=10).collect();
        for _ in 0..500 {
            let n = rng.random_range(0..40);
            let anomaly: Vec<bool> = (0..n).map(|_| rng.random::<f64>() < 0.4).collect();
            let scores: Vec<f64> = (0..n)
                .map(|i| {
                    if i < 3 || rng.random::<f64>() < 0.05 {
                        NAN
                    } else {
                        rng.random_range(0.8..1.2)
                    }
                })
                .collect();
            let direction = if rng.random::<bool>() {
                Direction::Above
            } else {
                Direction::Below
            };
            let threshold = rng.random_range(0.9..1.1);
            let mut got = Vec::new();
            score_episode_patiences(
                &anomaly,
                &scores,
                threshold,
                direction,
                &patiences,
                &mut Scratch::default(),
                |_, o| got.push(o),
            );
            for (p, o) in patiences.iter().zip(got) {
                assert_eq!(
                    o,
                    naive(
                        &anomaly,
                        &scores,
                        AlarmRule {
                            threshold,
                            direction,
                            patience: *p
                        }
                    )
                );
            }
        }
    }

    #[test]
    fn below_direction() {
        let o = score_episode(
            &[true; 2],
            &[0.5, 0.5],
            AlarmRule {
                threshold: 0.9,
                direction: Direction::Below,
                patience: 2,
            },
        );
        assert_eq!(o.fire, Some(1));
    }
}
