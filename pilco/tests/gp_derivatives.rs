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

use common::finite_diff::check_moment_derivatives;
use common::random::{random_gp, random_spd};
use pilco::gp::{MeanKind, MomentOptions, VarianceKind};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
        check_moment_derivatives(
            d,
            &|i, o| model.moments(i, o).unwrap(),
            seed.wrapping_add(1),
            variance,
        )?;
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
