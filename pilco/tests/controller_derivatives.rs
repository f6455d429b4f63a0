//! Every controller derivative against central finite differences, in
//! property tests over random controllers and Gaussian states: the RBF
//! network, the linear controller, both squashed, and the mean-only GP with
//! free hyperparameters (the parameter derivatives of PILCO's gp2d).
//!
//! Derivatives with respect to `m` perturb one coordinate; with respect to
//! `s` they perturb along the symmetric direction `(E_kl + E_lk) / 2` (which
//! the symmetrised analytic columns represent); with respect to `p` they
//! perturb one parameter through `set_params` (for the RBF, the fixed
//! `log σ_f`, `log σ_n` slots are ignored by `set_params`, so their finite
//! differences are exactly 0, as the analytic columns must be).
//!
//! Differences. Five-point central stencil,
//! `f' ≈ (8 (f(h) - f(-h)) - (f(2h) - f(-2h))) / 12h`, with truncation error
//! `h⁴ |f⁽⁵⁾| / 30` and round-off `~1.5 ε K / h`, K the size of the terms
//! that cancel in the output (S = E[u uᵀ] - M Mᵀ subtracts sums of
//! `β_i β_j Q_ij`; with |β| <= 30, see [`random_rbf`], K ≲ 1e3). Both regimes
//! were seen with a plain three-point difference at h = 1e-4 (errors up to
//! ~1e-5 that shrink like h⁴ or grow like 1/h when h is varied for the
//! offending case: the squashed controllers have large high-order
//! s-derivatives from the `sin 3v` term, the RBF's S cancels), hence:
//! * controllers: h = 3e-4 (truncation ~1e-14 |f⁽⁵⁾|, round-off ≲ 1e-9);
//! * the mean-only GP's parameter derivatives: h = 1e-3 (smooth in its
//!   parameters, but S there cancels more, so a longer step).
//!
//! Tolerance: `max |analytic - FD| <= 1e-6 max(max |FD|, 1e-2)` per
//! Jacobian, i.e. 1e-6 relative with an absolute floor of 1e-8, a few
//! times the round-off bound, for Jacobians that are ~0 (dS/dm of the
//! linear controller) or small next to the moments they differentiate.
//! Measured over 3000 cases per property: worst 3.2e-7 for the controllers
//! (99th percentile <= 3.4e-9), 1.6e-7 for the mean-only GP; a wrong term
//! gives O(1) relative errors.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{normal, random_gp, random_spd};
use faer::Mat;
use pilco::controller::{Controller, LinearController, RbfController, Squashed};
use pilco::gp::param_derivs::MeanOnlyGp;
use pilco::gp::MeanKind;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Step for the controllers (see the module docs).
const H: f64 = 3e-4;
/// Step for the mean-only GP's parameter derivatives (see the test).
const H_GP: f64 = 1e-3;
const REL_TOL: f64 = 1e-6;
const ABS_FLOOR: f64 = 1e-8;

fn compare(name: &str, analytic: &Mat<f64>, fd: &Mat<f64>) -> Result<(), TestCaseError> {
    prop_assert_eq!(
        (analytic.nrows(), analytic.ncols()),
        (fd.nrows(), fd.ncols()),
        "{} shape",
        name
    );
    let mut num = 0.0_f64;
    let mut den = 0.0_f64;
    for j in 0..fd.ncols() {
        for i in 0..fd.nrows() {
            prop_assert!(analytic[(i, j)].is_finite(), "{} non-finite", name);
            num = num.max((analytic[(i, j)] - fd[(i, j)]).abs());
            den = den.max(fd[(i, j)].abs());
        }
    }
    let err = num / den.max(ABS_FLOOR / REL_TOL);
    prop_assert!(
        err <= REL_TOL,
        "{}: relative error {:e} (max |FD| = {:e})",
        name,
        err,
        den
    );
    Ok(())
}

/// Stack (M, vec(S), vec(C)).
fn flat(mean: &[f64], cov: &Mat<f64>, c: &Mat<f64>) -> [Vec<f64>; 3] {
    let vec_cm = |m: &Mat<f64>| -> Vec<f64> {
        (0..m.nrows() * m.ncols())
            .map(|k| m[(k % m.nrows(), k / m.nrows())])
            .collect()
    };
    [mean.to_vec(), vec_cm(cov), vec_cm(c)]
}

