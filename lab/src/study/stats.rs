//! The statistics of a study: box-plot summaries of a sample and the paired
//! Wilcoxon signed-rank test.
//!
//! Every definition is stated, because "the median and quartiles" and "a
//! Wilcoxon test" each name several different computations:
//!
//! * **Quantiles** are numpy's `percentile(..., method="linear")`, Hyndman
//!   and Fan's type 7, which is also what matplotlib's `boxplot` uses: for a
//!   sorted sample `x₀ ≤ … ≤ xₙ₋₁` the `p`-quantile is `x[⌊h⌋] + (h − ⌊h⌋)
//!   (x[⌊h⌋+1] − x[⌊h⌋])` with `h = (n − 1) p`.
//! * **Whiskers** are matplotlib's (`cbook.boxplot_stats`, `whis = 1.5`):
//!   the most extreme data points within 1.5 IQR of the quartiles (never
//!   inside the box); **outliers** are the data beyond the whiskers.
//! * **Wilcoxon signed-rank** (two-sided, paired): zero differences are
//!   dropped (Wilcoxon's method, scipy's `zero_method="wilcox"`), tied
//!   `|d|` get their average rank. The p-value is exact (the null
//!   distribution of `W⁺` enumerated over all `2ⁿ` sign patterns) when
//!   `n ≤ 25` and there are no ties among `|d|`; otherwise it is the normal
//!   approximation with the tie correction of the variance and a continuity
//!   correction of 0.5. The result says which was used.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A statistic could not be computed from the data given.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum StatsError {
    /// The sample is empty.
    #[error("empty sample")]
    Empty,
    /// The sample holds a NaN or an infinity.
    #[error("the sample holds a non-finite value ({0})")]
    NonFinite(f64),
    /// The two samples of a paired statistic differ in length.
    #[error("paired samples of different lengths ({x} and {y})")]
    LengthMismatch {
        /// Length of the first sample.
        x: usize,
        /// Length of the second sample.
        y: usize,
    },
    /// Every paired difference is zero, so the signed-rank test has no data.
    #[error("every paired difference is zero: the signed-rank test has no data")]
    AllDifferencesZero,
    /// A quantile level outside `[0, 1]`.
    #[error("quantile level {0} is outside [0, 1]")]
    Level(f64),
}

fn sorted_finite(sample: &[f64]) -> Result<Vec<f64>, StatsError> {
    if sample.is_empty() {
        return Err(StatsError::Empty);
    }
    if let Some(&bad) = sample.iter().find(|v| !v.is_finite()) {
        return Err(StatsError::NonFinite(bad));
    }
    let mut sorted = sample.to_vec();
    sorted.sort_by(f64::total_cmp);
    Ok(sorted)
}

/// The `p`-quantile of an already sorted, non-empty sample, type 7 (see the
/// module docs).
fn quantile_sorted(sorted: &[f64], p: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * p;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The `p`-quantile of a sample, numpy's `percentile(x, 100 p,
/// method="linear")` (type 7).
pub fn quantile(sample: &[f64], p: f64) -> Result<f64, StatsError> {
    if !(0.0..=1.0).contains(&p) {
        return Err(StatsError::Level(p));
    }
    Ok(quantile_sorted(&sorted_finite(sample)?, p))
}

/// The median (type 7, the usual one: the middle value, or the mean of the
/// two middle values).
pub fn median(sample: &[f64]) -> Result<f64, StatsError> {
    quantile(sample, 0.5)
}

/// What a box plot draws for one sample (matplotlib's definitions, see the
/// module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxStats {
    /// Sample size.
    pub n: usize,
    /// Smallest value.
    pub min: f64,
    /// First quartile (type 7).
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// Third quartile (type 7).
    pub q3: f64,
    /// Largest value.
    pub max: f64,
    /// Lower whisker: the smallest datum ≥ `q1 − 1.5 IQR` (at most `q1`).
    pub whisker_low: f64,
    /// Upper whisker: the largest datum ≤ `q3 + 1.5 IQR` (at least `q3`).
    pub whisker_high: f64,
    /// The data beyond the whiskers, ascending.
    pub outliers: Vec<f64>,
}

impl BoxStats {
    /// Interquartile range `q3 − q1`.
    pub fn iqr(&self) -> f64 {
        self.q3 - self.q1
    }
}

