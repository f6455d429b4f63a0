//! GP training objective against PILCO MATLAB (UCL-SML/pilco-matlab HEAD
//! a0b48b7, `gpr.m` + `hypCurb.m` + `train.m`, run in GNU Octave 7.3):
//! `tests/data/pilco-matlab/gp_train_hypcurb.json` on the training set of
//! `gp_n75_D3_E2.json` (n = 75, D = 3, E = 2, zero prior mean).
//!
//! Layout there: `hyp(:, e) = [log l_1..l_D; log sf; log sn]`, the same as
//! our θ for [`MeanKind::Zero`]; JSON matrices are lists of rows, so column
//! `e` of `init_hyp` is `init_hyp[r][e]` over rows `r`.

mod common;

use common::{mat, reference, vector};
use faer::Mat;
use pilco::gp::train::{init_theta, nlml_and_grad, sample_std, train, HypPenalty, TrainOptions};
use pilco::gp::MeanKind;
use serde_json::Value;

struct Data {
    x: Mat<f64>,
    y: Mat<f64>,
    r: Value,
}

fn data() -> Data {
    let gp = reference("pilco-matlab/gp_n75_D3_E2.json");
    let r = reference("pilco-matlab/gp_train_hypcurb.json");
    Data {
        x: mat(&gp["inputs"]["X"]),
        y: mat(&gp["inputs"]["Y"]),
        r,
    }
}

fn col(m: &Mat<f64>, c: usize) -> Vec<f64> {
    (0..m.nrows()).map(|i| m[(i, c)]).collect()
}

/// Largest component-wise relative error `|a - b| / |b|`.
fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs() / b.abs())
        .fold(0.0, f64::max)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn init_matches_train_m() {
    let d = data();
    let init = mat(&d.r["init_hyp"]);
    // curb.std = std(X), the sample std, also enters the penalty.
    let curb_std = vector(&d.r["inputs"]["curb_std"]);
    let ours: Vec<f64> = (0..3).map(|c| sample_std(&col(&d.x, c))).collect();
    let e_std = max_rel(&ours, &curb_std);
    eprintln!("curb.std relative error {e_std:e}");
    // Both are the same two-pass formula over the same 75 doubles: a few ulps.
    assert!(e_std <= 1e-14, "{e_std:e}");
    for e in 0..2 {
        let theta = init_theta(&d.x, &col(&d.y, e), MeanKind::Zero, e).unwrap();
        let want = col(&init, e);
        let err = max_rel(&theta, &want);
        eprintln!("init_hyp output {}: relative error {err:e}", e + 1);
        // A log of a std agrees to ~1 ulp of the std; relative to the log it is
        // amplified by 1/|log std| ≈ 1/7e-4 for the first length scale
        // (1e-16 · 1400 ≈ 2e-13), still inside 1e-12.
        assert!(err <= 1e-12, "output {e}: {theta:?} vs {want:?}");
    }
}

#[test]
fn nlml_and_hypcurb_match_at_init_and_extreme_hypers() {
    let d = data();
    let init = mat(&d.r["init_hyp"]);
    let pen = HypPenalty::default();
    // The reference inputs state the penalty constants; make sure our
    // defaults are the same ones.
    assert_eq!(d.r["inputs"]["p"].as_f64(), Some(f64::from(pen.power)));
    assert_eq!(d.r["inputs"]["curb_ls"].as_f64(), Some(pen.ls_curb));
    assert_eq!(d.r["inputs"]["curb_snr"].as_f64(), Some(pen.snr_curb));
    for (key, e) in [
        ("output1", 0usize),
        ("output2", 1),
        ("output1_extreme", 0),
        ("output2_extreme", 1),
    ] {
        let case = &d.r[key];
        let hyp = if key.ends_with("extreme") {
            vector(&case["hyp"])
        } else {
            col(&init, e)
        };
        let y = col(&d.y, e);
        let mut g = vec![0.0; 5];
        let v = nlml_and_grad(&d.x, &y, MeanKind::Zero, e, &hyp, None, &mut g).unwrap();
        assert_eq!(v.penalty, 0.0);
        let e_f = rel(v.nlml, case["gpr_nlml"].as_f64().unwrap());
        let e_g = max_rel(&g, &vector(&case["gpr_dnlml"]));
        let mut gp = vec![0.0; 5];
        let vp = nlml_and_grad(&d.x, &y, MeanKind::Zero, e, &hyp, Some(&pen), &mut gp).unwrap();
        let e_fp = rel(vp.total(), case["hypCurb_f"].as_f64().unwrap());
        let e_gp = max_rel(&gp, &vector(&case["hypCurb_df"]));
        eprintln!(
            "{key}: gpr_nlml {e_f:.2e}, gpr_dnlml {e_g:.2e}, hypCurb_f {e_fp:.2e}, hypCurb_df {e_gp:.2e} \
             (nlml {:.6}, penalty {:.6e})",
            vp.nlml, vp.penalty
        );
        // 1e-10 relative at the init hypers: the same formulas in a different
        // summation order and a different Cholesky (faer vs LAPACK), on a
        // matrix with condition number ≤ 1 + nσ_f²/σ_n² = 7501; the smallest reference entry is
        // 12.09, so component-wise relative error is meaningful.
        //
        // The extreme cases (log l_1 = 5, σ_f/σ_n = e⁸) have cond(K + σ_n² I)
        // = 2.5e8 (mpmath), so values are only determined to ~cond·ε ≈ 6e-8 by
        // the rounding of K's entries. Octave's own values differ from the
        // exact ones (mpmath, see `extreme_cases_against_exact_values`) by
        // 1.9e-9 (nlml) and 3.9e-9 (gradient); 1e-10 against Octave is not
        // attainable in double precision, so these are compared at 1e-8
        // (Octave's error plus ours, with a factor ~1.5 of margin).
        let tol = if key.ends_with("extreme") {
            1e-8
        } else {
            1e-10
        };
        assert!(e_f <= tol, "{key}: gpr_nlml {e_f:e}");
        assert!(e_g <= tol, "{key}: gpr_dnlml {e_g:e}");
        assert!(e_fp <= tol, "{key}: hypCurb_f {e_fp:e}");
        assert!(e_gp <= tol, "{key}: hypCurb_df {e_gp:e}");
    }
}