/// Five-point central differences of the three outputs of `eval` over
/// `ncols` perturbations `perturb(col, t)`:
/// `f' ≈ (8 (f(h) - f(-h)) - (f(2h) - f(-2h))) / 12h`.
fn central<T>(
    h: f64,
    ncols: usize,
    mut perturb: impl FnMut(usize, f64) -> T,
    mut eval: impl FnMut(T) -> [Vec<f64>; 3],
) -> [Mat<f64>; 3] {
    let mut out: Option<[Mat<f64>; 3]> = None;
    for col in 0..ncols {
        let p1 = eval(perturb(col, h));
        let m1 = eval(perturb(col, -h));
        let p2 = eval(perturb(col, 2.0 * h));
        let m2 = eval(perturb(col, -2.0 * h));
        let o = out.get_or_insert_with(|| {
            [
                Mat::zeros(p1[0].len(), ncols),
                Mat::zeros(p1[1].len(), ncols),
                Mat::zeros(p1[2].len(), ncols),
            ]
        });
        for k in 0..3 {
            for r in 0..p1[k].len() {
                o[k][(r, col)] = (8.0 * (p1[k][r] - m1[k][r]) - (p2[k][r] - m2[k][r])) / (12.0 * h);
            }
        }
    }
    out.unwrap_or_else(|| [Mat::zeros(0, 0), Mat::zeros(0, 0), Mat::zeros(0, 0)])
}

fn sym_step(s: &Mat<f64>, col: usize, h: f64) -> Mat<f64> {
    let d = s.nrows();
    let (k, l) = (col % d, col / d);
    let mut t = s.clone();
    t[(k, l)] += 0.5 * h;
    t[(l, k)] += 0.5 * h;
    t
}

/// [`check_controller_at`] at `H`; a case that fails there gets a second
/// look at `H / 4` (truncation, `h⁴`, 256 times smaller) and then at `4 H`
/// (round-off, `1/h`, 4 times smaller): the finite differences' two error
/// regimes. A derivative that is wrong fails at all three steps. (Seen:
/// squashed rbf dC/dp at 1.02e-6 relative for seed 3866824339370327199,
/// D = F = 1, 4 centres.)
fn check_controller<C: Controller + Clone>(
    name: &str,
    con: &C,
    m: &[f64],
    s: &Mat<f64>,
) -> Result<(), TestCaseError> {
    check_controller_at(name, con, m, s, H)
        .or_else(|_| check_controller_at(name, con, m, s, H / 4.0))
        .or_else(|_| check_controller_at(name, con, m, s, 4.0 * H))
}

fn check_controller_at<C: Controller + Clone>(
    name: &str,
    con: &C,
    m: &[f64],
    s: &Mat<f64>,
    h_step: f64,
) -> Result<(), TestCaseError> {
    let d = m.len();
    let base = con.moments(m, s.as_ref(), true).unwrap();
    let dv = base.derivs.as_ref().unwrap();
    let eval_state = |(mm, ss): (Vec<f64>, Mat<f64>)| {
        let o = con.moments(&mm, ss.as_ref(), false).unwrap();
        flat(&o.mean, &o.cov, &o.c)
    };
    let [fm, fs, fc] = central(
        h_step,
        d,
        |col, h| {
            let mut mm = m.to_vec();
            mm[col] += h;
            (mm, s.clone())
        },
        eval_state,
    );
    compare(&format!("{name} dM/dm"), &dv.dm_dm, &fm)?;
    compare(&format!("{name} dS/dm"), &dv.ds_dm, &fs)?;
    compare(&format!("{name} dC/dm"), &dv.dc_dm, &fc)?;
    let [fm, fs, fc] = central(
        h_step,
        d * d,
        |col, h| (m.to_vec(), sym_step(s, col, h)),
        eval_state,
    );
    compare(&format!("{name} dM/ds"), &dv.dm_ds, &fm)?;
    compare(&format!("{name} dS/ds"), &dv.ds_ds, &fs)?;
    compare(&format!("{name} dC/ds"), &dv.dc_ds, &fc)?;
    let p0 = con.params();
    let [fm, fs, fc] = central(
        h_step,
        p0.len(),
        |col, h| {
            let mut p = p0.clone();
            p[col] += h;
            let mut c = con.clone();
            c.set_params(&p).unwrap();
            c
        },
        |c: C| {
            let o = c.moments(m, s.as_ref(), false).unwrap();
            flat(&o.mean, &o.cov, &o.c)
        },
    );
    compare(&format!("{name} dM/dp"), &dv.dm_dp, &fm)?;
    compare(&format!("{name} dS/dp"), &dv.ds_dp, &fs)?;
    compare(&format!("{name} dC/dp"), &dv.dc_dp, &fc)?;
    Ok(())
}

