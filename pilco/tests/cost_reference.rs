//! `pilco::cost` against PILCO MATLAB, Monte Carlo and finite differences.
//!
//! Reference values: `tests/data/pilco-matlab/sat_trig_loss.json`,
//! block `lossSat`, produced by UCL-SML/pilco-matlab HEAD a0b48b7
//! (`lossSat.m`) under GNU Octave 7.3. PILCO's `dLds`, `dSds` are `D x D`
//! matrices and `dCds` is `D x D^2`, all treating the entries of `s` as
//! independent; ours are symmetrised, so the reference is symmetrised
//! (`0.5 (D + D^T)`, or columns `(a, b)` and `(b, a)` averaged) first.

// Test helpers outside `#[test]` functions may panic too (clippy.toml only
// exempts the test functions themselves).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::finite_diff::{check_column, gaussian, stencil};
use common::monte_carlo::{cholesky, inverse_spd, mean_and_se, within_4_se, z_score};
use common::{
    col_from, col_mat, col_of, mat_from_rows, reference, rel_err_named, row_mat, scalar_mat,
    shaped, sym_cols, symmetrise,
};
use faer::{Col, Mat};
use pilco::cost::{Cost, CostError, CostMoments, SaturatingCost, SaturatingSum};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde_json::Value;

fn load() -> Value {
    reference("pilco-matlab/sat_trig_loss.json")
}

// ------------------------------------------------------ reference values

struct Reference {
    m: Col<f64>,
    s: Mat<f64>,
    cost: SaturatingCost,
}

fn reference_case(json: &Value) -> Reference {
    let block = &json["lossSat"]["inputs"];
    let shapes = &json["x_shapes"]["lossSat"]["inputs"];
    let get = |name: &str| shaped(&block[name], &shapes[name]);
    let cost = SaturatingCost::new(col_of(&get("z")), get("W")).unwrap();
    Reference {
        m: col_of(&get("m")),
        s: get("s"),
        cost,
    }
}

#[test]
fn loss_sat_matches_pilco_matlab() {
    let json = load();
    let case = reference_case(&json);
    let d = case.m.nrows();
    let got = case
        .cost
        .expected_with_variance(case.m.as_ref(), case.s.as_ref())
        .unwrap();
    let var = got.variance.as_ref().unwrap();
    let block = &json["lossSat"];
    let shapes = &json["x_shapes"]["lossSat"];
    let get = |name: &str| shaped(&block[name], &shapes[name]);
    let checks: Vec<(&str, Mat<f64>, Mat<f64>)> = vec![
        ("L", scalar_mat(got.mean), get("L")),
        ("dLdm", row_mat(&got.dmean_dm), get("dLdm")),
        ("dLds", got.dmean_ds.clone(), symmetrise(&get("dLds"))),
        ("S", scalar_mat(var.variance), get("S")),
        ("dSdm", row_mat(&var.dvariance_dm), get("dSdm")),
        ("dSds", var.dvariance_ds.clone(), symmetrise(&get("dSds"))),
        ("C", col_mat(&var.v), get("C")),
        ("dCdm", var.dv_dm.clone(), get("dCdm")),
        ("dCds", var.dv_ds.clone(), sym_cols(&get("dCds"), d)),
    ];
    let mut worst = 0.0_f64;
    for (name, ours, reference) in &checks {
        let rel = rel_err_named(name, ours.as_ref(), reference.as_ref());
        println!("{name:>6}: max rel err {rel:.3e}");
        assert!(rel <= 1e-9, "{name}: relative error {rel:e} > 1e-9");
        worst = worst.max(rel);
    }
    println!("lossSat worst relative error {worst:.3e}");

    // `expected` gives the same mean without the variance.
    let mean_only = case
        .cost
        .expected(case.m.as_ref(), case.s.as_ref())
        .unwrap();
    assert!(mean_only.variance.is_none());
    assert_eq!(mean_only.mean, got.mean);
}

// ------------------------------------------------------------ Monte Carlo

struct Sampled {
    /// Estimate and standard error of `E[c]`.
    mean: (f64, f64),
    /// Of `Var[c]`.
    variance: (f64, f64),
    /// Of each `V_r`.
    v: Vec<(f64, f64)>,
}

