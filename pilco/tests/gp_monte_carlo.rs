//! Moment matching against Monte Carlo: for random GPs with a linear prior
//! mean (non-trivial A and b), the predicted mean M, covariance S (cross-output
//! terms included) and input-output covariance Cov[x, f] match estimates from
//! N = 10^6 samples of x ~ N(mu, Sigma) within 4 standard errors, entry by
//! entry.
//!
//! Estimators (Rao-Blackwellised over the GP given x, which is exact):
//! * M_a     ≈ mean of m_a(x_i)                         (posterior mean at x_i);
//! * S_ab    ≈ sample covariance of m_a(x_i), m_b(x_i) plus δ_ab mean of
//!   v_a(x_i), v_a the latent posterior variance (outputs are conditionally
//!   independent given x);
//! * C_ka    ≈ mean of (x_ik - mu_k) m_a(x_i)  (mu is known exactly).
//!
//! The standard error of each entry is the sample standard deviation of its
//! per-sample term divided by sqrt(N). With ~50 entries per case, a
//! correct implementation exceeds 4 SE somewhere with probability ~3e-3; the
//! seeds are fixed, so the test is deterministic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{normal, random_gp, random_spd};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use pilco::gp::{GaussianInput, GpModel, MeanKind, MomentOptions};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const SAMPLES: usize = 1_000_000;
const BATCH: usize = 2_000;
const SIGMAS: f64 = 4.0;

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

fn sample_inputs(rng: &mut ChaCha8Rng, mu: &[f64], chol: &Mat<f64>, out: &mut Mat<f64>) {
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

/// Posterior means (B x E) and latent variances (B x E) at a batch of inputs,
/// with the kernel distances, `K_x (K + σ²I)^-1` and `K_x β` as matrix products.
fn batch_predict(model: &GpModel, xs: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
    let (bn, d) = (xs.nrows(), xs.ncols());
    let n = model.n();
    let e = model.output_dim();
    let x = model.inputs();
    let mut means = Mat::<f64>::zeros(bn, e);
    let mut vars = Mat::<f64>::zeros(bn, e);
    let mut kx = Mat::<f64>::zeros(bn, n);
    for (o, (h, p)) in model.hypers().iter().zip(model.posteriors()).enumerate() {
        let il: Vec<f64> = h.lengthscales_sq().iter().map(|l| 1.0 / l).collect();
        let sf2 = h.signal_var();
        // -0.5 |xs_s - x_j|²_Λ = xs_s·Λ⁻¹x_j - 0.5|xs_s|² - 0.5|x_j|²
        let xl = Mat::from_fn(n, d, |j, c| x[(j, c)] * il[c]);
        matmul(
            kx.as_mut(),
            Accum::Replace,
            xs.as_ref(),
            xl.transpose(),
            1.0,
            Par::Seq,
        );
        let ns: Vec<f64> = (0..bn)
            .map(|s| (0..d).map(|c| xs[(s, c)] * xs[(s, c)] * il[c]).sum::<f64>())
            .collect();
        let ln_sf2 = sf2.ln();
        for j in 0..n {
            let nj: f64 = (0..d).map(|c| x[(j, c)] * xl[(j, c)]).sum();
            let col = kx.col_as_slice_mut(j);
            // pilco's exp_fast (within two ulp of libm, tested in linalg),
            // not libm's: right after faer's matrix product the upper vector
            // registers are left dirty, and on some hosts each libm exp call
            // then pays an SSE/AVX state transition (measured 240 ns a call
            // instead of 10; this file took 160 s instead of a few).
            for s in 0..bn {
                col[s] = pilco::linalg::exp_fast(ln_sf2 + col[s] - 0.5 * ns[s] - 0.5 * nj);
            }
        }
        // kᵀ(K+σ²I)⁻¹k = |L⁻¹ k|² with one triangular solve for the batch.
        let mut lk = kx.transpose().to_owned();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            p.chol.l.as_ref(),
            lk.as_mut(),
            Par::Seq,
        );
        let beta = Mat::from_fn(n, 1, |j, _| p.beta[j]);
        let mut kb = Mat::<f64>::zeros(bn, 1);
        matmul(
            kb.as_mut(),
            Accum::Replace,
            kx.as_ref(),
            beta.as_ref(),
            1.0,
            Par::Seq,
        );
        let quad: Vec<f64> = (0..bn)
            .map(|s| lk.col_as_slice(s).iter().map(|v| v * v).sum::<f64>())
            .collect();
        for s in 0..bn {
            let mut m = h.mean_bias + kb[(s, 0)];
            for c in 0..d {
                m += h.mean_weights[c] * xs[(s, c)];
            }
            means[(s, o)] = m;
            vars[(s, o)] = sf2 - quad[s];
        }
    }
    (means, vars)
}

fn run_case(seed: u64, n: usize, d: usize, e: usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let model = random_gp(&mut rng, n, d, e, MeanKind::Linear);
    let mu: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
    let sigma = random_spd(&mut rng, d, 0.3, 0.02);
    let pred = model
        .moments(
            &GaussianInput::new(mu.clone(), sigma.clone()),
            MomentOptions::FULL,
        )
        .unwrap();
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
        sample_inputs(&mut srng, &mu, &chol, &mut xs);
        let (means, vars) = batch_predict(&model, &xs);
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
    eprintln!("n={n} D={d} E={e}: worst deviation {worst:.2} standard errors");
}

#[test]
fn linear_mean_moments_match_monte_carlo_n50_d3_e2() {
    run_case(11, 50, 3, 2);
}

#[test]
fn linear_mean_moments_match_monte_carlo_n100_d9_e4() {
    run_case(12, 100, 9, 4);
}
