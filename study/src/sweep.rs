//! The (K, W, P, τ) grid search (`docs/method.md#the-sweep`) and the choice of the best configuration.

use std::io::Write;
use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::{StudySet, detect, detect_patiences, natural_threshold, r_t_series};
use crate::error::StudyError;
use crate::evaluate::{DetectionMetrics, StepMetrics};
use navheads_heads::{AlarmRule, DetectorConfig, Direction, HeadId};

/// Fixed thresholds of the grid (`_T_ENT`, `docs/method.md#the-grid`); the natural threshold of each (K, W) joins them.
pub const FIXED_THRESHOLDS: [f64; 8] = [0.85, 0.90, 0.93, 0.95, 0.97, 1.00, 1.02, 1.05];
/// FER band the selection prefers (0.05 ≤ FER ≤ 0.10, `docs/conventions.md#sweep-selection-and-fallbacks`).
pub const FER_BAND: (f64, f64) = (0.05, 0.10);
/// The hard default when no configuration has 0 < FER ≤ 0.10: (W, K, P, τ) = (10, 2, 10, 0.85).
pub const FALLBACK: (usize, usize, usize, f64) = (10, 2, 10, 0.85);

/// The grid. Default: W, K, P ∈ 1..=10 and τ ∈ {natural} ∪ [`FIXED_THRESHOLDS`] (9,000 settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepGrid {
    /// Window sizes W, steps.
    pub windows: Vec<usize>,
    /// Numbers of heads K (capped at the heads available).
    pub ks: Vec<usize>,
    /// Patience values P, steps.
    pub patiences: Vec<usize>,
    /// Fixed thresholds τ.
    pub thresholds: Vec<f64>,
    /// Add each (K, W)'s natural threshold (rounded to 6 decimals).
    pub natural: bool,
}

impl Default for SweepGrid {
    fn default() -> Self {
        SweepGrid {
            windows: (1..=10).collect(),
            ks: (1..=10).collect(),
            patiences: (1..=10).collect(),
            thresholds: FIXED_THRESHOLDS.to_vec(),
            natural: true,
        }
    }
}

impl SweepGrid {
    /// Every list non-empty, W/K/P ≥ 1, thresholds finite and > 0.
    pub fn validate(&self) -> Result<(), StudyError> {
        for (field, v) in [
            ("windows", &self.windows),
            ("ks", &self.ks),
            ("patiences", &self.patiences),
        ] {
            if v.is_empty() || v.contains(&0) {
                return Err(StudyError::config(
                    field,
                    "needs at least one value, all >= 1",
                ));
            }
        }
        if self.thresholds.iter().any(|t| !t.is_finite() || *t <= 0.0)
            || (self.thresholds.is_empty() && !self.natural)
        {
            return Err(StudyError::config(
                "thresholds",
                "need finite values > 0 (or the natural threshold)",
            ));
        }
        Ok(())
    }
}

/// One evaluated setting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    pub k: usize,
    pub w: usize,
    pub p: usize,
    pub tau: f64,
    /// τ is this (K, W)'s natural threshold.
    pub natural: bool,
    /// Direction of this (K, W), applied to every τ.
    pub direction: Direction,
    pub metrics: DetectionMetrics,
}

/// How the best setting was chosen (`docs/conventions.md#sweep-selection-and-fallbacks`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// Max Gap among 0.05 ≤ FER ≤ 0.10.
    FerBand,
    /// Max Gap among 0 < FER ≤ 0.10 (nothing in the band).
    FerUpTo10,
    /// Neither existed: the hard default W=10, K=2, P=10, τ=0.85.
    Fallback,
}

/// `best_config.json`: `{K, W, P, tau, direction, heads, EDR, FER, Gap, precision, recall, f1, …}`.
/// [`DetectorConfigFile::from_json_file`](navheads_heads::config::DetectorConfigFile::from_json_file) reads it, so the server accepts it as its detector config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestConfig {
    #[serde(rename = "K")]
    pub k: usize,
    #[serde(rename = "W")]
    pub w: usize,
    #[serde(rename = "P")]
    pub p: usize,
    pub tau: f64,
    pub direction: Direction,
    /// The first K heads of the ranking, [layer, head].
    pub heads: Vec<HeadId>,
    #[serde(rename = "EDR")]
    pub edr: f64,
    #[serde(rename = "FER")]
    pub fer: f64,
    #[serde(rename = "Gap")]
    pub gap: f64,
    /// Instant step scoring (as the sweep scores).
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Latched step scoring (as the comparison scores).
    pub latched: StepMetrics,
    /// Mean detection latency, labelled steps.
    pub latency_mean: Option<f64>,
    /// τ is the natural threshold of (K, W).
    pub natural: bool,
    pub selection: Selection,
}

