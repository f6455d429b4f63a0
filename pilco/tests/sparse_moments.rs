//! The FITC sparse model with a linear prior mean at Gaussian inputs:
//!
//! * Monte Carlo: every entry of M, S (cross-output terms included) and
//!   Cov[x, f] within 4 standard errors of an estimate from 10^6 samples of
//!   x ~ N(mu, Sigma), Rao-Blackwellised over the sparse posterior given x
//!   (mean `k(x, U) β + A x + b`, latent variance `σ_f² - k(x, U) iK k(U, x)`),
//!   the harness and estimators of `gp_monte_carlo.rs`;
//! * every derivative against central finite differences, the harness and
//!   tolerances of `gp_derivatives.rs`, for the three means and both
//!   variance kinds (with a larger ridge, see [`FD_RIDGE`]);
//! * with the inducing inputs at the training inputs and no ridge, the
//!   sparse model is the full GP (to rounding).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::finite_diff::check_moment_derivatives;
use common::monte_carlo::check_moments_against_monte_carlo;
use common::random::{normal, random_gp, random_sparse, random_spd};
use faer::Mat;
use pilco::gp::sparse::DEFAULT_RIDGE;
use pilco::gp::{
    GaussianInput, GpModel, Inducing, MeanKind, MomentOptions, OutputHyper, SparseGpModel,
    VarianceKind,
};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Posterior means and latent variances (B x E each) at a batch of inputs.
fn batch_predict(model: &SparseGpModel, xs: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
    let (bn, d) = (xs.nrows(), xs.ncols());
    let u = model.support();
    let m = u.nrows();
    let e = model.output_dim();
    let mut means = Mat::<f64>::zeros(bn, e);
    let mut vars = Mat::<f64>::zeros(bn, e);
    for (o, (h, p)) in model.hypers().iter().zip(model.posteriors()).enumerate() {
        let il: Vec<f64> = h.lengthscales_sq().iter().map(|l| 1.0 / l).collect();
        let sf2 = h.signal_var();
        let k = Mat::from_fn(bn, m, |s, j| {
            let q: f64 = (0..d)
                .map(|c| (xs[(s, c)] - u[(j, c)]).powi(2) * il[c])
                .sum();
            sf2 * pilco::linalg::exp_fast(-0.5 * q)
        });
        let kik = &k * &p.inv_k;
        for s in 0..bn {
            let mut mean = h.mean_bias;
            for c in 0..d {
                mean += h.mean_weights[c] * xs[(s, c)];
            }
            let mut quad = 0.0;
            for j in 0..m {
                mean += k[(s, j)] * p.beta[j];
                quad += kik[(s, j)] * k[(s, j)];
            }
            means[(s, o)] = mean;
            vars[(s, o)] = sf2 - quad;
        }
    }
    (means, vars)
}

fn run_monte_carlo(seed: u64, n: usize, m: usize, d: usize, e: usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let model = random_sparse(&mut rng, (n, m, d, e), MeanKind::Linear, DEFAULT_RIDGE);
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
    eprintln!("n={n} M={m} D={d} E={e}: worst deviation {worst:.2} standard errors");
}

#[test]
fn sparse_linear_mean_moments_match_monte_carlo_n80_m15_d3_e2() {
    run_monte_carlo(21, 80, 15, 3, 2);
}

#[test]
fn sparse_linear_mean_moments_match_monte_carlo_n150_m30_d6_e4() {
    run_monte_carlo(22, 150, 30, 6, 4);
}

/// The ridge of the finite-difference models. The derivative code is the
/// full GP's run on (U, β, iK), exact for any of them; the finite
/// differences' rounding budget of `gp_derivatives.rs` assumes |β| up to
/// ~50, which PILCO's ridge (1e-6) does not bound when random inducing
/// inputs fall close together (d = 1, M = 7: cond(K_mm) ~ 1e6, |β| in the
/// thousands, and the stencil's rounding then exceeds 1e-6). A ridge of
/// 1e-3 keeps cond(K_mm) ≲ 1e4 and |β| in the same range as the full GP's.
const FD_RIDGE: f64 = 1e-3;

fn mean_kind() -> impl Strategy<Value = MeanKind> {
    prop_oneof![
        Just(MeanKind::Zero),
        Just(MeanKind::Identity),
        Just(MeanKind::Linear)
    ]
}

