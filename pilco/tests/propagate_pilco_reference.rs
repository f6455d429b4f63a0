//! Propagation and the policy value reproduce PILCO MATLAB
//! (UCL-SML/pilco-matlab HEAD a0b48b7, GNU Octave 7.3:
//! `propagated.m`, `value.m`, `loss_pendulum.m`), file
//! `tests/data/pilco-matlab/propagate_value_conlin_H15.json`.
//!
//! The problem is a pendulum, `x = [dθ, θ]`, with PILCO's general plant
//! structure: `angi = [2]` augments θ with `[sin θ, cos θ]`; the controller
//! `conCat(conlin, gSat)` (maxU = 2.5) sees `poli = [1 3 4]`; the full GP
//! (`gp0d`, zero mean, hyperparameters given) sees `dyni = [1 3 4]` plus the
//! action and predicts differences for `difi = [1 2]`; the cost is
//! `loss_pendulum` (a saturating cost on `sin θ`, `cos θ`, width 0.5);
//! `J = Σ_{t=1..H} E[c(x_t)]`, `x_0` not costed. Indices here are 0-based.
//!
//! Tolerance: 1e-8 relative, `max |ours - ref| / max |ref|` per array (the
//! measure of the reference file). Both sides evaluate the same closed forms
//! in double precision; they differ only in the order of operations. The
//! conditioning that amplifies rounding is the GP's: `(K + σ_n² I)⁻¹` with a
//! signal-to-noise ratio of about 20 on 40 points (condition number ~1e4),
//! so rounding of ~1e-16 grows to ~1e-12; 15 chained steps multiply this by
//! the Jacobian norms (~1, see `dSds`), and the covariance entries subtract
//! `M Mᵀ` from second moments, losing up to two more digits. 1e-8 leaves
//! room for that and still catches any wrong term (a missing
//! cross-covariance or a convention slip changes results at ≥ 1e-4).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::{Col, Mat};
use pilco::controller::{LinearController, Squashed};
use pilco::cost::{Cost, SaturatingCost};
use pilco::gp::{GaussianInput, GpModel, MeanKind, OutputHyper};
use pilco::optim::OptimOptions;
use pilco::policy_search::PolicySearch;
use pilco::propagate::{
    AugmentedCost, CostedStates, Horizon, PlantSpec, PlantStructure, Propagator,
};
use serde_json::Value;

const TOL: f64 = 1e-8;

fn check(name: &str, ours: &Mat<f64>, theirs: &Mat<f64>) {
    let err = rel_err(ours, theirs);
    eprintln!("{name}: relative error {err:.3e}");
    assert!(err <= TOL, "{name}: relative error {err:e} > {TOL:e}");
}

fn data() -> Value {
    reference("pilco-matlab/propagate_value_conlin_H15.json")
}

fn model(data: &Value) -> GpModel {
    let dm = &data["inputs"]["dynmodel"];
    let x = mat(&dm["inputs"]);
    let y = mat(&dm["targets"]);
    let hyp = mat(&dm["hyp"]); // (D+2) x E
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
    GpModel::new(x, y, MeanKind::Zero, hypers).unwrap()
}

/// PILCO's plant: angi = [2], poli = [1 3 4], dyni = [1 3 4], difi = [1 2] (1-based).
fn structure(data: &Value) -> PlantStructure {
    let plant = &data["inputs"]["plant"];
    let idx = |v: &Value| -> Vec<usize> { vector(v).iter().map(|&i| i as usize - 1).collect() };
    let angi = vec![plant["angi"].as_f64().unwrap() as usize - 1];
    PlantStructure::new(
        2,
        PlantSpec {
            angles: angi,
            policy_inputs: Some(idx(&plant["poli"])),
            dynamics_inputs: Some(idx(&plant["dyni"])),
            difference_targets: idx(&plant["difi"]),
        },
    )
    .unwrap()
}

/// conCat(conlin, gSat) with PILCO's parameter order p = [b; vec(w)].
fn controller(data: &Value) -> Squashed<LinearController> {
    let p = &data["inputs"]["policy_p"];
    let w = vector(&p["w"]);
    let b = p["b"].as_f64().unwrap();
    let lin = LinearController::new(Mat::from_fn(1, 3, |_, k| w[k]), vec![b]).unwrap();
    Squashed::new(lin, vec![data["inputs"]["maxU"].as_f64().unwrap()]).unwrap()
}