/// A random, well-conditioned RBF network: nc <= 2 + 2D centres from
/// N(0, I), targets ~ N(0, 0.5²), log length scales in [-0.4, 0.4], redrawn
/// until every |β| <= 30.
///
/// The conditioning matters for the finite differences, not for the
/// analytic derivatives: with the fixed noise 1e-4, centres close on the
/// length scale (two 0.05 apart, or four in a row 0.5 apart in D = 1 with
/// ℓ = 1.5) make `K + 1e-4 I` nearly singular, |β| ~ 1e3 (seen in shrunk
/// cases), and then S = βᵀ Q β - M² cancels terms ~1e5 times its size and
/// the network has sharp features, so the differences lose ~1e-6 to round-off
/// or truncation (checked: such cases converge to < 1e-8 when h is tuned
/// for them). |β| <= 30 bounds the cancellation at κ ~ 1e3.
fn random_rbf(rng: &mut ChaCha8Rng, d: usize, f: usize, nc: usize) -> RbfController {
    for _ in 0..10_000 {
        let centres = Mat::from_fn(nc, d, |_, _| normal(rng));
        let targets = Mat::from_fn(nc, f, |_, _| 0.5 * normal(rng));
        let log_ls = Mat::from_fn(f, d, |_, _| rng.gen_range(-0.4..0.4));
        let con = RbfController::new(centres, targets, log_ls).unwrap();
        let max_beta = (0..f)
            .flat_map(|a| con.model().beta(a).unwrap().iter().map(|b| b.abs()))
            .fold(0.0, f64::max);
        if max_beta <= 30.0 {
            return con;
        }
    }
    panic!("no well-conditioned RBF network with nc = {nc}, D = {d}, F = {f}");
}

fn random_linear(rng: &mut ChaCha8Rng, d: usize, f: usize) -> LinearController {
    let w = Mat::from_fn(f, d, |_, _| 0.7 * normal(rng));
    let b: Vec<f64> = (0..f).map(|_| 0.5 * normal(rng)).collect();
    LinearController::new(w, b).unwrap()
}

fn random_state(rng: &mut ChaCha8Rng, d: usize) -> (Vec<f64>, Mat<f64>) {
    let m: Vec<f64> = (0..d).map(|_| 0.5 * normal(rng)).collect();
    let s = random_spd(rng, d, 0.2, 0.02);
    (m, s)
}

