//! `pilco::squash` against PILCO MATLAB, Monte Carlo and finite differences.
//!
//! Reference values: `tests/data/pilco-matlab/sat_trig_loss.json`,
//! produced by UCL-SML/pilco-matlab HEAD a0b48b7 (`gSat.m`, `gTrig.m`) under
//! GNU Octave 7.3. PILCO's indices are 1-based; ours are 0-based. PILCO's
//! covariance derivatives treat the entries of `v` as independent, ours are
//! symmetrised, so reference columns `(a, b)` and `(b, a)` are averaged
//! before comparing.

// Test helpers outside `#[test]` functions may panic too (clippy.toml only
// exempts the test functions themselves).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::finite_diff::{check_column, gaussian, stencil};
use common::monte_carlo::{cholesky, inverse_spd, mean_and_se, within_4_se};
use common::{col_mat, col_of, reference, rel_err_named, shaped, sym_cols};
use faer::{Col, ColRef, Mat};
use pilco::squash::{SineSquash, SquashError, SquashMoments, TrigAugment};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde_json::Value;

// ---------------------------------------------------------------- helpers

fn load() -> Value {
    reference("pilco-matlab/sat_trig_loss.json")
}

fn field(block: &Value, shapes: &Value, name: &str) -> Mat<f64> {
    shaped(&block[name], &shapes[name])
}

/// Compares every output of `got` with the reference block; returns the
/// worst relative error. `cov` is PILCO's name of the covariance (`S` in
/// gSat, `V` in gTrig).
fn compare_reference(block: &Value, shapes: &Value, got: &SquashMoments, cov: &str) -> f64 {
    let d = field(&block["inputs"], &shapes["inputs"], "m").nrows();
    let get = |name: &str| field(block, shapes, name);
    let sym = |name: &str| sym_cols(&get(name), d);
    let checks: Vec<(String, Mat<f64>, Mat<f64>)> = vec![
        ("M".into(), col_mat(&got.mean), get("M")),
        (cov.into(), got.cov.clone(), get(cov)),
        ("C".into(), got.v.clone(), get("C")),
        ("dMdm".into(), got.dmean_dm.clone(), get("dMdm")),
        (
            format!("d{cov}dm"),
            got.dcov_dm.clone(),
            get(&format!("d{cov}dm")),
        ),
        ("dCdm".into(), got.dv_dm.clone(), get("dCdm")),
        ("dMdv".into(), got.dmean_ds.clone(), sym("dMdv")),
        (
            format!("d{cov}dv"),
            got.dcov_ds.clone(),
            sym(&format!("d{cov}dv")),
        ),
        ("dCdv".into(), got.dv_ds.clone(), sym("dCdv")),
    ];
    let mut worst = 0.0_f64;
    for (name, ours, reference) in &checks {
        let rel = rel_err_named(name, ours.as_ref(), reference.as_ref());
        println!("{name:>6}: max rel err {rel:.3e}");
        assert!(rel <= 1e-9, "{name}: relative error {rel:e} > 1e-9");
        worst = worst.max(rel);
    }
    worst
}

struct Case {
    m: Col<f64>,
    s: Mat<f64>,
    indices: Vec<usize>,
    scales: Vec<f64>,
}

fn reference_case(block: &Value, shapes: &Value) -> Case {
    let inputs = &block["inputs"];
    let shapes = &shapes["inputs"];
    let m = col_of(&field(inputs, shapes, "m"));
    let s = field(inputs, shapes, "v");
    let i = field(inputs, shapes, "i");
    let e = field(inputs, shapes, "e");
    Case {
        m,
        s,
        indices: (0..i.nrows()).map(|r| i[(r, 0)] as usize - 1).collect(),
        scales: (0..e.nrows()).map(|r| e[(r, 0)]).collect(),
    }
}

// ------------------------------------------------------ reference values

#[test]
fn gsat_matches_pilco_matlab() {
    let json = load();
    let case = reference_case(&json["gSat"], &json["x_shapes"]["gSat"]);
    let squash = SineSquash::new(case.m.nrows(), case.indices, case.scales).unwrap();
    let got = squash.moments(case.m.as_ref(), case.s.as_ref()).unwrap();
    let worst = compare_reference(&json["gSat"], &json["x_shapes"]["gSat"], &got, "S");
    println!("gSat worst relative error {worst:.3e}");
}

#[test]
fn gtrig_matches_pilco_matlab() {
    let json = load();
    let case = reference_case(&json["gTrig"], &json["x_shapes"]["gTrig"]);
    let trig = TrigAugment::new(case.m.nrows(), case.indices, case.scales).unwrap();
    let got = trig.moments(case.m.as_ref(), case.s.as_ref()).unwrap();
    let worst = compare_reference(&json["gTrig"], &json["x_shapes"]["gTrig"], &got, "V");
    println!("gTrig worst relative error {worst:.3e}");
}

