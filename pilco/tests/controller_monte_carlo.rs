//! Monte Carlo checks of the controllers' moments at a Gaussian state, with
//! 10^6 samples from a seeded ChaCha8Rng, on the PILCO reference controllers
//! (`controllers.json`: D = 3, F = 2, nc = 10, u_max = [2.5, 1]; the squashed
//! means sit at ~0.7 u_max, where the sine is strongly nonlinear) and on a
//! random wider state.
//!
//! Every entry of `M`, `S` and `Cov[x, u] = s C` must lie within 4 standard
//! errors of its sample estimate. Standard errors are estimated from the
//! samples: `sqrt(Var[u_a] / N)` for a mean, `sqrt(Var[(u_a - ū_a)(u_b -
//! ū_b)] / N)` for a covariance entry (likewise with `x_r` for `Cov[x, u]`).
//! At N = 10^6 they are ~1e-3 of the spread of each quantity (the values are
//! printed), so a moment off by more than ~0.4 % of its scale fails; with
//! ~12 entries per check, 4 SE keeps the chance of a false alarm below 1e-3.
//!
//! What is exact and what is PILCO's approximation:
//! * the RBF network: M, S and Cov[x, u] of the mean function are exact
//!   Gaussian integrals (S minus the `1e-6` regulariser, which is not part of
//!   the distribution and is subtracted before comparing);
//! * `Squashed<LinearController>`: `v = W x + b` is Gaussian, so the squashed
//!   moments are exact;
//! * `Squashed<RbfController>`: `conCat` treats `(x, v)` as jointly Gaussian
//!   with the moment-matched mean and covariance, which `v = π(x)` is not.
//!   What the controller computes exactly is the moments of
//!   `u = sat(v)` for `(x, v)` drawn from that joint Gaussian, so that is
//!   what is sampled and asserted. The discrepancy against the true
//!   `sat(π(x))` (the moment-matching approximation itself, not an error of
//!   the code) is printed in standard errors for information.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::random_spd;
use common::*;
use faer::Mat;
use pilco::controller::{Controller, LinearController, RbfController, Squashed};
use pilco::linalg::Cholesky;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const N: usize = 1_000_000;
const Z: f64 = 4.0;

/// Sample statistics of (x, u) pairs and their standard errors.
struct Stats {
    mean_u: Vec<f64>,
    se_mean_u: Vec<f64>,
    cov_u: Mat<f64>,
    se_cov_u: Mat<f64>,
    cov_xu: Mat<f64>,
    se_cov_xu: Mat<f64>,
}

fn stats(xs: &[f64], us: &[f64], d: usize, f: usize) -> Stats {
    let n = us.len() / f;
    let mean = |v: &[f64], k: usize, w: usize| v.iter().skip(k).step_by(w).sum::<f64>() / n as f64;
    let mx: Vec<f64> = (0..d).map(|r| mean(xs, r, d)).collect();
    let mu: Vec<f64> = (0..f).map(|a| mean(us, a, f)).collect();
    let mut var_u = vec![0.0; f];
    let mut cov_u = Mat::<f64>::zeros(f, f);
    let mut sq_u = Mat::<f64>::zeros(f, f);
    let mut cov_xu = Mat::<f64>::zeros(d, f);
    let mut sq_xu = Mat::<f64>::zeros(d, f);
    for i in 0..n {
        let x = &xs[i * d..(i + 1) * d];
        let u = &us[i * f..(i + 1) * f];
        for a in 0..f {
            let da = u[a] - mu[a];
            var_u[a] += da * da;
            for b in 0..f {
                let p = da * (u[b] - mu[b]);
                cov_u[(a, b)] += p;
                sq_u[(a, b)] += p * p;
            }
            for r in 0..d {
                let p = (x[r] - mx[r]) * da;
                cov_xu[(r, a)] += p;
                sq_xu[(r, a)] += p * p;
            }
        }
    }
    let nf = n as f64;
    let se = |sum: f64, sumsq: f64| ((sumsq / nf - (sum / nf).powi(2)) / nf).sqrt();
    Stats {
        se_mean_u: var_u.iter().map(|v| (v / nf / nf).sqrt()).collect(),
        mean_u: mu,
        se_cov_u: Mat::from_fn(f, f, |a, b| se(cov_u[(a, b)], sq_u[(a, b)])),
        cov_u: Mat::from_fn(f, f, |a, b| cov_u[(a, b)] / nf),
        se_cov_xu: Mat::from_fn(d, f, |r, a| se(cov_xu[(r, a)], sq_xu[(r, a)])),
        cov_xu: Mat::from_fn(d, f, |r, a| cov_xu[(r, a)] / nf),
    }
}