/// loss_pendulum: lossSat on [dθ, θ, sin θ, cos θ] with z = [0, t, sin t, cos t]
/// and W = Q / width², Q = ell² on the (sin, cos) block.
fn loss_pendulum(data: &Value, target_angle: f64) -> AugmentedCost<SaturatingCost> {
    let c = &data["inputs"]["cost"];
    let ell = c["p"].as_f64().unwrap();
    let width = c["width"].as_f64().unwrap();
    let w = ell * ell / (width * width);
    let z = Col::from_fn(2, |i| {
        if i == 0 {
            target_angle.sin()
        } else {
            target_angle.cos()
        }
    });
    let wm = Mat::from_fn(2, 2, |i, j| if i == j { w } else { 0.0 });
    let inner = SaturatingCost::on_subset(4, &[2, 3], z.as_ref(), wm.as_ref()).unwrap();
    AugmentedCost::new(2, vec![1], inner).unwrap()
}

fn cost_target_angle(data: &Value, key: &str) -> f64 {
    let t = vector(&data[key]);
    assert_eq!(t[0], 0.0, "loss_pendulum only costs the angle");
    t[1]
}

fn initial(data: &Value) -> GaussianInput {
    GaussianInput::new(vector(&data["inputs"]["m0"]), mat(&data["inputs"]["S0"]))
}

fn check_step(name: &str, r: &Value, m: &[f64], s: &Mat<f64>) {
    let data = data();
    let (gp, st, ctrl) = (model(&data), structure(&data), controller(&data));
    let prop = Propagator::new(&st, &gp, &ctrl).unwrap();
    let step = prop.step(m, s.as_ref(), true).unwrap();
    let j = step.jacobians.as_ref().unwrap();
    check(
        &format!("{name} Mnext"),
        &col(&step.mean),
        &mat(&r["Mnext"]),
    );
    check(&format!("{name} Snext"), &step.cov, &mat(&r["Snext"]));
    check(&format!("{name} dMdm"), &j.dm_dm, &mat(&r["dMdm"]));
    check(&format!("{name} dSdm"), &j.ds_dm, &mat(&r["dSdm"]));
    check(&format!("{name} dMds"), &j.dm_ds, &mat(&r["dMds"]));
    check(&format!("{name} dSds"), &j.ds_ds, &mat(&r["dSds"]));
    check(&format!("{name} dMdp"), &j.dm_dp, &mat(&r["dMdp"]));
    check(&format!("{name} dSdp"), &j.ds_dp, &mat(&r["dSdp"]));
    // The step without Jacobians gives the same distribution.
    let plain = prop.step(m, s.as_ref(), false).unwrap();
    assert!(plain.jacobians.is_none());
    check(
        &format!("{name} Mnext (no derivatives)"),
        &col(&plain.mean),
        &col(&step.mean),
    );
    check(
        &format!("{name} Snext (no derivatives)"),
        &plain.cov,
        &step.cov,
    );
}

#[test]
fn one_step_from_the_initial_state() {
    let data = data();
    let x0 = initial(&data);
    check_step("propagated", &data["propagated"], &x0.mean, &x0.cov);
}

#[test]
fn one_step_from_a_correlated_state() {
    let data = data();
    let r = &data["propagated_2"];
    check_step("propagated_2", r, &vector(&r["m"]), &mat(&r["s"]));
}

#[test]
fn loss_pendulum_and_its_derivatives() {
    let data = data();
    let r = &data["loss_pendulum"];
    let cost = loss_pendulum(&data, cost_target_angle(&data["inputs"]["cost"], "target"));
    let m = vector(&r["m"]);
    let s = mat(&r["s"]);
    let c = cost
        .expected(Col::from_fn(2, |i| m[i]).as_ref(), s.as_ref())
        .unwrap();
    check("loss L", &col(&[c.mean]), &col(&[r["L"].as_f64().unwrap()]));
    check(
        "loss dLdm",
        &col(&(0..2).map(|i| c.dmean_dm[i]).collect::<Vec<_>>()),
        &col(&vector(&r["dLdm"])),
    );
    let dlds: Vec<f64> = (0..4).map(|k| c.dmean_ds[(k % 2, k / 2)]).collect();
    check("loss dLds", &col(&dlds), &col(&vector(&r["dLds"])));
}

