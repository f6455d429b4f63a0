//! The controllers reproduce PILCO MATLAB (UCL-SML/pilco-matlab a0b48b7,
//! GNU Octave 7.3; `tests/data/pilco-matlab/controllers.json`):
//! `congp`, `conlin`, `conCat(congp, gSat)` and `conCat(conlin, gSat)` at one
//! uncertain state (D = 3, F = 2, nc = 10), values and all nine derivative
//! arrays.
//!
//! Tolerance: 1e-9 relative per array, `max |ours - ref| / max |ref|` (the
//! measure the reference file uses). Both sides evaluate the same closed
//! forms in double precision; the differences are rounding in the nc = 10
//! term sums, in the Cholesky solves of `K + 1e-4 I` (condition number up to
//! ~1e4 here, so ~1e-12 relative in β), and in `S = E[u uᵀ] - M Mᵀ`. The
//! reference's own finite-difference checks sit at 1e-11..1e-12, so a
//! derivative that is wrong anywhere shows up many orders above 1e-9.
//!
//! Reference s-derivatives treat the D² entries of `s` as independent; ours
//! are symmetrised, so theirs are symmetrised, `0.5 (d(:,ab) + d(:,ba))`,
//! before comparing (as `conventions.dXds` prescribes).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::Mat;
use pilco::controller::{Controller, LinearController, RbfController, Squashed};
use serde_json::Value;

const TOL: f64 = 1e-9;

fn vec_cm(m: &Mat<f64>) -> Vec<f64> {
    (0..m.nrows() * m.ncols())
        .map(|k| m[(k % m.nrows(), k / m.nrows())])
        .collect()
}

fn check(name: &str, ours: &Mat<f64>, theirs: &Mat<f64>) -> f64 {
    let err = rel_err(ours, theirs);
    eprintln!("{name}: relative error {err:.3e}");
    assert!(err <= TOL, "{name}: relative error {err:e} > {TOL:e}");
    err
}

fn compare_all(name: &str, con: &dyn Controller, r: &Value, m: &[f64], s: &Mat<f64>) {
    let d = m.len();
    let out = con.moments(m, s.as_ref(), true).unwrap();
    let dv = out.derivs.as_ref().unwrap();
    check(
        &format!("{name} M"),
        &col(&out.mean),
        &col(&vector(&r["M"])),
    );
    check(&format!("{name} S"), &out.cov, &mat(&r["S"]));
    check(&format!("{name} C"), &out.c, &mat(&r["C"]));
    check(&format!("{name} dMdm"), &dv.dm_dm, &mat(&r["dMdm"]));
    check(&format!("{name} dSdm"), &dv.ds_dm, &mat(&r["dSdm"]));
    check(&format!("{name} dCdm"), &dv.dc_dm, &mat(&r["dCdm"]));
    check(
        &format!("{name} dMds"),
        &dv.dm_ds,
        &sym_cols(&mat(&r["dMds"]), d),
    );
    check(
        &format!("{name} dSds"),
        &dv.ds_ds,
        &sym_cols(&mat(&r["dSds"]), d),
    );
    check(
        &format!("{name} dCds"),
        &dv.dc_ds,
        &sym_cols(&mat(&r["dCds"]), d),
    );
    check(&format!("{name} dMdp"), &dv.dm_dp, &mat(&r["dMdp"]));
    check(&format!("{name} dSdp"), &dv.ds_dp, &mat(&r["dSdp"]));
    check(&format!("{name} dCdp"), &dv.dc_dp, &mat(&r["dCdp"]));
}

struct Case {
    m: Vec<f64>,
    s: Mat<f64>,
    max_u: Vec<f64>,
    rbf: RbfController,
    lin: LinearController,
}

fn load(data: &Value) -> Case {
    let inp = &data["inputs"];
    let m = vector(&inp["m"]);
    let s = mat(&inp["s"]);
    let max_u = vector(&inp["maxU"]);
    let pg = &inp["p_congp"];
    let hyp = mat(&pg["hyp"]);
    let centres = mat(&pg["inputs"]);
    let targets = mat(&pg["targets"]);
    let (d, f, nc) = (centres.ncols(), targets.ncols(), centres.nrows());
    // The PILCO parameter vector [vec(hyp); vec(inputs); vec(targets)].
    let mut p = vec_cm(&hyp);
    p.extend(vec_cm(&centres));
    p.extend(vec_cm(&targets));
    let rbf = RbfController::from_params(d, f, nc, &p).unwrap();
    // ... equals the controller built from its parts, and round-trips.
    let log_ls = Mat::from_fn(f, d, |a, c| hyp[(c, a)]);
    let direct = RbfController::new(centres, targets, log_ls).unwrap();
    assert_eq!(rbf.params(), direct.params());
    assert_eq!(
        rbf.params(),
        p,
        "the reference's sf/sn rows are log 1, log 0.01"
    );
    let pl = &inp["p_conlin"];
    let lin = LinearController::new(mat(&pl["w"]), vector(&pl["b"])).unwrap();
    let mut pw = vector(&pl["b"]);
    pw.extend(vec_cm(&mat(&pl["w"])));
    assert_eq!(lin.params(), pw);
    Case {
        m,
        s,
        max_u,
        rbf,
        lin,
    }
}

