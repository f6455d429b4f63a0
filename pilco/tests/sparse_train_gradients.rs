//! The analytic gradient of the penalised FITC nlml with respect to θ (log
//! length scales, log σ_f, log σ_n, the linear mean's weights and bias) and
//! to the inducing inputs, against central finite differences, for every
//! mean kind, over random data, hyperparameters and inducing inputs (not at
//! the data points).
//!
//! Step and tolerance as `train_gradients.rs` (h = 1e-5, error
//! `max_k |g_k - fd_k| ≤ 1e-6 · max(‖fd‖∞, 1)`), whose error budget carries
//! over once the FITC-specific conditioning is bounded: the ridge on `K_mm`
//! is 1e-3 here instead of PILCO's 1e-6, so that cond(K_mm) ≤ ~M σ_f² / 1e-3
//! ≈ 1e4 even for inducing inputs that fall close together, and the
//! rounding of f stays ≈ cond · ε · |f| ≈ 1e-12 |f|, an FD error ≈ 1e-7 |f|
//! at h = 1e-5 (the gradient formulas hold for any ridge: it is a constant on
//! the diagonal). Over 600 fixed cases (`fitc_gradient_margin_over_fixed_cases`)
//! the worst error was 3.0e-7 · max(‖fd‖∞, 1), 3x inside the tolerance.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{random_theta, regression_data};
use faer::Mat;
use pilco::gp::sparse::train::FitcProblem;
use pilco::gp::train::HypPenalty;
use pilco::gp::MeanKind;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const H: f64 = 1e-5;
const REL: f64 = 1e-6;
const FLOOR: f64 = 1.0;
const RIDGE: f64 = 1e-3;

struct Case {
    x: Mat<f64>,
    y: Vec<f64>,
    output: usize,
    theta: Vec<f64>,
    u: Vec<f64>,
}

fn case(seed: u64, mean: MeanKind) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.gen_range(6..=30);
    let d = rng.gen_range(1..=4);
    let m = rng.gen_range(1..=8);
    let output = rng.gen_range(0..d);
    let (x, y) = regression_data(&mut rng, n, d, output);
    let theta = random_theta(&mut rng, &x, mean, 1.5, 0.5..3.0);
    let u = (0..m * d).map(|_| rng.gen_range(-2.0..2.0)).collect();
    Case {
        x,
        y,
        output,
        theta,
        u,
    }
}

fn check(seed: u64, mean: MeanKind) -> Result<f64, TestCaseError> {
    let c = case(seed, mean);
    let pen = HypPenalty::default();
    let pr = FitcProblem::new(&c.x, &c.y, mean, c.output, Some(pen), RIDGE).unwrap();
    let p = c.theta.len();
    let mut g = vec![0.0; p];
    let mut gu = vec![0.0; c.u.len()];
    let v = pr.eval(&c.theta, &c.u, &mut g, Some(&mut gu)).unwrap();
    let f = |theta: &[f64], u: &[f64]| {
        let mut s = vec![0.0; p];
        pr.eval(theta, u, &mut s, None).unwrap().total()
    };
    let mut analytic = g.clone();
    analytic.extend_from_slice(&gu);
    let mut fd = Vec::with_capacity(analytic.len());
    for k in 0..p {
        let mut tp = c.theta.clone();
        tp[k] += H;
        let mut tm = c.theta.clone();
        tm[k] -= H;
        fd.push((f(&tp, &c.u) - f(&tm, &c.u)) / (2.0 * H));
    }
    for k in 0..c.u.len() {
        let mut up = c.u.clone();
        up[k] += H;
        let mut um = c.u.clone();
        um[k] -= H;
        fd.push((f(&c.theta, &up) - f(&c.theta, &um)) / (2.0 * H));
    }
    let scale = fd.iter().fold(FLOOR, |m, v| m.max(v.abs()));
    let err = analytic
        .iter()
        .zip(&fd)
        .fold(0.0, |m, (a, b)| f64::max(m, (a - b).abs()));
    prop_assert!(
        err <= REL * scale,
        "{mean} seed {seed}: max error {err:e} vs scale {scale:e} (f = {}); analytic {analytic:?}, fd {fd:?}",
        v.total()
    );
    Ok(err / scale)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn fitc_gradient_matches_fd_zero_mean(seed in any::<u64>()) {
        check(seed, MeanKind::Zero)?;
    }

    #[test]
    fn fitc_gradient_matches_fd_identity_mean(seed in any::<u64>()) {
        check(seed, MeanKind::Identity)?;
    }

    #[test]
    fn fitc_gradient_matches_fd_linear_mean(seed in any::<u64>()) {
        check(seed, MeanKind::Linear)?;
    }
}

/// The worst relative error over a fixed set of cases, printed (run with
/// `--nocapture`) to document the margin of the tolerance.
#[test]
fn fitc_gradient_margin_over_fixed_cases() {
    let mut worst = 0.0_f64;
    for mean in [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear] {
        for seed in 0..200 {
            let e = check(seed, mean).unwrap();
            worst = worst.max(e);
        }
    }
    eprintln!("worst FITC gradient error over 600 cases: {worst:.3e} of max(|fd|, 1)");
}