/// `N = 10^6` samples of `c(x)`, `x ~ N(m, s)`. Standard errors, per entry:
/// * `E[c]`: sample std of `c` over `sqrt(N)`;
/// * `Var[c]`: the estimate is the mean of `(c - mean c)^2`, its standard
///   error the sample std of those squares over `sqrt(N)`;
/// * `V_r = (s^-1 Cov[x, c])_r = Cov[y_r, c]` with `y = s^-1 (x - m)`: the
///   mean of the products `y_r (c - mean c)`, standard error their sample
///   std over `sqrt(N)`.
fn sample_cost(cost: &impl Cost, m: &Col<f64>, s: &Mat<f64>, seed: u64) -> Sampled {
    const N: usize = 1_000_000;
    let d = m.nrows();
    let l = cholesky(s.as_ref());
    let s_inv = inverse_spd(s.as_ref());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cs = Vec::with_capacity(N);
    let mut ys: Vec<Vec<f64>> = vec![Vec::with_capacity(N); d];
    let mut xi = Col::<f64>::zeros(d);
    let mut x = Col::<f64>::zeros(d);
    for _ in 0..N {
        for i in 0..d {
            xi[i] = StandardNormal.sample(&mut rng);
        }
        for i in 0..d {
            x[i] = m[i] + (0..=i).map(|k| l[(i, k)] * xi[k]).sum::<f64>();
        }
        cs.push(cost.value(x.as_ref()).unwrap());
        for r in 0..d {
            ys[r].push((0..d).map(|j| s_inv[(r, j)] * (x[j] - m[j])).sum());
        }
    }
    let mean = mean_and_se(&cs);
    let centred: Vec<f64> = cs.iter().map(|c| c - mean.0).collect();
    let squares: Vec<f64> = centred.iter().map(|c| c * c).collect();
    let v = ys
        .iter()
        .map(|y| {
            mean_and_se(
                &y.iter()
                    .zip(&centred)
                    .map(|(a, b)| a * b)
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    Sampled {
        mean,
        variance: mean_and_se(&squares),
        v,
    }
}

/// Mean, variance and `V` within 4 standard errors; returns the worst
/// deviation in standard errors.
fn check_monte_carlo(label: &str, got: &CostMoments, mc: &Sampled) -> f64 {
    let var = got.variance.as_ref().unwrap();
    let mut worst = within_4_se(&format!("{label} mean"), got.mean, mc.mean);
    worst = worst.max(within_4_se(
        &format!("{label} variance"),
        var.variance,
        mc.variance,
    ));
    for (r, est) in mc.v.iter().enumerate() {
        worst = worst.max(within_4_se(&format!("{label} V[{r}]"), var.v[r], *est));
    }
    println!("{label}: worst Monte Carlo deviation {worst:.2} standard errors");
    worst
}

#[test]
fn loss_sat_moments_match_monte_carlo() {
    let case = reference_case(&load());
    let got = case
        .cost
        .expected_with_variance(case.m.as_ref(), case.s.as_ref())
        .unwrap();
    let mc = sample_cost(&case.cost, &case.m, &case.s, 21);
    check_monte_carlo("lossSat ref", &got, &mc);
}

/// The grasping shape: a wide and a peaked cost on the same two of four
/// coordinates, plus a third term on another subset. The terms are strongly
/// correlated, so the variance of the sum needs the cross terms.
fn grasp_like_sum() -> SaturatingSum {
    let target = col_from(&[0.4, -0.2]);
    let wide = SaturatingCost::on_subset(
        4,
        &[0, 2],
        target.as_ref(),
        mat_from_rows(&[&[1.0, 0.2], &[0.2, 0.6]]).as_ref(),
    )
    .unwrap();
    let peaked = SaturatingCost::on_subset(
        4,
        &[0, 2],
        target.as_ref(),
        mat_from_rows(&[&[6.0, 1.0], &[1.0, 4.0]]).as_ref(),
    )
    .unwrap();
    let third = SaturatingCost::on_subset(
        4,
        &[3, 1],
        col_from(&[0.5, 0.0]).as_ref(),
        mat_from_rows(&[&[2.0, 0.0], &[0.0, 0.5]]).as_ref(),
    )
    .unwrap();
    SaturatingSum::new(vec![wide, peaked, third]).unwrap()
}

fn grasp_like_input() -> (Col<f64>, Mat<f64>) {
    let m = col_from(&[0.1, 0.3, 0.2, -0.4]);
    let a = mat_from_rows(&[
        &[0.5, 0.0, 0.0, 0.0],
        &[0.1, 0.4, 0.0, 0.0],
        &[-0.2, 0.3, 0.45, 0.0],
        &[0.1, -0.1, 0.2, 0.6],
    ]);
    (m, &a * a.transpose())
}

#[test]
fn saturating_sum_moments_match_monte_carlo() {
    let sum = grasp_like_sum();
    let (m, s) = grasp_like_input();
    let got = sum.expected_with_variance(m.as_ref(), s.as_ref()).unwrap();
    let mc = sample_cost(&sum, &m, &s, 22);
    check_monte_carlo("wide+peaked+subset sum", &got, &mc);

    // The test has the power to see the cross terms: treating the terms as
    // independent (PILCO's lossAdd) is far outside 4 standard errors.
    let independent: f64 = sum
        .terms()
        .iter()
        .map(|t| {
            t.expected_with_variance(m.as_ref(), s.as_ref())
                .unwrap()
                .variance
                .unwrap()
                .variance
        })
        .sum();
    let z = z_score(independent, mc.variance);
    println!("sum of term variances is {z:.1} standard errors off");
    assert!(z > 40.0, "cross terms undetectable: {z}");
}

// ----------------------------------------------------- finite differences

/// Step of the 5-point central stencil `(-f(2h) + 8 f(h) - 8 f(-h) + f(-2h)) / 12h`.
const H: f64 = 1e-4;
/// Relative tolerance on every derivative entry.
const REL_TOL: f64 = 1e-6;
/// Absolute floor of the tolerance. Means lie in `[0, 2]` (at most two
/// terms), variances in `[0, 1]`, `V` entries are `O(1)` (`q b`, with `b` at
/// most a few units for these inputs). Rounding in the stencil is about
/// `(18 / 12) eps |f| / H ~ 1.5 * 2.2e-16 * 2 / 1e-4 ~ 7e-12`, truncation
/// `H^4 |f^(5)| / 30` is ~1e-16 times a moderate constant. A floor of 1e-9
/// is ~100x the FD noise and far below any real derivative error.
const ABS_FLOOR: f64 = 1e-9;

/// Mean, variance and `V`: the outputs that have derivatives.
fn outputs(x: &CostMoments) -> [Vec<f64>; 3] {
    let var = x.variance.as_ref().expect("variance requested");
    [
        vec![x.mean],
        vec![var.variance],
        (0..var.v.nrows()).map(|i| var.v[i]).collect(),
    ]
}

/// `d x d` matrix as the `1 x d^2` Jacobian row over `vec(s)`.
fn vec_row(x: &Mat<f64>) -> Mat<f64> {
    let d = x.nrows();
    Mat::from_fn(1, d * d, |_, ab| x[(ab % d, ab / d)])
}

/// Every derivative of `expected_with_variance` against central
/// differences: `m` along each axis, `s` along `(E_ab + E_ba) / 2` against
/// the symmetrised column `(a, b)`, which must equal column `(b, a)`.
fn check_derivatives(cost: &impl Cost, m: &Col<f64>, s: &Mat<f64>) -> Result<(), TestCaseError> {
    let d = m.nrows();
    let eval =
        |m: &Col<f64>, s: &Mat<f64>| cost.expected_with_variance(m.as_ref(), s.as_ref()).unwrap();
    let at = eval(m, s);
    let var = at.variance.as_ref().unwrap();
    // The clamp to 0 below 1e-12 must not be active anywhere in the stencil.
    prop_assert!(
        var.variance > 1e-9,
        "generator produced a degenerate variance {}",
        var.variance
    );

    let dm = [
        row_mat(&at.dmean_dm),
        row_mat(&var.dvariance_dm),
        var.dv_dm.clone(),
    ];
    let names = ["dL/dm", "dVar/dm", "dV/dm"];
    for j in 0..d {
        let fd = stencil(H, |h| {
            let mut mh = m.clone();
            mh[j] += h;
            outputs(&eval(&mh, s))
        });
        for o in 0..3 {
            check_column(names[o], &dm[o], j, &fd[o], REL_TOL, ABS_FLOOR)?;
        }
    }
    let ds = [
        vec_row(&at.dmean_ds),
        vec_row(&var.dvariance_ds),
        var.dv_ds.clone(),
    ];
    let names = ["dL/ds", "dVar/ds", "dV/ds"];
    for a in 0..d {
        for b in 0..=a {
            let fd = stencil(H, |h| {
                let mut sh = s.clone();
                sh[(a, b)] += 0.5 * h;
                sh[(b, a)] += 0.5 * h;
                outputs(&eval(m, &sh))
            });
            for o in 0..3 {
                check_column(names[o], &ds[o], a + b * d, &fd[o], REL_TOL, ABS_FLOOR)?;
                for r in 0..ds[o].nrows() {
                    prop_assert_eq!(
                        ds[o][(r, a + b * d)],
                        ds[o][(r, b + a * d)],
                        "{} not symmetrised",
                        names[o]
                    );
                }
            }
        }
    }
    Ok(())
}

/// A random weight `B B^T / k + floor I` of size `k` (positive definite on
/// its own coordinates; singular once embedded in a larger state).
fn weight(k: usize, b_raw: &[f64], floor: f64) -> Mat<f64> {
    let b = Mat::from_fn(k, k, |i, j| b_raw[i * 4 + j]);
    let mut w = &b * b.transpose() * (1.0 / k as f64);
    for i in 0..k {
        w[(i, i)] += floor;
    }
    w
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, ..ProptestConfig::default() })]

    /// Targets within 0.8 of the mean in every coordinate and `W <= 0.74 I`
    /// keep `q` (and so the variance) well away from the 1e-12 clamp.
    #[test]
    fn saturating_cost_derivatives_match_finite_differences(
        d in 1usize..=4,
        m_raw in prop::collection::vec(-1.0f64..1.0, 4),
        a_raw in prop::collection::vec(-1.0f64..1.0, 16),
        dz in prop::collection::vec(-0.8f64..0.8, 4),
        b_raw in prop::collection::vec(-0.8f64..0.8, 16),
    ) {
        let (m, s) = gaussian(d, &m_raw, &a_raw);
        let z = Col::from_fn(d, |i| m[i] + dz[i]);
        let cost = SaturatingCost::new(z, weight(d, &b_raw, 0.1)).unwrap();
        check_derivatives(&cost, &m, &s)?;
    }

    /// A cost on a random subset: its embedded weight is singular.
    #[test]
    fn subset_cost_derivatives_match_finite_differences(
        d in 2usize..=4,
        m_raw in prop::collection::vec(-1.0f64..1.0, 4),
        a_raw in prop::collection::vec(-1.0f64..1.0, 16),
        dz in prop::collection::vec(-0.8f64..0.8, 4),
        b_raw in prop::collection::vec(-0.8f64..0.8, 16),
        order in Just((0..4usize).collect::<Vec<_>>()).prop_shuffle(),
        k_raw in 1usize..=3,
    ) {
        let (m, s) = gaussian(d, &m_raw, &a_raw);
        let k = k_raw.min(d - 1);
        let indices: Vec<usize> = order.into_iter().filter(|&i| i < d).take(k).collect();
        let z = Col::from_fn(k, |p| m[indices[p]] + dz[p]);
        let cost = SaturatingCost::on_subset(d, &indices, z.as_ref(), weight(k, &b_raw, 0.1).as_ref()).unwrap();
        check_derivatives(&cost, &m, &s)?;
    }

    /// Wide plus peaked (4x the weight), with different targets.
    #[test]
    fn saturating_sum_derivatives_match_finite_differences(
        d in 1usize..=4,
        m_raw in prop::collection::vec(-1.0f64..1.0, 4),
        a_raw in prop::collection::vec(-1.0f64..1.0, 16),
        dz1 in prop::collection::vec(-0.8f64..0.8, 4),
        dz2 in prop::collection::vec(-0.4f64..0.4, 4),
        b_raw in prop::collection::vec(-0.6f64..0.6, 16),
    ) {
        let (m, s) = gaussian(d, &m_raw, &a_raw);
        let w = weight(d, &b_raw, 0.1);
        let wide = SaturatingCost::new(Col::from_fn(d, |i| m[i] + dz1[i]), w.clone()).unwrap();
        let peaked_w = Mat::from_fn(d, d, |i, j| 4.0 * w[(i, j)]);
        let peaked = SaturatingCost::new(Col::from_fn(d, |i| m[i] + dz2[i]), peaked_w).unwrap();
        let sum = SaturatingSum::new(vec![wide, peaked]).unwrap();
        check_derivatives(&sum, &m, &s)?;
    }
}

