//! The FITC sparse GP with a zero prior mean reproduces PILCO MATLAB
//! (UCL-SML/pilco-matlab a0b48b7, GNU Octave 7.3.0): `gp1d` moment matching
//! with every derivative, for shared and per-output pseudo-inputs
//! (`gp1_fitc_n300_M40_D3_E2.json`), and the training objective `fitc.m`
//! with its gradient w.r.t. the pseudo-inputs
//! (`train_fitc_n300_M40_D3_E2.json`); n = 300, D = 3, E = 2, M = 40, the
//! ridge 1e-6 on K_mm.
//!
//! # Tolerances
//!
//! The problem is ill-conditioned: cond(K_mm) ≈ 3e6..1e7 and cond(Q_B) =
//! cond(K_mm + K_mn Λ⁻¹ K_nm) ≈ 4e10..3e11 (the files' `checks.cond_*`).
//! β and iK = K_mm⁻¹ - Q_B⁻¹ are therefore determined only to about
//! cond(Q_B) · ε ≈ 1e11 · 1.1e-16 ≈ 1e-5 relative in their worst direction;
//! the file reports that an independent double-precision recomputation with
//! different (but equivalent) algebra agreed with PILCO to ~1e-9 absolute.
//! We follow PILCO's Cholesky route (the same factors `L`, `A_m`,
//! `(L A_m)⁻¹`, module `gp::sparse::fitc`), so the rounding of the two
//! implementations is correlated and most of that amplification cancels; what
//! remains is K_mm⁻¹ (ours from the Cholesky factor, PILCO's `Kmm\eye` by
//! LU) and summation order, of order cond(K_mm) · ε ≈ 1e-9 relative in iK,
//! which the moments see only through `Σ iK ∘ Q`, a term of S. Measured
//! (`--nocapture`): M, V and their derivatives 1.2e-12, S and its
//! derivatives 5.0e-10, the nlml 2.8e-11, dnlml/dU 2.4e-10, dnlml/dθ
//! against PILCO-side finite differences 4.7e-9. The tolerances are:
//!
//! * M, V and their derivatives: 1e-10 relative (`max |ours - ref| / max |ref|`),
//!   i.e. well inside the cond(K_mm) · ε bound, and 100x the measured error;
//! * S and its derivatives: 5e-9 (S carries the iK term, whose K_mm⁻¹
//!   differs at cond(K_mm) · ε ≈ 1e-9 between the two routes);
//! * the nlml (≈ -722, a sum of n = 300 terms of order one and log-determinants
//!   of M x M factors): 5e-10, between the measured 2.8e-11 and the 1e-9 an
//!   independent route would need;
//! * its gradient w.r.t. the pseudo-inputs: 1e-8 (contractions of M x n
//!   matrices built from Q_B⁻¹; PILCO's own finite-difference check of it
//!   reached only 6e-8, `checks.shared_dnlml_dinduce_fd_relerr`);
//! * the θ gradient against PILCO's 5-point differences (h = 1e-4) of
//!   `fitc.m`: 1e-7, the accuracy of such a stencil on |nlml| ≈ 400
//!   (rounding ε · 400 / 1e-4 ≈ 1e-9 absolute, amplified by cond(Q_B) in
//!   the evaluations, against gradients of order 10-100).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::Mat;
use pilco::gp::sparse::train::FitcProblem;
use pilco::gp::sparse::DEFAULT_RIDGE;
use pilco::gp::{GaussianInput, Inducing, MeanKind, MomentOptions, OutputHyper, SparseGpModel};
use serde_json::Value;

const TOL_MV: f64 = 1e-10;
const TOL_S: f64 = 5e-9;
const TOL_NLML: f64 = 5e-10;
const TOL_DNLML: f64 = 1e-8;
const TOL_DHYP_FD: f64 = 1e-7;

fn hypers(data: &Value) -> Vec<OutputHyper> {
    let hyp = mat(&data["inputs"]["hyp"]); // (D+2) x E
    let d = hyp.nrows() - 2;
    (0..hyp.ncols())
        .map(|e| OutputHyper {
            log_lengthscales: (0..d).map(|c| hyp[(c, e)]).collect(),
            log_signal_std: hyp[(d, e)],
            log_noise_std: hyp[(d + 1, e)],
            mean_weights: vec![0.0; d],
            mean_bias: 0.0,
        })
        .collect()
}

