//! Monte Carlo checks: sampling a Gaussian, standard errors, and the test
//! that an analytic moment lies within 4 standard errors of its estimate.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Mat, MatRef};

/// Lower Cholesky factor `L` of an SPD `s` (`s = L Lᵀ`), by hand.
pub fn cholesky(s: MatRef<'_, f64>) -> Mat<f64> {
    let n = s.nrows();
    let mut l = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        let mut diag = s[(j, j)];
        for k in 0..j {
            diag -= l[(j, k)] * l[(j, k)];
        }
        assert!(diag > 0.0, "covariance not positive definite");
        l[(j, j)] = diag.sqrt();
        for i in j + 1..n {
            let mut x = s[(i, j)];
            for k in 0..j {
                x -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = x / l[(j, j)];
        }
    }
    l
}

/// `s⁻¹` of an SPD `s`.
pub fn inverse_spd(s: MatRef<'_, f64>) -> Mat<f64> {
    let n = s.nrows();
    let l = cholesky(s);
    // Solve L L^T X = I column by column.
    let mut inv = Mat::<f64>::zeros(n, n);
    for c in 0..n {
        let mut y = vec![0.0; n];
        for i in 0..n {
            let mut x = if i == c { 1.0 } else { 0.0 };
            for k in 0..i {
                x -= l[(i, k)] * y[k];
            }
            y[i] = x / l[(i, i)];
        }
        for i in (0..n).rev() {
            let mut x = y[i];
            for k in i + 1..n {
                x -= l[(k, i)] * inv[(k, c)];
            }
            inv[(i, c)] = x / l[(i, i)];
        }
    }
    inv
}

/// Mean and standard error (sample std / sqrt N) of a sample.
pub fn mean_and_se(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// How many standard errors the estimate `(estimate, se)` is from `analytic`.
pub fn z_score(analytic: f64, (estimate, se): (f64, f64)) -> f64 {
    assert!(se > 0.0, "zero standard error");
    (estimate - analytic).abs() / se
}

/// Checks `estimate` within 4 standard errors of `analytic`; returns the
/// deviation in standard errors.
pub fn within_4_se(what: &str, analytic: f64, (estimate, se): (f64, f64)) -> f64 {
    assert!(se > 0.0, "{what}: zero standard error");
    let z = z_score(analytic, (estimate, se));
    assert!(
        z <= 4.0,
        "{what}: analytic {analytic:.6e}, Monte Carlo {estimate:.6e} +- {se:.2e} ({z:.2} standard errors)"
    );
    z
}