#[test]
fn reference_penalised_nlml_is_hypcurb_at_hyp_trained() {
    // Interpretation check: train_result.penalised_nlml is hypCurb at
    // hyp_trained (the value minimize.m ended on).
    let d = data();
    let trained = mat(&d.r["train_result"]["hyp_trained"]);
    let want = vector(&d.r["train_result"]["penalised_nlml"]);
    for e in 0..2 {
        let mut g = vec![0.0; 5];
        let v = nlml_and_grad(
            &d.x,
            &col(&d.y, e),
            MeanKind::Zero,
            e,
            &col(&trained, e),
            Some(&HypPenalty::default()),
            &mut g,
        )
        .unwrap();
        let err = rel(v.total(), want[e]);
        eprintln!(
            "hypCurb(hyp_trained) output {}: relative error {err:e}",
            e + 1
        );
        assert!(err <= 1e-10, "output {e}: {} vs {}", v.total(), want[e]);
    }
}

#[test]
fn training_finds_an_optimum_at_least_as_good_as_pilco() {
    let d = data();
    let want = vector(&d.r["train_result"]["penalised_nlml"]);
    let (model, report) = train(
        d.x.clone(),
        d.y.clone(),
        MeanKind::Zero,
        &TrainOptions::default(),
    )
    .unwrap();
    for (e, o) in report.outputs.iter().enumerate() {
        eprintln!(
            "output {}: penalised nlml {:.9} (PILCO {:.9}, diff {:+.3e}), {} line searches, {} evals, {}, {:.3} ms; hyp {:?}",
            e + 1,
            o.objective,
            want[e],
            o.objective - want[e],
            o.iterations,
            o.evals,
            o.status,
            o.elapsed_secs * 1e3,
            model.hypers()[e]
        );
        // PILCO ran 300 line searches of BFGS; a converged optimum of the
        // same objective must be at least as low, up to 1e-3 (far above the
        // objective's rounding, ~1e-13, and far below the differences
        // between distinct local optima of a 75-point GP, which are O(0.1)).
        assert!(
            o.objective <= want[e] + 1e-3,
            "output {e}: {} vs {}",
            o.objective,
            want[e]
        );
        assert!(o.status.is_converged(), "{}", o.status);
    }
}

#[test]
// The exact values keep all the digits mpmath printed.
#[allow(clippy::excessive_precision)]
fn extreme_cases_against_exact_values() {
    // Exact nlml and gradient (to > 20 digits) of the two extreme cases,
    // computed with mpmath 1.3.0 at 50 significant digits from the same
    // doubles (X, Y, hyp of the reference files), by the formulas of gpr.m
    // (Cholesky, K⁻¹ - ααᵀ, ½ tr(W ∂K)).
    let exact: [(&str, usize, f64, [f64; 5]); 2] = [
        (
            "output1_extreme",
            0,
            7932535.472952668530601048,
            [
                4754482.8847577090997,
                11714615.328726594443,
                11096212.692773425057,
                -5293356.8119185673812,
                -10572106.363747572626,
            ],
        ),
        (
            "output2_extreme",
            1,
            241621.5710199271741308012,
            [
                77262.180936514006507,
                472107.66148456345462,
                521657.20514523676854,
                -162401.86242189912222,
                -321232.45555500898947,
            ],
        ),
    ];
    let d = data();
    for (key, e, f_exact, g_exact) in exact {
        let case = &d.r[key];
        let hyp = vector(&case["hyp"]);
        let mut g = vec![0.0; 5];
        let v = nlml_and_grad(&d.x, &col(&d.y, e), MeanKind::Zero, e, &hyp, None, &mut g).unwrap();
        let ours_f = rel(v.nlml, f_exact);
        let ours_g = max_rel(&g, &g_exact);
        let octave_f = rel(case["gpr_nlml"].as_f64().unwrap(), f_exact);
        let octave_g = max_rel(&vector(&case["gpr_dnlml"]), &g_exact);
        eprintln!(
            "{key} vs exact: ours nlml {ours_f:.2e}, dnlml {ours_g:.2e}; \
             Octave nlml {octave_f:.2e}, dnlml {octave_g:.2e}"
        );
        // At least as accurate as PILCO MATLAB on the same problem: Octave's
        // worst errors over both cases are 1.9e-9 (nlml) and 3.9e-9 (dnlml).
        assert!(ours_f <= 2e-9, "{key}: nlml {ours_f:e}");
        assert!(ours_g <= 4e-9, "{key}: dnlml {ours_g:e}");
    }
}