impl BestConfig {
    /// The detector config this file stands for.
    pub fn detector_config(&self) -> DetectorConfig {
        DetectorConfig {
            heads: self.heads.clone(),
            window: self.w,
            patience: self.p,
            threshold: self.tau,
            direction: self.direction,
        }
    }

    fn from_row(row: &SweepRow, heads: &[HeadId], selection: Selection) -> Self {
        let m = &row.metrics;
        BestConfig {
            k: row.k,
            w: row.w,
            p: row.p,
            tau: row.tau,
            direction: row.direction,
            heads: heads[..row.k.min(heads.len())].to_vec(),
            edr: m.edr,
            fer: m.fer,
            gap: m.gap,
            precision: m.instant.precision,
            recall: m.instant.recall,
            f1: m.instant.f1,
            latched: m.latched,
            latency_mean: m.latency_mean,
            natural: row.natural,
            selection,
        }
    }
}

/// All rows, in sweep order (W, then K, then ascending τ, then P), and the chosen best.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepResult {
    pub rows: Vec<SweepRow>,
    pub best: BestConfig,
}

impl SweepResult {
    /// Writes every row as CSV.
    pub fn write_csv(&self, path: impl AsRef<Path>) -> Result<(), StudyError> {
        let path = path.as_ref();
        let io = |e| StudyError::io(path, e);
        let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
        writeln!(w, "W,K,P,tau,natural,direction,EDR,FER,Gap,latency_mean,precision,recall,f1,latched_precision,latched_recall,latched_f1,n_det,n_anom,n_fp,n_norm").map_err(io)?;
        for r in &self.rows {
            let m = &r.metrics;
            writeln!(
                w,
                "{},{},{},{},{},{},{:.6},{:.6},{:.6},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{},{},{},{}",
                r.w, r.k, r.p, r.tau, r.natural, r.direction.symbol(), m.edr, m.fer, m.gap,
                m.latency_mean.map_or(String::new(), |l| format!("{l:.3}")),
                m.instant.precision, m.instant.recall, m.instant.f1,
                m.latched.precision, m.latched.recall, m.latched.f1,
                m.n_det, m.n_anom, m.n_fp, m.n_norm
            )
            .map_err(io)?;
        }
        w.flush().map_err(io)
    }
}