// ------------------------------------------------------ structural checks

#[test]
fn subset_cost_is_the_cost_of_the_marginal() {
    let (m, s) = grasp_like_input();
    let indices = [3, 1];
    let z = col_from(&[0.5, -0.1]);
    let w = mat_from_rows(&[&[2.0, 0.3], &[0.3, 0.5]]);
    let sub = SaturatingCost::on_subset(4, &indices, z.as_ref(), w.as_ref()).unwrap();
    let full = sub.expected_with_variance(m.as_ref(), s.as_ref()).unwrap();

    let marginal = SaturatingCost::new(z.clone(), w.clone()).unwrap();
    let mm = Col::from_fn(2, |p| m[indices[p]]);
    let ss = Mat::from_fn(2, 2, |p, q| s[(indices[p], indices[q])]);
    let small = marginal
        .expected_with_variance(mm.as_ref(), ss.as_ref())
        .unwrap();

    approx::assert_relative_eq!(full.mean, small.mean, max_relative = 1e-13);
    let (fv, sv) = (full.variance.unwrap(), small.variance.unwrap());
    approx::assert_relative_eq!(fv.variance, sv.variance, max_relative = 1e-12);
    for i in 0..4 {
        let p = indices.iter().position(|&x| x == i);
        let expect = p.map_or(0.0, |p| small.dmean_dm[p]);
        approx::assert_abs_diff_eq!(full.dmean_dm[i], expect, epsilon = 1e-14);
        for j in 0..4 {
            let q = indices.iter().position(|&x| x == j);
            let expect = match (p, q) {
                (Some(p), Some(q)) => small.dmean_ds[(p, q)],
                _ => 0.0,
            };
            approx::assert_abs_diff_eq!(full.dmean_ds[(i, j)], expect, epsilon = 1e-14);
            let expect = match (p, q) {
                (Some(p), Some(q)) => sv.dvariance_ds[(p, q)],
                _ => 0.0,
            };
            approx::assert_abs_diff_eq!(fv.dvariance_ds[(i, j)], expect, epsilon = 1e-14);
        }
    }
}

