//! The adjoint of moment matching (`MomentCache::vjp`) equals the transposed
//! forward Jacobians applied to the same output adjoints, for every mean
//! function and both variance kinds. Both are analytic and share no code
//! beyond the forward pass, so they must agree to rounding: 1e-11 relative to
//! the largest entry (n ≤ 30 terms in each contraction).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{normal, random_gp, random_spd};
use faer::Mat;
use pilco::gp::{moment_match_with_cache, MeanKind, MomentOptions, VarianceKind};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn check(seed: u64, n: usize, d: usize, e: usize, mean: MeanKind, variance: VarianceKind) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let model = random_gp(&mut rng, n, d, e, mean);
    let mu: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
    let sigma = random_spd(&mut rng, d, 0.2, 0.01);
    let opts = MomentOptions {
        variance,
        derivatives: true,
    };
    let (m, cache) = moment_match_with_cache(&model.parts(), &mu, sigma.as_ref(), opts).unwrap();
    let j = m.derivs.unwrap();
    let m_bar: Vec<f64> = (0..e).map(|_| normal(&mut rng)).collect();
    // A non-symmetric S adjoint: only its symmetric part may matter.
    let s_bar = Mat::from_fn(e, e, |_, _| normal(&mut rng));
    let v_bar = Mat::from_fn(d, e, |_, _| normal(&mut rng));
    let (mu_bar, sig_bar) = cache.vjp(&m_bar, s_bar.as_ref(), v_bar.as_ref()).unwrap();

    let ybar_s: Vec<f64> = (0..e * e).map(|k| s_bar[(k % e, k / e)]).collect();
    let ybar_v: Vec<f64> = (0..d * e).map(|k| v_bar[(k % d, k / d)]).collect();
    let contract = |jm: &Mat<f64>, js: &Mat<f64>, jv: &Mat<f64>, col: usize| -> f64 {
        (0..e).map(|r| jm[(r, col)] * m_bar[r]).sum::<f64>()
            + (0..e * e).map(|r| js[(r, col)] * ybar_s[r]).sum::<f64>()
            + (0..d * e).map(|r| jv[(r, col)] * ybar_v[r]).sum::<f64>()
    };
    let mut scale = 0.0_f64;
    let mut err = 0.0_f64;
    for l in 0..d {
        let want = contract(&j.dm_dmu, &j.ds_dmu, &j.dv_dmu, l);
        scale = scale.max(want.abs());
        err = err.max((want - mu_bar[l]).abs());
    }
    for l in 0..d {
        for k in 0..d {
            let want = contract(&j.dm_dsigma, &j.ds_dsigma, &j.dv_dsigma, k + d * l);
            scale = scale.max(want.abs());
            err = err.max((want - sig_bar[(k, l)]).abs());
        }
    }
    assert!(scale > 1e-3, "degenerate case");
    assert!(
        err <= 1e-11 * scale,
        "adjoint vs Jacobianᵀ: {err:e} (scale {scale:e})"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
    #[test]
    fn adjoint_equals_transposed_jacobians(
        seed in any::<u64>(),
        n in 3usize..30,
        d in 1usize..6,
        e in 1usize..5,
        mean in prop_oneof![Just(MeanKind::Zero), Just(MeanKind::Identity), Just(MeanKind::Linear)],
        variance in prop_oneof![Just(VarianceKind::Full), Just(VarianceKind::MeanOnly)],
    ) {
        let e = if mean == MeanKind::Identity { e.min(d) } else { e };
        check(seed, n, d, e, mean, variance);
    }
}

#[test]
fn adjoint_at_robotino_shape() {
    check(5, 60, 18, 9, MeanKind::Linear, VarianceKind::Full);
}
