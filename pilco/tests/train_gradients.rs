//! The analytic gradient of the penalised nlml against central finite
//! differences, for every mean kind, over random data and hyperparameters.

// Test helpers outside #[test] functions: unwrap is their assertion.
#![allow(clippy::unwrap_used)]

mod common;

use common::random::{random_theta, regression_data};
use faer::Mat;
use pilco::gp::train::{nlml_and_grad, sample_std, HypPenalty};
use pilco::gp::MeanKind;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Step of the central difference in θ (log hypers and mean parameters are
/// all O(1)).
const H: f64 = 1e-5;
/// Relative tolerance, with respect to ‖fd‖∞ (see [`FLOOR`]).
const REL: f64 = 1e-6;
/// Tolerance: `max_k |g_k - fd_k| ≤ REL · max(‖fd‖∞, FLOOR)`, the measure the
/// reference files use (`max|analytic - FD| / max|FD|`), with an absolute
/// floor of REL·FLOOR = 1e-6. A per-component relative test is not
/// meaningful: a component can be 1e-4 of the others (a length scale 100x
/// the data's spread), and then its finite difference is dominated by the
/// rounding of f. That rounding is ~κ·ε·|f| (κ = cond(K + σ_n² I), observed
/// ≈ 3e-13·|f|), giving an FD error ~1.5e-8·|f|, and |f| ≤ 31·‖g‖∞ over 9000
/// sampled cases (∂/∂log σ_n ≈ n - data-fit term keeps ‖g‖∞ comparable to
/// |f|). Truncation h²|f'''|/6, with |f'''| ≲ 40·‖g‖∞ (the p = 30 penalty's
/// third derivative over its first is ≤ p²/log(100)² ≈ 42 at u ≈ 1), is
/// ≤ 1e-9·‖g‖∞. The worst error over those 9000 cases (3000 per mean kind)
/// was 5.8e-8·‖fd‖∞, 17x inside the tolerance; scaling one gradient term by
/// 1 + 1e-4 makes every mean kind fail.
const FLOOR: f64 = 1.0;

fn case(seed: u64, mean: MeanKind) -> (Mat<f64>, Vec<f64>, usize, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.gen_range(5..=24);
    let d = rng.gen_range(1..=4);
    let output = rng.gen_range(0..d);
    let (x, y) = regression_data(&mut rng, n, d, output);
    // Length scales within ±5 of log std(X_d): up to 1.09 curb widths
    // (log 100 = 4.6), where the penalty and its derivatives are large.
    // σ_f/σ_n between e^0.5 and e^4 (cond(K + σ_n² I) ≤ 1 + n e⁸ ≈ 7e4).
    let theta = random_theta(&mut rng, &x, mean, 5.0, 0.5..4.0);
    (x, y, output, theta)
}

fn check(seed: u64, mean: MeanKind) -> Result<(), TestCaseError> {
    let (x, y, output, theta) = case(seed, mean);
    let pen = HypPenalty::default();
    let p = theta.len();
    let mut g = vec![0.0; p];
    let v = nlml_and_grad(&x, &y, mean, output, &theta, Some(&pen), &mut g).unwrap();
    let mut scratch = vec![0.0; p];
    let mut fd = vec![0.0; p];
    for k in 0..p {
        let mut tp = theta.clone();
        tp[k] += H;
        let fp = nlml_and_grad(&x, &y, mean, output, &tp, Some(&pen), &mut scratch).unwrap();
        let mut tm = theta.clone();
        tm[k] -= H;
        let fm = nlml_and_grad(&x, &y, mean, output, &tm, Some(&pen), &mut scratch).unwrap();
        fd[k] = (fp.total() - fm.total()) / (2.0 * H);
    }
    let scale = fd.iter().fold(FLOOR, |m, v| m.max(v.abs()));
    let err = g
        .iter()
        .zip(&fd)
        .fold(0.0, |m, (a, b)| f64::max(m, (a - b).abs()));
    prop_assert!(
        err <= REL * scale,
        "{mean} seed {seed}: max error {err:e} vs scale {scale:e} (f = {}); analytic {g:?}, fd {fd:?}, θ = {theta:?}",
        v.total()
    );
    Ok(())
}

proptest! {
    // 48 random problems per mean kind: each costs 2p + 1 evaluations of an
    // n ≤ 24 GP, so the whole test takes well under a second.
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn gradient_matches_fd_zero_mean(seed in any::<u64>()) {
        check(seed, MeanKind::Zero)?;
    }

    #[test]
    fn gradient_matches_fd_identity_mean(seed in any::<u64>()) {
        check(seed, MeanKind::Identity)?;
    }

    #[test]
    fn gradient_matches_fd_linear_mean(seed in any::<u64>()) {
        check(seed, MeanKind::Linear)?;
    }
}

#[test]
fn penalty_gradient_is_checked_where_it_dominates() {
    // A case whose length scale is 5 past log std(X): the penalty term
    // (≈ 12) and its gradient (≈ 80) dominate component 0, so a wrong penalty
    // derivative cannot hide below the tolerance.
    let n = 10;
    let x = Mat::from_fn(n, 1, |i, _| i as f64 / 3.0);
    let y: Vec<f64> = (0..n).map(|i| (i as f64 / 3.0).sin()).collect();
    let col: Vec<f64> = (0..n).map(|i| x[(i, 0)]).collect();
    let theta = vec![sample_std(&col).ln() + 5.0, 0.0, -2.0];
    let pen = HypPenalty::default();
    let mut g = vec![0.0; 3];
    let with = nlml_and_grad(&x, &y, MeanKind::Zero, 0, &theta, Some(&pen), &mut g).unwrap();
    let mut g0 = vec![0.0; 3];
    let without = nlml_and_grad(&x, &y, MeanKind::Zero, 0, &theta, None, &mut g0).unwrap();
    let u: f64 = 5.0 / 100f64.ln();
    assert!((with.penalty - u.powi(30)).abs() <= 1e-12 * u.powi(30));
    assert_eq!(without.penalty, 0.0);
    let dpen = 30.0 * u.powi(29) / 100f64.ln();
    // Both gradients come from the same kernel pass; the penalty adds exactly
    // its closed-form derivative (up to rounding of the addition).
    assert!(
        (g[0] - g0[0] - dpen).abs() <= 1e-12 * dpen,
        "{} vs {}",
        g[0] - g0[0],
        dpen
    );
    let mut s = vec![0.0; 3];
    let mut tp = theta.clone();
    tp[0] += H;
    let fp = nlml_and_grad(&x, &y, MeanKind::Zero, 0, &tp, Some(&pen), &mut s).unwrap();
    let mut tm = theta.clone();
    tm[0] -= H;
    let fm = nlml_and_grad(&x, &y, MeanKind::Zero, 0, &tm, Some(&pen), &mut s).unwrap();
    let fd = (fp.total() - fm.total()) / (2.0 * H);
    assert!((g[0] - fd).abs() <= REL * fd.abs(), "{} vs {fd}", g[0]);
}
