//! The Gaussian prior on the linear mean's weights
//! (`TrainOptions::mean_prior_scale`, `NlmlProblem::with_mean_prior`):
//! its gradient against central finite differences, its value in closed
//! form, and what it is for: on collinear inputs seen only over a small
//! range, the free fit splits a state's own weight between collinear
//! inputs; the prior keeps it at the identity, and the weights the data do
//! determine stay where the flat fit puts them.
#![allow(clippy::unwrap_used)] // test code: panics are the assertions

use faer::Mat;
use pilco::gp::train::{init_theta, train, NlmlProblem, TrainOptions};
use pilco::gp::MeanKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// `x1' = x1 + 0.5 u + noise`, `x2 = x1 + small noise` (collinear with x1).
fn collinear(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x = Mat::zeros(n, 3);
    let mut y = Mat::zeros(n, 2);
    for i in 0..n {
        let x1: f64 = 0.1 * rng.sample::<f64, _>(StandardNormal);
        let x2 = x1 + 0.002 * rng.sample::<f64, _>(StandardNormal);
        let u: f64 = rng.gen_range(-1.0..1.0);
        x[(i, 0)] = x1;
        x[(i, 1)] = x2;
        x[(i, 2)] = u;
        y[(i, 0)] = x1 + 0.5 * u + 0.01 * rng.sample::<f64, _>(StandardNormal);
        y[(i, 1)] = x2 + 0.01 * rng.sample::<f64, _>(StandardNormal);
    }
    (x, y)
}

#[test]
fn the_prior_term_and_its_gradient_match_finite_differences() {
    let (x, y) = collinear(30, 1);
    let col: Vec<f64> = (0..30).map(|i| y[(i, 0)]).collect();
    let mut flat = NlmlProblem::new(&x, &col, MeanKind::Linear, 0, None).unwrap();
    let mut prior = NlmlProblem::new(&x, &col, MeanKind::Linear, 0, None)
        .unwrap()
        .with_mean_prior(&x, &col, 0, 0.1)
        .unwrap();
    let mut theta = init_theta(&x, &col, MeanKind::Linear, 0).unwrap();
    // Move the weights off the fit so every prior term is active.
    theta[5] += 0.3;
    theta[6] -= 0.2;
    theta[7] += 0.1;
    let p = theta.len();
    let (mut g0, mut g1) = (vec![0.0; p], vec![0.0; p]);
    let v0 = flat.eval(&theta, &mut g0).unwrap();
    let v1 = prior.eval(&theta, &mut g1).unwrap();
    assert_eq!(
        v0.nlml, v1.nlml,
        "the prior is a penalty, not part of the nlml"
    );
    // Closed form: ½ Σ (a_c - a0_c)² / τ_c², τ_c = 0.1 std(y - x_0) / std(x_c).
    let std = |v: &[f64]| pilco::gp::train::sample_std(v);
    let r: Vec<f64> = (0..30).map(|i| col[i] - x[(i, 0)]).collect();
    let expected: f64 = (0..3)
        .map(|c| {
            let xc: Vec<f64> = (0..30).map(|i| x[(i, c)]).collect();
            let tau = 0.1 * std(&r) / std(&xc);
            let a0 = if c == 0 { 1.0 } else { 0.0 };
            0.5 * ((theta[5 + c] - a0) / tau).powi(2)
        })
        .sum();
    assert!(
        (v1.penalty - expected).abs() <= 1e-12 * expected,
        "{} vs {expected}",
        v1.penalty
    );
    // Central differences of nlml + penalty (h = 1e-6 on O(1) parameters;
    // truncation h²|f'''|/6 and rounding ε|f|/h are both ≲ 1e-8 relative to
    // the gradient's size here, so 1e-6 relative to ‖fd‖∞ is safe and a
    // wrong prior gradient (off by a factor 2, or a missing term, whose
    // size is ~1e3 here) fails by orders of magnitude).
    let h = 1e-6;
    let mut fd = vec![0.0; p];
    for k in 0..p {
        let (mut tp, mut tm) = (theta.clone(), theta.clone());
        tp[k] += h;
        tm[k] -= h;
        let mut scratch = vec![0.0; p];
        let fp = prior.eval(&tp, &mut scratch).unwrap().total();
        let fm = prior.eval(&tm, &mut scratch).unwrap().total();
        fd[k] = (fp - fm) / (2.0 * h);
    }
    let scale = fd.iter().fold(1.0_f64, |m, v| m.max(v.abs()));
    for k in 0..p {
        assert!(
            (g1[k] - fd[k]).abs() <= 1e-6 * scale,
            "θ[{k}]: analytic {} vs fd {} (scale {scale})",
            g1[k],
            fd[k]
        );
    }
    // Only the weights' gradient changes.
    for k in 0..5 {
        assert_eq!(g0[k], g1[k]);
    }
    assert_ne!(g0[5], g1[5]);
}

#[test]
fn the_prior_keeps_collinear_weights_at_the_identity() {
    let (x, y) = collinear(60, 2);
    let flat = train(
        x.clone(),
        y.clone(),
        MeanKind::Linear,
        &TrainOptions::default(),
    )
    .unwrap()
    .0;
    let prior = train(
        x,
        y,
        MeanKind::Linear,
        &TrainOptions {
            mean_prior_scale: Some(0.1),
            ..TrainOptions::default()
        },
    )
    .unwrap()
    .0;
    let wf = &flat.hypers()[0].mean_weights;
    let wp = &prior.hypers()[0].mean_weights;
    // The data cannot tell x1 from x2 (they differ by 2 % of their spread,
    // less than the noise): the flat fit moves weight off x1.
    let flat_off = (wf[0] - 1.0).abs() + wf[1].abs();
    let prior_off = (wp[0] - 1.0).abs() + wp[1].abs();
    assert!(
        prior_off < 0.25 * flat_off,
        "prior {wp:?} should sit nearer (1, 0, ·) than flat {wf:?}"
    );
    // The action's weight is determined by the data: both find 0.5.
    assert!((wf[2] - 0.5).abs() < 0.02, "{wf:?}");
    assert!((wp[2] - 0.5).abs() < 0.02, "{wp:?}");
}

#[test]
fn bad_scales_are_refused() {
    let (x, y) = collinear(10, 3);
    let col: Vec<f64> = (0..10).map(|i| y[(i, 0)]).collect();
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let err = NlmlProblem::new(&x, &col, MeanKind::Linear, 0, None)
            .unwrap()
            .with_mean_prior(&x, &col, 0, bad)
            .unwrap_err();
        assert!(err.to_string().contains("mean_prior_scale"), "{err}");
    }
    let err = train(
        x,
        y,
        MeanKind::Linear,
        &TrainOptions {
            noise_std_min: vec![0.1],
            ..TrainOptions::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("noise_std_min"), "{err}");
}
