//! Exactness on a linear-Gaussian system: a linear controller `u = W x + b`
//! (no squashing) and a linear-mean GP `f(x, u) = A_x x + A_u u + c` whose
//! kernel part is switched off (`log σ_f = -30`, so the residual GP
//! contributes `σ_f² ≈ 1e-26` times weights of order `|y - m(X)| / σ_n² ≲
//! 1e3`, i.e. nothing at double precision). Then every moment-matching step
//! is exact and the propagated distribution must be the closed form
//!
//! * direct targets: `m' = M m + A_u b + c`, `S' = M S Mᵀ`, `M = A_x + A_u W`;
//! * difference targets: the same with `M = I + A_x + A_u W`.
//!
//! Tolerance 1e-10, relative to the largest entry of each reference array,
//! over `H = 12` steps. Both sides compute the same products in a different
//! order, so they differ by rounding only: ~1e-16 per operation, growing at
//! most linearly over the horizon for the closed loop used here
//! (`0.97 ×` an orthogonal matrix, so the covariance keeps its scale), i.e.
//! ≲ 1e-13. The GP's kernel remainder is below
//! 1e-20. Any structural error (a missing `A_u Σ_xu` cross term, a dropped
//! `Cov[x, Δ]`) changes the covariance at O(1).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{normal, random_spd};
use common::rel_err;
use faer::linalg::solvers::Solve;
use faer::Mat;
use pilco::controller::LinearController;
use pilco::gp::{GaussianInput, GpModel, MeanKind, OutputHyper};
use pilco::propagate::{Horizon, PlantStructure, Propagator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-10;
const H: usize = 12;

struct System {
    ax: Mat<f64>,
    au: Mat<f64>,
    c: Vec<f64>,
    w: Mat<f64>,
    b: Vec<f64>,
}

fn random_system(rng: &mut ChaCha8Rng, d: usize, f: usize, difference: bool) -> System {
    // The closed loop M = 0.97 Q with Q orthogonal (the Cayley transform of
    // a random skew matrix): stable, and the covariance neither blows up nor
    // decays, so relative errors stay meaningful over the horizon.
    let k = Mat::from_fn(d, d, |i, j| if i < j { 0.7 * normal(rng) } else { 0.0 });
    let k = &k - k.transpose();
    let ident = Mat::<f64>::identity(d, d);
    let q = (&ident - &k).partial_piv_lu().solve(&ident + &k);
    let closed = Mat::from_fn(d, d, |i, j| 0.97 * q[(i, j)]);
    let au = Mat::from_fn(d, f, |_, _| normal(rng) / (d as f64).sqrt());
    let w = Mat::from_fn(f, d, |_, _| normal(rng) / (d as f64).sqrt());
    // A_x + A_u W = M (direct) or I + A_x + A_u W = M (difference).
    let mut ax = &closed - &au * &w;
    if difference {
        for i in 0..d {
            ax[(i, i)] -= 1.0;
        }
    }
    System {
        ax,
        au,
        c: (0..d).map(|_| 0.5 * normal(rng)).collect(),
        w,
        b: (0..f).map(|_| 0.5 * normal(rng)).collect(),
    }
}

/// A linear-mean GP with mean `[A_x A_u] x̃ + c` and the kernel switched off,
/// trained on noisy samples of that mean.
fn model(rng: &mut ChaCha8Rng, sys: &System, n: usize) -> GpModel {
    let (d, f) = (sys.ax.nrows(), sys.au.ncols());
    let x = Mat::from_fn(n, d + f, |_, _| normal(rng));
    let mean_of = |i: usize, e: usize| {
        sys.c[e]
            + (0..d).map(|k| sys.ax[(e, k)] * x[(i, k)]).sum::<f64>()
            + (0..f).map(|k| sys.au[(e, k)] * x[(i, d + k)]).sum::<f64>()
    };
    let y = Mat::from_fn(n, d, |i, e| mean_of(i, e) + 0.1 * normal(rng));
    let hypers = (0..d)
        .map(|e| OutputHyper {
            log_lengthscales: (0..d + f).map(|_| rng.gen_range(-0.5..0.5)).collect(),
            log_signal_std: -30.0,
            log_noise_std: -2.0,
            mean_weights: (0..d)
                .map(|k| sys.ax[(e, k)])
                .chain((0..f).map(|k| sys.au[(e, k)]))
                .collect(),
            mean_bias: sys.c[e],
        })
        .collect();
    GpModel::new(x, y, MeanKind::Linear, hypers).unwrap()
}

fn check_system(seed: u64, d: usize, f: usize, difference: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let sys = random_system(&mut rng, d, f, difference);
    let gp = model(&mut rng, &sys, 15);
    let ctrl = LinearController::new(sys.w.clone(), sys.b.clone()).unwrap();
    let structure = if difference {
        PlantStructure::differences(d).unwrap()
    } else {
        PlantStructure::direct(d).unwrap()
    };
    let prop = Propagator::new(&structure, &gp, &ctrl).unwrap();

    let mut closed = &sys.ax + &sys.au * &sys.w;
    if difference {
        for i in 0..d {
            closed[(i, i)] += 1.0;
        }
    }
    let offset: Vec<f64> = (0..d)
        .map(|e| sys.c[e] + (0..f).map(|k| sys.au[(e, k)] * sys.b[k]).sum::<f64>())
        .collect();

    let m0: Vec<f64> = (0..d).map(|_| normal(&mut rng)).collect();
    let s0 = random_spd(&mut rng, d, 0.5, 0.05);
    let mut m = Mat::from_fn(d, 1, |i, _| m0[i]);
    let mut s = s0.clone();
    let cost =
        pilco::cost::SaturatingCost::new(faer::Col::zeros(d), Mat::<f64>::identity(d, d)).unwrap();
    let pred = prop
        .value(&GaussianInput::new(m0, s0), &Horizon::new(H), &cost, false)
        .unwrap();
    let mut worst = (0.0_f64, 0.0_f64);
    for t in 1..=H {
        m = &closed * &m;
        for e in 0..d {
            m[(e, 0)] += offset[e];
        }
        s = &closed * &s * closed.transpose();
        let em = rel_err(&common::col(&pred.means[t]), &m);
        let es = rel_err(&pred.covs[t], &s);
        worst = (worst.0.max(em), worst.1.max(es));
        assert!(em <= TOL, "seed {seed}, t = {t}: mean error {em:e}");
        assert!(es <= TOL, "seed {seed}, t = {t}: covariance error {es:e}");
    }
    eprintln!(
        "seed {seed} D={d} F={f} difference={difference}: worst mean {:.2e}, covariance {:.2e}",
        worst.0, worst.1
    );
}

#[test]
fn direct_targets_are_exact() {
    for (seed, d, f) in [(1, 1, 1), (2, 2, 1), (3, 3, 2), (4, 4, 3)] {
        check_system(seed, d, f, false);
    }
}

#[test]
fn difference_targets_are_exact() {
    for (seed, d, f) in [(11, 1, 1), (12, 2, 1), (13, 3, 2), (14, 4, 3)] {
        check_system(seed, d, f, true);
    }
}
