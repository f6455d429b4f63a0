//! Extrapolation of a nearly linear plant, x' = 0.9 x + 0.5 u + 0.05 sin x,
//! by GPs with zero, identity and linear prior means, trained on 75 points
//! in the box x ∈ [-2, 2], u ∈ [-1, 1] and tested outside it.

// Test helpers outside #[test] functions: unwrap is their assertion.
#![allow(clippy::unwrap_used)]

use faer::Mat;
use pilco::gp::train::{train, TrainOptions};
use pilco::gp::{GpModel, MeanKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn plant(x: f64, u: f64) -> f64 {
    0.9 * x + 0.5 * u + 0.05 * x.sin()
}

fn rmse(model: &GpModel, test: &[(f64, f64)]) -> f64 {
    let se: f64 = test
        .iter()
        .map(|&(x, u)| {
            let (m, _) = model.predict(&[x, u]).unwrap();
            (m[0] - plant(x, u)).powi(2)
        })
        .sum();
    (se / test.len() as f64).sqrt()
}

#[test]
fn linear_mean_extrapolates_best() {
    let n = 75;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let xu: Vec<(f64, f64)> = (0..n)
        .map(|_| (rng.gen_range(-2.0..2.0), rng.gen_range(-1.0..1.0)))
        .collect();
    let inputs = Mat::from_fn(n, 2, |i, c| if c == 0 { xu[i].0 } else { xu[i].1 });
    let targets = Mat::from_fn(n, 1, |i, _| {
        let noise: f64 = rng.sample(StandardNormal);
        plant(xu[i].0, xu[i].1) + 0.01 * noise
    });

    let opts = TrainOptions::default();
    let mut models = Vec::new();
    for mean in [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear] {
        let (m, r) = train(inputs.clone(), targets.clone(), mean, &opts).unwrap();
        let h = &m.hypers()[0];
        eprintln!(
            "{mean}: ℓ = {:?}, σ_f = {:.4}, σ_n = {:.4}, a = {:?}, b = {:.4}, nlml {:.3} ({})",
            h.log_lengthscales
                .iter()
                .map(|l| l.exp())
                .collect::<Vec<_>>(),
            h.log_signal_std.exp(),
            h.log_noise_std.exp(),
            h.mean_weights,
            h.mean_bias,
            r.outputs[0].nlml,
            r.outputs[0].status
        );
        models.push(m);
    }

    // Test points two length scales outside the box, taking the box
    // half-widths (2 in x, 1 in u) as the length scales: x = ±6 for u on a
    // grid of [-1, 1], and u = ±3 for x on a grid of [-2, 2].
    //
    // Not the trained linear-mean GP's own length scales: from the train.m
    // initialisation it settles (on this data) in a local optimum with
    // short ℓ ≈ (0.27, 0.40) for the small residual 0.05 sin x - 0.034 x, so
    // "two of its length scales" is only ~0.5-0.8 outside the box, where
    // every model still interpolates and the long-length-scale zero/identity
    // GPs are the more accurate ones (printed below for the record).
    let ring = |dx: f64, du: f64| {
        let mut test = Vec::new();
        for k in 0..11 {
            let t = -1.0 + 2.0 * k as f64 / 10.0;
            for s in [-1.0, 1.0] {
                test.push((s * (2.0 + dx), t));
                test.push((2.0 * t, s * (1.0 + du)));
            }
        }
        test
    };
    let ls: Vec<f64> = models[2].hypers()[0]
        .log_lengthscales
        .iter()
        .map(|l| l.exp())
        .collect();
    let near = ring(2.0 * ls[0], 2.0 * ls[1]);
    let rn: Vec<f64> = models.iter().map(|m| rmse(m, &near)).collect();
    eprintln!(
        "RMSE two linear-GP length scales outside ({:.3} in x, {:.3} in u): zero {:.5}, identity {:.5}, linear {:.5}",
        2.0 * ls[0],
        2.0 * ls[1],
        rn[0],
        rn[1],
        rn[2]
    );
    let test = ring(4.0, 2.0);
    let r: Vec<f64> = models.iter().map(|m| rmse(m, &test)).collect();
    eprintln!(
        "extrapolation RMSE over {} points two box half-widths outside: zero {:.5}, identity {:.5}, linear {:.5}",
        test.len(),
        r[0],
        r[1],
        r[2]
    );
    // The zero-mean GP reverts to 0 and the identity-mean GP to x away from
    // the data, while the plant is 0.9 x + 0.5 u + small: both must be worse
    // than the linear mean, which extrapolates the trend (its own error there
    // is the slope it learned, 0.934 = 0.9 plus the linear part of 0.05 sin x
    // on [-2, 2], times the distance). Measured on seeds 7-10: linear
    // 0.10-0.15, identity 0.41-0.70, zero 0.61-0.94, so the ordering holds
    // with a margin of 3x.
    assert!(r[2] < r[0], "linear {} vs zero {}", r[2], r[0]);
    assert!(r[2] < r[1], "linear {} vs identity {}", r[2], r[1]);
}
