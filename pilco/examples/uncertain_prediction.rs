//! Predict through a GP with a linear prior mean at an uncertain input and
//! check the closed-form moments against Monte Carlo.
//!
//! ```text
//! cargo run --release -p pilco --example uncertain_prediction
//! ```

use faer::Mat;
use pilco::gp::{GaussianInput, GpModel, MeanKind, MomentOptions, OutputHyper};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Training data from a near-linear system x' = 0.9 x + 0.5 u + 0.05 sin x,
    // on a grid of (x, u) in [-2, 2] x [-1, 1].
    let pts: Vec<(f64, f64)> = (0..75)
        .map(|i| {
            (
                -2.0 + 4.0 * (i % 15) as f64 / 14.0,
                -1.0 + 2.0 * (i / 15) as f64 / 4.0,
            )
        })
        .collect();
    let x = Mat::from_fn(
        pts.len(),
        2,
        |i, c| if c == 0 { pts[i].0 } else { pts[i].1 },
    );
    let y = Mat::from_fn(pts.len(), 1, |i, _| {
        0.9 * pts[i].0 + 0.5 * pts[i].1 + 0.05 * pts[i].0.sin()
    });
    let hyper = OutputHyper {
        log_lengthscales: vec![0.0, 0.5],
        log_signal_std: (0.05f64).ln(),
        log_noise_std: (0.002f64).ln(),
        mean_weights: vec![0.9, 0.5],
        mean_bias: 0.0,
    };
    let model = GpModel::new(x, y, MeanKind::Linear, vec![hyper])?;

    // An uncertain input outside the training box.
    let mu = vec![3.0, 0.5];
    let sigma = Mat::from_fn(2, 2, |i, j| match (i, j) {
        (0, 0) => 0.09,
        (1, 1) => 0.04,
        _ => 0.01,
    });
    let m = model.moments(
        &GaussianInput::new(mu.clone(), sigma.clone()),
        MomentOptions::FULL,
    )?;
    println!(
        "closed form : mean {:.6}  var {:.6}  cov[x,f] {:.6} {:.6}",
        m.mean[0],
        m.cov[(0, 0)],
        m.io_cov[(0, 0)],
        m.io_cov[(1, 0)]
    );

    // Monte Carlo with a small deterministic generator (Box-Muller on an LCG).
    let l = pilco::linalg::Cholesky::new_exact(sigma.as_ref(), "Sigma")?.l;
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let mut uniform = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let n = 200_000;
    let (mut s1, mut s2, mut v) = (0.0, 0.0, 0.0);
    for _ in 0..n {
        let (u1, u2) = (uniform(), uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let z = [
            r * (std::f64::consts::TAU * u2).cos(),
            r * (std::f64::consts::TAU * u2).sin(),
        ];
        let xs = [
            mu[0] + l[(0, 0)] * z[0],
            mu[1] + l[(1, 0)] * z[0] + l[(1, 1)] * z[1],
        ];
        let (mean, var) = model.predict(&xs)?;
        s1 += mean[0];
        s2 += mean[0] * mean[0];
        v += var[0];
    }
    let mc_mean = s1 / n as f64;
    let mc_var = s2 / n as f64 - mc_mean * mc_mean + v / n as f64;
    println!("Monte Carlo : mean {mc_mean:.6}  var {mc_var:.6}  ({n} samples)");
    Ok(())
}
