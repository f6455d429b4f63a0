//! The one-pass pair kernel (`crate::simd::omega`, AVX-512) against the
//! general loop it replaces: every output, derivative and adjoint the same
//! bits.

use faer::{Mat, MatRef};

use super::FULL_OMEGA_ONLY;
use crate::gp::moments::{moment_match_with_cache, GaussianInput, MomentOptions};
use crate::gp::{GpModel, MeanKind, OutputHyper};
use crate::simd::omega::tests::GENERAL_LOOP_ONLY;

fn model(n: usize, d: usize, e: usize) -> (GpModel, Vec<f64>, Mat<f64>) {
    let x = Mat::from_fn(n, d, |i, c| ((i * 7 + c * 13) % 17) as f64 / 8.0 - 1.0);
    let y = Mat::from_fn(n, e, |i, o| {
        (x[(i, o % d)] + 0.3 * x[(i, (o + 1) % d)]).sin()
    });
    let hypers = (0..e)
        .map(|o| OutputHyper {
            log_lengthscales: (0..d).map(|c| 0.2 + 0.07 * ((c + o) % 4) as f64).collect(),
            log_signal_std: -0.1 * o as f64,
            log_noise_std: -3.0,
            mean_weights: (0..d).map(|c| if c == o { 0.8 } else { 0.05 }).collect(),
            mean_bias: 0.1,
        })
        .collect();
    let gp = GpModel::new(x, y, MeanKind::Linear, hypers).expect("model");
    let mu = (0..d).map(|c| 0.05 * c as f64 - 0.1).collect();
    let b = Mat::from_fn(d, d, |i, j| {
        0.1 * (((i * 5 + j * 3) % 7) as f64 / 7.0 - 0.4)
    });
    let mut sigma = &b * b.transpose();
    for i in 0..d {
        sigma[(i, i)] += 0.02;
    }
    (gp, mu, sigma)
}

fn bits(m: MatRef<'_, f64>) -> Vec<u64> {
    (0..m.ncols())
        .flat_map(|j| (0..m.nrows()).map(move |i| m[(i, j)].to_bits()))
        .collect()
}

/// Moments, derivatives, and the adjoint of fixed output adjoints.
fn run(gp: &GpModel, mu: &[f64], sigma: &Mat<f64>, general: bool) -> Vec<Vec<u64>> {
    GENERAL_LOOP_ONLY.with(|c| c.set(general));
    let parts = gp.parts();
    let (e, d) = (parts.outputs.len(), mu.len());
    let input = GaussianInput::new(mu.to_vec(), sigma.clone());
    let full = gp
        .moments(&input, MomentOptions::FULL_WITH_DERIVATIVES)
        .expect("moments");
    let der = full.derivs.as_ref().expect("derivatives");
    let (m, cache) =
        moment_match_with_cache(&parts, mu, sigma.as_ref(), MomentOptions::FULL).expect("cache");
    let m_bar: Vec<f64> = (0..e).map(|a| 0.3 + a as f64).collect();
    let s_bar = Mat::from_fn(e, e, |a, b| if a == b { 1.0 } else { 0.2 });
    let v_bar = Mat::from_fn(d, e, |c, a| 0.01 * (c + 2 * a) as f64 - 0.02);
    let (mu_bar, sig_bar) = cache
        .vjp(&m_bar, s_bar.as_ref(), v_bar.as_ref())
        .expect("vjp");
    GENERAL_LOOP_ONLY.with(|c| c.set(false));
    vec![
        full.mean.iter().map(|v| v.to_bits()).collect(),
        bits(full.cov.as_ref()),
        bits(full.v.as_ref()),
        bits(der.dm_dmu.as_ref()),
        bits(der.dm_dsigma.as_ref()),
        bits(der.ds_dmu.as_ref()),
        bits(der.ds_dsigma.as_ref()),
        bits(der.dv_dmu.as_ref()),
        bits(der.dv_dsigma.as_ref()),
        m.mean.iter().map(|v| v.to_bits()).collect(),
        bits(m.cov.as_ref()),
        mu_bar.iter().map(|v| v.to_bits()).collect(),
        bits(sig_bar.as_ref()),
    ]
}