/// The largest |analytic - sample| in standard errors over all entries.
fn worst_z(name: &str, st: &Stats, mean: &[f64], cov: &Mat<f64>, cxu: &Mat<f64>) -> f64 {
    let (d, f) = (cxu.nrows(), cxu.ncols());
    let mut worst = 0.0_f64;
    let mut report = |what: String, analytic: f64, sample: f64, se: f64| {
        assert!(se > 0.0, "{name} {what}: zero standard error");
        let z = (analytic - sample).abs() / se;
        eprintln!(
            "{name} {what}: analytic {analytic:.6e}, sample {sample:.6e}, SE {se:.2e}, |z| {z:.2}"
        );
        worst = worst.max(z);
    };
    for a in 0..f {
        report(format!("M[{a}]"), mean[a], st.mean_u[a], st.se_mean_u[a]);
    }
    for a in 0..f {
        for b in a..f {
            report(
                format!("S[{a},{b}]"),
                cov[(a, b)],
                st.cov_u[(a, b)],
                st.se_cov_u[(a, b)],
            );
        }
    }
    for r in 0..d {
        for a in 0..f {
            report(
                format!("Cov[x,u][{r},{a}]"),
                cxu[(r, a)],
                st.cov_xu[(r, a)],
                st.se_cov_xu[(r, a)],
            );
        }
    }
    worst
}

fn chol_lower(s: &Mat<f64>) -> Mat<f64> {
    Cholesky::new_exact(s.as_ref(), "test covariance")
        .unwrap()
        .l
}

/// Draw N states x ~ N(m, s) and map them through `map`.
fn sample_states(
    rng: &mut ChaCha8Rng,
    m: &[f64],
    s: &Mat<f64>,
    f: usize,
    mut map: impl FnMut(&[f64]) -> Vec<f64>,
) -> (Vec<f64>, Vec<f64>) {
    let d = m.len();
    let l = chol_lower(s);
    let mut xs = Vec::with_capacity(N * d);
    let mut us = Vec::with_capacity(N * f);
    let mut z = vec![0.0; d];
    let mut x = vec![0.0; d];
    for _ in 0..N {
        for zi in z.iter_mut() {
            *zi = StandardNormal.sample(rng);
        }
        for r in 0..d {
            x[r] = m[r] + (0..=r).map(|c| l[(r, c)] * z[c]).sum::<f64>();
        }
        xs.extend_from_slice(&x);
        us.extend(map(&x));
    }
    (xs, us)
}

struct Setup {
    m: Vec<f64>,
    s: Mat<f64>,
    max_u: Vec<f64>,
    rbf: RbfController,
    lin: LinearController,
}

fn reference_setup() -> Setup {
    let data = reference("pilco-matlab/controllers.json");
    let inp = &data["inputs"];
    let pg = &inp["p_congp"];
    let hyp = mat(&pg["hyp"]);
    let centres = mat(&pg["inputs"]);
    let (d, f) = (centres.ncols(), hyp.ncols());
    let rbf = RbfController::new(
        centres,
        mat(&pg["targets"]),
        Mat::from_fn(f, d, |a, c| hyp[(c, a)]),
    )
    .unwrap();
    let pl = &inp["p_conlin"];
    let lin = LinearController::new(mat(&pl["w"]), vector(&pl["b"])).unwrap();
    Setup {
        m: vector(&inp["m"]),
        s: mat(&inp["s"]),
        max_u: vector(&inp["maxU"]),
        rbf,
        lin,
    }
}

/// A wider state than the reference's (variances ~0.5): more of the sine's
/// nonlinearity is exercised.
fn wide_state(d: usize, seed: u64) -> (Vec<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m = (0..d)
        .map(|_| 0.3 * common::random::normal(&mut rng))
        .collect::<Vec<f64>>();
    let s = random_spd(&mut rng, d, 0.5, 0.05);
    (m, s)
}

