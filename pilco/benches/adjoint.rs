//! `J + ∇J`, forward mode (the old default) against the reverse sweep (the
//! new one), side by side:
//!
//! * `adjoint/valve/{forward,adjoint}`: the nrontsis/PILCO fixture (2
//!   states, 1 action, H = 15, squashed RBF policy with 10 centres, n = 75,
//!   difference targets);
//! * `adjoint/robotino_rbf{20,50}/{forward,adjoint}`: the Robotino scale,
//!   n = 200, D = 18 GP inputs, E = 9, H = 20, RBF policies with 20 centres
//!   (the robotino-mug experiment) and 50 centres.
//!
//! and `adjoint_2threads`: the reverse sweep with each dynamics-model call
//! spread over 2 threads ([`PolicySearch::with_threads`]). See
//! `fixtures/mod.rs` for the problems. Everything else single-threaded.
//!
//! [`PolicySearch::with_threads`]: pilco::policy_search::PolicySearch::with_threads

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use pilco::policy_search::GradientMode;

#[path = "fixtures/mod.rs"]
mod fixtures;

const MODES: [(&str, GradientMode, usize); 3] = [
    ("forward", GradientMode::Forward, 1),
    ("adjoint", GradientMode::Adjoint, 1),
    ("adjoint_2threads", GradientMode::Adjoint, 2),
];

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("adjoint/valve");
    let (mut search, theta) = fixtures::valve();
    for (name, mode, threads) in MODES {
        search.set_gradient_mode(mode);
        search.set_threads(threads);
        group.bench_function(name, |b| {
            b.iter(|| search.value_and_grad(black_box(&theta)).unwrap())
        });
    }
    group.finish();

    for nc in [20, 50] {
        let mut group = c.benchmark_group(format!("adjoint/robotino_rbf{nc}"));
        group.sample_size(10);
        group.warm_up_time(Duration::from_secs(1));
        group.measurement_time(Duration::from_secs(8));
        let (mut search, theta) = fixtures::robotino(nc);
        for (name, mode, threads) in MODES {
            search.set_gradient_mode(mode);
            search.set_threads(threads);
            let (j, g) = search.value_and_grad(&theta).unwrap();
            let gmax = g.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            eprintln!("robotino rbf{nc} {name}: J = {j:.6}, max |dJ/dθ| = {gmax:.3e}");
            group.bench_function(name, |b| {
                b.iter(|| search.value_and_grad(black_box(&theta)).unwrap())
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
