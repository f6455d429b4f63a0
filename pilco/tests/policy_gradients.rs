//! Analytic derivatives of the propagation and of `J(θ)` against finite
//! differences, in property tests over random problems: random GPs with
//! every mean function (zero, identity, linear) on random plant structures
//! (angles or not, random policy and model inputs, direct and difference
//! targets), random linear and RBF controllers with and without the sine
//! squash, random costs (saturating, sums, subsets, costs of the
//! angle-augmented state), random horizons, costing conventions and
//! discounts.
//!
//! Differences use the 5-point stencil
//! `(-f(x+2h) + 8 f(x+h) - 8 f(x-h) + f(x-2h)) / 12h` with `h = 1e-3`:
//! truncation error `h⁴ |f⁽⁵⁾| / 30 ≈ 3e-14 |f⁽⁵⁾|`, round-off
//! `≈ 1.5 ε |f| κ / h`, with `|J| ≲ 6`, `ε = 1.1e-16` and `κ ≲ 1e3` the
//! amplification of rounding by the GP weights at these noise levels, so
//! ~1e-9. A Jacobian passes when `max |analytic - FD| ≤ 1e-6 · max |FD|`,
//! or `≤ 1e-8` absolutely when the Jacobian is itself tiny (the absolute
//! floor sits an order above the FD error and far below typical entries,
//! 1e-3 .. 1); the `dJ/dθ` check takes a second look at `h / 4` when a
//! random problem is curved on the scale of `h` (see
//! `check_value_gradient`). Covariance columns are compared along symmetric
//! perturbations `s + h (E_kl + E_lk) / 2`, what the symmetrised analytic
//! columns represent, with `h = min(1e-3, 0.02 min_k s_kk)`: the moments
//! vary with `s` on the scale of `s` (initial variances are 0.01 .. 0.1), so
//! `h` is scaled to keep the truncation error at the level above (the
//! round-off then grows by at most 5x, to ~5e-9).
//!
//! The random RBF networks keep their centres at least one length scale
//! apart. Nearly coincident centres make `K + 1e-4 I` nearly singular and
//! the weights ~1e4 times the targets: J is then so curved (truncation
//! ~1e-2 at h = 4e-3, falling as h⁴) and so sensitive to rounding (~1e-10
//! per evaluation) that no step resolves a relative 1e-6; such problems
//! test the finite differences, not the gradient.
//!
//! A third test checks the forward recursion itself: `dJ/dθ` from
//! [`Propagator::value`] equals `value.m`'s explicit chain of the one-step
//! Jacobians (`dm_{t+1}/dθ = ∂m/∂m dm_t/dθ + ∂m/∂S dS_t/dθ + ∂m/∂θ`, ...)
//! to 1e-10 relative: both are analytic, in a different order of sums.

//! Half of the random problems (by seed) run on the FITC sparse model
//! built on the same data and hyperparameters
//! (`common::random::full_or_sparse`): propagation and its gradients are
//! the same code on either model.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{full_or_sparse, normal, random_gp, random_spd};
use faer::{Col, Mat};
use pilco::controller::{Controller, LinearController, RbfController, Squashed};
use pilco::cost::{Cost, SaturatingCost, SaturatingSum};
use pilco::gp::{DynamicsModel, GaussianInput, MeanKind};
use pilco::linalg::vec_index;
use pilco::propagate::{
    AugmentedCost, CostedStates, Horizon, PlantSpec, PlantStructure, Propagator, StateTangent,
};
use proptest::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const H: f64 = 1e-3;
const REL_TOL: f64 = 1e-6;
const ABS_FLOOR: f64 = 1e-8;

struct Problem {
    what: String,
    structure: PlantStructure,
    gp: DynamicsModel,
    ctrl: Box<dyn Controller>,
    cost: Box<dyn Cost>,
    initial: GaussianInput,
    horizon: Horizon,
}

fn subset(rng: &mut ChaCha8Rng, n: usize, min: usize) -> Vec<usize> {
    let mut all: Vec<usize> = (0..n).collect();
    all.shuffle(rng);
    let k = rng.gen_range(min..=n);
    all.truncate(k);
    all
}

