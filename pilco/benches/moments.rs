//! Moment matching at an uncertain input, with and without derivatives, at
//! the valve size (n = 75, D = 3, E = 2) and the Robotino size (n = 200,
//! D = 18, E = 9), linear mean, full variance, single thread, seeded data.

#![allow(clippy::expect_used)]

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use faer::Mat;
use pilco::gp::{
    moment_match_with_cache, GaussianInput, GpModel, MeanKind, MomentOptions, OutputHyper,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn problem(n: usize, d: usize, e: usize, seed: u64) -> (GpModel, GaussianInput) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut normal = || -> f64 { rng.sample(StandardNormal) };
    let x = Mat::from_fn(n, d, |_, _| normal());
    let y = Mat::from_fn(n, e, |i, o| {
        (x[(i, o % d)] + 0.5 * x[(i, (o + 1) % d)]).sin()
    });
    let hypers = (0..e)
        .map(|o| OutputHyper {
            log_lengthscales: (0..d).map(|c| 0.3 + 0.05 * ((c + o) % 5) as f64).collect(),
            log_signal_std: -0.2,
            log_noise_std: -2.5,
            mean_weights: (0..d).map(|c| if c == o { 0.9 } else { 0.02 }).collect(),
            mean_bias: 0.1,
        })
        .collect();
    let model = GpModel::new(x, y, MeanKind::Linear, hypers).expect("model");
    let mu: Vec<f64> = (0..d)
        .map(|c| 0.1 * (c as f64 - d as f64 / 2.0) / d as f64)
        .collect();
    let b = Mat::from_fn(d, d, |i, j| {
        0.1 * (((i * 7 + j * 3) % 11) as f64 / 11.0 - 0.5)
    });
    let mut sigma = &b * b.transpose();
    for i in 0..d {
        sigma[(i, i)] += 0.01;
    }
    (model, GaussianInput::new(mu, sigma))
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("moment_matching");
    for (n, d, e) in [(75, 3, 2), (200, 18, 9)] {
        let (model, input) = problem(n, d, e, 7);
        let label = format!("n{n}_D{d}_E{e}");
        if n > 100 {
            group.sample_size(30);
        }
        group.bench_with_input(BenchmarkId::new("values", &label), &(), |bch, _| {
            bch.iter(|| model.moments(&input, MomentOptions::FULL).expect("mm"))
        });
        group.bench_with_input(
            BenchmarkId::new("with_derivatives", &label),
            &(),
            |bch, _| {
                bch.iter(|| {
                    model
                        .moments(&input, MomentOptions::FULL_WITH_DERIVATIVES)
                        .expect("mm")
                })
            },
        );
        group.bench_with_input(
            BenchmarkId::new("values_and_adjoint", &label),
            &(),
            |bch, _| {
                let m_bar = vec![1.0; e];
                let s_bar = Mat::from_fn(e, e, |a, b| if a == b { 1.0 } else { 0.1 });
                let v_bar = Mat::from_fn(d, e, |c, a| 0.01 * (c + a) as f64);
                bch.iter(|| {
                    let parts = model.parts();
                    let (_, cache) = moment_match_with_cache(
                        &parts,
                        &input.mean,
                        input.cov.as_ref(),
                        MomentOptions::FULL,
                    )
                    .expect("mm");
                    cache
                        .vjp(&m_bar, s_bar.as_ref(), v_bar.as_ref())
                        .expect("vjp")
                })
            },
        );
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
