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

use common::monte_carlo::check_moments_against_monte_carlo;
use common::random::{normal, random_gp, random_spd};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use pilco::gp::{GaussianInput, GpModel, MeanKind, MomentOptions};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
    let worst =
        check_moments_against_monte_carlo(&pred, &mu, &sigma, seed, |xs| batch_predict(&model, xs));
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
