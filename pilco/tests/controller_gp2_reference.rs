//! The mean-only GP with free hyperparameters ([`MeanOnlyGp`], the engine
//! of the RBF controller) reproduces PILCO MATLAB's `gp2d` (UCL-SML/
//! pilco-matlab a0b48b7, GNU Octave 7.3; `gp_n75_D3_E2.json`, part `gp2`):
//! M, S, V, their derivatives with respect to the input mean and covariance,
//! and the `gp2d_extra` derivatives with respect to the training inputs
//! `vec(X)`, targets `vec(Y)` and hyperparameters `vec(hyp)` (hyp
//! (D+2) x E = [log ℓ; log σ_f; log σ_n], σ_f and σ_n free here).
//!
//! Tolerances (relative, `max |ours - ref| / max |ref|` per array): 1e-10
//! for M, V and their derivatives, 1e-8 for S and its derivatives, the
//! GP-core issue's. Both sides compute the same closed forms in double
//! precision over n = 75 points; S subtracts `M Mᵀ` from second moments
//! that are sums of `β_i β_j Q_ij` with `|β|` large at these noise levels,
//! which costs a few more digits than M and V. PILCO's S includes `1e-6` on
//! the diagonal; ours does not, so it is added before comparing S (it is a
//! constant, so no derivative is affected).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::Mat;
use pilco::gp::param_derivs::MeanOnlyGp;

const TOL_MV: f64 = 1e-10;
const TOL_S: f64 = 1e-8;

fn check(name: &str, ours: &Mat<f64>, theirs: &Mat<f64>, tol: f64) {
    let err = rel_err(ours, theirs);
    eprintln!("gp2 {name}: relative error {err:.3e}");
    assert!(err <= tol, "{name}: relative error {err:e} > {tol:e}");
}

#[test]
fn mean_only_gp_matches_pilco_gp2d_including_parameter_derivatives() {
    let data = reference("pilco-matlab/gp_n75_D3_E2.json");
    let inp = &data["inputs"];
    let gp = MeanOnlyGp::new(mat(&inp["X"]), mat(&inp["Y"]), mat(&inp["hyp"])).unwrap();
    let d = gp.input_dim();
    let mu = vector(&inp["m"]);
    let sigma = mat(&inp["s"]);
    let out = gp.moments(&mu, sigma.as_ref(), true).unwrap();
    let r = &data["gp2"];
    let m = &out.moments;
    let md = m.derivs.as_ref().unwrap();
    let pd = out.params.as_ref().unwrap();

    let mut s = m.cov.clone();
    for i in 0..s.nrows() {
        s[(i, i)] += 1e-6;
    }
    check("M", &col(&m.mean), &col(&vector(&r["M"])), TOL_MV);
    check("S", &s, &mat(&r["S"]), TOL_S);
    check("V", &m.v, &mat(&r["V"]), TOL_MV);
    check("dMdm", &md.dm_dmu, &mat(&r["dMdm"]), TOL_MV);
    check("dSdm", &md.ds_dmu, &mat(&r["dSdm"]), TOL_S);
    check("dVdm", &md.dv_dmu, &mat(&r["dVdm"]), TOL_MV);
    check(
        "dMds",
        &md.dm_dsigma,
        &sym_cols(&mat(&r["dMds"]), d),
        TOL_MV,
    );
    check("dSds", &md.ds_dsigma, &sym_cols(&mat(&r["dSds"]), d), TOL_S);
    check(
        "dVds",
        &md.dv_dsigma,
        &sym_cols(&mat(&r["dVds"]), d),
        TOL_MV,
    );

    check("dMdi", &pd.dm_dinputs, &mat(&r["dMdi"]), TOL_MV);
    check("dSdi", &pd.ds_dinputs, &mat(&r["dSdi"]), TOL_S);
    check("dVdi", &pd.dv_dinputs, &mat(&r["dVdi"]), TOL_MV);
    check("dMdt", &pd.dm_dtargets, &mat(&r["dMdt"]), TOL_MV);
    check("dSdt", &pd.ds_dtargets, &mat(&r["dSdt"]), TOL_S);
    check("dVdt", &pd.dv_dtargets, &mat(&r["dVdt"]), TOL_MV);
    check("dMdX", &pd.dm_dhyp, &mat(&r["dMdX"]), TOL_MV);
    check("dSdX", &pd.ds_dhyp, &mat(&r["dSdX"]), TOL_S);
    check("dVdX", &pd.dv_dhyp, &mat(&r["dVdX"]), TOL_MV);
}

/// The mean function depends on σ_f and σ_n only through σ_n / σ_f
/// (scaling both scales K + σ_n² I and k(x, X) alike), so the log σ_f and
/// log σ_n columns of every parameter Jacobian are negatives of each other.
/// PILCO's gp2d hard-codes this for dSdX; ours computes both columns
/// independently, so this is a check. Each column is a difference of terms
/// of the size of the moments themselves (`2 M` explicit against
/// `-2 αᵀ K β` through β; |M|, |S|, |V| < 1 here), so round-off leaves
/// ~n ε ≈ 2e-14 absolute; the tolerance is 1e-12 absolute, while a wrong
/// column would be off by ~the column scale (> 1e-3, asserted).
#[test]
fn signal_and_noise_columns_cancel() {
    let data = reference("pilco-matlab/gp_n75_D3_E2.json");
    let inp = &data["inputs"];
    let gp = MeanOnlyGp::new(mat(&inp["X"]), mat(&inp["Y"]), mat(&inp["hyp"])).unwrap();
    let (d, e) = (gp.input_dim(), gp.output_dim());
    let out = gp
        .moments(&vector(&inp["m"]), mat(&inp["s"]).as_ref(), true)
        .unwrap();
    let pd = out.params.unwrap();
    for jac in [&pd.dm_dhyp, &pd.ds_dhyp, &pd.dv_dhyp] {
        for a in 0..e {
            let (cf, cn) = (d + (d + 2) * a, d + 1 + (d + 2) * a);
            let scale = (0..jac.nrows())
                .map(|r| jac[(r, cf)].abs())
                .fold(0.0, f64::max);
            assert!(scale > 1e-3, "the signal column must not be trivially zero");
            for r in 0..jac.nrows() {
                let sum = jac[(r, cf)] + jac[(r, cn)];
                assert!(sum.abs() <= 1e-12, "row {r}, output {a}: {sum:e}");
            }
        }
    }
}
