//! The statistics an experiment reports: means with standard errors, seeded bootstrap
//! intervals, the interquartile mean, and the paired comparison of two arms played on the same
//! seeds and tracks.
//!
//! Every draw is NumPy's: the generator is `numpy.random.default_rng(seed)` and a resample is
//! `rng.integers(0, n, size=n)`, so a reviewer can recompute any interval with NumPy alone
//! (`tests/data/experiment_stats.py` does, and the unit tests hold this module to its output).

use kerb_env::{NumpyIntegers, Pcg64};

/// The confidence of every interval.
pub const CONFIDENCE: f64 = 0.95;
/// Bootstrap resamples of every interval.
pub const RESAMPLES: usize = 10_000;
/// The bootstrap generator's seed: fixed, so the same data always gives the same interval.
pub const BOOTSTRAP_SEED: u64 = 0;

/// The arithmetic mean (NaN for no values).
pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The standard error of the mean: the sample standard deviation (n − 1) over √n; none for
/// fewer than two values.
pub fn standard_error(values: &[f64]) -> Option<f64> {
    let n = values.len();
    if n < 2 {
        return None;
    }
    let m = mean(values);
    let variance = values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64;
    Some((variance / n as f64).sqrt())
}

/// The interquartile mean: the mean of what remains when a quarter of the values (rounded
/// down) is cut from each end, as `scipy.stats.trim_mean(values, 0.25)` and rliable's IQM.
pub fn interquartile_mean(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let cut = values.len() / 4;
    mean(&sorted[cut..sorted.len() - cut])
}

/// The `q`-th percentile (0–100) of sorted values, interpolated linearly between the closest
/// ranks as `numpy.percentile`'s default does.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    let position = q / 100.0 * (sorted.len() - 1) as f64;
    let below = position.floor() as usize;
    let above = (below + 1).min(sorted.len() - 1);
    let t = position - below as f64;
    let (a, b) = (sorted[below], sorted[above]);
    // NumPy's lerp, which takes the nearer end so the result never leaves [a, b].
    if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    }
}

/// A two-sided interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Interval {
    /// Lower end.
    pub low: f64,
    /// Upper end.
    pub high: f64,
}

/// The percentile interval of bootstrap statistics at [`CONFIDENCE`].
fn percentile_interval(mut statistics: Vec<f64>) -> Interval {
    statistics.sort_by(f64::total_cmp);
    let tail = (1.0 - CONFIDENCE) / 2.0 * 100.0;
    Interval {
        low: percentile(&statistics, tail),
        high: percentile(&statistics, 100.0 - tail),
    }
}

/// NumPy's integer draws for the bootstraps: [`NumpyIntegers`] with `integers(0, n, size=n)`.
struct Resampler(NumpyIntegers);

impl Resampler {
    fn new(seed: u64) -> Self {
        Resampler(NumpyIntegers::new(Pcg64::from_seed(seed)))
    }

    /// A uniform index in [0, n), 0 < n ≤ 2^32.
    fn below(&mut self, n: usize) -> usize {
        self.0.integers(n as u64) as usize
    }

    /// `rng.integers(0, n, size=n)` (which draws nothing when n is 1).
    fn resample(&mut self, n: usize) -> Vec<usize> {
        if n == 1 {
            return vec![0];
        }
        (0..n).map(|_| self.below(n)).collect()
    }
}

/// The 95 % percentile-bootstrap interval of the mean of `values` (one value per seed): each
/// resample draws as many values with replacement. None for fewer than two values.
pub fn bootstrap_mean_interval(values: &[f64]) -> Option<Interval> {
    if values.len() < 2 {
        return None;
    }
    let mut rng = Resampler::new(BOOTSTRAP_SEED);
    let means = (0..RESAMPLES)
        .map(|_| {
            let drawn: Vec<f64> = rng
                .resample(values.len())
                .into_iter()
                .map(|i| values[i])
                .collect();
            mean(&drawn)
        })
        .collect();
    Some(percentile_interval(means))
}