// ------------------------------------------------------------ Monte Carlo

/// Monte Carlo check of mean, covariance and `V = s^-1 Cov[x, u]` with
/// `N = 10^6` samples of `x ~ N(m, s)`.
///
/// Standard errors, each entry on its own:
/// * mean `M_k`: sample std of `u_k` over `sqrt(N)`;
/// * covariance `S_kl`: sample std of the products
///   `(u_k - mean u_k)(u_l - mean u_l)` over `sqrt(N)`;
/// * `V_rk`: `V = Cov[s^-1 (x - m), u]`, so the estimate is the mean of
///   `y_r (u_k - mean u_k)` with `y = s^-1 (x - m)`, and its standard error
///   the sample std of those products over `sqrt(N)`.
///
/// Returns the largest deviation in standard errors.
fn monte_carlo_check(
    label: &str,
    map: impl Fn(ColRef<'_, f64>) -> Col<f64>,
    got: &SquashMoments,
    m: &Col<f64>,
    s: &Mat<f64>,
    seed: u64,
) -> f64 {
    const N: usize = 1_000_000;
    let d = m.nrows();
    let n = got.mean.nrows();
    let l = cholesky(s.as_ref());
    let s_inv = inverse_spd(s.as_ref());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut us = vec![Vec::with_capacity(N); n];
    let mut ys = vec![Vec::with_capacity(N); d];
    let mut xi = Col::<f64>::zeros(d);
    let mut x = Col::<f64>::zeros(d);
    for _ in 0..N {
        for i in 0..d {
            xi[i] = StandardNormal.sample(&mut rng);
        }
        for i in 0..d {
            x[i] = m[i] + (0..=i).map(|k| l[(i, k)] * xi[k]).sum::<f64>();
        }
        let u = map(x.as_ref());
        for k in 0..n {
            us[k].push(u[k]);
        }
        for r in 0..d {
            ys[r].push((0..d).map(|j| s_inv[(r, j)] * (x[j] - m[j])).sum());
        }
    }
    let mut worst = 0.0_f64;
    let means: Vec<(f64, f64)> = us.iter().map(|u| mean_and_se(u)).collect();
    for k in 0..n {
        worst = worst.max(within_4_se(
            &format!("{label} M[{k}]"),
            got.mean[k],
            means[k],
        ));
    }
    let centred: Vec<Vec<f64>> = us
        .iter()
        .zip(&means)
        .map(|(u, &(mu, _))| u.iter().map(|x| x - mu).collect())
        .collect();
    let products =
        |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x * y).collect() };
    for k in 0..n {
        for l in 0..n {
            let est = mean_and_se(&products(&centred[k], &centred[l]));
            worst = worst.max(within_4_se(
                &format!("{label} S[{k},{l}]"),
                got.cov[(k, l)],
                est,
            ));
        }
    }
    for r in 0..d {
        for k in 0..n {
            let est = mean_and_se(&products(&ys[r], &centred[k]));
            worst = worst.max(within_4_se(
                &format!("{label} V[{r},{k}]"),
                got.v[(r, k)],
                est,
            ));
        }
    }
    println!("{label}: worst Monte Carlo deviation {worst:.2} standard errors");
    worst
}

#[test]
fn gsat_moments_match_monte_carlo() {
    let json = load();
    let case = reference_case(&json["gSat"], &json["x_shapes"]["gSat"]);
    let squash = SineSquash::new(case.m.nrows(), case.indices, case.scales).unwrap();
    let got = squash.moments(case.m.as_ref(), case.s.as_ref()).unwrap();
    monte_carlo_check(
        "gSat ref",
        |x| squash.apply(x).unwrap(),
        &got,
        &case.m,
        &case.s,
        11,
    );
}

#[test]
fn gsat_wide_input_with_repeated_index_matches_monte_carlo() {
    // Wide, correlated input (deep in the saturation), index 0 used twice so
    // two outputs are functions of the same coordinate.
    let m = Col::from_fn(3, |i| [0.8, -0.3, 1.7][i]);
    let a = Mat::from_fn(3, 3, |i, j| {
        [[1.1, 0.0, 0.0], [0.4, 0.7, 0.0], [-0.6, 0.5, 0.9]][i][j]
    });
    let s = &a * a.transpose();
    let squash = SineSquash::new(3, vec![0, 2, 0], vec![1.0, 2.0, 0.5]).unwrap();
    let got = squash.moments(m.as_ref(), s.as_ref()).unwrap();
    monte_carlo_check("gSat wide", |x| squash.apply(x).unwrap(), &got, &m, &s, 12);
}