#[test]
fn congp_matches_pilco_matlab() {
    let data = reference("pilco-matlab/controllers.json");
    let c = load(&data);
    compare_all("congp", &c.rbf, &data["congp"], &c.m, &c.s);
}

#[test]
fn conlin_matches_pilco_matlab() {
    let data = reference("pilco-matlab/controllers.json");
    let c = load(&data);
    compare_all("conlin", &c.lin, &data["conlin"], &c.m, &c.s);
}

#[test]
fn concat_congp_gsat_matches_pilco_matlab() {
    let data = reference("pilco-matlab/controllers.json");
    let c = load(&data);
    let sq = Squashed::new(c.rbf, c.max_u).unwrap();
    compare_all(
        "conCat(congp, gSat)",
        &sq,
        &data["conCat_congp_gSat"],
        &c.m,
        &c.s,
    );
}

#[test]
fn concat_conlin_gsat_matches_pilco_matlab() {
    let data = reference("pilco-matlab/controllers.json");
    let c = load(&data);
    let sq = Squashed::new(c.lin, c.max_u).unwrap();
    compare_all(
        "conCat(conlin, gSat)",
        &sq,
        &data["conCat_conlin_gSat"],
        &c.m,
        &c.s,
    );
}

/// The fixed signal/noise entries: zero derivative, ignored on input.
#[test]
fn congp_fixed_hyperparameters_stay_fixed() {
    let data = reference("pilco-matlab/controllers.json");
    let c = load(&data);
    let (d, f) = (c.rbf.state_dim(), c.rbf.action_dim());
    let out = c.rbf.moments(&c.m, c.s.as_ref(), true).unwrap();
    let dv = out.derivs.unwrap();
    for a in 0..f {
        for k in [d + (d + 2) * a, d + 1 + (d + 2) * a] {
            for jac in [&dv.dm_dp, &dv.ds_dp, &dv.dc_dp] {
                for r in 0..jac.nrows() {
                    assert_eq!(jac[(r, k)], 0.0);
                }
            }
        }
    }
    let mut rbf = c.rbf.clone();
    let mut p = rbf.params();
    p[d] = 3.0;
    p[d + 1] = f64::NAN;
    rbf.set_params(&p).unwrap();
    assert_eq!(rbf.params(), c.rbf.params());
    let free = rbf.free_params();
    assert_eq!(free.len(), rbf.num_params() - 2 * f);
    rbf.set_free_params(&free).unwrap();
    assert_eq!(rbf.params(), c.rbf.params());
}

/// `action` is the deterministic map: the moment-matched mean at `s = 0`
/// for the unsquashed controllers (the RBF's `S_REGULARISER` does not touch
/// the mean) and for the squashed linear one (no regulariser), and the sine
/// of the inner action for the squashed RBF (whose zero-variance moments
/// see the 1e-6 regulariser). Round-off only: 1e-12 relative.
#[test]
fn actions_are_the_deterministic_maps() {
    let data = reference("pilco-matlab/controllers.json");
    let c = load(&data);
    let d = c.m.len();
    let zero = Mat::<f64>::zeros(d, d);
    let close = |a: &[f64], b: &[f64], what: &str| {
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x - y).abs() <= 1e-12 * (1.0 + y.abs()),
                "{what}: {x} vs {y}"
            );
        }
    };
    let sq_lin = Squashed::new(c.lin.clone(), c.max_u.clone()).unwrap();
    for (what, con) in [
        ("congp", &c.rbf as &dyn Controller),
        ("conlin", &c.lin),
        ("conCat(conlin)", &sq_lin),
    ] {
        let at0 = con.moments(&c.m, zero.as_ref(), false).unwrap();
        close(&con.action(&c.m).unwrap(), &at0.mean, what);
    }
    let sq_rbf = Squashed::new(c.rbf.clone(), c.max_u.clone()).unwrap();
    let v = c.rbf.action(&c.m).unwrap();
    let expect: Vec<f64> = v
        .iter()
        .zip(&c.max_u)
        .map(|(v, e)| e * (9.0 * v.sin() + (3.0 * v).sin()) / 8.0)
        .collect();
    close(&sq_rbf.action(&c.m).unwrap(), &expect, "conCat(congp)");
}