fn variance_kind() -> impl Strategy<Value = VarianceKind> {
    prop_oneof![Just(VarianceKind::Full), Just(VarianceKind::MeanOnly)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn sparse_moment_derivatives_match_central_differences(
        seed in any::<u64>(),
        n in 8usize..40,
        m in 2usize..12,
        d in 1usize..5,
        e in 1usize..4,
        mean in mean_kind(),
        variance in variance_kind(),
    ) {
        let e = if mean == MeanKind::Identity { e.min(d) } else { e };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let model = random_sparse(&mut rng, (n, m, d, e), mean, FD_RIDGE);
        check_moment_derivatives(
            d,
            &|i, o| model.moments(i, o).unwrap(),
            seed.wrapping_add(1),
            variance,
        )?;
    }
}

/// Training inputs on a grid with spacing 1.2 and length scales about 0.6,
/// so that K (without noise) is well conditioned.
fn grid_gp(mean: MeanKind) -> GpModel {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let base = random_gp(&mut rng, 20, 2, 2, mean);
    let x = Mat::from_fn(20, 2, |i, c| {
        if c == 0 {
            1.2 * (i % 5) as f64 - 2.4
        } else {
            1.2 * (i / 5) as f64 - 1.8
        }
    });
    let hypers: Vec<OutputHyper> = base
        .hypers()
        .iter()
        .map(|h| OutputHyper {
            log_lengthscales: vec![0.6f64.ln(), 0.7f64.ln()],
            ..h.clone()
        })
        .collect();
    GpModel::new(x, base.targets().clone(), mean, hypers).unwrap()
}

/// `max |a - b| / max |b|` over a matrix.
fn rel(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    common::rel_err(a, b)
}

/// With U = X and no ridge, Q_nn = K and Λ = σ_n² I, so β and iK are the
/// full GP's `(K + σ_n² I)⁻¹ r` and `(K + σ_n² I)⁻¹` (iK = K⁻¹ - (K + K²/σ_n²)⁻¹
/// algebraically). Numerically iK is a difference of two inverses whose
/// entries are up to cond(K)/σ_f² in size, so it carries an absolute error
/// ≈ cond(K) · ε / σ_f²; here cond(K) ≤ 50 (printed), so moments and
/// derivatives agree to 1e-11 relative, measured ~1e-13.
#[test]
fn sparse_with_inducing_at_the_training_inputs_is_the_full_gp() {
    for mean in [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear] {
        let full = grid_gp(mean);
        let sparse = SparseGpModel::new(
            full.inputs().clone(),
            full.targets().clone(),
            mean,
            full.hypers().to_vec(),
            Inducing::Shared(full.inputs().clone()),
            0.0,
        )
        .unwrap();
        let k = pilco::gp::kernel_matrix(full.inputs(), &full.hypers()[0]);
        let ev = k
            .self_adjoint_eigenvalues(faer::Side::Lower)
            .expect("eigenvalues");
        let cond = ev.iter().cloned().fold(0.0, f64::max)
            / ev.iter().cloned().fold(f64::INFINITY, f64::min);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mu = vec![0.3, -0.2];
        let sigma = random_spd(&mut rng, 2, 0.3, 0.05);
        let input = GaussianInput::new(mu, sigma);
        let a = full
            .moments(&input, MomentOptions::FULL_WITH_DERIVATIVES)
            .unwrap();
        let b = sparse
            .moments(&input, MomentOptions::FULL_WITH_DERIVATIVES)
            .unwrap();
        let (da, db) = (a.derivs.unwrap(), b.derivs.unwrap());
        let errs = [
            rel(&common::col(&b.mean), &common::col(&a.mean)),
            rel(&b.cov, &a.cov),
            rel(&b.v, &a.v),
            rel(&db.dm_dmu, &da.dm_dmu),
            rel(&db.ds_dmu, &da.ds_dmu),
            rel(&db.dv_dmu, &da.dv_dmu),
            rel(&db.dm_dsigma, &da.dm_dsigma),
            rel(&db.ds_dsigma, &da.ds_dsigma),
            rel(&db.dv_dsigma, &da.dv_dsigma),
        ];
        let worst = errs.iter().cloned().fold(0.0, f64::max);
        eprintln!("{mean}: cond(K) = {cond:.1}, worst relative difference {worst:.3e}");
        assert!(
            cond < 50.0,
            "the grid problem is not well conditioned: {cond}"
        );
        assert!(worst <= 1e-11, "{mean}: sparse (U = X) vs full GP {errs:?}");
        // Deterministic predictions too.
        let (m1, v1) = full.predict(&[0.1, 0.4]).unwrap();
        let (m2, v2) = sparse.predict(&[0.1, 0.4]).unwrap();
        for o in 0..2 {
            assert!((m1[o] - m2[o]).abs() <= 1e-11 * m1[o].abs().max(1.0));
            assert!((v1[o] - v2[o]).abs() <= 1e-11);
        }
    }
}
