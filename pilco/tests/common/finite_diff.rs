//! Finite-difference checks of the three outputs (mean, covariance or
//! variance, and `V`) of a moment-matching map, for proptest.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Col, Mat};
use pilco::gp::{GaussianInput, MomentOptions, Moments, VarianceKind};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::random::{normal, random_spd};
use proptest::prelude::*;

/// The 5-point central stencil `(-f(2h) + 8 f(h) - 8 f(-h) + f(-2h)) / 12h`
/// of each of the three outputs of `f`, step `h`.
pub fn stencil(h: f64, f: impl Fn(f64) -> [Vec<f64>; 3]) -> [Vec<f64>; 3] {
    let (p2, p1, m1, m2) = (f(2.0 * h), f(h), f(-h), f(-2.0 * h));
    std::array::from_fn(|o| {
        (0..p1[o].len())
            .map(|r| (-p2[o][r] + 8.0 * p1[o][r] - 8.0 * m1[o][r] + m2[o][r]) / (12.0 * h))
            .collect()
    })
}

/// Column `col` of `analytic` against the finite differences `fd`: each
/// entry within `rel_tol |fd| + abs_floor`.
pub fn check_column(
    what: &str,
    analytic: &Mat<f64>,
    col: usize,
    fd: &[f64],
    rel_tol: f64,
    abs_floor: f64,
) -> Result<(), TestCaseError> {
    prop_assert_eq!(analytic.nrows(), fd.len());
    for (r, &f) in fd.iter().enumerate() {
        let a = analytic[(r, col)];
        prop_assert!(
            (a - f).abs() <= rel_tol * f.abs() + abs_floor,
            "{} row {} column {}: analytic {:e}, finite difference {:e}",
            what,
            r,
            col,
            a,
            f
        );
    }
    Ok(())
}

/// A Gaussian input of dimension `d <= 4` from drawn numbers: `m = m_raw[..d]`,
/// `s = A Aᵀ / d + 0.05 I` with `A_ij = a_raw[4 i + j]` (SPD, and a
/// stencil step of a few `1e-4` cannot leave the cone).
pub fn gaussian(d: usize, m_raw: &[f64], a_raw: &[f64]) -> (Col<f64>, Mat<f64>) {
    let m = Col::from_fn(d, |i| m_raw[i]);
    let a = Mat::from_fn(d, d, |i, j| a_raw[i * 4 + j]);
    let mut s = &a * a.transpose() * (1.0 / d as f64);
    for i in 0..d {
        s[(i, i)] += 0.05;
    }
    (m, s)
}

/// Step, relative tolerance and absolute floor of
/// [`check_moment_derivatives`] (justified in `tests/gp_derivatives.rs`).
const MOMENT_H: f64 = 1e-3;
const REL_TOL: f64 = 1e-6;
const ABS_FLOOR: f64 = 1e-8;

/// Flatten (M, vec(S), vec(V)) of a prediction.
fn outputs(m: &Moments) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let e = m.mean.len();
    let d = m.v.nrows();
    let s = (0..e * e).map(|k| m.cov[(k % e, k / e)]).collect();
    let v = (0..d * e).map(|k| m.v[(k % d, k / d)]).collect();
    (m.mean.clone(), s, v)
}

fn compare(name: &str, analytic: &Mat<f64>, fd: &Mat<f64>) -> Result<(), TestCaseError> {
    let mut num = 0.0_f64;
    let mut den = 0.0_f64;
    for j in 0..fd.ncols() {
        for i in 0..fd.nrows() {
            num = num.max((analytic[(i, j)] - fd[(i, j)]).abs());
            den = den.max(fd[(i, j)].abs());
        }
    }
    let err = num / den.max(ABS_FLOOR / REL_TOL);
    prop_assert!(
        err <= REL_TOL,
        "{name}: relative error {err:e} (max |FD| = {den:e})"
    );
    Ok(())
}