/// Box-plot statistics of a sample: errors if it is empty or holds a
/// non-finite value.
pub fn box_stats(sample: &[f64]) -> Result<BoxStats, StatsError> {
    let sorted = sorted_finite(sample)?;
    let q1 = quantile_sorted(&sorted, 0.25);
    let median = quantile_sorted(&sorted, 0.5);
    let q3 = quantile_sorted(&sorted, 0.75);
    let iqr = q3 - q1;
    let (fence_low, fence_high) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
    // As matplotlib: the whisker is the extreme datum inside the fence, but
    // never inside the box.
    let whisker_high = sorted
        .iter()
        .copied()
        .filter(|&v| v <= fence_high)
        .fold(f64::NEG_INFINITY, f64::max)
        .max(q3);
    let whisker_low = sorted
        .iter()
        .copied()
        .filter(|&v| v >= fence_low)
        .fold(f64::INFINITY, f64::min)
        .min(q1);
    let outliers = sorted
        .iter()
        .copied()
        .filter(|&v| v < whisker_low || v > whisker_high)
        .collect();
    Ok(BoxStats {
        n: sorted.len(),
        min: sorted[0],
        q1,
        median,
        q3,
        max: sorted[sorted.len() - 1],
        whisker_low,
        whisker_high,
        outliers,
    })
}

/// The median of the paired differences `xᵢ − yᵢ` (zeros included): a
/// plain descriptive effect size next to the signed-rank test, with no
/// resampling.
pub fn median_difference(x: &[f64], y: &[f64]) -> Result<f64, StatsError> {
    median(&differences(x, y)?)
}

fn differences(x: &[f64], y: &[f64]) -> Result<Vec<f64>, StatsError> {
    if x.len() != y.len() {
        return Err(StatsError::LengthMismatch {
            x: x.len(),
            y: y.len(),
        });
    }
    let d: Vec<f64> = x.iter().zip(y).map(|(a, b)| a - b).collect();
    if d.is_empty() {
        return Err(StatsError::Empty);
    }
    if let Some(&bad) = d.iter().find(|v| !v.is_finite()) {
        return Err(StatsError::NonFinite(bad));
    }
    Ok(d)
}

/// How a signed-rank p-value was computed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PValueMethod {
    /// Exact: the null distribution of `W⁺` enumerated (`n ≤ 25`, no ties
    /// among `|d|`).
    Exact,
    /// Normal approximation, tie-corrected variance, continuity correction
    /// 0.5; `z` is the standardised statistic.
    Normal {
        /// The standardised (continuity-corrected) statistic.
        z: f64,
    },
}

impl PValueMethod {
    /// How the method reads in a report.
    pub fn describe(&self) -> String {
        match self {
            Self::Exact => "exact null distribution".to_string(),
            Self::Normal { z } => {
                format!("normal approximation with tie and continuity correction, z = {z:.3}")
            }
        }
    }
}

/// The largest `n` for which the exact null distribution is enumerated.
pub const EXACT_MAX_N: usize = 25;

/// The result of [`wilcoxon_signed_rank`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Wilcoxon {
    /// Pairs given.
    pub pairs: usize,
    /// Pairs with a zero difference, dropped.
    pub zeros_dropped: usize,
    /// Pairs ranked (`pairs − zeros_dropped`): the test's `n`.
    pub n: usize,
    /// Sum of the ranks of the positive differences `x − y`.
    pub w_plus: f64,
    /// Sum of the ranks of the negative differences.
    pub w_minus: f64,
    /// The two-sided test statistic `min(W⁺, W⁻)` (scipy's `statistic`).
    pub statistic: f64,
    /// Two-sided p-value.
    pub p_value: f64,
    /// Whether ties among `|d|` were present.
    pub ties: bool,
    /// How `p_value` was computed.
    pub method: PValueMethod,
}

/// Average ranks (1-based) of `values`, and the sizes of the tie groups
/// with more than one member.
fn average_ranks(values: &[f64]) -> (Vec<f64>, Vec<usize>) {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut ties = Vec::new();
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && values[order[end]] == values[order[start]] {
            end += 1;
        }
        // Positions start..end (0-based) share ranks start+1..=end.
        let rank = (start + 1 + end) as f64 / 2.0;
        for &i in &order[start..end] {
            ranks[i] = rank;
        }
        if end - start > 1 {
            ties.push(end - start);
        }
        start = end;
    }
    (ranks, ties)
}

