//! The FITC sparse model against the full GP at the Robotino scale (D = 18
//! GP inputs, E = 9 outputs, linear mean, H = 20, RBF policy with 20
//! centres; `fixtures::robotino_with`):
//!
//! * `sparse/moments/{full_n300,sparse_n2000_m300}`: one moment-matching
//!   call with the reverse-mode cache (what `J + ∇J` runs per step);
//! * `sparse/value_and_grad/{full_n300,sparse_n2000_m300}`: `J + ∇J`
//!   (reverse sweep, one thread);
//! * `sparse/fitc_nlml_grad/n2000_m300`: one evaluation of the FITC nlml
//!   with its gradient w.r.t. θ and the inducing inputs, one output;
//! * `sparse/train/n2000_m300`: one [`train_sparse`] with the defaults
//!   (hyperparameters on a 200-point subset, 5 L-BFGS line searches of the
//!   joint refinement of θ and the 300 x 18 inducing inputs), on the
//!   Robotino-like data, on one thread and (`n2000_m300_2threads`) on two,
//!   the learner's `[policy] threads` of the Robotino experiments
//!   (`examples/sparse_train_time.rs` times other budgets).
//!
//! The sparse model's moment matching runs the full GP's code on its M
//! support points, so at M = 300 it costs what the full GP costs at n = 300.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use pilco::gp::sparse::train::{train_sparse, FitcProblem, SparseTrainOptions};
use pilco::gp::sparse::{initial_inducing, DEFAULT_RIDGE};
use pilco::gp::train::theta_from_hyper;
use pilco::gp::{GpModel, Inducing, MeanKind, MomentOptions, SparseGpModel};
use pilco::propagate::Dynamics;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[path = "fixtures/mod.rs"]
mod fixtures;

const NC: usize = 20;

fn full(n: usize) -> GpModel {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (x, y, h) = fixtures::robotino_data(n, &mut rng);
    GpModel::new(x, y, MeanKind::Linear, h).unwrap()
}

fn sparse(n: usize, m: usize) -> SparseGpModel {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (x, y, h) = fixtures::robotino_data(n, &mut rng);
    let u = initial_inducing(&x, m, 1).unwrap();
    SparseGpModel::new(
        x,
        y,
        MeanKind::Linear,
        h,
        Inducing::Shared(u),
        DEFAULT_RIDGE,
    )
    .unwrap()
}

fn bench(c: &mut Criterion) {
    let full300 = full(300);
    let sparse2000 = sparse(2000, 300);
    let d = full300.input_dim();
    let mu: Vec<f64> = (0..d).map(|i| 0.1 * i as f64 - 0.5).collect();
    let sigma = faer::Mat::from_fn(d, d, |i, j| if i == j { 0.02 } else { 0.002 });
    {
        let mut group = c.benchmark_group("sparse/moments");
        group.sample_size(20);
        group.bench_function("full_n300", |b| {
            b.iter(|| {
                full300
                    .moments_with_cache(black_box(&mu), sigma.as_ref())
                    .unwrap()
            })
        });
        group.bench_function("sparse_n2000_m300", |b| {
            b.iter(|| {
                sparse2000
                    .moments_with_cache(black_box(&mu), sigma.as_ref())
                    .unwrap()
            })
        });
        // With the forward Jacobians too.
        group.bench_function("sparse_n2000_m300_jacobians", |b| {
            b.iter(|| {
                pilco::gp::moment_match(
                    &sparse2000.parts(),
                    black_box(&mu),
                    sigma.as_ref(),
                    MomentOptions::FULL_WITH_DERIVATIVES,
                )
                .unwrap()
            })
        });
        group.finish();
    }
    {
        let mut group = c.benchmark_group("sparse/value_and_grad");
        group.sample_size(10);
        group.warm_up_time(Duration::from_secs(1));
        group.measurement_time(Duration::from_secs(8));
        let (mut s_full, theta) = fixtures::robotino_with(NC, 300, |x, y, h| {
            GpModel::new(x, y, MeanKind::Linear, h).unwrap()
        });
        let (j, _) = s_full.value_and_grad(&theta).unwrap();
        eprintln!("full n=300: J = {j:.6}");
        group.bench_function("full_n300", |b| {
            b.iter(|| s_full.value_and_grad(black_box(&theta)).unwrap())
        });
        let (mut s_sparse, theta) = fixtures::robotino_with(NC, 2000, |x, y, h| {
            let u = initial_inducing(&x, 300, 1).unwrap();
            SparseGpModel::new(
                x,
                y,
                MeanKind::Linear,
                h,
                Inducing::Shared(u),
                DEFAULT_RIDGE,
            )
            .unwrap()
        });
        let (j, _) = s_sparse.value_and_grad(&theta).unwrap();
        eprintln!("sparse n=2000 M=300: J = {j:.6}");
        group.bench_function("sparse_n2000_m300", |b| {
            b.iter(|| s_sparse.value_and_grad(black_box(&theta)).unwrap())
        });
        group.finish();
    }
    {
        let mut group = c.benchmark_group("sparse/fitc_nlml_grad");
        group.sample_size(10);
        let x = sparse2000.inputs();
        let y0: Vec<f64> = (0..x.nrows())
            .map(|i| sparse2000.targets()[(i, 0)])
            .collect();
        let pr = FitcProblem::new(x, &y0, MeanKind::Linear, 0, None, DEFAULT_RIDGE).unwrap();
        let theta = theta_from_hyper(&sparse2000.hypers()[0], MeanKind::Linear);
        let u = sparse2000.support();
        let ut: Vec<f64> = (0..u.nrows())
            .flat_map(|i| (0..u.ncols()).map(move |c| (i, c)))
            .map(|(i, c)| u[(i, c)])
            .collect();
        let mut g = vec![0.0; theta.len()];
        let mut gu = vec![0.0; ut.len()];
        group.bench_function("n2000_m300", |b| {
            b.iter(|| {
                pr.eval(black_box(&theta), &ut, &mut g, Some(&mut gu))
                    .unwrap()
            })
        });
        group.finish();
    }
    {
        let mut group = c.benchmark_group("sparse/train");
        group.sample_size(10);
        group.warm_up_time(Duration::from_millis(1));
        group.measurement_time(Duration::from_secs(30));
        let (x, y) = (sparse2000.inputs().clone(), sparse2000.targets().clone());
        for threads in [1, 2] {
            let opts = SparseTrainOptions {
                inducing: 300,
                threads,
                ..SparseTrainOptions::default()
            };
            let name = if threads == 1 {
                "n2000_m300".to_string()
            } else {
                format!("n2000_m300_{threads}threads")
            };
            group.bench_function(name, |b| {
                b.iter(|| train_sparse(x.clone(), y.clone(), MeanKind::Linear, &opts).unwrap())
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
