//! Cohen's d (Eq. 4) and the running mean/variance it is computed from.

/// Pooled standard deviations below this give d = 0 (`docs/method.md#ranking-by-cohens-d`).
pub const POOLED_STD_FLOOR: f64 = 1e-10;

/// Streaming count, mean and sample variance (Welford), so head selection never holds the samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunningStats {
    n: usize,
    mean: f64,
    m2: f64,
}

impl RunningStats {
    /// Adds one sample.
    pub fn push(&mut self, x: f64) {
        self.n += 1;
        let delta = x - self.mean;
        self.mean += delta / self.n as f64;
        self.m2 += delta * (x - self.mean);
    }

    /// Number of samples.
    pub fn count(&self) -> usize {
        self.n
    }

    /// Sample mean (0 when empty).
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Sample variance with ddof = 1 (0 with fewer than two samples).
    pub fn variance(&self) -> f64 {
        if self.n < 2 {
            0.0
        } else {
            self.m2 / (self.n - 1) as f64
        }
    }
}

impl FromIterator<f64> for RunningStats {
    fn from_iter<I: IntoIterator<Item = f64>>(iter: I) -> Self {
        let mut s = RunningStats::default();
        iter.into_iter().for_each(|x| s.push(x));
        s
    }
}

/// Cohen's d (Eq. 4): |μ_a − μ_b| / σ_pooled with ddof-1 variances; 0 when either group has fewer
/// than two samples or σ_pooled < 1e-10 (`docs/method.md#ranking-by-cohens-d`). Symmetric in its arguments.
pub fn cohens_d(a: &RunningStats, b: &RunningStats) -> f64 {
    if a.n < 2 || b.n < 2 {
        return 0.0;
    }
    let pooled = (((a.n - 1) as f64 * a.variance() + (b.n - 1) as f64 * b.variance())
        / (a.n + b.n - 2) as f64)
        .sqrt();
    if pooled < POOLED_STD_FLOOR {
        return 0.0;
    }
    (a.mean - b.mean).abs() / pooled
}

/// Cohen's d of two samples (see [`cohens_d`]).
pub fn cohens_d_samples(a: &[f64], b: &[f64]) -> f64 {
    cohens_d(&a.iter().copied().collect(), &b.iter().copied().collect())
}