/// Runs the grid in parallel over (W, K) and selects the best setting. `progress` is called once per
/// finished (W, K) pair with the number finished so far.
pub fn run_sweep(
    set: &StudySet,
    grid: &SweepGrid,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<SweepResult, StudyError> {
    grid.validate()?;
    if set.heads.is_empty() || set.episodes.is_empty() {
        return Err(StudyError::Data(
            "the sweep needs at least one head and one labelled episode".into(),
        ));
    }
    let mut ks: Vec<usize> = grid.ks.iter().map(|k| (*k).min(set.heads.len())).collect();
    ks.dedup();
    let signals: Vec<Vec<Vec<f64>>> = ks.par_iter().map(|k| set.signal(*k)).collect();
    let pairs: Vec<(usize, usize)> = grid
        .windows
        .iter()
        .flat_map(|w| (0..ks.len()).map(move |ki| (*w, ki)))
        .collect();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let rows: Vec<SweepRow> = pairs
        .par_iter()
        .flat_map_iter(|&(w, ki)| {
            let scores: Vec<Vec<f64>> = signals[ki].iter().map(|s| r_t_series(s, w)).collect();
            let rows = sweep_pair(set, &scores, ks[ki], w, grid);
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            rows
        })
        .collect();
    let best = match select_best(&rows) {
        Some((i, sel)) => BestConfig::from_row(&rows[i], &set.heads, sel),
        None => {
            let (w, k, p, tau) = FALLBACK;
            let k = k.min(set.heads.len());
            let row = evaluate_setting(set, k, w, p, tau);
            BestConfig::from_row(&row, &set.heads, Selection::Fallback)
        }
    };
    Ok(SweepResult { rows, best })
}

fn sweep_pair(
    set: &StudySet,
    scores: &[Vec<f64>],
    k: usize,
    w: usize,
    grid: &SweepGrid,
) -> Vec<SweepRow> {
    let (nat, direction) = natural_threshold(set, scores);
    let nat = nat
        .filter(|_| grid.natural)
        .map(|t| (t * 1e6).round() / 1e6);
    let mut taus = grid.thresholds.clone();
    taus.extend(nat);
    taus.sort_by(f64::total_cmp);
    taus.dedup();
    let mut rows = Vec::with_capacity(taus.len() * grid.patiences.len());
    for &tau in &taus {
        let per_p = detect_patiences(set, scores, tau, direction, &grid.patiences, None);
        for (&p, metrics) in grid.patiences.iter().zip(per_p) {
            rows.push(SweepRow {
                k,
                w,
                p,
                tau,
                natural: nat == Some(tau),
                direction,
                metrics,
            });
        }
    }
    rows
}

/// Evaluates one setting with the direction of its (K, W), as the sweep would.
pub fn evaluate_setting(set: &StudySet, k: usize, w: usize, p: usize, tau: f64) -> SweepRow {
    let scores: Vec<Vec<f64>> = set.signal(k).iter().map(|s| r_t_series(s, w)).collect();
    let (nat, direction) = natural_threshold(set, &scores);
    let metrics = detect(
        set,
        &scores,
        AlarmRule {
            threshold: tau,
            direction,
            patience: p,
        },
        None,
    );
    let natural = nat.is_some_and(|n| ((n * 1e6).round() / 1e6) == tau);
    SweepRow {
        k,
        w,
        p,
        tau,
        natural,
        direction,
        metrics,
    }
}

/// The selection (`docs/conventions.md#sweep-selection-and-fallbacks`) over rows in sweep order: max Gap within 0.05 ≤ FER ≤ 0.10, ties to the lower FER
/// and then the earlier row; else the same within 0 < FER ≤ 0.10; else `None`.
pub fn select_best(rows: &[SweepRow]) -> Option<(usize, Selection)> {
    let pick = |keep: &dyn Fn(f64) -> bool| {
        let mut best: Option<usize> = None;
        for (i, r) in rows.iter().enumerate() {
            if !keep(r.metrics.fer) {
                continue;
            }
            let better = best.is_none_or(|b| {
                let (g, f) = (rows[b].metrics.gap, rows[b].metrics.fer);
                r.metrics.gap > g || (r.metrics.gap == g && r.metrics.fer < f)
            });
            if better {
                best = Some(i);
            }
        }
        best
    };
    pick(&|f| (FER_BAND.0..=FER_BAND.1).contains(&f))
        .map(|i| (i, Selection::FerBand))
        .or_else(|| pick(&|f| f > 0.0 && f <= FER_BAND.1).map(|i| (i, Selection::FerUpTo10)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::Tally;

    fn row(p: usize, edr: f64, fer: f64) -> SweepRow {
        let mut metrics = Tally::default().metrics();
        (metrics.edr, metrics.fer, metrics.gap) = (edr, fer, edr - fer);
        SweepRow {
            k: 1,
            w: 1,
            p,
            tau: 1.0,
            natural: false,
            direction: Direction::Above,
            metrics,
        }
    }

    #[test]
    fn selection_rule_and_tie_breaks() {
        // In the band: p=2 and p=3 tie on Gap 0.4; the lower FER (p=3) wins. p=1 has a larger Gap but
        // FER 0.2 is outside; p=4 ties p=3 exactly and comes later.
        let rows = [
            row(1, 0.9, 0.2),
            row(2, 0.5, 0.1),
            row(3, 0.46, 0.06),
            row(4, 0.46, 0.06),
            row(5, 0.3, 0.0),
        ];
        assert_eq!(select_best(&rows), Some((2, Selection::FerBand)));
        // Nothing in the band: 0 < FER ≤ 0.10 (FER 0 is never chosen).
        let rows = [row(1, 0.9, 0.0), row(2, 0.3, 0.02), row(3, 0.2, 0.01)];
        assert_eq!(select_best(&rows), Some((1, Selection::FerUpTo10)));
        assert_eq!(select_best(&[row(1, 0.9, 0.0), row(2, 0.9, 0.5)]), None);
    }

    #[test]
    fn grid_validation_names_the_list() {
        let err = SweepGrid {
            patiences: vec![0],
            ..SweepGrid::default()
        }
        .validate()
        .unwrap_err();
        assert!(matches!(
            err,
            StudyError::Config(navheads_heads::FieldError {
                field: "patiences",
                ..
            })
        ));
    }
}