fn per_output(v: &Value) -> Vec<Mat<f64>> {
    v.as_array().unwrap().iter().map(mat).collect()
}

fn check(name: &str, ours: &Mat<f64>, theirs: &Mat<f64>, tol: f64) -> f64 {
    let err = rel_err(ours, theirs);
    eprintln!("{name}: relative error {err:.3e}");
    assert!(err <= tol, "{name}: relative error {err:e} > {tol:e}");
    err
}

fn run_gp1(part: &str, inducing: Inducing, mean: MeanKind) {
    let data = reference("pilco-matlab/gp1_fitc_n300_M40_D3_E2.json");
    let x = mat(&data["inputs"]["X"]);
    let y = mat(&data["inputs"]["Y"]);
    let d = x.ncols();
    let model = SparseGpModel::new(x, y, mean, hypers(&data), inducing, DEFAULT_RIDGE).unwrap();
    let input = GaussianInput::new(vector(&data["inputs"]["m"]), mat(&data["inputs"]["s"]));
    let r = &data[part];
    let m = model
        .moments(&input, MomentOptions::FULL_WITH_DERIVATIVES)
        .unwrap();
    let dv = m.derivs.as_ref().unwrap();
    let tag = format!("{part}/{mean}");
    check(
        &format!("{tag} M"),
        &col(&m.mean),
        &col(&vector(&r["M"])),
        TOL_MV,
    );
    check(&format!("{tag} S"), &m.cov, &mat(&r["S"]), TOL_S);
    check(&format!("{tag} V"), &m.v, &mat(&r["V"]), TOL_MV);
    check(&format!("{tag} dMdm"), &dv.dm_dmu, &mat(&r["dMdm"]), TOL_MV);
    check(&format!("{tag} dVdm"), &dv.dv_dmu, &mat(&r["dVdm"]), TOL_MV);
    check(&format!("{tag} dSdm"), &dv.ds_dmu, &mat(&r["dSdm"]), TOL_S);
    check(
        &format!("{tag} dMds"),
        &dv.dm_dsigma,
        &sym_cols(&mat(&r["dMds"]), d),
        TOL_MV,
    );
    check(
        &format!("{tag} dVds"),
        &dv.dv_dsigma,
        &sym_cols(&mat(&r["dVds"]), d),
        TOL_MV,
    );
    check(
        &format!("{tag} dSds"),
        &dv.ds_dsigma,
        &sym_cols(&mat(&r["dSds"]), d),
        TOL_S,
    );
    // gp1 (no derivatives) on the same model.
    let plain = model.moments(&input, MomentOptions::FULL).unwrap();
    let r1 = &data[format!("{part}_gp1").as_str()];
    check(
        &format!("{tag} gp1 M"),
        &col(&plain.mean),
        &col(&vector(&r1["M"])),
        TOL_MV,
    );
    check(&format!("{tag} gp1 S"), &plain.cov, &mat(&r1["S"]), TOL_S);
    check(&format!("{tag} gp1 V"), &plain.v, &mat(&r1["V"]), TOL_MV);
}

#[test]
fn zero_mean_shared_inducing_reproduces_pilco_gp1d() {
    let data = reference("pilco-matlab/gp1_fitc_n300_M40_D3_E2.json");
    let u = mat(&data["inputs"]["induce"]);
    run_gp1("gp1_fitc", Inducing::Shared(u.clone()), MeanKind::Zero);
    // The linear mean at A = 0, b = 0 is the same model.
    run_gp1("gp1_fitc", Inducing::Shared(u), MeanKind::Linear);
}

#[test]
fn zero_mean_per_output_inducing_reproduces_pilco_gp1d() {
    let data = reference("pilco-matlab/gp1_fitc_n300_M40_D3_E2.json");
    let us = per_output(&data["inputs"]["induce_per_output"]);
    run_gp1(
        "gp1_fitc_per_output",
        Inducing::PerOutput(us),
        MeanKind::Zero,
    );
}

/// The shared set is what the file says it is: rows `induce_idx` of X.
#[test]
fn reference_inducing_inputs_are_training_rows() {
    let data = reference("pilco-matlab/gp1_fitc_n300_M40_D3_E2.json");
    let x = mat(&data["inputs"]["X"]);
    let u = mat(&data["inputs"]["induce"]);
    let idx = vector(&data["inputs"]["induce_idx"]);
    for (i, &k) in idx.iter().enumerate() {
        for c in 0..x.ncols() {
            assert_eq!(u[(i, c)], x[(k as usize - 1, c)]);
        }
    }
}