fn random_controller(rng: &mut ChaCha8Rng, dp: usize, f: usize) -> (String, Box<dyn Controller>) {
    let kind = rng.gen_range(0..4);
    let u_max: Vec<f64> = (0..f).map(|_| rng.gen_range(0.5..3.0)).collect();
    let linear = |rng: &mut ChaCha8Rng| {
        let w = Mat::from_fn(f, dp, |_, _| 0.7 * normal(rng));
        let b = (0..f).map(|_| 0.5 * normal(rng)).collect();
        LinearController::new(w, b).unwrap()
    };
    let rbf = |rng: &mut ChaCha8Rng| {
        // Centres at least one length scale apart: nearly coincident centres
        // make the network's K + 1e-4 I nearly singular, its weights ~1e4
        // times the targets, and J so curved and so sensitive to rounding
        // that no finite-difference step resolves 1e-6 (see the module docs).
        let nc = rng.gen_range(2..6);
        let log_ls: Mat<f64> = Mat::from_fn(f, dp, |_, _| rng.gen_range(-0.3..0.7));
        let max_ls = (0..dp)
            .map(|c| (0..f).map(|a| log_ls[(a, c)].exp()).fold(0.0, f64::max))
            .collect::<Vec<_>>();
        let mut centres: Vec<Vec<f64>> = Vec::with_capacity(nc);
        while centres.len() < nc {
            let c: Vec<f64> = (0..dp).map(|_| 1.5 * normal(rng)).collect();
            let far = centres.iter().all(|o| {
                (0..dp)
                    .map(|k| ((c[k] - o[k]) / max_ls[k]).powi(2))
                    .sum::<f64>()
                    >= 1.0
            });
            if far {
                centres.push(c);
            }
        }
        let centres = Mat::from_fn(nc, dp, |i, k| centres[i][k]);
        let targets = Mat::from_fn(nc, f, |_, _| 0.7 * normal(rng));
        RbfController::new(centres, targets, log_ls).unwrap()
    };
    match kind {
        0 => ("linear".into(), Box::new(linear(rng))),
        1 => (
            "squashed linear".into(),
            Box::new(Squashed::new(linear(rng), u_max).unwrap()),
        ),
        2 => ("rbf".into(), Box::new(rbf(rng))),
        _ => (
            "squashed rbf".into(),
            Box::new(Squashed::new(rbf(rng), u_max).unwrap()),
        ),
    }
}

fn random_saturating(rng: &mut ChaCha8Rng, d: usize) -> SaturatingCost {
    if d > 1 && rng.gen_bool(0.3) {
        let idx = subset(rng, d, 1);
        let k = idx.len();
        let z = Col::from_fn(k, |_| normal(rng));
        let w = random_spd(rng, k, 1.0, 0.1);
        SaturatingCost::on_subset(d, &idx, z.as_ref(), w.as_ref()).unwrap()
    } else {
        let z = Col::from_fn(d, |_| normal(rng));
        let w = random_spd(rng, d, 1.0, 0.1);
        SaturatingCost::new(z, w).unwrap()
    }
}

fn random_cost(rng: &mut ChaCha8Rng, d: usize, angles: &[usize]) -> (String, Box<dyn Cost>) {
    if !angles.is_empty() && rng.gen_bool(0.5) {
        let aug = d + 2 * angles.len();
        let inner = random_saturating(rng, aug);
        return (
            "augmented".into(),
            Box::new(AugmentedCost::new(d, angles.to_vec(), inner).unwrap()),
        );
    }
    if rng.gen_bool(0.3) {
        let terms = vec![random_saturating(rng, d), random_saturating(rng, d)];
        return ("sum".into(), Box::new(SaturatingSum::new(terms).unwrap()));
    }
    ("saturating".into(), Box::new(random_saturating(rng, d)))
}