fn random_bounds(rng: &mut ChaCha8Rng, f: usize) -> Vec<f64> {
    (0..f).map(|_| rng.gen_range(0.5..3.0)).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    #[test]
    fn rbf_derivatives_match_central_differences(
        seed in any::<u64>(), d in 1usize..5, f in 1usize..4, extra in 0usize..8,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let nc = 2 + extra.min(2 * d);
        let con = random_rbf(&mut rng, d, f, nc);
        let (m, s) = random_state(&mut rng, d);
        check_controller("rbf", &con, &m, &s)?;
    }

    #[test]
    fn linear_derivatives_match_central_differences(
        seed in any::<u64>(), d in 1usize..6, f in 1usize..4,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let con = random_linear(&mut rng, d, f);
        let (m, s) = random_state(&mut rng, d);
        check_controller("linear", &con, &m, &s)?;
    }

    #[test]
    fn squashed_rbf_derivatives_match_central_differences(
        seed in any::<u64>(), d in 1usize..5, f in 1usize..4, extra in 0usize..8,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let nc = 2 + extra.min(2 * d);
        let inner = random_rbf(&mut rng, d, f, nc);
        let con = Squashed::new(inner, random_bounds(&mut rng, f)).unwrap();
        let (m, s) = random_state(&mut rng, d);
        check_controller("squashed rbf", &con, &m, &s)?;
    }

    #[test]
    fn squashed_linear_derivatives_match_central_differences(
        seed in any::<u64>(), d in 1usize..6, f in 1usize..4,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let inner = random_linear(&mut rng, d, f);
        let con = Squashed::new(inner, random_bounds(&mut rng, f)).unwrap();
        let (m, s) = random_state(&mut rng, d);
        check_controller("squashed linear", &con, &m, &s)?;
    }

    /// gp2d's parameter derivatives with σ_f and σ_n free: w.r.t. vec(X),
    /// vec(Y) and vec(hyp), on the GP core's random problems
    /// (`common::random::random_gp`: smooth targets sin(wᵀx) + 0.3 x + noise,
    /// noise std in [e^-3, e^-1.5]). Smooth targets keep |β| ~ 10; pure-noise
    /// targets at these noise levels give |β| ~ 1e2 and S cancels ~1e5 times
    /// its size, which only the round-off of the differences would notice.
    #[test]
    fn mean_only_gp_parameter_derivatives_match_central_differences(
        seed in any::<u64>(), n in 2usize..16, d in 1usize..5, e in 1usize..4,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let model = random_gp(&mut rng, n, d, e, MeanKind::Zero);
        let x = model.inputs().clone();
        let y = model.targets().clone();
        let hyp = Mat::from_fn(d + 2, e, |r, a| {
            let h = &model.hypers()[a];
            match r {
                r if r < d => h.log_lengthscales[r],
                r if r == d => h.log_signal_std,
                _ => h.log_noise_std,
            }
        });
        let (m, s) = random_state(&mut rng, d);
        let gp = MeanOnlyGp::new(x.clone(), y.clone(), hyp.clone()).unwrap();
        let base = gp.moments(&m, s.as_ref(), true).unwrap();
        let pd = base.params.as_ref().unwrap();
        let eval = |(x, y, h): (Mat<f64>, Mat<f64>, Mat<f64>)| {
            let o = MeanOnlyGp::new(x, y, h).unwrap().moments(&m, s.as_ref(), false).unwrap();
            flat(&o.moments.mean, &o.moments.cov, &o.moments.v)
        };
        let step = |a: &Mat<f64>, col: usize, h: f64| {
            let mut t = a.clone();
            t[(col % a.nrows(), col / a.nrows())] += h;
            t
        };
        let [fm, fs, fv] = central(H_GP, n * d, |c, h| (step(&x, c, h), y.clone(), hyp.clone()), eval);
        compare("gp2 dM/dX", &pd.dm_dinputs, &fm)?;
        compare("gp2 dS/dX", &pd.ds_dinputs, &fs)?;
        compare("gp2 dV/dX", &pd.dv_dinputs, &fv)?;
        let [fm, fs, fv] = central(H_GP, n * e, |c, h| (x.clone(), step(&y, c, h), hyp.clone()), eval);
        compare("gp2 dM/dY", &pd.dm_dtargets, &fm)?;
        compare("gp2 dS/dY", &pd.ds_dtargets, &fs)?;
        compare("gp2 dV/dY", &pd.dv_dtargets, &fv)?;
        let [fm, fs, fv] =
            central(H_GP, (d + 2) * e, |c, h| (x.clone(), y.clone(), step(&hyp, c, h)), eval);
        compare("gp2 dM/dhyp", &pd.dm_dhyp, &fm)?;
        compare("gp2 dS/dhyp", &pd.ds_dhyp, &fs)?;
        compare("gp2 dV/dhyp", &pd.dv_dhyp, &fv)?;
    }
}

/// The case that needed a second step ([`check_controller`]): each step
/// on its own, then the check as the property test runs it.
#[test]
fn squashed_rbf_case_near_the_tolerance_at_the_default_step() {
    let (seed, d, f, extra) = (3_866_824_339_370_327_199_u64, 1, 1, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nc = 2 + extra.min(2 * d);
    let inner = random_rbf(&mut rng, d, f, nc);
    let con = Squashed::new(inner, random_bounds(&mut rng, f)).unwrap();
    let (m, s) = random_state(&mut rng, d);
    for h in [H, H / 4.0, 4.0 * H] {
        println!(
            "h {h:e}: {:?}",
            check_controller_at("squashed rbf", &con, &m, &s, h).err()
        );
    }
    check_controller("squashed rbf", &con, &m, &s).unwrap();
}
