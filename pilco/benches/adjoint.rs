//! `J + ∇J`, forward mode against the reverse sweep, single-threaded:
//!
//! * `adjoint/valve/{forward,adjoint}`: the nrontsis/PILCO fixture of
//!   `benches/policy.rs` (2 states, 1 action, H = 15, squashed RBF policy
//!   with 10 centres, n = 75, difference targets);
//! * `adjoint/robotino/{forward,adjoint}`: the Robotino scale, n = 200,
//!   9 states + 9 actions (D = 18 GP inputs), E = 9, H = 20, an RBF policy
//!   with 50 centres on the 9-D state, direct targets, linear-mean GP
//!   (random data and hyperparameters of realistic size).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use faer::{Col, Mat};
use pilco::controller::{Controller, RbfController, Squashed};
use pilco::cost::SaturatingCost;
use pilco::gp::{GaussianInput, GpModel, MeanKind, OutputHyper};
use pilco::policy_search::{GradientMode, PolicySearch};
use pilco::propagate::{CostedStates, PlantStructure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde_json::Value;

fn fixture() -> Value {
    let path = format!(
        "{}/../../shared/reference/nrontsis-pilco/policy_2s1a_H15_rbf10_n75.json",
        env!("CARGO_MANIFEST_DIR")
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn mat(v: &Value) -> Mat<f64> {
    let rows = v.as_array().unwrap();
    let c = rows[0].as_array().unwrap().len();
    Mat::from_fn(rows.len(), c, |i, j| rows[i][j].as_f64().unwrap())
}

fn valve() -> (
    PolicySearch<GpModel, SaturatingCost, Squashed<RbfController>>,
    Vec<f64>,
) {
    let data = fixture();
    let x = mat(&data["X"]);
    let y = mat(&data["Y"]);
    let hyp = &data["gp_hyp"];
    let ls = mat(&hyp["lengthscales"]);
    let num = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let sf2 = num(&hyp["sf2"]);
    let sn2 = num(&hyp["sn2"]);
    let hypers = (0..2)
        .map(|o| OutputHyper {
            log_lengthscales: (0..3).map(|c| ls[(o, c)].ln()).collect(),
            log_signal_std: 0.5 * sf2[o].ln(),
            log_noise_std: 0.5 * sn2[o].ln(),
            mean_weights: vec![0.0; 3],
            mean_bias: 0.0,
        })
        .collect();
    let gp = GpModel::new(x, y, MeanKind::Zero, hypers).unwrap();
    let ls = mat(&data["ctrl_lengthscales"]);
    let rbf = RbfController::new(
        mat(&data["ctrl_centers"]),
        mat(&data["ctrl_targets"]),
        Mat::from_fn(1, 2, |_, c| ls[(0, c)].ln()),
    )
    .unwrap();
    let ctrl = Squashed::new(rbf, vec![data["max_action"].as_f64().unwrap()]).unwrap();
    let theta = ctrl.params();
    let m0 = mat(&data["m_init"]);
    let initial = GaussianInput::new(vec![m0[(0, 0)], m0[(0, 1)]], mat(&data["S_init"]));
    let cost = SaturatingCost::new(Col::zeros(2), mat(&data["W"])).unwrap();
    let search = PolicySearch::with_plant(
        PlantStructure::differences(2).unwrap(),
        gp,
        initial,
        cost,
        ctrl,
        data["horizon"].as_f64().unwrap() as usize,
    )
    .unwrap()
    .with_costed_states(CostedStates::BeforePropagation);
    (search, theta)
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// Robotino scale: 9 states, 9 actions, n = 200, H = 20, RBF policy with
/// 50 centres.
fn robotino() -> (
    PolicySearch<GpModel, SaturatingCost, RbfController>,
    Vec<f64>,
) {
    let (d, f, n, nc, h) = (9, 9, 200, 50, 20);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let x = Mat::from_fn(n, d + f, |_, _| normal(&mut rng));
    let y = Mat::from_fn(n, d, |i, o| {
        0.9 * x[(i, o)] + 0.1 * x[(i, d + o)] + 0.05 * (x[(i, (o + 1) % d)]).sin()
    });
    let hypers = (0..d)
        .map(|o| OutputHyper {
            log_lengthscales: (0..d + f).map(|_| rng.gen_range(0.5..1.5)).collect(),
            log_signal_std: -1.0,
            log_noise_std: -4.0,
            mean_weights: (0..d + f)
                .map(|c| {
                    if c == o {
                        0.9
                    } else if c == d + o {
                        0.1
                    } else {
                        0.0
                    }
                })
                .collect(),
            mean_bias: 0.0,
        })
        .collect();
    let gp = GpModel::new(x, y, MeanKind::Linear, hypers).unwrap();
    let centres = Mat::from_fn(nc, d, |_, _| 0.7 * normal(&mut rng));
    let targets = Mat::from_fn(nc, f, |_, _| 0.3 * normal(&mut rng));
    let log_ls = Mat::from_fn(f, d, |_, _| rng.gen_range(0.0..0.5));
    let ctrl = RbfController::new(centres, targets, log_ls).unwrap();
    let theta = ctrl.params();
    let initial = GaussianInput::new(
        (0..d).map(|_| 0.5 * normal(&mut rng)).collect(),
        Mat::from_fn(d, d, |i, j| if i == j { 0.01 } else { 0.0 }),
    );
    let cost = SaturatingCost::new(
        Col::zeros(d),
        Mat::from_fn(d, d, |i, j| if i == j { 0.5 } else { 0.0 }),
    )
    .unwrap();
    let search = PolicySearch::new(gp, initial, cost, ctrl, h).unwrap();
    (search, theta)
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("adjoint/valve");
    let (mut search, theta) = valve();
    for (name, mode) in [
        ("forward", GradientMode::Forward),
        ("adjoint", GradientMode::Adjoint),
    ] {
        search.set_gradient_mode(mode);
        group.bench_function(name, |b| {
            b.iter(|| search.value_and_grad(black_box(&theta)).unwrap())
        });
    }
    group.finish();

    let mut group = c.benchmark_group("adjoint/robotino");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    let (mut search, theta) = robotino();
    for (name, mode) in [
        ("forward", GradientMode::Forward),
        ("adjoint", GradientMode::Adjoint),
    ] {
        search.set_gradient_mode(mode);
        let (j, g) = search.value_and_grad(&theta).unwrap();
        let gmax = g.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        eprintln!("robotino {name}: J = {j:.6}, max |dJ/dθ| = {gmax:.3e}");
        group.bench_function(name, |b| {
            b.iter(|| search.value_and_grad(black_box(&theta)).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
