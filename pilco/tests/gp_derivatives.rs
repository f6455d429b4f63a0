//! Every moment-matching derivative against central finite differences, in
//! property tests over random GPs, inputs and covariances, for the zero,
//! identity and linear prior means and both variance kinds.
//!
//! The finite differences use the five-point central stencil with
//! h = 1e-3: truncation error O(h⁴ f⁽⁵⁾/30) ~ 1e-11 on these problems (length
//! scales O(1), variances down to 0.01; a case with Sigma_11 = 0.018 measured
//! 5e-10 at h = 3e-3 and 1e-11 at h = 1e-3). Round-off is the larger term: the outputs
//! are sums of β_i β_j Q_ij with |β| up to ~50 (noise std ~0.05), i.e. terms
//! up to ~2.5e3 that cancel down to S ~ 1e-3, so S carries an absolute error
//! of ~1e-11 and its difference quotient ~1e-8 at worst (measured on the
//! worst random case found: FD and analytic agree to 1.2e-9 at h = 1e-3, to
//! 5e-9 at h = 1e-4), which sets the absolute floor. Hence a relative error of 1e-6
//! (measured as max |analytic - FD| / max |FD| over each Jacobian, with an
//! absolute floor of 1e-8 for Jacobians whose entries are all small) only passes
//! a correct derivative. Covariance derivatives are compared along symmetric
//! perturbations Sigma + h (E_kl + E_lk)/2, which is what the symmetrised
//! analytic columns represent.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{normal, random_gp, random_spd};
use faer::Mat;
use pilco::gp::{GaussianInput, GpModel, MeanKind, MomentOptions, Moments, VarianceKind};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const H: f64 = 1e-3;
const REL_TOL: f64 = 1e-6;
const ABS_FLOOR: f64 = 1e-8;

/// Flatten (M, vec(S), vec(V)) of a prediction.
fn outputs(m: &Moments) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let e = m.mean.len();
    let d = m.v.nrows();
    let s = (0..e * e).map(|k| m.cov[(k % e, k / e)]).collect();
    let v = (0..d * e).map(|k| m.v[(k % d, k / d)]).collect();
    (m.mean.clone(), s, v)
}

fn compare(name: &str, analytic: &Mat<f64>, fd: &Mat<f64>) -> Result<(), TestCaseError> {
    let mut num = 0.0_f64;
    let mut den = 0.0_f64;
    for j in 0..fd.ncols() {
        for i in 0..fd.nrows() {
            num = num.max((analytic[(i, j)] - fd[(i, j)]).abs());
            den = den.max(fd[(i, j)].abs());
        }
    }
    let err = num / den.max(ABS_FLOOR / REL_TOL);
    prop_assert!(
        err <= REL_TOL,
        "{name}: relative error {err:e} (max |FD| = {den:e})"
    );
    Ok(())
}