fn random_problem(seed: u64) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = rng.gen_range(1..=3);
    let f = rng.gen_range(1..=2);
    let angles = if d >= 2 && rng.gen_bool(0.5) {
        vec![rng.gen_range(0..d)]
    } else {
        vec![]
    };
    let aug = d + 2 * angles.len();
    let poli = subset(&mut rng, aug, 1);
    let mut mean = [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear][rng.gen_range(0..3)];
    let mut dyni = subset(&mut rng, aug, 0);
    if mean == MeanKind::Identity && dyni.len() + f < d {
        dyni = (0..d).collect();
    }
    if mean == MeanKind::Identity && rng.gen_bool(0.5) {
        // The usual identity-mean wiring: the state first, in order.
        dyni = (0..d).collect();
    }
    if dyni.len() + f < d && mean == MeanKind::Identity {
        mean = MeanKind::Linear;
    }
    let difi = subset(&mut rng, d, 0);
    let structure = PlantStructure::new(
        d,
        PlantSpec {
            angles: angles.clone(),
            policy_inputs: Some(poli.clone()),
            dynamics_inputs: Some(dyni.clone()),
            difference_targets: difi.clone(),
        },
    )
    .unwrap();
    let n = rng.gen_range(10..25);
    let gp = full_or_sparse(random_gp(&mut rng, n, dyni.len() + f, d, mean), seed);
    let kind = gp.kind();
    let (ctrl_kind, ctrl) = random_controller(&mut rng, poli.len(), f);
    let (cost_kind, cost) = random_cost(&mut rng, d, &angles);
    let m0: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
    let s0 = random_spd(&mut rng, d, 0.1, 0.01);
    let costed = [
        CostedStates::Propagated,
        CostedStates::BeforePropagation,
        CostedStates::All,
    ][rng.gen_range(0..3)];
    let horizon = Horizon {
        steps: rng.gen_range(1..=5),
        costed,
        discount: if rng.gen_bool(0.5) {
            1.0
        } else {
            rng.gen_range(0.8..1.0)
        },
    };
    Problem {
        what: format!(
            "seed {seed}: D={d} F={f} angles={angles:?} poli={poli:?} dyni={dyni:?} \
             difi={difi:?} {mean} {kind} GP, {ctrl_kind} controller, {cost_kind} cost, {horizon:?}"
        ),
        structure,
        gp,
        ctrl,
        cost,
        initial: GaussianInput::new(m0, s0),
        horizon,
    }
}

fn value(p: &mut Problem, theta: &[f64]) -> f64 {
    p.ctrl.set_params(theta).unwrap();
    let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
    prop.value(&p.initial, &p.horizon, &*p.cost, false)
        .unwrap()
        .value
}

/// 5-point central difference of a vector-valued `f` along one coordinate.
fn stencil_h(h: f64, f: &mut dyn FnMut(f64) -> Vec<f64>) -> Vec<f64> {
    let (a, b, c, d) = (f(2.0 * h), f(h), f(-h), f(-2.0 * h));
    (0..a.len())
        .map(|i| (-a[i] + 8.0 * b[i] - 8.0 * c[i] + d[i]) / (12.0 * h))
        .collect()
}

fn stencil(f: &mut dyn FnMut(f64) -> Vec<f64>) -> Vec<f64> {
    stencil_h(H, f)
}

fn compare(
    what: &str,
    name: &str,
    analytic: &Mat<f64>,
    fd: &Mat<f64>,
) -> Result<f64, TestCaseError> {
    prop_assert_eq!(
        (analytic.nrows(), analytic.ncols()),
        (fd.nrows(), fd.ncols())
    );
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
        "{what}\n{name}: relative error {err:e} (max |FD| = {den:e}, max |diff| = {num:e})"
    );
    Ok(err)
}

fn flat(mean: &[f64], cov: &Mat<f64>) -> Vec<f64> {
    let d = mean.len();
    let mut v = mean.to_vec();
    v.extend((0..d * d).map(|k| cov[(k % d, k / d)]));
    v
}

fn check_value_gradient(seed: u64) -> Result<f64, TestCaseError> {
    let mut p = random_problem(seed);
    let theta = p.ctrl.params();
    let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
    let pred = prop.value(&p.initial, &p.horizon, &*p.cost, true).unwrap();
    let g = pred.gradient.unwrap();
    let analytic = Mat::from_fn(1, theta.len(), |_, q| g[q]);
    let what = p.what.clone();
    compare_value_gradient(&what, &analytic, &mut p, &theta)
}

/// `dJ/dθ` by the 5-point stencil at `step`, one parameter at a time.
fn fd_value_gradient(p: &mut Problem, theta: &[f64], step: f64) -> Mat<f64> {
    let mut fd = Mat::<f64>::zeros(1, theta.len());
    for q in 0..theta.len() {
        fd[(0, q)] = stencil_h(step, &mut |h| {
            let mut t = theta.to_vec();
            t[q] += h;
            vec![value(p, &t)]
        })[0];
    }
    fd
}

/// [`compare`] against the differences at `H`, and at `H / 4` if that
/// fails. A problem curved on a scale near h (seen: seed
/// 12537165853514685174, FD error 9.6e-8 of 1.1e-2 at h = 1e-3, then
/// 7.7e-10 at 3e-4 and 7.8e-12 at 1e-4: the h⁴ truncation) passes at h / 4,
/// where the truncation is 256 times smaller and the round-off (~4e-9)
/// still far below the tolerance; a gradient wrong by 1e-5 relative fails
/// at both steps ([`a_wrong_gradient_is_detected`]).
fn compare_value_gradient(
    what: &str,
    analytic: &Mat<f64>,
    p: &mut Problem,
    theta: &[f64],
) -> Result<f64, TestCaseError> {
    compare(what, "dJ/dθ", analytic, &fd_value_gradient(p, theta, H)).or_else(|_| {
        let fd = fd_value_gradient(p, theta, H / 4.0);
        compare(what, "dJ/dθ (h / 4)", analytic, &fd)
    })
}