/// Two-sided exact p-value of `W⁺ = w` under the null for `n` untied ranks:
/// `min(1, 2 min(P(W⁺ ≤ w), P(W⁺ ≥ w)))`, the counts of each rank sum over
/// all `2ⁿ` sign patterns found by dynamic programming.
fn exact_p(n: usize, w: f64) -> f64 {
    let max = n * (n + 1) / 2;
    let mut counts = vec![0u64; max + 1];
    counts[0] = 1;
    for k in 1..=n {
        for s in (k..=max).rev() {
            counts[s] += counts[s - k];
        }
    }
    let total = 2f64.powi(n as i32);
    // Without ties w is an integer.
    let w = w.round() as usize;
    let below: u64 = counts[..=w].iter().sum();
    let above: u64 = counts[w..].iter().sum();
    (2.0 * below.min(above) as f64 / total).min(1.0)
}

/// The paired, two-sided Wilcoxon signed-rank test of `x` against `y`
/// (differences `x − y`; definitions in the module docs).
pub fn wilcoxon_signed_rank(x: &[f64], y: &[f64]) -> Result<Wilcoxon, StatsError> {
    let d = differences(x, y)?;
    let pairs = d.len();
    let nonzero: Vec<f64> = d.into_iter().filter(|&v| v != 0.0).collect();
    let n = nonzero.len();
    if n == 0 {
        return Err(StatsError::AllDifferencesZero);
    }
    let abs: Vec<f64> = nonzero.iter().map(|v| v.abs()).collect();
    let (ranks, tie_groups) = average_ranks(&abs);
    let w_plus: f64 = nonzero
        .iter()
        .zip(&ranks)
        .filter(|(v, _)| **v > 0.0)
        .map(|(_, r)| r)
        .sum();
    let total = (n * (n + 1)) as f64 / 2.0;
    let w_minus = total - w_plus;
    let ties = !tie_groups.is_empty();
    let (p_value, method) = if n <= EXACT_MAX_N && !ties {
        (exact_p(n, w_plus), PValueMethod::Exact)
    } else {
        let nf = n as f64;
        let mean = nf * (nf + 1.0) / 4.0;
        let tie_term: f64 = tie_groups
            .iter()
            .map(|&t| {
                let t = t as f64;
                t * t * t - t
            })
            .sum::<f64>()
            / 48.0;
        let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term;
        let diff = w_plus - mean;
        // Continuity correction: half a rank towards the mean, as R's
        // `wilcox.test` and scipy (no correction when W⁺ is the mean).
        let correction = if diff > 0.0 {
            0.5
        } else if diff < 0.0 {
            -0.5
        } else {
            0.0
        };
        let z = (diff - correction) / var.sqrt();
        (
            (erfc(z.abs() / std::f64::consts::SQRT_2)).min(1.0),
            PValueMethod::Normal { z },
        )
    };
    Ok(Wilcoxon {
        pairs,
        zeros_dropped: pairs - n,
        n,
        w_plus,
        w_minus,
        statistic: w_plus.min(w_minus),
        p_value,
        ties,
        method,
    })
}