#[test]
fn gtrig_moments_match_monte_carlo() {
    let json = load();
    let case = reference_case(&json["gTrig"], &json["x_shapes"]["gTrig"]);
    let trig = TrigAugment::new(case.m.nrows(), case.indices, case.scales).unwrap();
    let got = trig.moments(case.m.as_ref(), case.s.as_ref()).unwrap();
    monte_carlo_check(
        "gTrig ref",
        |x| trig.apply(x).unwrap(),
        &got,
        &case.m,
        &case.s,
        13,
    );
}

// ----------------------------------------------------- finite differences

/// Step of the 5-point central stencil `(-f(2h) + 8 f(h) - 8 f(-h) + f(-2h)) / 12h`.
const H: f64 = 1e-4;
/// Relative tolerance on every derivative entry.
const REL_TOL: f64 = 1e-6;
/// Absolute floor of the tolerance. The outputs are bounded by
/// `max(u_max)^2 <= 9` (covariances; means by 3). Rounding in the stencil is
/// about `(18 / 12) eps |f| / H ~ 1.5 * 2.2e-16 * 9 / 1e-4 = 3e-11`; the
/// truncation error `H^4 |f^(5)| / 30` with frequencies up to 6 (`sin(3x)`
/// products) is below `1e-16 * 6^5 * 9 / 30 ~ 2.3e-13`. The floor is ~300x
/// the worst FD noise and still 1e-8 relative to the output scale, so any
/// wrong term (an O(output) error) fails.
const ABS_FLOOR: f64 = 1e-8;

/// The outputs that have derivatives: `M` (as a column), `vec(S)`, `vec(V)`.
fn outputs(x: &SquashMoments) -> [Vec<f64>; 3] {
    let vec_of = |a: &Mat<f64>| -> Vec<f64> {
        let mut out = Vec::with_capacity(a.nrows() * a.ncols());
        for j in 0..a.ncols() {
            for i in 0..a.nrows() {
                out.push(a[(i, j)]);
            }
        }
        out
    };
    [
        (0..x.mean.nrows()).map(|i| x.mean[i]).collect(),
        vec_of(&x.cov),
        vec_of(&x.v),
    ]
}