#[test]
fn trajectory_value_and_gradient() {
    let data = data();
    let (gp, st, ctrl) = (model(&data), structure(&data), controller(&data));
    let cost = loss_pendulum(&data, cost_target_angle(&data["inputs"]["cost"], "target"));
    let h = data["inputs"]["H"].as_f64().unwrap() as usize;
    let prop = Propagator::new(&st, &gp, &ctrl).unwrap();
    let horizon = Horizon {
        costed: CostedStates::Propagated,
        ..Horizon::new(h)
    };
    let pred = prop.value(&initial(&data), &horizon, &cost, true).unwrap();

    let tr = &data["trajectory"];
    let m_ref = mat(&tr["M"]); // 2 x (H+1)
    let s_ref = mat(&tr["S_flat"]); // 4 x (H+1)
    let cost_ref = vector(&tr["cost"]);
    assert_eq!(pred.means.len(), h + 1);
    let m_ours = Mat::from_fn(2, h + 1, |i, t| pred.means[t][i]);
    let s_ours = Mat::from_fn(4, h + 1, |k, t| pred.covs[t][(k % 2, k / 2)]);
    check("trajectory M", &m_ours, &m_ref);
    check("trajectory S", &s_ours, &s_ref);
    // Every state's expected cost (the reference costs x_0 too, for the record).
    let all_costs: Vec<f64> = pred
        .means
        .iter()
        .zip(&pred.covs)
        .map(|(m, s)| {
            cost.expected(Col::from_fn(2, |i| m[i]).as_ref(), s.as_ref())
                .unwrap()
                .mean
        })
        .collect();
    check("trajectory cost", &col(&all_costs), &col(&cost_ref));
    assert_eq!(pred.expected_costs[0], None, "x_0 is not costed (t = 1..H)");
    for t in 1..=h {
        assert_eq!(pred.expected_costs[t], Some(all_costs[t]));
    }

    let v = &data["value"];
    check(
        "value J",
        &col(&[pred.value]),
        &col(&[v["J"].as_f64().unwrap()]),
    );
    check(
        "value dJdp",
        &col(pred.gradient.as_ref().unwrap()),
        &col(&vector(&v["dJdp_vector"])),
    );
}

#[test]
fn value_with_target_0p6_through_policy_search() {
    let data = data();
    let r = &data["value_target_0p6"];
    let cost = loss_pendulum(&data, cost_target_angle(r, "cost_target"));
    let h = data["inputs"]["H"].as_f64().unwrap() as usize;
    let ctrl = controller(&data);
    let theta = {
        use pilco::controller::Controller;
        ctrl.params()
    };
    let gp = model(&data);
    let mut search = PolicySearch::with_plant(structure(&data), &gp, initial(&data), cost, ctrl, h)
        .unwrap()
        .with_costed_states(CostedStates::Propagated);
    let (j, g) = search.value_and_grad(&theta).unwrap();
    check(
        "target 0.6 J",
        &col(&[j]),
        &col(&[r["J"].as_f64().unwrap()]),
    );
    check(
        "target 0.6 dJdp",
        &col(&g),
        &col(&vector(&r["dJdp_vector"])),
    );
    let j_only = search.value(&theta).unwrap();
    check("target 0.6 J (value only)", &col(&[j_only]), &col(&[j]));
    let pred = search.predict_trajectory(&theta).unwrap();
    let per_step: Vec<f64> = pred.expected_costs[1..]
        .iter()
        .map(|c| c.unwrap())
        .collect();
    check(
        "target 0.6 cost per step",
        &col(&per_step),
        &col(&vector(&r["cost_per_step"])),
    );
    // A few optimiser iterations on this objective lower it (smoke test of
    // the PILCO-structured plant inside the optimiser).
    let opts = OptimOptions {
        max_iters: 5,
        ..OptimOptions::default()
    };
    let (theta_opt, trace) = search.optimise(&theta, &opts).unwrap();
    assert!(trace.final_value < j, "{} !< {j}", trace.final_value);
    // The returned parameters are those of the reported value (evaluated
    // here without derivatives, so equal up to rounding).
    let j_opt = search.value(&theta_opt).unwrap();
    assert!((j_opt - trace.final_value).abs() <= 1e-12 * j.abs());
}
