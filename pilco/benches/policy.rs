//! Policy evaluation and optimisation on the nrontsis/PILCO fixture problem
//! (`reference/nrontsis-pilco/policy_2s1a_H15_rbf10_n75.json`): 2 states,
//! 1 action, H = 15, an RBF policy with 10 centres, dynamics GPs on
//! n = 75 transitions with difference targets, single thread.
//!
//! * `policy/value_and_grad`: one `J(θ)` and `∇J(θ)`;
//! * `policy/value`: `J(θ)` alone;
//! * `policy_optimise/optimise_50_{bfgs,lbfgs10}`: 50 line searches of
//!   BFGS and of L-BFGS (memory 10, scipy's default) from the fixture's
//!   initial parameters;
//! * `policy/parts/*`: the pieces of one step with derivatives (the GP at
//!   the joint state-action input, the controller), to see where time goes.
//!
//! The fixture's policy squashes with `a sin(v)`; ours squashes with PILCO's
//! `gSat` (`Squashed`). The two cost the same (a handful of exponentials
//! per action), so the timings compare with nrontsis/PILCO's on this
//! problem: 33 ms per J + ∇J and 6.1 s for 50 L-BFGS-B iterations (the
//! fixture's own record says 86 ms per evaluation and 6.9 s), and PILCO
//! MATLAB's 103 ms per J + ∇J.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use faer::{Col, Mat};
use pilco::controller::{Controller, RbfController, Squashed};
use pilco::cost::SaturatingCost;
use pilco::gp::{GaussianInput, GpModel, MeanKind, OutputHyper};
use pilco::optim::{Method, OptimOptions};
use pilco::policy_search::PolicySearch;
use pilco::propagate::{CostedStates, Dynamics, PlantStructure};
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

type Search = PolicySearch<GpModel, SaturatingCost, Squashed<RbfController>>;

fn problem() -> (Search, Vec<f64>) {
    let data = fixture();
    let x = mat(&data["X"]);
    let y = mat(&data["Y"]);
    let hyp = &data["gp_hyp"];
    let ls = mat(&hyp["lengthscales"]);
    let sf2: Vec<f64> = hyp["sf2"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let sn2: Vec<f64> = hyp["sn2"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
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

fn bench(c: &mut Criterion) {
    let (mut search, theta) = problem();
    let mut group = c.benchmark_group("policy");
    group.bench_function("value_and_grad", |b| {
        b.iter(|| search.value_and_grad(black_box(&theta)).unwrap())
    });
    group.bench_function("value", |b| {
        b.iter(|| search.value(black_box(&theta)).unwrap())
    });

    // The pieces of one step with derivatives, at the initial state.
    let ctrl = search.controller().clone();
    let m = search.initial().mean.clone();
    let s = search.initial().cov.clone();
    let cm = ctrl.moments(&m, s.as_ref(), true).unwrap();
    let gm = vec![m[0], m[1], cm.mean[0]];
    let mut gs = Mat::<f64>::zeros(3, 3);
    for i in 0..2 {
        for j in 0..2 {
            gs[(i, j)] = s[(i, j)];
        }
    }
    let sc = s.as_ref() * cm.c.as_ref();
    for i in 0..2 {
        gs[(i, 2)] = sc[(i, 0)];
        gs[(2, i)] = sc[(i, 0)];
    }
    gs[(2, 2)] = cm.cov[(0, 0)];
    group.bench_function("parts/controller_with_derivatives", |b| {
        b.iter(|| ctrl.moments(black_box(&m), s.as_ref(), true).unwrap())
    });
    let gp = search.dynamics().clone();
    group.bench_function("parts/gp_with_derivatives", |b| {
        b.iter(|| Dynamics::moments(&gp, black_box(&gm), gs.as_ref(), true).unwrap())
    });
    group.finish();

    let mut group = c.benchmark_group("policy_optimise");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    for (name, method) in [
        ("optimise_50_bfgs", Method::Bfgs),
        ("optimise_50_lbfgs10", Method::Lbfgs { memory: 10 }),
    ] {
        // No convergence test, so every run does the same 50 line searches.
        let opts = OptimOptions {
            method,
            max_iters: 50,
            rel_decrease_tol: 0.0,
            grad_tol: 0.0,
            ..OptimOptions::default()
        };
        let (_, trace) = search.optimise(&theta, &opts).unwrap();
        eprintln!(
            "{name}: J {:.6} -> {:.6}, {} line searches, {} evaluations, {}",
            trace.initial_value, trace.final_value, trace.iterations, trace.evals, trace.status
        );
        group.bench_function(name, |b| {
            b.iter(|| {
                search
                    .optimise(black_box(&theta), &opts)
                    .unwrap()
                    .1
                    .final_value
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
