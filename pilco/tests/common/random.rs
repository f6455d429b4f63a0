#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Random GP problems for Monte Carlo and finite-difference tests.

use faer::Mat;
use pilco::gp::{
    fixed_mean_params, DynamicsModel, GpModel, Inducing, MeanKind, OutputHyper, SparseGpModel,
};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

pub fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// A random SPD matrix `scale * (B Bᵀ / d) + floor * I`.
pub fn random_spd(rng: &mut ChaCha8Rng, d: usize, scale: f64, floor: f64) -> Mat<f64> {
    let b = Mat::from_fn(d, d, |_, _| normal(rng));
    let mut s = &b * b.transpose();
    for j in 0..d {
        for i in 0..d {
            s[(i, j)] *= scale / d as f64;
        }
        s[(j, j)] += floor;
    }
    pilco::linalg::symmetrise(&mut s);
    s
}

/// A GP with random inputs, nonlinear targets and random hyperparameters.
/// For `MeanKind::Linear` the mean weights and bias are random and
/// non-trivial (|a| ~ 0.5, |b| ~ 1).
pub fn random_gp(rng: &mut ChaCha8Rng, n: usize, d: usize, e: usize, mean: MeanKind) -> GpModel {
    let x = Mat::from_fn(n, d, |_, _| normal(rng));
    let w = Mat::from_fn(d, e, |_, _| normal(rng));
    let y = Mat::from_fn(n, e, |i, o| {
        let mut s = 0.0;
        for c in 0..d {
            s += w[(c, o)] * x[(i, c)];
        }
        (s).sin() + 0.3 * x[(i, o % d)] + 0.05 * normal(rng)
    });
    let hypers = (0..e)
        .map(|o| {
            let (a, b) = match mean {
                MeanKind::Linear => ((0..d).map(|_| 0.5 * normal(rng)).collect(), normal(rng)),
                other => fixed_mean_params(other, o, d),
            };
            OutputHyper {
                log_lengthscales: (0..d).map(|_| rng.gen_range(-0.3..0.7)).collect(),
                log_signal_std: rng.gen_range(-0.5..0.3),
                log_noise_std: rng.gen_range(-3.0..-1.5),
                mean_weights: a,
                mean_bias: b,
            }
        })
        .collect();
    GpModel::new(x, y, mean, hypers).expect("random GP")
}

/// A FITC model on the data and hyperparameters of [`random_gp`], with `m`
/// shared inducing inputs drawn around the data (standard normal, not at
/// the training inputs) and the ridge `ridge` on `K_mm`.
pub fn random_sparse(
    rng: &mut ChaCha8Rng,
    (n, m, d, e): (usize, usize, usize, usize),
    mean: MeanKind,
    ridge: f64,
) -> SparseGpModel {
    let gp = random_gp(rng, n, d, e, mean);
    let u = Mat::from_fn(m, d, |_, _| normal(rng));
    SparseGpModel::new(
        gp.inputs().clone(),
        gp.targets().clone(),
        mean,
        gp.hypers().to_vec(),
        Inducing::Shared(u),
        ridge,
    )
    .expect("random sparse GP")
}

/// `gp` as a [`DynamicsModel`]: for half of the `seed`s, the FITC model on
/// its data and hyperparameters with `max(2, n / 2)` shared inducing inputs
/// around the data and a ridge of 1e-3 (which bounds cond(K_mm), and so
/// |β|, at the level the full GP's finite-difference budgets assume, see
/// `sparse_moments.rs`); the full GP otherwise. The draws come from a stream
/// of their own, so the full-GP problems of a seed are unchanged.
pub fn full_or_sparse(gp: GpModel, seed: u64) -> DynamicsModel {
    let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed ^ 0x5ba2_5e00);
    if !rng.gen_bool(0.5) {
        return DynamicsModel::Full(gp);
    }
    let (n, d) = (gp.n(), gp.input_dim());
    let m = (n / 2).max(2);
    let u = Mat::from_fn(m, d, |_, _| normal(&mut rng));
    DynamicsModel::Sparse(
        SparseGpModel::new(
            gp.inputs().clone(),
            gp.targets().clone(),
            gp.mean_kind(),
            gp.hypers().to_vec(),
            Inducing::Shared(u),
            1e-3,
        )
        .expect("random sparse GP"),
    )
}

/// Training data for one output's marginal likelihood: `n x d` inputs
/// uniform in [-2, 2] and targets `sin(wᵀx) + 0.5 x_output + 0.3` plus
/// uniform noise of half-width 0.05 (a nonlinear trend the linear mean can
/// take part of).
pub fn regression_data(
    rng: &mut ChaCha8Rng,
    n: usize,
    d: usize,
    output: usize,
) -> (Mat<f64>, Vec<f64>) {
    let x = Mat::from_fn(n, d, |_, _| rng.gen_range(-2.0..2.0));
    let w: Vec<f64> = (0..d).map(|_| rng.gen_range(-1.5..1.5)).collect();
    let y = (0..n)
        .map(|i| {
            let s: f64 = (0..d).map(|c| w[c] * x[(i, c)]).sum();
            s.sin() + 0.5 * x[(i, output)] + 0.3 + 0.05 * rng.gen_range(-1.0..1.0)
        })
        .collect();
    (x, y)
}

/// A training parameter vector θ for `x` (the layout of
/// `pilco::gp::train::theta_len`): log length scales within `±ls_spread` of
/// the log std of each input column, log σ_f in [-1, 1], log σ_n below it by
/// `snr_gap` (log σ_f/σ_n), and for the linear mean weights and bias in
/// [-1, 1].
pub fn random_theta(
    rng: &mut ChaCha8Rng,
    x: &Mat<f64>,
    mean: MeanKind,
    ls_spread: f64,
    snr_gap: std::ops::Range<f64>,
) -> Vec<f64> {
    let (n, d) = (x.nrows(), x.ncols());
    let mut theta = Vec::with_capacity(pilco::gp::train::theta_len(mean, d));
    for c in 0..d {
        let col: Vec<f64> = (0..n).map(|i| x[(i, c)]).collect();
        theta.push(pilco::gp::train::sample_std(&col).ln() + rng.gen_range(-ls_spread..ls_spread));
    }
    let lsf = rng.gen_range(-1.0..1.0);
    theta.push(lsf);
    theta.push(lsf - rng.gen_range(snr_gap));
    if mean == MeanKind::Linear {
        for _ in 0..d {
            theta.push(rng.gen_range(-1.0..1.0));
        }
        theta.push(rng.gen_range(-1.0..1.0));
    }
    theta
}
