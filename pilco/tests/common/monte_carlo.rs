//! Monte Carlo checks: sampling a Gaussian, standard errors, and the test
//! that an analytic moment lies within 4 standard errors of its estimate.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Mat, MatRef};
use pilco::gp::Moments;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::random::normal;

/// Samples of [`check_moments_against_monte_carlo`].
pub const SAMPLES: usize = 1_000_000;
const BATCH: usize = 2_000;
const SIGMAS: f64 = 4.0;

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

/// Accumulates sums and sums of squares of per-sample terms.
struct Stat {
    sum: Vec<f64>,
    sq: Vec<f64>,
}
impl Stat {
    fn new(k: usize) -> Self {
        Self {
            sum: vec![0.0; k],
            sq: vec![0.0; k],
        }
    }
    fn add(&mut self, i: usize, v: f64) {
        self.sum[i] += v;
        self.sq[i] += v * v;
    }
    fn mean_se(&self, i: usize, n: usize) -> (f64, f64) {
        let m = self.sum[i] / n as f64;
        let var = (self.sq[i] / n as f64 - m * m).max(0.0) * n as f64 / (n as f64 - 1.0);
        (m, (var / n as f64).sqrt())
    }
}

pub fn sample_inputs(rng: &mut ChaCha8Rng, mu: &[f64], chol: &Mat<f64>, out: &mut Mat<f64>) {
    let d = mu.len();
    for s in 0..out.nrows() {
        let z: Vec<f64> = (0..d).map(|_| normal(rng)).collect();
        for r in 0..d {
            let mut v = mu[r];
            for c in 0..=r {
                v += chol[(r, c)] * z[c];
            }
            out[(s, r)] = v;
        }
    }
}

/// Checks every entry of the moments `pred` of a model at `N(mu, sigma)`
/// (M, S with its cross-output terms, Cov[x, f]) within 4 standard errors
/// of a Monte Carlo estimate over [`SAMPLES`] inputs (seeded by `seed`),
/// Rao-Blackwellised over the GP given x: `predict` maps a batch of inputs
/// (B x D) to the posterior means and latent variances (B x E each).
/// Returns the worst deviation in standard errors.
pub fn check_moments_against_monte_carlo(
    pred: &Moments,
    mu: &[f64],
    sigma: &Mat<f64>,
    seed: u64,
    mut predict: impl FnMut(&Mat<f64>) -> (Mat<f64>, Mat<f64>),
) -> f64 {
    let (d, e) = (mu.len(), pred.mean.len());
    let chol = pilco::linalg::Cholesky::new_exact(sigma.as_ref(), "Sigma")
        .unwrap()
        .l;

    // One pass. S is estimated as the sample covariance, written with the
    // analytic mean as centring constant c (an exact identity:
    // mean[(m_a-c_a)(m_b-c_b)] - (M̂_a-c_a)(M̂_b-c_b) is the sample covariance
    // for any c); the standard error is that of the per-sample term.
    let c = pred.mean.clone();
    let mut stat_m = Stat::new(e);
    let mut stat_s = Stat::new(e * e);
    let mut stat_c = Stat::new(d * e);
    let mut xs = Mat::<f64>::zeros(BATCH, d);
    let mut srng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    for _ in 0..SAMPLES / BATCH {
        sample_inputs(&mut srng, mu, &chol, &mut xs);
        let (means, vars) = predict(&xs);
        for s in 0..BATCH {
            for a in 0..e {
                stat_m.add(a, means[(s, a)]);
                for b in 0..e {
                    let mut t = (means[(s, a)] - c[a]) * (means[(s, b)] - c[b]);
                    if a == b {
                        t += vars[(s, a)];
                    }
                    stat_s.add(a + e * b, t);
                }
                for k in 0..d {
                    stat_c.add(k + d * a, (xs[(s, k)] - mu[k]) * means[(s, a)]);
                }
            }
        }
    }
    let m_hat: Vec<f64> = (0..e).map(|a| stat_m.sum[a] / SAMPLES as f64).collect();
    for a in 0..e {
        for b in 0..e {
            stat_s.sum[a + e * b] -= SAMPLES as f64 * (m_hat[a] - c[a]) * (m_hat[b] - c[b]);
        }
    }

    let mut worst = 0.0_f64;
    let mut check = |name: String, est: (f64, f64), analytic: f64| {
        let z = (analytic - est.0).abs() / est.1;
        worst = worst.max(z);
        assert!(
            z <= SIGMAS,
            "{name}: analytic {analytic:.8} vs MC {:.8} ± {:.2e} (SE): {z:.2} SE",
            est.0,
            est.1
        );
    };
    for a in 0..e {
        check(format!("M[{a}]"), stat_m.mean_se(a, SAMPLES), pred.mean[a]);
        for b in 0..e {
            check(
                format!("S[{a},{b}]"),
                stat_s.mean_se(a + e * b, SAMPLES),
                pred.cov[(a, b)],
            );
        }
        for k in 0..d {
            check(
                format!("C[{k},{a}]"),
                stat_c.mean_se(k + d * a, SAMPLES),
                pred.io_cov[(k, a)],
            );
        }
    }
    // Cross-output covariances must be genuinely non-zero for the test to mean something.
    assert!(pred.cov[(0, 1)].abs() > 10.0 * stat_s.mean_se(e, SAMPLES).1);
    worst
}
