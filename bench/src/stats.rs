//! Summaries of repeated timings and the tables the subcommands print.

use serde::Serialize;

/// Median, p90 and extremes of a set of timings, all in the samples' unit (`unit`).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Summary {
    pub unit: &'static str,
    pub runs: usize,
    pub median: f64,
    pub p90: f64,
    pub min: f64,
    pub max: f64,
}

/// Nearest-rank percentile of sorted values (p in [0, 100]).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

impl Summary {
    pub fn of(samples: &[f64], unit: &'static str) -> Self {
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let median = if s.len() % 2 == 1 {
            s[s.len() / 2]
        } else {
            (s[s.len() / 2 - 1] + s[s.len() / 2]) / 2.0
        };
        Self {
            unit,
            runs: s.len(),
            median,
            p90: percentile(&s, 90.0),
            min: s[0],
            max: s[s.len() - 1],
        }
    }
}

/// Mean of paired differences with its two-sided 95 % confidence interval (Student's t), the
/// figure an A/B of two noisy timings supports: an interval that spans 0 resolves no difference.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MeanInterval {
    pub mean: f64,
    pub low: f64,
    pub high: f64,
    pub n: usize,
}

impl MeanInterval {
    /// Needs at least two samples.
    pub fn of(samples: &[f64]) -> Self {
        let n = samples.len();
        let mean = samples.iter().sum::<f64>() / n as f64;
        let var = samples.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0);
        let half = t_975((n - 1) as f64) * (var / n as f64).sqrt();
        Self {
            mean,
            low: mean - half,
            high: mean + half,
            n,
        }
    }
}

/// The 97.5 % quantile of Student's t with `df` degrees of freedom: the normal quantile with the
/// Cornish–Fisher expansion in 1/df (within 0.8 % of the table at df = 3, 0.3 % from df = 4).
pub fn t_975(df: f64) -> f64 {
    let z: f64 = 1.959_963_984_540_054;
    let (z3, z5, z7) = (z.powi(3), z.powi(5), z.powi(7));
    z + (z3 + z) / (4.0 * df)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * df * df)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * df.powi(3))
}

/// A Markdown table.
pub fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut out = format!(
        "| {} |\n|{}|\n",
        header.join(" | "),
        vec!["---"; header.len()].join("|")
    );
    for row in rows {
        out.push_str(&format!("| {} |\n", row.join(" | ")));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_p90_by_nearest_rank() {
        let s = Summary::of(&[5.0, 1.0, 3.0, 2.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0], "ms");
        assert_eq!(s.median, 5.5);
        assert_eq!(s.p90, 9.0);
        assert_eq!((s.min, s.max), (1.0, 10.0));
        assert_eq!(Summary::of(&[2.0, 1.0, 3.0], "ms").median, 2.0);
    }

    #[test]
    fn t_quantile_matches_the_table_and_the_interval_its_formula() {
        // Student's t table, 97.5 %: df 3, 9, 19, 60.
        for (df, table) in [
            (3.0, 3.182),
            (4.0, 2.776),
            (9.0, 2.262),
            (19.0, 2.093),
            (60.0, 2.000),
        ] {
            assert!(
                (t_975(df) / table - 1.0).abs() < 0.008,
                "df {df}: {}",
                t_975(df)
            );
        }
        // Mean 2, sample variance 2.5 over 5 samples: half-width t(4)·sqrt(2.5/5) = 2.776·0.7071.
        let ci = MeanInterval::of(&[0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(ci.mean, 2.0);
        assert!(
            (ci.high - ci.mean - 2.776 * 0.5f64.sqrt()).abs() < 0.01,
            "{ci:?}"
        );
        assert!((ci.mean - ci.low - (ci.high - ci.mean)).abs() < 1e-12);
    }
}