/// Every derivative of a moment-matching map `moments` (input dimension
/// `d`) at a random Gaussian input drawn from `seed`, against the 5-point
/// central stencil, for the variance kind `variance`.
pub fn check_moment_derivatives(
    d: usize,
    moments: &dyn Fn(&GaussianInput, MomentOptions) -> Moments,
    seed: u64,
    variance: VarianceKind,
) -> Result<(), TestCaseError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mu: Vec<f64> = (0..d).map(|_| 0.7 * normal(&mut rng)).collect();
    let sigma = random_spd(&mut rng, d, 0.2, 0.01);
    let opts = MomentOptions {
        variance,
        derivatives: true,
    };
    let plain = MomentOptions {
        variance,
        derivatives: false,
    };
    let base = moments(&GaussianInput::new(mu.clone(), sigma.clone()), opts);
    let dv = base.derivs.as_ref().unwrap();
    let e = base.mean.len();

    let eval = |mu: &[f64], s: &Mat<f64>| {
        outputs(&moments(&GaussianInput::new(mu.to_vec(), s.clone()), plain))
    };
    let mut fd_m_mu = Mat::<f64>::zeros(e, d);
    let mut fd_s_mu = Mat::<f64>::zeros(e * e, d);
    let mut fd_v_mu = Mat::<f64>::zeros(d * e, d);
    // Five-point central stencil: (-f(+2h) + 8 f(+h) - 8 f(-h) + f(-2h)) / 12h.
    let stencil = |f: &dyn Fn(f64) -> (Vec<f64>, Vec<f64>, Vec<f64>)| {
        let (p2, p1, m1, m2) = (
            f(2.0 * MOMENT_H),
            f(MOMENT_H),
            f(-MOMENT_H),
            f(-2.0 * MOMENT_H),
        );
        let comb = |a: &[f64], b: &[f64], c: &[f64], d: &[f64]| -> Vec<f64> {
            (0..a.len())
                .map(|r| (-a[r] + 8.0 * b[r] - 8.0 * c[r] + d[r]) / (12.0 * MOMENT_H))
                .collect::<Vec<f64>>()
        };
        (
            comb(&p2.0, &p1.0, &m1.0, &m2.0),
            comb(&p2.1, &p1.1, &m1.1, &m2.1),
            comb(&p2.2, &p1.2, &m1.2, &m2.2),
        )
    };
    for l in 0..d {
        let g = stencil(&|h: f64| {
            let mut p = mu.clone();
            p[l] += h;
            eval(&p, &sigma)
        });
        for (fd, xs) in [
            (&mut fd_m_mu, &g.0),
            (&mut fd_s_mu, &g.1),
            (&mut fd_v_mu, &g.2),
        ] {
            for r in 0..xs.len() {
                fd[(r, l)] = xs[r];
            }
        }
    }
    let mut fd_m_s = Mat::<f64>::zeros(e, d * d);
    let mut fd_s_s = Mat::<f64>::zeros(e * e, d * d);
    let mut fd_v_s = Mat::<f64>::zeros(d * e, d * d);
    for l in 0..d {
        for k in 0..d {
            let g = stencil(&|h: f64| {
                let mut p = sigma.clone();
                p[(k, l)] += 0.5 * h;
                p[(l, k)] += 0.5 * h;
                eval(&mu, &p)
            });
            let col = k + d * l;
            for (fd, xs) in [
                (&mut fd_m_s, &g.0),
                (&mut fd_s_s, &g.1),
                (&mut fd_v_s, &g.2),
            ] {
                for r in 0..xs.len() {
                    fd[(r, col)] = xs[r];
                }
            }
        }
    }
    compare("dM/dmu", &dv.dm_dmu, &fd_m_mu)?;
    compare("dS/dmu", &dv.ds_dmu, &fd_s_mu)?;
    compare("dV/dmu", &dv.dv_dmu, &fd_v_mu)?;
    compare("dM/dSigma", &dv.dm_dsigma, &fd_m_s)?;
    compare("dS/dSigma", &dv.ds_dsigma, &fd_s_s)?;
    compare("dV/dSigma", &dv.dv_dsigma, &fd_v_s)?;
    Ok(())
}
