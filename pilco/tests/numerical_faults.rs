//! Numerical faults forced on purpose, and what the library does with each
//! (the fault list of issue 18's note, `docs/robustness.md`):
//!
//! 1. A kernel matrix `K + σ_n² I` that is singular (duplicated inputs,
//!    noise-free targets, a tiny noise): evaluating the training objective
//!    there is a typed `NotPositiveDefinite` error, not a panic or a NaN;
//!    training treats such points as failed line-search points and backs
//!    off, and the model is factorised with escalating jitter
//!    (`linalg::JITTER_LADDER`), so training on such data succeeds.
//! 2. A NaN training target: a typed `NonFinite` error naming the targets,
//!    before any work.
//! 3. A policy objective `J(θ)` that is NaN, or has a NaN gradient, at some
//!    points during policy optimisation: those points are failed
//!    line-search points, the optimiser backs off, and it still lowers `J`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Col, Mat};
use pilco::controller::{Controller, RbfController, Squashed};
use pilco::cost::SaturatingCost;
use pilco::gp::train::{train, NlmlProblem, TrainOptions};
use pilco::gp::{GaussianInput, GpError, MeanKind};
use pilco::linalg::LinalgError;
use pilco::optim::{minimize, FnObjective, OptimOptions};
use pilco::policy_search::PolicySearch;

/// 30 inputs that are 3 distinct points repeated 10 times, with targets
/// that are an exact function of the input (no noise at all).
fn duplicated() -> (Mat<f64>, Mat<f64>) {
    let pts: [[f64; 2]; 3] = [[0.0, 0.5], [1.0, -0.5], [2.0, 0.25]];
    let n = 30;
    let x = Mat::from_fn(n, 2, |i, c| pts[i % 3][c]);
    let y = Mat::from_fn(n, 1, |i, _| (pts[i % 3][0]).sin() + 0.5 * pts[i % 3][1]);
    (x, y)
}

#[test]
fn singular_kernel_matrix_is_a_typed_error_and_training_backs_off() {
    let (x, y) = duplicated();
    let col: Vec<f64> = (0..x.nrows()).map(|i| y[(i, 0)]).collect();
    let mut problem = NlmlProblem::new(&x, &col, MeanKind::Zero, 0, None).unwrap();
    // log ℓ = 0, log σ_f = 0, log σ_n = -40: K + σ_n² I has rank 3 of 30.
    let theta = [0.0, 0.0, 0.0, -40.0];
    let mut grad = [0.0; 4];
    match problem.eval(&theta, &mut grad) {
        Err(GpError::Linalg(LinalgError::NotPositiveDefinite { n, .. })) => assert_eq!(n, 30),
        other => panic!("expected NotPositiveDefinite, got {other:?}"),
    }

    // No penalty and no noise floor: the noise is driven towards 0, through
    // singular points the optimiser backs off from.
    let opts = TrainOptions {
        penalty: None,
        noise_floor_rel: 0.0,
        ..TrainOptions::default()
    };
    let (model, report) = train(x, y, MeanKind::Zero, &opts).unwrap();
    let out = &report.outputs[0];
    eprintln!(
        "trained: nlml {}, {} evaluations, {} failed, status {}",
        out.nlml, out.evals, out.failed_evals, out.status
    );
    assert!(
        out.failed_evals > 0,
        "no singular point was met: the case is not forced"
    );
    assert!(out.nlml.is_finite() && out.objective.is_finite());
    let (mean, var) = model.predict(&[1.0, -0.5]).unwrap();
    assert!(
        mean[0].is_finite() && var[0].is_finite(),
        "{mean:?} {var:?}"
    );
    assert!((mean[0] - (1.0f64.sin() - 0.25)).abs() < 1e-3, "{mean:?}");
}

#[test]
fn nan_training_target_is_a_typed_error_naming_the_targets() {
    let (x, mut y) = duplicated();
    y[(7, 0)] = f64::NAN;
    let err = train(x, y, MeanKind::Linear, &TrainOptions::default()).unwrap_err();
    assert!(matches!(err, GpError::NonFinite(_)), "{err:?}");
    assert!(err.to_string().contains("training targets"), "{err}");
}

#[test]
fn nan_points_of_the_policy_objective_are_backed_off() {
    // A model of x' = 0.9 x + 0.2 u (one state, one action).
    let n = 40;
    let x = Mat::from_fn(n, 2, |i, c| {
        let t = i as f64 / n as f64;
        if c == 0 {
            4.0 * t - 2.0
        } else {
            (7.0 * t).sin()
        }
    });
    let y = Mat::from_fn(n, 1, |i, _| 0.9 * x[(i, 0)] + 0.2 * x[(i, 1)]);
    let (model, _) = train(x, y, MeanKind::Linear, &TrainOptions::default()).unwrap();
    let rbf = RbfController::new(
        Mat::from_fn(4, 1, |i, _| i as f64 - 1.5),
        Mat::from_fn(4, 1, |i, _| 0.1 * (i as f64 - 1.0)),
        Mat::zeros(1, 1),
    )
    .unwrap();
    let ctrl = Squashed::new(rbf, vec![1.0]).unwrap();
    let theta0 = ctrl.params();
    let cost = SaturatingCost::new(Col::zeros(1), Mat::from_fn(1, 1, |_, _| 1.0)).unwrap();
    let x0 = GaussianInput::new(vec![1.5], Mat::from_fn(1, 1, |_, _| 0.01));
    let mut search = PolicySearch::new(&model, x0, cost, ctrl, 10).unwrap();
    let j0 = search.value(&theta0).unwrap();

    // Every 3rd evaluation after the first has J = NaN, every 5th a NaN
    // gradient entry.
    let mut count = 0usize;
    let (mut nan_values, mut nan_grads) = (0usize, 0usize);
    let mut obj = FnObjective::new(theta0.len(), |th: &[f64], g: &mut [f64]| {
        count += 1;
        let (j, grad) = search.value_and_grad(th)?;
        g.copy_from_slice(&grad);
        if count > 1 && count.is_multiple_of(3) {
            nan_values += 1;
            return Ok(f64::NAN);
        }
        if count > 1 && count.is_multiple_of(5) {
            nan_grads += 1;
            g[0] = f64::NAN;
        }
        Ok::<f64, pilco::policy_search::PolicySearchError>(j)
    });
    let opts = OptimOptions {
        max_iters: 20,
        ..OptimOptions::default()
    };
    let r = minimize(&mut obj, &theta0, &opts).unwrap();
    eprintln!(
        "J {j0} -> {} in {} evaluations ({} failed: {nan_values} NaN J, {nan_grads} NaN ∇J), {}",
        r.f, r.evals, r.failed_evals, r.status
    );
    assert!(nan_values > 0 && nan_grads > 0);
    assert_eq!(r.failed_evals, nan_values + nan_grads);
    assert!(r.x.iter().all(|v| v.is_finite()));
    assert!(r.f.is_finite() && r.f < j0, "J {j0} -> {}", r.f);
}