/// The 95 % hierarchical bootstrap interval of the mean of paired differences
/// `differences[seed][track]`: each resample draws seeds with replacement, then, for each
/// seed drawn, its tracks with replacement, so both the runs' and the tracks' variation
/// widen it. None for fewer than two seeds, or a seed without tracks.
pub fn paired_bootstrap_interval(differences: &[Vec<f64>]) -> Option<Interval> {
    if differences.len() < 2 || differences.iter().any(Vec::is_empty) {
        return None;
    }
    let mut rng = Resampler::new(BOOTSTRAP_SEED);
    let means = (0..RESAMPLES)
        .map(|_| {
            let seeds = rng.resample(differences.len());
            let mut drawn = Vec::new();
            for seed in seeds {
                let tracks = &differences[seed];
                drawn.extend(rng.resample(tracks.len()).into_iter().map(|t| tracks[t]));
            }
            mean(&drawn)
        })
        .collect();
    Some(percentile_interval(means))
}

/// The probability that arm B scores higher than arm A on a seed and track drawn at random
/// from those both played: the share of positive paired differences, ties counting half.
pub fn probability_of_improvement(differences: &[Vec<f64>]) -> f64 {
    let all: Vec<f64> = differences.iter().flatten().copied().collect();
    let wins = all.iter().filter(|d| **d > 0.0).count() as f64;
    let ties = all.iter().filter(|d| **d == 0.0).count() as f64;
    (wins + ties / 2.0) / all.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    /// Values and statistics computed by NumPy and SciPy (`tests/data/experiment_stats.py`).
    #[derive(Deserialize)]
    struct Golden {
        numpy_integers: NumpyDraws,
        seed_means: Vec<f64>,
        standard_error: f64,
        bootstrap_interval: [f64; 2],
        episodes: Vec<f64>,
        interquartile_mean: f64,
        differences: Vec<Vec<f64>>,
        paired_interval: [f64; 2],
        probability_of_improvement: f64,
    }

    #[derive(Deserialize)]
    struct NumpyDraws {
        seed: u64,
        n: usize,
        values: Vec<usize>,
    }

    fn golden() -> Golden {
        serde_json::from_str(include_str!("../../tests/data/experiment_stats.json")).unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-9 * b.abs().max(1.0)
    }

    #[test]
    fn integer_draws_are_numpys() {
        let g = golden().numpy_integers;
        let mut rng = Resampler::new(g.seed);
        let drawn: Vec<usize> = (0..g.values.len()).map(|_| rng.below(g.n)).collect();
        assert_eq!(drawn, g.values);
    }

    #[test]
    fn seed_statistics_match_numpy() {
        let g = golden();
        assert!(close(
            standard_error(&g.seed_means).unwrap(),
            g.standard_error
        ));
        let interval = bootstrap_mean_interval(&g.seed_means).unwrap();
        assert!(close(interval.low, g.bootstrap_interval[0]), "{interval:?}");
        assert!(
            close(interval.high, g.bootstrap_interval[1]),
            "{interval:?}"
        );
        assert!(close(interquartile_mean(&g.episodes), g.interquartile_mean));
    }

    #[test]
    fn paired_statistics_match_numpy() {
        let g = golden();
        let interval = paired_bootstrap_interval(&g.differences).unwrap();
        assert!(close(interval.low, g.paired_interval[0]), "{interval:?}");
        assert!(close(interval.high, g.paired_interval[1]), "{interval:?}");
        assert!(close(
            probability_of_improvement(&g.differences),
            g.probability_of_improvement
        ));
    }

    #[test]
    fn too_little_data_gives_no_interval() {
        assert_eq!(bootstrap_mean_interval(&[1.0]), None);
        assert_eq!(standard_error(&[1.0]), None);
        assert_eq!(paired_bootstrap_interval(&[vec![1.0]]), None);
        assert_eq!(paired_bootstrap_interval(&[vec![1.0], vec![]]), None);
        assert_eq!(
            probability_of_improvement(&[vec![1.0, 0.0, -1.0, 2.0]]),
            0.625
        );
    }

    #[test]
    fn percentiles_interpolate_as_numpy() {
        let sorted = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(percentile(&sorted, 0.0), 1.0);
        assert_eq!(percentile(&sorted, 100.0), 8.0);
        assert_eq!(percentile(&sorted, 50.0), 3.0);
        assert_eq!(
            interquartile_mean(&[5.0, 1.0, 100.0, 3.0, 4.0, 2.0, -50.0, 6.0]),
            3.5
        );
    }
}