/// The case that needed the second step ([`check_value_gradient`]).
#[test]
fn value_gradient_of_a_problem_curved_on_the_step_scale() {
    check_value_gradient(12_537_165_853_514_685_174).unwrap();
}

fn check_step_jacobians(seed: u64) -> Result<f64, TestCaseError> {
    let mut p = random_problem(seed);
    let theta = p.ctrl.params();
    let (m0, s0) = (p.initial.mean.clone(), p.initial.cov.clone());
    let d = m0.len();
    let np = theta.len();
    let step = {
        let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
        prop.step(&m0, s0.as_ref(), true).unwrap()
    };
    let j = step.jacobians.unwrap();
    let mut eval = |m: &[f64], s: &Mat<f64>, t: &[f64]| {
        p.ctrl.set_params(t).unwrap();
        let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
        let st = prop.step(m, s.as_ref(), false).unwrap();
        flat(&st.mean, &st.cov)
    };
    let rows = d + d * d;
    let mut fd_m = Mat::<f64>::zeros(rows, d);
    for l in 0..d {
        let c = stencil(&mut |h| {
            let mut m = m0.clone();
            m[l] += h;
            eval(&m, &s0, &theta)
        });
        for r in 0..rows {
            fd_m[(r, l)] = c[r];
        }
    }
    // The moments vary with s on the scale of s itself (a variance of
    // 0.01 is changed by 10% by h = 1e-3), so the step is scaled to it.
    let min_var = (0..d).map(|k| s0[(k, k)]).fold(f64::INFINITY, f64::min);
    let h_s = H.min(0.02 * min_var);
    let mut fd_s = Mat::<f64>::zeros(rows, d * d);
    for l in 0..d {
        for k in 0..d {
            let c = stencil_h(h_s, &mut |h| {
                let mut s = s0.clone();
                s[(k, l)] += 0.5 * h;
                s[(l, k)] += 0.5 * h;
                eval(&m0, &s, &theta)
            });
            for r in 0..rows {
                fd_s[(r, vec_index(k, l, d))] = c[r];
            }
        }
    }
    let mut fd_p = Mat::<f64>::zeros(rows, np);
    for q in 0..np {
        let c = stencil(&mut |h| {
            let mut t = theta.clone();
            t[q] += h;
            eval(&m0, &s0, &t)
        });
        for r in 0..rows {
            fd_p[(r, q)] = c[r];
        }
    }
    let top = |x: &Mat<f64>| x.as_ref().subrows(0, d).to_owned();
    let bottom = |x: &Mat<f64>| x.as_ref().subrows(d, d * d).to_owned();
    let what = p.what.clone();
    let mut worst = 0.0_f64;
    worst = worst.max(compare(&what, "dM/dm", &j.dm_dm, &top(&fd_m))?);
    worst = worst.max(compare(&what, "dS/dm", &j.ds_dm, &bottom(&fd_m))?);
    worst = worst.max(compare(&what, "dM/ds", &j.dm_ds, &top(&fd_s))?);
    worst = worst.max(compare(&what, "dS/ds", &j.ds_ds, &bottom(&fd_s))?);
    worst = worst.max(compare(&what, "dM/dθ", &j.dm_dp, &top(&fd_p))?);
    worst = worst.max(compare(&what, "dS/dθ", &j.ds_dp, &bottom(&fd_p))?);
    Ok(worst)
}

