//! End to end on a simple system: collect data with random actions, train a
//! linear-mean GP with `pilco::gp::train`, optimise a random squashed RBF
//! policy on the learned model with `PolicySearch::optimise`, and check that
//! (1) the predicted `J` decreases and (2) the optimised policy, rolled out
//! on the TRUE system, lowers the real cost.
//!
//! The system is a damped pendulum near its stable equilibrium,
//! `θ'' = u - 0.5 θ' - sin θ`, Euler-discretised with `dt = 0.1`, state
//! `x = [θ, θ']`, `|u| ≤ 2`. It starts at `θ ≈ 2` at rest and the cost is a
//! saturating cost on the distance to the origin, `1 - exp(-½ xᵀ W x)`,
//! `W = diag(4, 0.25)`, summed over `x_0 .. x_H`, `H = 30` (3 s). Left alone
//! the pendulum takes ~8 s to settle, so a policy that brakes it lowers
//! the cost substantially; the sine makes the GP's kernel part matter
//! (the linear mean alone cannot represent it).
//!
//! Thresholds: the run is deterministic (seeded data, model, policy and
//! initial states), and both checks ask for a decrease of at least 20%:
//! far beyond rounding or a lucky line search, and well below the ~38%
//! that 40 line searches achieve (J 20.74 -> 12.77 predicted, 20.77 ->
//! 12.78 real, printed), so the test fails if the gradient, the
//! propagation or the optimiser is broken (a wrong gradient sign or scale
//! stalls the line search at the start). That the predicted and the real
//! costs agree to 0.1% is a property of this well-modelled system, not
//! asserted.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Col, Mat};
use pilco::controller::{Controller, RbfController, Squashed};
use pilco::cost::{Cost, SaturatingCost};
use pilco::gp::train::{train, TrainOptions};
use pilco::gp::{GaussianInput, MeanKind};
use pilco::optim::OptimOptions;
use pilco::policy_search::PolicySearch;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const DT: f64 = 0.1;
const U_MAX: f64 = 2.0;
const H: usize = 30;

fn true_step(x: &[f64], u: f64) -> Vec<f64> {
    let (th, om) = (x[0], x[1]);
    let acc = u.clamp(-U_MAX, U_MAX) - 0.5 * om - th.sin();
    vec![th + DT * om, om + DT * acc]
}

fn initial() -> GaussianInput {
    GaussianInput::new(
        vec![2.0, 0.0],
        Mat::from_fn(2, 2, |i, j| if i == j { 0.01 } else { 0.0 }),
    )
}

fn sample_initial(rng: &mut ChaCha8Rng) -> Vec<f64> {
    let x0 = initial();
    (0..2)
        .map(|i| x0.mean[i] + x0.cov[(i, i)].sqrt() * rng.sample::<f64, _>(StandardNormal))
        .collect()
}

fn cost() -> SaturatingCost {
    let w = Mat::from_fn(2, 2, |i, j| match (i, j) {
        (0, 0) => 4.0,
        (1, 1) => 0.25,
        _ => 0.0,
    });
    SaturatingCost::new(Col::zeros(2), w).unwrap()
}

/// Mean real cost `Σ_{t=0}^{H} c(x_t)` over rollouts of the true system from
/// `starts`, with the controller's deterministic action.
fn real_cost(ctrl: &impl Controller, starts: &[Vec<f64>]) -> f64 {
    let c = cost();
    let mut total = 0.0;
    for x0 in starts {
        let mut x = x0.clone();
        for t in 0..=H {
            total += c.value(Col::from_fn(2, |i| x[i]).as_ref()).unwrap();
            if t < H {
                let u = ctrl.action(&x).unwrap()[0];
                x = true_step(&x, u);
            }
        }
    }
    total / starts.len() as f64
}

#[test]
fn optimised_policy_lowers_predicted_and_real_cost() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);

    // 1. Data: four episodes with uniformly random actions.
    let mut inputs = Vec::new();
    let mut targets = Vec::new();
    for _ in 0..4 {
        let mut x = sample_initial(&mut rng);
        for _ in 0..H {
            let u = rng.gen_range(-U_MAX..U_MAX);
            let next = true_step(&x, u);
            inputs.push([x[0], x[1], u]);
            targets.push([next[0], next[1]]);
            x = next;
        }
    }
    let n = inputs.len();
    let xin = Mat::from_fn(n, 3, |i, c| inputs[i][c]);
    let yout = Mat::from_fn(n, 2, |i, c| targets[i][c]);

    // 2. The model: a linear-mean GP predicting the next state directly.
    let (model, report) = train(xin, yout, MeanKind::Linear, &TrainOptions::default()).unwrap();
    eprintln!(
        "trained on {n} transitions, nlml {:.3}",
        report.total_nlml()
    );

    // 3. A random squashed RBF policy with 10 centres.
    let centres = Mat::from_fn(10, 2, |_, c| {
        let spread = if c == 0 { 1.5 } else { 1.0 };
        spread * rng.sample::<f64, _>(StandardNormal)
    });
    let ptargets = Mat::from_fn(10, 1, |_, _| 0.1 * rng.sample::<f64, _>(StandardNormal));
    let rbf = RbfController::new(centres, ptargets, Mat::zeros(1, 2)).unwrap();
    let ctrl = Squashed::new(rbf, vec![U_MAX]).unwrap();
    let theta0 = ctrl.params();
    let starts: Vec<Vec<f64>> = (0..50).map(|_| sample_initial(&mut rng)).collect();
    let real0 = real_cost(&ctrl, &starts);

    // 4. Policy search on the model.
    let mut search = PolicySearch::new(&model, initial(), cost(), ctrl, H).unwrap();
    let j0 = search.value(&theta0).unwrap();
    let opts = OptimOptions {
        max_iters: 40,
        ..OptimOptions::default()
    };
    let (theta, trace) = search.optimise(&theta0, &opts).unwrap();
    let j1 = search.value(&theta).unwrap();
    eprintln!(
        "J: {j0:.4} -> {j1:.4} in {} line searches, {} evaluations, {:.3} s ({})",
        trace.iterations, trace.evals, trace.elapsed_secs, trace.status
    );
    let values = trace.values();
    assert_eq!(values.len(), trace.iterations + 1);
    assert!((values[0] - j0).abs() <= 1e-12 * j0);
    assert!(
        values.windows(2).all(|w| w[1] <= w[0]),
        "J increased: {values:?}"
    );
    assert!(j1 <= 0.8 * j0, "predicted J only went from {j0} to {j1}");

    // 5. The optimised policy on the true system.
    let real1 = real_cost(search.controller(), &starts);
    eprintln!("real cost over 50 rollouts: {real0:.4} -> {real1:.4}");
    assert!(
        real1 <= 0.8 * real0,
        "real cost only went from {real0} to {real1}"
    );
}