fn check_states<C: Controller>(name: &str, con: &C, states: &[(Vec<f64>, Mat<f64>)], seed: u64) {
    let f = con.action_dim();
    for (k, (m, s)) in states.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(seed + k as u64);
        let out = con.moments(m, s.as_ref(), false).unwrap();
        let (xs, us) = sample_states(&mut rng, m, s, f, |x| con.action(x).unwrap());
        let st = stats(&xs, &us, m.len(), f);
        let mut cov = out.cov.clone();
        if name.starts_with("rbf") {
            for a in 0..f {
                cov[(a, a)] -= pilco::controller::rbf::S_REGULARISER;
            }
        }
        let cxu = s * &out.c;
        let z = worst_z(&format!("{name} state {k}"), &st, &out.mean, &cov, &cxu);
        assert!(
            z <= Z,
            "{name} state {k}: an entry is {z:.2} standard errors off"
        );
    }
}

#[test]
fn rbf_moments_match_monte_carlo() {
    let st = reference_setup();
    let states = vec![(st.m.clone(), st.s.clone()), wide_state(3, 11)];
    check_states("rbf", &st.rbf, &states, 100);
}

#[test]
fn squashed_linear_moments_match_monte_carlo() {
    let st = reference_setup();
    let sq = Squashed::new(st.lin, st.max_u).unwrap();
    let states = vec![(st.m.clone(), st.s.clone()), wide_state(3, 12)];
    check_states("squashed linear", &sq, &states, 200);
}

#[test]
fn squashed_rbf_moments_match_monte_carlo_of_the_moment_matched_joint() {
    let st = reference_setup();
    let sq = Squashed::new(st.rbf.clone(), st.max_u.clone()).unwrap();
    let (d, f) = (st.rbf.state_dim(), st.rbf.action_dim());
    let states = [(st.m.clone(), st.s.clone()), wide_state(3, 13)];
    for (k, (m, s)) in states.iter().enumerate() {
        let out = sq.moments(m, s.as_ref(), false).unwrap();
        let cxu = s * &out.c;
        // The joint Gaussian of (x, v) conCat builds from the RBF moments.
        let v = st.rbf.moments(m, s.as_ref(), false).unwrap();
        let j = d + f;
        let sc = s * &v.c;
        let sj = Mat::from_fn(j, j, |r, c| match (r < d, c < d) {
            (true, true) => s[(r, c)],
            (true, false) => sc[(r, c - d)],
            (false, true) => sc[(c, r - d)],
            (false, false) => v.cov[(r - d, c - d)],
        });
        let mj: Vec<f64> = m.iter().chain(&v.mean).copied().collect();
        let sat = |v: &[f64]| -> Vec<f64> {
            v.iter()
                .zip(&st.max_u)
                .map(|(v, e)| e * (9.0 * v.sin() + (3.0 * v).sin()) / 8.0)
                .collect()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(300 + k as u64);
        let (xv, us) = sample_states(&mut rng, &mj, &sj, f, |xv| sat(&xv[d..]));
        let xs: Vec<f64> = xv.chunks(j).flat_map(|c| c[..d].iter().copied()).collect();
        let stj = stats(&xs, &us, d, f);
        let name = format!("squashed rbf (joint Gaussian) state {k}");
        let z = worst_z(&name, &stj, &out.mean, &out.cov, &cxu);
        assert!(z <= Z, "{name}: an entry is {z:.2} standard errors off");

        // For information: the true distribution of sat(π(x)).
        let mut rng = ChaCha8Rng::seed_from_u64(400 + k as u64);
        let (xs, us) = sample_states(&mut rng, m, s, f, |x| sq.action(x).unwrap());
        let stt = stats(&xs, &us, d, f);
        let zt = worst_z(
            &format!("squashed rbf (true sat(pi(x)), not asserted) state {k}"),
            &stt,
            &out.mean,
            &out.cov,
            &cxu,
        );
        eprintln!("moment-matching approximation at state {k}: worst {zt:.1} SE");
    }
}