/// `value.m`'s recursion with explicit one-step Jacobians.
fn chained_gradient(p: &Problem) -> Vec<f64> {
    let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
    let d = p.initial.mean.len();
    let np = p.ctrl.num_params();
    let h = p.horizon.steps;
    let (mut m, mut s) = (p.initial.mean.clone(), p.initial.cov.clone());
    let mut tan = StateTangent::zeros(d, np);
    let mut grad = vec![0.0; np];
    let mut w = 1.0;
    for t in 0..=h {
        if p.horizon.costed.includes(t, h) {
            let c = p
                .cost
                .expected(Col::from_fn(d, |i| m[i]).as_ref(), s.as_ref())
                .unwrap();
            for (q, g) in grad.iter_mut().enumerate() {
                let mut v = 0.0;
                for a in 0..d {
                    v += c.dmean_dm[a] * tan.dm[(a, q)];
                    for b in 0..d {
                        v += c.dmean_ds[(a, b)] * tan.ds[(vec_index(a, b, d), q)];
                    }
                }
                *g += w * v;
            }
        }
        if t == h {
            break;
        }
        let st = prop.step(&m, s.as_ref(), true).unwrap();
        let j = st.jacobians.unwrap();
        let dm = &j.dm_dm * &tan.dm + &j.dm_ds * &tan.ds + &j.dm_dp;
        let ds = &j.ds_dm * &tan.dm + &j.ds_ds * &tan.ds + &j.ds_dp;
        tan = StateTangent { dm, ds };
        m = st.mean;
        s = st.cov;
        w *= p.horizon.discount;
    }
    grad
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

    #[test]
    fn value_gradient_matches_finite_differences(seed in any::<u64>()) {
        check_value_gradient(seed)?;
    }

    #[test]
    fn step_jacobians_match_finite_differences(seed in any::<u64>()) {
        check_step_jacobians(seed)?;
    }

    #[test]
    fn forward_recursion_equals_chained_step_jacobians(seed in any::<u64>()) {
        let p = random_problem(seed);
        let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
        let g = prop.value(&p.initial, &p.horizon, &*p.cost, true).unwrap().gradient.unwrap();
        let c = chained_gradient(&p);
        let num = g.iter().zip(&c).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let den = c.iter().map(|v| v.abs()).fold(0.0, f64::max);
        // Both analytic; 1e-10 relative with a 1e-14 floor for all-zero gradients.
        prop_assert!(num <= 1e-10 * den.max(1e-4), "{}: {num:e} vs {den:e}", p.what);
    }
}

/// The random problems really cover every combination the tests claim:
/// each controller, cost, mean (on the full and the sparse model) and
/// costing kind, angles and differences.
#[test]
fn the_random_problems_cover_every_kind() {
    let descriptions: Vec<String> = (0..200).map(|s| random_problem(s).what).collect();
    for needle in [
        "zero full GP",
        "identity full GP",
        "linear full GP",
        "zero sparse GP",
        "identity sparse GP",
        "linear sparse GP",
        "controller, ",
        "squashed linear",
        "squashed rbf",
        ": D=3",
        "augmented cost",
        "sum cost",
        "saturating cost",
        "angles=[0]",
        "angles=[1]",
        "Propagated",
        "BeforePropagation",
        "All",
    ] {
        assert!(
            descriptions.iter().any(|w| w.contains(needle)),
            "no random problem with {needle}"
        );
    }
    assert!(descriptions
        .iter()
        .any(|w| w.contains(" linear controller")));
    assert!(descriptions.iter().any(|w| w.contains(" rbf controller")));
    assert!(descriptions.iter().any(|w| !w.contains("difi=[]")));
}

/// A deliberately wrong gradient fails the comparison (the test can fail).
#[test]
fn a_wrong_gradient_is_detected() {
    let mut p = random_problem(7);
    let theta = p.ctrl.params();
    let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl).unwrap();
    let g = prop
        .value(&p.initial, &p.horizon, &*p.cost, true)
        .unwrap()
        .gradient
        .unwrap();
    let np = theta.len();
    let q = (0..np)
        .max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs()))
        .unwrap();
    let mut wrong = Mat::from_fn(1, np, |_, k| g[k]);
    wrong[(0, q)] *= 1.0 + 1e-5;
    let fd = fd_value_gradient(&mut p, &theta, H);
    assert!(compare("perturbed", "dJ/dθ", &wrong, &fd).is_err());
    assert!(compare("exact", "dJ/dθ", &Mat::from_fn(1, np, |_, k| g[k]), &fd).is_ok());
    // Nor does the second step of the property check let it through.
    assert!(compare_value_gradient("perturbed", &wrong, &mut p, &theta).is_err());
}

/// The same checks over a fixed set of seeds, reporting the worst measured
/// error (the proptest cases above are drawn afresh on each run).
#[test]
fn worst_errors_over_fixed_seeds() {
    let (mut worst_value, mut worst_step) = (0.0_f64, 0.0_f64);
    for seed in 0..100 {
        worst_value = worst_value.max(check_value_gradient(seed).unwrap());
        worst_step = worst_step.max(check_step_jacobians(seed).unwrap());
    }
    eprintln!("worst relative error over 100 seeds: dJ/dθ {worst_value:.2e}, step Jacobians {worst_step:.2e}");
}
