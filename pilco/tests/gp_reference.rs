//! Moment matching with a zero prior mean (and with a linear mean at A = 0,
//! b = 0) reproduces PILCO MATLAB (UCL-SML/pilco-matlab a0b48b7, GNU Octave
//! 7.3: gp0d and gp2d) and nrontsis/PILCO (a89c36a, TensorFlow 2.12, GPflow
//! 2.1.5: MGPR.predict_on_noisy_inputs).
//!
//! Tolerances are the issue's: 1e-10 relative for M and V and their
//! derivatives, 1e-8 for S and its derivatives, relative meaning
//! `max |ours - ref| / max |ref|` over each array (the measure the reference
//! files use themselves). Both implementations compute the same closed form
//! in double precision; the remaining differences are rounding in n = 75 term
//! sums and in the Cholesky solves (the S entries subtract `M M^T` from
//! second moments, which loses a few more digits, hence 1e-8).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::Mat;
use pilco::gp::{GaussianInput, GpModel, MeanKind, MomentOptions, OutputHyper};

const TOL_MV: f64 = 1e-10;
const TOL_S: f64 = 1e-8;

fn model_from_pilco(data: &serde_json::Value, mean: MeanKind) -> GpModel {
    let x = mat(&data["inputs"]["X"]);
    let y = mat(&data["inputs"]["Y"]);
    let hyp = mat(&data["inputs"]["hyp"]); // (D+2) x E
    let d = x.ncols();
    let hypers = (0..y.ncols())
        .map(|e| OutputHyper {
            log_lengthscales: (0..d).map(|c| hyp[(c, e)]).collect(),
            log_signal_std: hyp[(d, e)],
            log_noise_std: hyp[(d + 1, e)],
            mean_weights: vec![0.0; d],
            mean_bias: 0.0,
        })
        .collect();
    GpModel::new(x, y, mean, hypers).unwrap()
}

fn check(name: &str, ours: &Mat<f64>, theirs: &Mat<f64>, tol: f64) {
    let err = rel_err(ours, theirs);
    eprintln!("{name}: relative error {err:.3e}");
    assert!(err <= tol, "{name}: relative error {err:e} > {tol:e}");
}

fn run_pilco_matlab(mean: MeanKind) {
    let data = reference("pilco-matlab/gp_n75_D3_E2.json");
    let model = model_from_pilco(&data, mean);
    let d = model.input_dim();
    let input = GaussianInput::new(vector(&data["inputs"]["m"]), mat(&data["inputs"]["s"]));

    for (part, opts) in [
        ("gp0", MomentOptions::FULL_WITH_DERIVATIVES),
        ("gp2", MomentOptions::MEAN_ONLY_WITH_DERIVATIVES),
    ] {
        let r = &data[part];
        let m = model.moments(&input, opts).unwrap();
        let dv = m.derivs.as_ref().unwrap();
        let mut s = m.cov.clone();
        if part == "gp2" {
            // PILCO's gp2 adds 1e-6 to the diagonal; our mean-only view does not.
            for i in 0..s.nrows() {
                s[(i, i)] += 1e-6;
            }
        }
        check(
            &format!("{mean}/{part} M"),
            &col(&m.mean),
            &col(&vector(&r["M"])),
            TOL_MV,
        );
        check(&format!("{mean}/{part} S"), &s, &mat(&r["S"]), TOL_S);
        check(&format!("{mean}/{part} V"), &m.v, &mat(&r["V"]), TOL_MV);
        check(
            &format!("{mean}/{part} dMdm"),
            &dv.dm_dmu,
            &mat(&r["dMdm"]),
            TOL_MV,
        );
        check(
            &format!("{mean}/{part} dVdm"),
            &dv.dv_dmu,
            &mat(&r["dVdm"]),
            TOL_MV,
        );
        check(
            &format!("{mean}/{part} dSdm"),
            &dv.ds_dmu,
            &mat(&r["dSdm"]),
            TOL_S,
        );
        // The stored s-derivatives are symmetric already (checks.*_is_symmetric
        // ~1e-16); compare against their symmetrised form to be exact about it.
        check(
            &format!("{mean}/{part} dMds"),
            &dv.dm_dsigma,
            &sym_cols(&mat(&r["dMds"]), d),
            TOL_MV,
        );
        check(
            &format!("{mean}/{part} dVds"),
            &dv.dv_dsigma,
            &sym_cols(&mat(&r["dVds"]), d),
            TOL_MV,
        );
        check(
            &format!("{mean}/{part} dSds"),
            &dv.ds_dsigma,
            &sym_cols(&mat(&r["dSds"]), d),
            TOL_S,
        );
    }
}

#[test]
fn zero_mean_reproduces_pilco_matlab_gp0_gp2() {
    run_pilco_matlab(MeanKind::Zero);
}

#[test]
fn linear_mean_at_zero_reproduces_pilco_matlab_gp0_gp2() {
    run_pilco_matlab(MeanKind::Linear);
}

#[test]
fn zero_mean_reproduces_nrontsis_mgpr() {
    let data = reference("nrontsis-pilco/mgpr_n75_D3_E2.json");
    let x = mat(&data["X"]);
    let y = mat(&data["Y"]);
    let d = x.ncols();
    let ls = mat(&data["lengthscales"]); // E x D
    let sf2 = vector(&data["sf2"]);
    let sn2 = vector(&data["sn2"]);
    for mean in [MeanKind::Zero, MeanKind::Linear] {
        let hypers = (0..y.ncols())
            .map(|e| OutputHyper {
                log_lengthscales: (0..d).map(|c| ls[(e, c)].ln()).collect(),
                log_signal_std: 0.5 * sf2[e].ln(),
                log_noise_std: 0.5 * sn2[e].ln(),
                mean_weights: vec![0.0; d],
                mean_bias: 0.0,
            })
            .collect();
        let model = GpModel::new(x.clone(), y.clone(), mean, hypers).unwrap();
        let input = GaussianInput::new(vector(&data["m"]), mat(&data["s"]));
        let m = model.moments(&input, MomentOptions::FULL).unwrap();
        check(
            &format!("nrontsis/{mean} M"),
            &col(&m.mean),
            &col(&vector(&data["M"])),
            TOL_MV,
        );
        check(
            &format!("nrontsis/{mean} S"),
            &m.cov,
            &mat(&data["S"]),
            TOL_S,
        );
        check(
            &format!("nrontsis/{mean} V"),
            &m.v,
            &mat(&data["V"]),
            TOL_MV,
        );
    }
}