#[test]
fn one_pass_kernel_and_general_loop_agree_to_the_bit() {
    // The valve's model shape, a partial last chunk, fewer rows than a
    // vector, and the kernel's largest D.
    for (n, d, e) in [(75, 3, 2), (13, 2, 3), (5, 1, 1), (40, 8, 2), (130, 3, 2)] {
        let (gp, mu, sigma) = model(n, d, e);
        let kernel = run(&gp, &mu, &sigma, false);
        let general = run(&gp, &mu, &sigma, true);
        let names = [
            "M",
            "S",
            "V",
            "dM/dmu",
            "dM/dSigma",
            "dS/dmu",
            "dS/dSigma",
            "dV/dmu",
            "dV/dSigma",
            "M (cache)",
            "S (cache)",
            "mu_bar",
            "Sigma_bar",
        ];
        for ((k, g), name) in kernel.iter().zip(&general).zip(names) {
            assert_eq!(k, g, "n {n}, D {d}, E {e}: {name}");
        }
    }
}

/// A model on `n` distinct pseudo-random inputs (`K` well conditioned),
/// unlike [`model`]'s 17 levels per input.
fn distinct_model(n: usize, d: usize, e: usize) -> (GpModel, Vec<f64>, Mat<f64>) {
    let (gp, mu, sigma) = model(n, d, e);
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x2545_f491_4f6c_dd1d_u64);
    let mut unif = move || rng.gen_range(-1.0_f64..1.0);
    let x = Mat::from_fn(n, d, |_, _| unif());
    let y = Mat::from_fn(n, e, |i, o| {
        (x[(i, o % d)] + 0.3 * x[(i, (o + 1) % d)]).sin()
    });
    let hypers = gp.hypers().to_vec();
    let gp = GpModel::new(x, y, MeanKind::Linear, hypers).expect("model");
    (gp, mu, sigma)
}

/// An upper bound of `Σ_ij |Ω_ij|` over the pairs: `0 < Q_ij ≤ σ_a² σ_b²`,
/// so `|Ω_ij| ≤ σ_a² σ_b² (|β_ai β_bj| + |K⁻¹_ij|)`.
fn omega_abs_bound(gp: &GpModel) -> f64 {
    let parts = gp.parts();
    let mut worst = 0.0_f64;
    for oa in &parts.outputs {
        for ob in &parts.outputs {
            let l1 = |b: &[f64]| b.iter().map(|v| v.abs()).sum::<f64>();
            let mut s = l1(oa.beta) * l1(ob.beta);
            if let Some(ik) = oa.inv_k {
                s += (0..ik.ncols())
                    .flat_map(|j| (0..ik.nrows()).map(move |i| ik[(i, j)].abs()))
                    .sum::<f64>();
            }
            worst = worst.max(oa.signal_var * ob.signal_var * s);
        }
    }
    worst
}

/// The column-at-a-time pass (`Ω V` fused, the pairs `(a, a)` from
/// `Ω`'s upper triangle) against forming all of `Ω` and multiplying it
/// by `V` afterwards: the same sums in a different rounding. `S` is a
/// sum of terms up to `κ = Σ|Ω_ij| / max|S|` times larger than itself
/// (10⁴ to 10⁷ here: small noise, large `β` and `K⁻¹`), so two
/// roundings of it differ by up to about `ε κ` of its size, and the
/// derivatives, made of the same sums, likewise. Measured: at most 0.09
/// of `ε κ` over the outputs; a slip in the symmetric algebra (a factor
/// 2, a missed diagonal) is of the order of `S` itself.
#[test]
fn symmetric_pairs_match_the_whole_omega() {
    for (n, d, e, distinct) in [
        (75, 3, 2, true),
        (75, 3, 2, false),
        (13, 2, 3, false),
        (5, 1, 1, false),
        (40, 8, 2, true),
        (130, 3, 2, true),
    ] {
        let (gp, mu, sigma) = if distinct {
            distinct_model(n, d, e)
        } else {
            model(n, d, e)
        };
        let by_column = run(&gp, &mu, &sigma, false);
        FULL_OMEGA_ONLY.with(|c| c.set(true));
        let whole = run(&gp, &mu, &sigma, false);
        FULL_OMEGA_ONLY.with(|c| c.set(false));
        let values = |b: &[u64]| b.iter().map(|v| f64::from_bits(*v)).collect::<Vec<_>>();
        let s_max = values(&whole[1])
            .iter()
            .fold(0.0_f64, |m, v| m.max(v.abs()));
        let kappa = omega_abs_bound(&gp) / s_max;
        for (i, (k, g)) in by_column.iter().zip(&whole).enumerate() {
            let (k, g) = (values(k), values(g));
            let scale = g.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            let err = k
                .iter()
                .zip(&g)
                .fold(0.0_f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= f64::EPSILON * kappa * scale,
                "n {n}, D {d}, E {e}, output {i}: {err:e} of {scale:e}, kappa {kappa:e}"
            );
        }
    }
}