#[test]
fn v_is_the_mean_gradient_and_its_jacobian_twice_the_s_gradient() {
    // For Gaussian expectations, s^-1 Cov[x, c] = dE[c]/dm (Stein) and
    // d2E/dm dm^T = 2 dE/ds (heat equation); PILCO's C satisfies both.
    let sum = grasp_like_sum();
    let (m, s) = grasp_like_input();
    let got = sum.expected_with_variance(m.as_ref(), s.as_ref()).unwrap();
    let var = got.variance.as_ref().unwrap();
    for i in 0..4 {
        approx::assert_relative_eq!(
            var.v[i],
            got.dmean_dm[i],
            max_relative = 1e-12,
            epsilon = 1e-15
        );
        for j in 0..4 {
            approx::assert_relative_eq!(
                var.dv_dm[(i, j)],
                2.0 * got.dmean_ds[(i, j)],
                max_relative = 1e-12,
                epsilon = 1e-15
            );
        }
    }
}

#[test]
fn single_term_sum_equals_the_term_and_deterministic_input_gives_the_value() {
    let case = reference_case(&load());
    let sum = SaturatingSum::new(vec![case.cost.clone()]).unwrap();
    let a = case
        .cost
        .expected_with_variance(case.m.as_ref(), case.s.as_ref())
        .unwrap();
    let b = sum
        .expected_with_variance(case.m.as_ref(), case.s.as_ref())
        .unwrap();
    assert_eq!(a.mean, b.mean);
    assert_eq!(a.variance.unwrap().variance, b.variance.unwrap().variance);

    let zero = Mat::<f64>::zeros(4, 4);
    let at_mean = case
        .cost
        .expected_with_variance(case.m.as_ref(), zero.as_ref())
        .unwrap();
    approx::assert_relative_eq!(
        at_mean.mean,
        case.cost.value(case.m.as_ref()).unwrap(),
        max_relative = 1e-14
    );
    // Zero variance is clamped to exactly 0 with zero derivatives.
    let var = at_mean.variance.unwrap();
    assert_eq!(var.variance, 0.0);
    assert!((0..4).all(|i| var.dvariance_dm[i] == 0.0));
}

