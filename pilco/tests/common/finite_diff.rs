//! Finite-difference checks of the three outputs (mean, covariance or
//! variance, and `V`) of a moment-matching map, for proptest.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Col, Mat};
use proptest::prelude::*;

/// The 5-point central stencil `(-f(2h) + 8 f(h) - 8 f(-h) + f(-2h)) / 12h`
/// of each of the three outputs of `f`, step `h`.
pub fn stencil(h: f64, f: impl Fn(f64) -> [Vec<f64>; 3]) -> [Vec<f64>; 3] {
    let (p2, p1, m1, m2) = (f(2.0 * h), f(h), f(-h), f(-2.0 * h));
    std::array::from_fn(|o| {
        (0..p1[o].len())
            .map(|r| (-p2[o][r] + 8.0 * p1[o][r] - 8.0 * m1[o][r] + m2[o][r]) / (12.0 * h))
            .collect()
    })
}

/// Column `col` of `analytic` against the finite differences `fd`: each
/// entry within `rel_tol |fd| + abs_floor`.
pub fn check_column(
    what: &str,
    analytic: &Mat<f64>,
    col: usize,
    fd: &[f64],
    rel_tol: f64,
    abs_floor: f64,
) -> Result<(), TestCaseError> {
    prop_assert_eq!(analytic.nrows(), fd.len());
    for (r, &f) in fd.iter().enumerate() {
        let a = analytic[(r, col)];
        prop_assert!(
            (a - f).abs() <= rel_tol * f.abs() + abs_floor,
            "{} row {} column {}: analytic {:e}, finite difference {:e}",
            what,
            r,
            col,
            a,
            f
        );
    }
    Ok(())
}

/// A Gaussian input of dimension `d <= 4` from drawn numbers: `m = m_raw[..d]`,
/// `s = A Aᵀ / d + 0.05 I` with `A_ij = a_raw[4 i + j]` (SPD, and a
/// stencil step of a few `1e-4` cannot leave the cone).
pub fn gaussian(d: usize, m_raw: &[f64], a_raw: &[f64]) -> (Col<f64>, Mat<f64>) {
    let m = Col::from_fn(d, |i| m_raw[i]);
    let a = Mat::from_fn(d, d, |i, j| a_raw[i * 4 + j]);
    let mut s = &a * a.transpose() * (1.0 / d as f64);
    for i in 0..d {
        s[(i, i)] += 0.05;
    }
    (m, s)
}