/// The complementary error function, by the Chebyshev fit of Numerical
/// Recipes (`erfcc`, fractional error below 1.2 × 10⁻⁷ everywhere): ample
/// for a p-value.
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b} (tol {tol})");
    }

    #[test]
    fn quantiles_are_type_7() {
        // By hand, h = (n − 1) p on 1..=5 (n = 5): p = 0.25 → h = 1 → 2;
        // on 1..=4: h = 0.75 → 1 + 0.75 = 1.75, h(0.75) = 2.25 → 3.25.
        close(
            quantile(&[5.0, 1.0, 4.0, 2.0, 3.0], 0.25).unwrap(),
            2.0,
            1e-12,
        );
        close(quantile(&[4.0, 3.0, 2.0, 1.0], 0.25).unwrap(), 1.75, 1e-12);
        close(quantile(&[4.0, 3.0, 2.0, 1.0], 0.75).unwrap(), 3.25, 1e-12);
        close(median(&[4.0, 3.0, 2.0, 1.0]).unwrap(), 2.5, 1e-12);
        close(quantile(&[7.0], 0.9).unwrap(), 7.0, 0.0);
        close(quantile(&[1.0, 9.0], 1.0).unwrap(), 9.0, 0.0);
        assert_eq!(quantile(&[], 0.5), Err(StatsError::Empty));
        assert_eq!(quantile(&[1.0], 1.5), Err(StatsError::Level(1.5)));
        assert!(matches!(
            median(&[1.0, f64::NAN]),
            Err(StatsError::NonFinite(_))
        ));
    }

    #[test]
    fn box_stats_by_hand() {
        // (numpy 2.x percentile([30, 1, …, 9], [25, 50, 75]) → 3.25 5.5 7.75
        // and percentile([20, 1, 2, 3, 4, -20], [25, 75]) → 1.25 3.75.)
        // 1..=9 and 30: q1 = x[2.25] = 3.25, median = 5.5, q3 = x[6.75] =
        // 7.75, IQR 4.5, fences −3.5 and 14.5: whiskers 1 and 9, 30 an
        // outlier.
        let s = box_stats(&[30.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]).unwrap();
        close(s.q1, 3.25, 1e-12);
        close(s.median, 5.5, 1e-12);
        close(s.q3, 7.75, 1e-12);
        close(s.iqr(), 4.5, 1e-12);
        assert_eq!((s.whisker_low, s.whisker_high), (1.0, 9.0));
        assert_eq!(s.outliers, vec![30.0]);
        assert_eq!((s.n, s.min, s.max), (10, 1.0, 30.0));
        // Outliers on both sides: [−20, 1, 2, 3, 4, 20]: q1 = x[1.25] =
        // 1.25, q3 = x[3.75] = 3.75, IQR 2.5, fences −2.5 and 7.5.
        let s = box_stats(&[20.0, 1.0, 2.0, 3.0, 4.0, -20.0]).unwrap();
        close(s.q1, 1.25, 1e-12);
        close(s.q3, 3.75, 1e-12);
        assert_eq!((s.whisker_low, s.whisker_high), (1.0, 4.0));
        assert_eq!(s.outliers, vec![-20.0, 20.0]);
        // A datum exactly on the fence is a whisker, not an outlier:
        // [0, 0, 1, 1, 2.5]: q1 = 0, q3 = 1, fence 2.5 → 2.5 is the whisker.
        let s = box_stats(&[0.0, 0.0, 1.0, 1.0, 2.5]).unwrap();
        assert_eq!(s.whisker_high, 2.5);
        assert!(s.outliers.is_empty());
        // One value: everything collapses onto it.
        let s = box_stats(&[3.0]).unwrap();
        assert_eq!((s.q1, s.median, s.q3), (3.0, 3.0, 3.0));
        assert_eq!((s.whisker_low, s.whisker_high), (3.0, 3.0));
    }

    #[test]
    fn ranks_average_ties() {
        let (r, ties) = average_ranks(&[3.0, 1.0, 3.0, 2.0, 3.0]);
        assert_eq!(r, vec![4.0, 1.0, 4.0, 2.0, 4.0]);
        assert_eq!(ties, vec![3]);
    }

    #[test]
    fn exact_distribution_by_hand() {
        // n = 3: the 8 sign patterns give W⁺ ∈ {0,1,2,3,3,4,5,6}; P(W⁺ ≤ 0)
        // = 1/8, two-sided 1/4; P(W⁺ ≤ 1) = 2/8 → 1/2; W⁺ = 3 → 1.
        close(exact_p(3, 0.0), 0.25, 1e-15);
        close(exact_p(3, 1.0), 0.5, 1e-15);
        close(exact_p(3, 3.0), 1.0, 1e-15);
        close(exact_p(3, 6.0), 0.25, 1e-15);
        // n = 25 does not overflow: the whole distribution sums to 2²⁵.
        close(exact_p(25, 0.0), 2.0 / 2f64.powi(25), 1e-20);
    }

    #[test]
    fn wilcoxon_exact_matches_scipy_example() {
        // scipy.stats.wilcoxon's documented example (the "Darwin" data of
        // its docstring, differences in height of cross- and
        // self-fertilised corn): statistic 24, two-sided p = 0.041259765625
        // (exact). Rechecked with scipy 1.17.1: wilcoxon(d, method="exact")
        // → statistic 24.0, pvalue 0.041259765625.
        let d = [
            6.0, 8.0, 14.0, 16.0, 23.0, 24.0, 28.0, 29.0, 41.0, -48.0, 49.0, 56.0, 60.0, -67.0,
            75.0,
        ];
        let zeros = [0.0; 15];
        let w = wilcoxon_signed_rank(&d, &zeros).unwrap();
        assert_eq!(w.method, PValueMethod::Exact);
        assert_eq!((w.n, w.zeros_dropped), (15, 0));
        assert_eq!(w.statistic, 24.0);
        assert_eq!(w.w_plus, 96.0);
        close(w.p_value, 0.041_259_765_625, 1e-12);
        // Swapping the samples swaps W⁺ and W⁻, not p.
        let r = wilcoxon_signed_rank(&zeros, &d).unwrap();
        assert_eq!((r.w_plus, r.statistic), (24.0, 24.0));
        close(r.p_value, w.p_value, 1e-15);
    }

    #[test]
    fn wilcoxon_normal_with_ties_and_zeros_by_hand() {
        // d = [1, −1, 2, 2, 3, 0, 4, 4, 4, 5]: the zero is dropped (n = 9);
        // |d| ranks: 1,1 → 1.5; 2,2 → 3.5; 3 → 5; 4,4,4 → 7; 5 → 9.
        // W⁺ = 45 − 1.5 = 43.5, mean 22.5, variance 9·10·19/24 − (6+6+24)/48
        // = 71.25 − 0.75 = 70.5; z = (43.5 − 22.5 − 0.5)/√70.5 = 2.44152…,
        // p = erfc(z/√2). scipy 1.17.1: wilcoxon(d, zero_method="wilcox",
        // correction=True, method="approx") → statistic 1.5, pvalue
        // 0.014625802185752967.
        let d = [1.0, -1.0, 2.0, 2.0, 3.0, 0.0, 4.0, 4.0, 4.0, 5.0];
        let w = wilcoxon_signed_rank(&d, &[0.0; 10]).unwrap();
        assert_eq!((w.pairs, w.zeros_dropped, w.n), (10, 1, 9));
        assert!(w.ties);
        assert_eq!(w.w_plus, 43.5);
        assert_eq!(w.statistic, 1.5);
        let z_expected = 20.5 / 70.5f64.sqrt();
        match w.method {
            PValueMethod::Normal { z } => close(z, z_expected, 1e-12),
            PValueMethod::Exact => panic!("ties must use the normal approximation"),
        }
        close(w.p_value, 0.014_625_802_185_752_967, 1e-8);
    }

    #[test]
    fn wilcoxon_large_n_uses_normal() {
        // n = 30 untied: W⁺ = 465 (all positive), mean 232.5, var
        // 30·31·61/24 = 2363.75, z = 232/48.618… = 4.7719…. scipy 1.17.1:
        // wilcoxon(arange(1, 31), correction=True, method="approx") → pvalue
        // 1.8253714563612074e-06.
        let x: Vec<f64> = (1..=30).map(f64::from).collect();
        let w = wilcoxon_signed_rank(&x, &[0.0; 30]).unwrap();
        let z = (465.0 - 232.5 - 0.5) / 2363.75f64.sqrt();
        assert_eq!(w.method, PValueMethod::Normal { z });
        close(w.p_value, erfc(z / std::f64::consts::SQRT_2), 1e-15);
        close(w.p_value, 1.825_371_456_361_207_4e-6, 1e-12);
    }

    #[test]
    fn wilcoxon_errors() {
        assert_eq!(
            wilcoxon_signed_rank(&[1.0], &[1.0, 2.0]),
            Err(StatsError::LengthMismatch { x: 1, y: 2 })
        );
        assert_eq!(
            wilcoxon_signed_rank(&[1.0, 2.0], &[1.0, 2.0]),
            Err(StatsError::AllDifferencesZero)
        );
        assert_eq!(wilcoxon_signed_rank(&[], &[]), Err(StatsError::Empty));
    }

    #[test]
    fn erfc_known_values() {
        // erfc(0) = 1, erfc(1) = 0.157299207050285, erfc(2) = 0.004677734981047
        // (Abramowitz & Stegun table 7.1).
        close(erfc(0.0), 1.0, 2e-7);
        close(erfc(1.0), 0.157_299_207_050_285, 2e-8);
        close(erfc(2.0), 0.004_677_734_981_047, 1e-9);
        close(erfc(-1.0), 2.0 - 0.157_299_207_050_285, 2e-8);
    }

    #[test]
    fn median_difference_includes_zeros() {
        // d = [1, 0, 0, 5] → median 0.5.
        close(
            median_difference(&[2.0, 1.0, 3.0, 9.0], &[1.0, 1.0, 3.0, 4.0]).unwrap(),
            0.5,
            1e-15,
        );
    }
}