/// Every derivative of `moments` against central differences: `m` along each
/// axis, `s` along `(E_ab + E_ba) / 2` against the (symmetrised) column
/// `(a, b)`, which must also equal column `(b, a)`.
fn check_derivatives(
    moments: impl Fn(&Col<f64>, &Mat<f64>) -> SquashMoments,
    m: &Col<f64>,
    s: &Mat<f64>,
) -> Result<(), TestCaseError> {
    let d = m.nrows();
    let at = moments(m, s);
    let names = ["dM/dm", "dS/dm", "dV/dm"];
    let dm = [&at.dmean_dm, &at.dcov_dm, &at.dv_dm];
    for j in 0..d {
        let fd = stencil(H, |h| {
            let mut mh = m.clone();
            mh[j] += h;
            outputs(&moments(&mh, s))
        });
        for o in 0..3 {
            check_column(names[o], dm[o], j, &fd[o], REL_TOL, ABS_FLOOR)?;
        }
    }
    let names = ["dM/ds", "dS/ds", "dV/ds"];
    let ds = [&at.dmean_ds, &at.dcov_ds, &at.dv_ds];
    for a in 0..d {
        for b in 0..=a {
            let fd = stencil(H, |h| {
                let mut sh = s.clone();
                sh[(a, b)] += 0.5 * h;
                sh[(b, a)] += 0.5 * h;
                outputs(&moments(m, &sh))
            });
            for o in 0..3 {
                check_column(names[o], ds[o], a + b * d, &fd[o], REL_TOL, ABS_FLOOR)?;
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

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn gsat_derivatives_match_finite_differences(
        d in 1usize..=4,
        m_raw in prop::collection::vec(-2.0f64..2.0, 4),
        a_raw in prop::collection::vec(-1.0f64..1.0, 16),
        picks in prop::collection::vec((0usize..4, 0.2f64..3.0), 1..=3),
    ) {
        let (m, s) = gaussian(d, &m_raw, &a_raw);
        let indices = picks.iter().map(|&(i, _)| i % d).collect();
        let u_max = picks.iter().map(|&(_, e)| e).collect();
        let squash = SineSquash::new(d, indices, u_max).unwrap();
        check_derivatives(|m, s| squash.moments(m.as_ref(), s.as_ref()).unwrap(), &m, &s)?;
    }

    #[test]
    fn gtrig_derivatives_match_finite_differences(
        d in 1usize..=4,
        m_raw in prop::collection::vec(-3.0f64..3.0, 4),
        a_raw in prop::collection::vec(-1.0f64..1.0, 16),
        picks in prop::collection::vec((0usize..4, -3.0f64..3.0), 1..=3),
    ) {
        let (m, s) = gaussian(d, &m_raw, &a_raw);
        let indices = picks.iter().map(|&(i, _)| i % d).collect();
        let scales = picks.iter().map(|&(_, e)| e).collect();
        let trig = TrigAugment::new(d, indices, scales).unwrap();
        check_derivatives(|m, s| trig.moments(m.as_ref(), s.as_ref()).unwrap(), &m, &s)?;
    }
}

// --------------------------------------------------- deterministic values

#[test]
fn apply_is_the_sine_saturation_and_trig_pairs() {
    let x = Col::from_fn(2, |i| [0.3, -2.0][i]);
    let squash = SineSquash::new(2, vec![1, 0], vec![2.0, 0.5]).unwrap();
    let u = squash.apply(x.as_ref()).unwrap();
    let sat = |x: f64, e: f64| e * (9.0 * x.sin() + (3.0 * x).sin()) / 8.0;
    assert_eq!(u[0], sat(-2.0, 2.0));
    assert_eq!(u[1], sat(0.3, 0.5));
    // The saturation reaches exactly +-u_max at +-pi/2.
    let top = SineSquash::new(1, vec![0], vec![1.5]).unwrap();
    let peak = top
        .apply(Col::from_fn(1, |_| std::f64::consts::FRAC_PI_2).as_ref())
        .unwrap();
    approx::assert_relative_eq!(peak[0], 1.5, max_relative = 1e-15);

    let trig = TrigAugment::new(2, vec![0], vec![3.0]).unwrap();
    let t = trig.apply(x.as_ref()).unwrap();
    assert_eq!((t[0], t[1]), (3.0 * 0.3f64.sin(), 3.0 * 0.3f64.cos()));
}

#[test]
fn zero_covariance_gives_the_deterministic_map() {
    let m = Col::from_fn(2, |i| [0.7, -1.2][i]);
    let s = Mat::<f64>::zeros(2, 2);
    let squash = SineSquash::new(2, vec![0, 1], vec![1.0, 2.0]).unwrap();
    let got = squash.moments(m.as_ref(), s.as_ref()).unwrap();
    let u = squash.apply(m.as_ref()).unwrap();
    for k in 0..2 {
        approx::assert_relative_eq!(got.mean[k], u[k], max_relative = 1e-15);
        for l in 0..2 {
            approx::assert_abs_diff_eq!(got.cov[(k, l)], 0.0, epsilon = 1e-15);
        }
    }
}

// --------------------------------------------------------------- errors

#[test]
fn invalid_maps_and_inputs_are_rejected() {
    assert_eq!(
        SineSquash::new(3, vec![0, 3], vec![1.0, 1.0]),
        Err(SquashError::IndexOutOfRange {
            output: 1,
            index: 3,
            dim: 3
        })
    );
    assert_eq!(
        SineSquash::new(3, vec![0, 1], vec![1.0]),
        Err(SquashError::LengthMismatch {
            what: "u_max",
            expected: 2,
            found: 1
        })
    );
    assert_eq!(
        SineSquash::new(3, vec![0], vec![0.0]),
        Err(SquashError::NonPositiveBound {
            output: 0,
            value: 0.0
        })
    );
    assert_eq!(
        SineSquash::new(3, vec![], vec![]),
        Err(SquashError::NoOutputs)
    );
    assert_eq!(
        TrigAugment::new(0, vec![0], vec![1.0]),
        Err(SquashError::ZeroDimension)
    );
    assert!(matches!(
        TrigAugment::new(2, vec![1], vec![f64::NAN]),
        Err(SquashError::NonFinite {
            what: "scales",
            row: 0,
            ..
        })
    ));

    let squash = SineSquash::new(2, vec![0], vec![1.0]).unwrap();
    let m = Col::<f64>::zeros(2);
    assert!(matches!(
        squash.moments(
            Col::<f64>::zeros(3).as_ref(),
            Mat::<f64>::identity(2, 2).as_ref()
        ),
        Err(SquashError::LengthMismatch {
            what: "input mean",
            expected: 2,
            found: 3
        })
    ));
    assert_eq!(
        squash
            .moments(m.as_ref(), Mat::<f64>::identity(2, 3).as_ref())
            .err(),
        Some(SquashError::CovarianceShape {
            rows: 2,
            cols: 3,
            dim: 2
        })
    );
    let mut s = Mat::<f64>::identity(2, 2);
    s[(1, 0)] = f64::INFINITY;
    assert!(matches!(
        squash.moments(m.as_ref(), s.as_ref()),
        Err(SquashError::NonFinite {
            what: "input covariance",
            row: 1,
            col: 0,
            ..
        })
    ));
}