fn row_major(u: &Mat<f64>) -> Vec<f64> {
    (0..u.nrows())
        .flat_map(|i| (0..u.ncols()).map(move |c| (i, c)))
        .map(|(i, c)| u[(i, c)])
        .collect()
}

/// nlml and its gradient w.r.t. θ and U of one output.
fn fitc_output(data: &Value, e: usize, u: &Mat<f64>) -> (f64, Vec<f64>, Mat<f64>) {
    let x = mat(&data["inputs"]["X"]);
    let y = mat(&data["inputs"]["Y"]);
    let h = &hypers(data)[e];
    let d = x.ncols();
    let yc: Vec<f64> = (0..y.nrows()).map(|i| y[(i, e)]).collect();
    let pr = FitcProblem::new(&x, &yc, MeanKind::Zero, e, None, DEFAULT_RIDGE).unwrap();
    let mut theta = h.log_lengthscales.clone();
    theta.push(h.log_signal_std);
    theta.push(h.log_noise_std);
    let mut g = vec![0.0; theta.len()];
    let ut = row_major(u);
    let mut gu = vec![0.0; ut.len()];
    let v = pr.eval(&theta, &ut, &mut g, Some(&mut gu)).unwrap();
    assert_eq!(v.penalty, 0.0);
    let gum = Mat::from_fn(u.nrows(), d, |i, c| gu[i * d + c]);
    (v.nlml, g, gum)
}

fn check_scalar(name: &str, ours: f64, theirs: f64, tol: f64) {
    let err = (ours - theirs).abs() / theirs.abs();
    eprintln!("{name}: {ours:.12} vs {theirs:.12}, relative error {err:.3e}");
    assert!(err <= tol, "{name}: relative error {err:e} > {tol:e}");
}

#[test]
fn fitc_nlml_and_inducing_gradient_reproduce_pilco_fitc_m() {
    let data = reference("pilco-matlab/train_fitc_n300_M40_D3_E2.json");
    let e = mat(&data["inputs"]["Y"]).ncols();
    let u = mat(&data["inputs"]["induce"]);
    let sh = &data["shared"];
    let per = vector(&sh["nlml_per_output"]);
    let per_grad = per_output(&sh["dnlml_dinduce_per_output"]);
    let fd_hyp = mat(&sh["dnlml_dhyp_fd"]);
    let mut total = 0.0;
    let mut grad_sum = Mat::<f64>::zeros(u.nrows(), u.ncols());
    for o in 0..e {
        let (nlml, g, gu) = fitc_output(&data, o, &u);
        check_scalar(&format!("shared nlml output {o}"), nlml, per[o], TOL_NLML);
        check(
            &format!("shared dnlml/dU output {o}"),
            &gu,
            &per_grad[o],
            TOL_DNLML,
        );
        // The hyperparameter gradient PILCO does not provide, against its
        // 5-point central differences of fitc.m (tolerance in the module doc).
        let fd: Vec<f64> = (0..g.len()).map(|k| fd_hyp[(k, o)]).collect();
        check(
            &format!("dnlml/dhyp output {o} vs PILCO FD"),
            &col(&g),
            &col(&fd),
            TOL_DHYP_FD,
        );
        total += nlml;
        grad_sum = &grad_sum + &gu;
    }
    check_scalar("shared nlml", total, sh["nlml"].as_f64().unwrap(), TOL_NLML);
    check(
        "shared dnlml/dU (summed over outputs)",
        &grad_sum,
        &mat(&sh["dnlml_dinduce"]),
        TOL_DNLML,
    );
    // Per-output pseudo-inputs.
    let us = per_output(&data["inputs"]["induce_per_output"]);
    let pr = &data["per_output"];
    let grads = per_output(&pr["dnlml_dinduce"]);
    let mut total = 0.0;
    for o in 0..e {
        let (nlml, _, gu) = fitc_output(&data, o, &us[o]);
        total += nlml;
        check(
            &format!("per-output dnlml/dU_{o}"),
            &gu,
            &grads[o],
            TOL_DNLML,
        );
    }
    check_scalar(
        "per-output nlml",
        total,
        pr["nlml"].as_f64().unwrap(),
        TOL_NLML,
    );
}
