//! Interval estimates for the tables: a result is a number and how sure we are of it.
//!
//! - [`wilson95`]: a success count over trials (Pick&Place's successful grasps over attempts). The
//!   Wilson score interval keeps its coverage near 95 % for the small counts an evaluation gives
//!   (3/12, 0/4), where the normal approximation collapses to a zero-width interval at 0/n.
//! - [`mean_ci95`] / [`RoundScores`]: a mean of per-round scores (Pour, Wipe) or of per-replicate
//!   rates, with Student's t.

use serde::{Deserialize, Serialize};

/// The two-sided 95% Student's t quantile for `dof` degrees of freedom.
pub fn t95(dof: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match dof {
        0 => f64::NAN,
        d if d <= 30 => T[d - 1],
        _ => 1.96,
    }
}

/// Mean and 95% confidence interval of `xs` (the interval needs two values).
pub fn mean_ci95(xs: &[f64]) -> (f64, Option<(f64, f64)>) {
    let n = xs.len();
    if n == 0 {
        return (0.0, None);
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, None);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let half = t95(n - 1) * (var / n as f64).sqrt();
    (mean, Some((mean - half, mean + half)))
}

/// The Wilson score 95% interval of `successes` in `trials` (None without trials).
pub fn wilson95(successes: u32, trials: u32) -> Option<(f64, f64)> {
    if trials == 0 {
        return None;
    }
    const Z: f64 = 1.959_963_985;
    let n = trials as f64;
    let p = (successes.min(trials)) as f64 / n;
    let z2 = Z * Z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some(((centre - half).max(0.0), (centre + half).min(1.0)))
}

/// Per-round scores summarised by their count, sum and sum of squares, so episodes, cells and
/// replicates add up without keeping every round.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundScores {
    pub rounds: u32,
    pub sum: f64,
    pub sum_sq: f64,
}

impl RoundScores {
    pub fn add(&mut self, score: f64) {
        self.rounds += 1;
        self.sum += score;
        self.sum_sq += score * score;
    }

    pub fn merge(&mut self, other: &RoundScores) {
        self.rounds += other.rounds;
        self.sum += other.sum;
        self.sum_sq += other.sum_sq;
    }

    pub fn mean(&self) -> f64 {
        if self.rounds == 0 {
            0.0
        } else {
            self.sum / self.rounds as f64
        }
    }

    /// The t-interval of the mean round score, clipped to the scores' range [0, 1] (two rounds or more).
    pub fn ci95(&self) -> Option<(f64, f64)> {
        if self.rounds < 2 {
            return None;
        }
        let n = self.rounds as f64;
        let mean = self.mean();
        let var = ((self.sum_sq - n * mean * mean) / (n - 1.0)).max(0.0);
        let half = t95(self.rounds as usize - 1) * (var / n).sqrt();
        Some(((mean - half).max(0.0), (mean + half).min(1.0)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_published_values() {
        // Reference values (Newcombe 1998, Table I): 0/10 -> [0, 0.2775]; 10/10 -> [0.7225, 1];
        // 15/148 -> [0.0624, 0.1605].
        let (lo, hi) = wilson95(0, 10).unwrap();
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson95(10, 10).unwrap();
        assert!((lo - 0.7225).abs() < 1e-3 && hi == 1.0, "{lo} {hi}");
        let (lo, hi) = wilson95(15, 148).unwrap();
        assert!((lo - 0.0624).abs() < 1e-3 && (hi - 0.1605).abs() < 1e-3);
        assert_eq!(wilson95(0, 0), None);
    }

    #[test]
    fn round_scores_interval_covers_the_mean_and_narrows_with_rounds() {
        let mut few = RoundScores::default();
        let mut many = RoundScores::default();
        for (i, s) in [0.6, 0.8, 0.7, 0.9].iter().cycle().take(40).enumerate() {
            if i < 4 {
                few.add(*s);
            }
            many.add(*s);
        }
        let (a, b) = few.ci95().unwrap();
        let (c, d) = many.ci95().unwrap();
        assert!((few.mean() - 0.75).abs() < 1e-12 && a < 0.75 && b > 0.75);
        assert!(d - c < (b - a) / 2.0, "40 rounds narrow the interval");
        let mut one = RoundScores::default();
        one.add(0.5);
        assert_eq!(one.ci95(), None);
    }
}
