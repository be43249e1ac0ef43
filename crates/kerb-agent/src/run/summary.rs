//! Test statistics of a set of returns, as the paper reports them.

use serde::{Deserialize, Serialize};

/// Max, min, mean, population standard deviation and variance of returns.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReturnSummary {
    /// Number of returns.
    pub count: u64,
    /// Largest return.
    pub max: f64,
    /// Smallest return.
    pub min: f64,
    /// Mean return.
    pub mean: f64,
    /// Population standard deviation (NumPy's `np.std`, what the seed code printed).
    pub std: f64,
    /// Population variance.
    pub variance: f64,
}

impl ReturnSummary {
    /// Statistics of `returns`; `None` when there are none.
    pub fn of(returns: &[f64]) -> Option<ReturnSummary> {
        if returns.is_empty() {
            return None;
        }
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let variance = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
        Some(ReturnSummary {
            count: returns.len() as u64,
            max: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            min: returns.iter().copied().fold(f64::INFINITY, f64::min),
            mean,
            std: variance.sqrt(),
            variance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn population_statistics() {
        let s = ReturnSummary::of(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).unwrap();
        assert_eq!((s.count, s.max, s.min, s.mean), (8, 9.0, 2.0, 5.0));
        assert_eq!((s.variance, s.std), (4.0, 2.0));
        assert!(ReturnSummary::of(&[]).is_none());
    }
}