// --------------------------------------------------------------- errors

#[test]
fn invalid_costs_and_inputs_are_rejected() {
    let eye = Mat::<f64>::identity(2, 2);
    let z = col_from(&[0.0, 1.0]);
    assert!(matches!(
        SaturatingCost::new(z.clone(), mat_from_rows(&[&[1.0, 0.5], &[0.4, 1.0]])),
        Err(CostError::NotSymmetric { row: 1, col: 0, difference }) if (difference + 0.1).abs() < 1e-12
    ));
    assert!(matches!(
        SaturatingCost::new(z.clone(), mat_from_rows(&[&[1.0, 2.0], &[2.0, 1.0]])),
        Err(CostError::NotPositiveSemidefinite { min_eigenvalue }) if (min_eigenvalue + 1.0).abs() < 1e-12
    ));
    assert!(matches!(
        SaturatingCost::new(col_from(&[0.0, f64::NAN]), eye.clone()),
        Err(CostError::NonFinite {
            what: "target z",
            row: 1,
            col: 0,
            ..
        })
    ));
    assert_eq!(
        SaturatingCost::new(z.clone(), Mat::identity(3, 3)),
        Err(CostError::DimensionMismatch {
            what: "weight W",
            expected: 2,
            found: 3
        })
    );
    assert_eq!(
        SaturatingCost::new(z.clone(), Mat::identity(2, 3)),
        Err(CostError::NotSquare {
            what: "weight W",
            rows: 2,
            cols: 3
        })
    );
    assert_eq!(
        SaturatingCost::new(Col::zeros(0), Mat::zeros(0, 0)),
        Err(CostError::ZeroDimension)
    );
    assert_eq!(
        SaturatingCost::on_subset(3, &[0, 3], z.as_ref(), eye.as_ref()),
        Err(CostError::IndexOutOfRange { index: 3, dim: 3 })
    );
    assert_eq!(
        SaturatingCost::on_subset(3, &[1, 1], z.as_ref(), eye.as_ref()),
        Err(CostError::DuplicateIndex { index: 1 })
    );
    assert_eq!(SaturatingSum::new(vec![]), Err(CostError::EmptySum));
    let two = SaturatingCost::new(z.clone(), eye.clone()).unwrap();
    let three = SaturatingCost::new(Col::zeros(3), Mat::identity(3, 3)).unwrap();
    assert_eq!(
        SaturatingSum::new(vec![two.clone(), three]),
        Err(CostError::DimensionMismatch {
            what: "term of the cost sum",
            expected: 2,
            found: 3
        })
    );

    // Inputs, checked on every call.
    assert!(matches!(
        two.expected(Col::zeros(3).as_ref(), eye.as_ref()),
        Err(CostError::DimensionMismatch {
            what: "input mean",
            expected: 2,
            found: 3
        })
    ));
    assert!(matches!(
        two.expected(z.as_ref(), Mat::identity(3, 3).as_ref()),
        Err(CostError::DimensionMismatch {
            what: "input covariance",
            expected: 2,
            found: 3
        })
    ));
    let mut s = eye.clone();
    s[(0, 1)] = f64::NAN;
    assert!(matches!(
        two.expected(z.as_ref(), s.as_ref()),
        Err(CostError::NonFinite {
            what: "input covariance",
            row: 0,
            col: 1,
            ..
        })
    ));
    let indefinite = mat_from_rows(&[&[-2.0, 0.0], &[0.0, 1.0]]);
    assert!(matches!(
        two.expected(z.as_ref(), indefinite.as_ref()),
        Err(CostError::IndefiniteInput { determinant }) if determinant < 0.0
    ));
    assert!(matches!(
        two.value(col_from(&[f64::INFINITY, 0.0]).as_ref()),
        Err(CostError::NonFinite { what: "state", .. })
    ));
    // Errors name what was wrong.
    let msg = CostError::NotPositiveSemidefinite {
        min_eigenvalue: -1.0,
    }
    .to_string();
    assert!(msg.contains("weight W") && msg.contains("-1e0"), "{msg}");
    // A trait object works as a cost.
    let boxed: Box<dyn Cost> = Box::new(two);
    assert_eq!(boxed.dim(), 2);
}