fn check_model(model: &GpModel, seed: u64, variance: VarianceKind) -> Result<(), TestCaseError> {
    let d = model.input_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mu: Vec<f64> = (0..d).map(|_| 0.7 * normal(&mut rng)).collect();
    let sigma = random_spd(&mut rng, d, 0.2, 0.01);
    let opts = MomentOptions {
        variance,
        derivatives: true,
    };
    let plain = MomentOptions {
        variance,
        derivatives: false,
    };
    let base = model
        .moments(&GaussianInput::new(mu.clone(), sigma.clone()), opts)
        .unwrap();
    let dv = base.derivs.as_ref().unwrap();
    let e = base.mean.len();

    let eval = |mu: &[f64], s: &Mat<f64>| {
        outputs(
            &model
                .moments(&GaussianInput::new(mu.to_vec(), s.clone()), plain)
                .unwrap(),
        )
    };
    let mut fd_m_mu = Mat::<f64>::zeros(e, d);
    let mut fd_s_mu = Mat::<f64>::zeros(e * e, d);
    let mut fd_v_mu = Mat::<f64>::zeros(d * e, d);
    // Five-point central stencil: (-f(+2h) + 8 f(+h) - 8 f(-h) + f(-2h)) / 12h.
    let stencil = |f: &dyn Fn(f64) -> (Vec<f64>, Vec<f64>, Vec<f64>)| {
        let (p2, p1, m1, m2) = (f(2.0 * H), f(H), f(-H), f(-2.0 * H));
        let comb = |a: &[f64], b: &[f64], c: &[f64], d: &[f64]| -> Vec<f64> {
            (0..a.len())
                .map(|r| (-a[r] + 8.0 * b[r] - 8.0 * c[r] + d[r]) / (12.0 * H))
                .collect::<Vec<f64>>()
        };
        (
            comb(&p2.0, &p1.0, &m1.0, &m2.0),
            comb(&p2.1, &p1.1, &m1.1, &m2.1),
            comb(&p2.2, &p1.2, &m1.2, &m2.2),
        )
    };
    for l in 0..d {
        let g = stencil(&|h: f64| {
            let mut p = mu.clone();
            p[l] += h;
            eval(&p, &sigma)
        });
        for (fd, xs) in [
            (&mut fd_m_mu, &g.0),
            (&mut fd_s_mu, &g.1),
            (&mut fd_v_mu, &g.2),
        ] {
            for r in 0..xs.len() {
                fd[(r, l)] = xs[r];
            }
        }
    }
    let mut fd_m_s = Mat::<f64>::zeros(e, d * d);
    let mut fd_s_s = Mat::<f64>::zeros(e * e, d * d);
    let mut fd_v_s = Mat::<f64>::zeros(d * e, d * d);
    for l in 0..d {
        for k in 0..d {
            let g = stencil(&|h: f64| {
                let mut p = sigma.clone();
                p[(k, l)] += 0.5 * h;
                p[(l, k)] += 0.5 * h;
                eval(&mu, &p)
            });
            let col = k + d * l;
            for (fd, xs) in [
                (&mut fd_m_s, &g.0),
                (&mut fd_s_s, &g.1),
                (&mut fd_v_s, &g.2),
            ] {
                for r in 0..xs.len() {
                    fd[(r, col)] = xs[r];
                }
            }
        }
    }
    compare("dM/dmu", &dv.dm_dmu, &fd_m_mu)?;
    compare("dS/dmu", &dv.ds_dmu, &fd_s_mu)?;
    compare("dV/dmu", &dv.dv_dmu, &fd_v_mu)?;
    compare("dM/dSigma", &dv.dm_dsigma, &fd_m_s)?;
    compare("dS/dSigma", &dv.ds_dsigma, &fd_s_s)?;
    compare("dV/dSigma", &dv.dv_dsigma, &fd_v_s)?;
    Ok(())
}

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
    fn moment_derivatives_match_central_differences(
        seed in any::<u64>(),
        n in 5usize..30,
        d in 1usize..5,
        e in 1usize..4,
        mean in mean_kind(),
        variance in variance_kind(),
    ) {
        let e = if mean == MeanKind::Identity { e.min(d) } else { e };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let model = random_gp(&mut rng, n, d, e, mean);
        check_model(&model, seed.wrapping_add(1), variance)?;
    }
}

/// The affine terms must actually be exercised: with A != 0 the derivatives
/// differ from those of the zero-mean residual GP.
#[test]
fn linear_mean_changes_the_derivatives() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let model = random_gp(&mut rng, 20, 3, 2, MeanKind::Linear);
    let zero_parts = {
        let mut p = model.parts();
        for o in &mut p.outputs {
            o.mean_weights = &[0.0, 0.0, 0.0];
            o.mean_bias = 0.0;
        }
        p
    };
    let mu = vec![0.1, -0.2, 0.3];
    let sigma = random_spd(&mut rng, 3, 0.2, 0.01);
    let a = pilco::gp::moment_match(
        &model.parts(),
        &mu,
        sigma.as_ref(),
        MomentOptions::FULL_WITH_DERIVATIVES,
    )
    .unwrap();
    let b = pilco::gp::moment_match(
        &zero_parts,
        &mu,
        sigma.as_ref(),
        MomentOptions::FULL_WITH_DERIVATIVES,
    )
    .unwrap();
    let (da, db) = (a.derivs.unwrap(), b.derivs.unwrap());
    let diff = (0..da.ds_dsigma.ncols())
        .map(|j| (da.ds_dsigma[(1, j)] - db.ds_dsigma[(1, j)]).abs())
        .fold(0.0, f64::max);
    assert!(
        diff > 1e-3,
        "linear mean did not change dS/dSigma ({diff:e})"
    );
}
