//! Policy evaluation and optimisation on the nrontsis/PILCO fixture problem
//! (`tests/data/nrontsis-pilco/policy_2s1a_H15_rbf10_n75.json`): 2 states,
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
use faer::Mat;
use pilco::controller::Controller;
use pilco::optim::{Method, OptimOptions};
use pilco::propagate::Dynamics;

#[path = "fixtures/mod.rs"]
mod fixtures;

fn bench(c: &mut Criterion) {
    let (mut search, theta) = fixtures::valve();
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
