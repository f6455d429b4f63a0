//! GP training cost: one nlml + gradient evaluation, and a full training
//! run with the default options (linear mean, hypCurb penalty, BFGS with
//! up to 300 line searches per output), at PILCO's sizes: n = 75, D = 3,
//! E = 2 (the reference problem's shape) and n = 200, D = 18, E = 9 (a
//! 9-state, 9-action plant). Data are seeded: y = A x + b + 0.1 sin(W x) +
//! N(0, 0.01²).

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use faer::Mat;
use pilco::gp::train::{init_theta, train, HypPenalty, NlmlProblem, TrainOptions};
use pilco::gp::MeanKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn data(n: usize, d: usize, e: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Mat<f64> = Mat::from_fn(n, d, |_, _| rng.gen_range(-2.0..2.0));
    let a = Mat::from_fn(e, d, |_, _| rng.gen_range(-1.0..1.0) / (d as f64).sqrt());
    let w = Mat::from_fn(e, d, |_, _| rng.gen_range(-1.0..1.0) / (d as f64).sqrt());
    let b: Vec<f64> = (0..e).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let y = Mat::from_fn(n, e, |i, o| {
        let (mut lin, mut arg) = (b[o], 0.0);
        for c in 0..d {
            lin += a[(o, c)] * x[(i, c)];
            arg += w[(o, c)] * x[(i, c)];
        }
        let noise: f64 = rng.sample(StandardNormal);
        lin + 0.1 * (2.0 * arg).sin() + 0.01 * noise
    });
    (x, y)
}

/// Bench set-up failing is a bug in the bench: stop with the error.
fn ok<T, E: std::fmt::Display>(r: Result<T, E>, what: &str) -> T {
    match r {
        Ok(v) => v,
        Err(e) => panic!("{what}: {e}"),
    }
}

const SIZES: [(usize, usize, usize); 2] = [(75, 3, 2), (200, 18, 9)];

fn nlml_eval(c: &mut Criterion) {
    let mut group = c.benchmark_group("nlml_grad");
    group.measurement_time(Duration::from_secs(10));
    for (n, d, e) in SIZES {
        let (x, y) = data(n, d, e, 1);
        let y0: Vec<f64> = (0..n).map(|i| y[(i, 0)]).collect();
        let theta = ok(init_theta(&x, &y0, MeanKind::Linear, 0), "init");
        let mut prob = ok(
            NlmlProblem::new(&x, &y0, MeanKind::Linear, 0, Some(HypPenalty::default())),
            "problem",
        );
        let mut g = vec![0.0; theta.len()];
        ok(prob.eval(&theta, &mut g), "nlml at the initial θ");
        group.bench_function(format!("linear_n{n}_D{d}"), |bch| {
            bch.iter(|| prob.eval(black_box(&theta), &mut g))
        });
    }
    group.finish();
}

fn train_small(c: &mut Criterion) {
    let (n, d, e) = SIZES[0];
    let (x, y) = data(n, d, e, 2);
    let opts = TrainOptions::default();
    ok(
        train(x.clone(), y.clone(), MeanKind::Linear, &opts),
        "train",
    );
    let mut group = c.benchmark_group("train");
    group.bench_function(format!("linear_n{n}_D{d}_E{e}"), |bch| {
        bch.iter(|| train(x.clone(), y.clone(), MeanKind::Linear, black_box(&opts)))
    });
    group.finish();
}

fn train_large(c: &mut Criterion) {
    let (n, d, e) = SIZES[1];
    let (x, y) = data(n, d, e, 3);
    let opts = TrainOptions::default();
    // Report the work one run does, so the timing can be read per evaluation.
    let (_, rep) = ok(
        train(x.clone(), y.clone(), MeanKind::Linear, &opts),
        "train",
    );
    let evals: usize = rep.outputs.iter().map(|o| o.evals).sum();
    let iters: usize = rep.outputs.iter().map(|o| o.iterations).sum();
    eprintln!(
        "train n{n} D{d} E{e}: {iters} line searches, {evals} evaluations over {e} outputs, {:.2} s",
        rep.elapsed_secs
    );
    for o in &rep.outputs {
        eprintln!(
            "  output {}: {} line searches, {} evals, {}, objective {:.4} (init {:.4})",
            o.output,
            o.iterations,
            o.evals,
            o.status,
            o.objective,
            o.initial_objective.unwrap_or(f64::NAN)
        );
    }
    let mut group = c.benchmark_group("train");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(45));
    group.bench_function(format!("linear_n{n}_D{d}_E{e}"), |bch| {
        bch.iter(|| train(x.clone(), y.clone(), MeanKind::Linear, black_box(&opts)))
    });
    group.finish();
}

criterion_group!(benches, nlml_eval, train_small, train_large);
criterion_main!(benches);
