//! The policy objective and its gradient reproduce nrontsis/PILCO (a89c36a,
//! TensorFlow 2.12, GPflow 2.1.5: `PILCO.predict` / `training_loss`), file
//! `tests/data/nrontsis-pilco/policy_2s1a_H15_rbf10_n75.json`.
//!
//! Its conventions, mapped to ours:
//!
//! * loss `= -Σ_{t=0}^{H-1} E[r(x_t)]` with `r = exp(-½ (x-t)ᵀ W (x-t))`, the
//!   reward taken before each propagation (`x_H` unscored). With our
//!   saturating cost `c = 1 - r` that is `J - H` for
//!   [`CostedStates::BeforePropagation`]; `saturating_cost_x1_to_xH_initial`
//!   is `J` for [`CostedStates::Propagated`] (`t = 1..=H`).
//! * controller: a deterministic GP with `σ_f² = 1`, noise `1e-4` in `K`, the
//!   mean-only variance plus `1e-6` (our [`RbfController`], whose fixed
//!   `σ_f`, `σ_n` are exactly these), squashed by `u = a_max sin(v)` —
//!   *not* PILCO's `gSat`, so this file carries a test-only sine squash.
//! * dynamics: zero-mean GPs on `(x, u) -> Δx`: PILCO's difference targets
//!   ([`PlantStructure::differences`]), or equivalently our identity mean
//!   with targets `x + Δx` and direct targets; both are checked.
//! * gradient: GPflow's lengthscales are positive-transformed parameters.
//!   The reference gradient matches the derivative with respect to the
//!   length scale itself; at the fixture's `ℓ = 1` this equals our
//!   derivative with respect to `log ℓ` (`∂/∂log ℓ = ℓ ∂/∂ℓ`), which is
//!   what is compared (for `ℓ ≠ 1` it would be divided by `ℓ`).
//!
//! Tolerances, relative (`max |ours - ref| / max |ref|`): 1e-7 for the
//! loss and the costs, 5e-7 for the gradient. Both sides evaluate the same
//! closed forms in double precision, but this fixture is ill-conditioned:
//! the dynamics GPs have `σ_n² = 1e-6` against `σ_f² ≈ 0.9, 2.8` and long
//! length scales, so `K + σ_n² I` has a condition number of ~1e8 and the
//! weights `β` lose about 8 digits to rounding in any implementation. The
//! test `the_fixture_has_a_rounding_floor` measures this floor: merely
//! reordering the 75 training points (the same model in exact arithmetic)
//! moves our loss by up to ~7e-8 and our gradient by up to ~2.4e-7
//! relative, the size of our distance to the reference (1.1e-8, 1.1e-7),
//! which carries rounding of its own. 1e-8 is therefore not attainable on
//! this fixture; the tolerances are about twice the measured floor. They
//! still catch convention slips: a softplus-parametrised length scale would
//! change those entries by 37%; dropping the `1e-6` variance regulariser
//! moves the gradient by ~5e-7, at the limit of what the fixture resolves.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::{Col, Mat, MatRef};
use pilco::controller::{
    Controller, ControllerDerivatives, ControllerError, ControllerMoments, RbfController,
};
use pilco::cost::SaturatingCost;
use pilco::gp::{GaussianInput, GpModel, MeanKind, OutputHyper};
use pilco::policy_search::PolicySearch;
use pilco::propagate::{CostedStates, PlantStructure};
use serde_json::Value;

/// Loss and cost sums (see the module docs).
const TOL_VALUE: f64 = 1e-7;
/// Gradient (see the module docs).
const TOL_GRAD: f64 = 5e-7;

/// nrontsis's `squash_sin` after a one-action controller: `u = a sin(v)`.
/// At `v ~ N(μ, σ)`: `M = a e^{-σ/2} sin μ`,
/// `S = a²/2 [(1 - e^{-σ}) - (e^{-2σ} - e^{-σ}) cos 2μ]`, and
/// `C = C_v R` with `R = a e^{-σ/2} cos μ` (its `V2`). Derivatives by the
/// chain rule through `μ`, `σ`, `C_v`.
#[derive(Debug, Clone)]
struct SinSquashed<C> {
    inner: C,
    a: f64,
}

impl<C: Controller> Controller for SinSquashed<C> {
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn num_params(&self) -> usize {
        self.inner.num_params()
    }
    fn params(&self) -> Vec<f64> {
        self.inner.params()
    }
    fn set_params(&mut self, p: &[f64]) -> Result<(), ControllerError> {
        self.inner.set_params(p)
    }
    fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        Ok(vec![self.a * self.inner.action(x)?[0].sin()])
    }
    fn moments(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<ControllerMoments, ControllerError> {
        assert_eq!(self.inner.action_dim(), 1);
        let v = self.inner.moments(m, s, derivatives)?;
        let (mu, sg, a) = (v.mean[0], v.cov[(0, 0)], self.a);
        let (e1, e2, eh) = ((-sg).exp(), (-2.0 * sg).exp(), (-0.5 * sg).exp());
        let mean = a * eh * mu.sin();
        let var = 0.5 * a * a * ((1.0 - e1) - (e2 - e1) * (2.0 * mu).cos());
        let r = a * eh * mu.cos();
        let d = m.len();
        let c = Mat::from_fn(d, 1, |i, _| v.c[(i, 0)] * r);
        // Partials with respect to μ and σ.
        let (m_mu, m_sg) = (r, -0.5 * mean);
        let s_mu = a * a * (e2 - e1) * (2.0 * mu).sin();
        let s_sg = 0.5 * a * a * (e1 - (e1 - 2.0 * e2) * (2.0 * mu).cos());
        let (r_mu, r_sg) = (-mean, -0.5 * r);
        let derivs = v.derivs.map(|dv| {
            let chain = |dmu: &Mat<f64>, dsg: &Mat<f64>, dcv: &Mat<f64>| {
                let n = dmu.ncols();
                let dm = Mat::from_fn(1, n, |_, q| m_mu * dmu[(0, q)] + m_sg * dsg[(0, q)]);
                let ds = Mat::from_fn(1, n, |_, q| s_mu * dmu[(0, q)] + s_sg * dsg[(0, q)]);
                let dc = Mat::from_fn(d, n, |i, q| {
                    dcv[(i, q)] * r + v.c[(i, 0)] * (r_mu * dmu[(0, q)] + r_sg * dsg[(0, q)])
                });
                (dm, ds, dc)
            };
            let (dm_dm, ds_dm, dc_dm) = chain(&dv.dm_dm, &dv.ds_dm, &dv.dc_dm);
            let (dm_ds, ds_ds, dc_ds) = chain(&dv.dm_ds, &dv.ds_ds, &dv.dc_ds);
            let (dm_dp, ds_dp, dc_dp) = chain(&dv.dm_dp, &dv.ds_dp, &dv.dc_dp);
            ControllerDerivatives {
                dm_dm,
                ds_dm,
                dc_dm,
                dm_ds,
                ds_ds,
                dc_ds,
                dm_dp,
                ds_dp,
                dc_dp,
            }
        });
        Ok(ControllerMoments {
            mean: vec![mean],
            cov: Mat::from_fn(1, 1, |_, _| var),
            c,
            derivs,
        })
    }
}

fn data() -> Value {
    reference("nrontsis-pilco/policy_2s1a_H15_rbf10_n75.json")
}

/// The dynamics GPs: zero mean on Δx, or identity mean on x + Δx.
fn dynamics(data: &Value, mean: MeanKind) -> GpModel {
    let x = mat(&data["X"]);
    let mut y = mat(&data["Y"]);
    let hyp = &data["gp_hyp"];
    let ls = mat(&hyp["lengthscales"]); // E x D
    let sf2 = vector(&hyp["sf2"]);
    let sn2 = vector(&hyp["sn2"]);
    let (d, e) = (x.ncols(), y.ncols());
    if mean == MeanKind::Identity {
        for o in 0..e {
            for i in 0..x.nrows() {
                y[(i, o)] += x[(i, o)];
            }
        }
    }
    let hypers = (0..e)
        .map(|o| {
            let (a, b) = pilco::gp::fixed_mean_params(mean, o, d);
            OutputHyper {
                log_lengthscales: (0..d).map(|c| ls[(o, c)].ln()).collect(),
                log_signal_std: 0.5 * sf2[o].ln(),
                log_noise_std: 0.5 * sn2[o].ln(),
                mean_weights: a,
                mean_bias: b,
            }
        })
        .collect();
    GpModel::new(x, y, mean, hypers).unwrap()
}

fn controller(data: &Value) -> SinSquashed<RbfController> {
    let centres = mat(&data["ctrl_centers"]);
    let targets = mat(&data["ctrl_targets"]);
    let ls = mat(&data["ctrl_lengthscales"]); // 1 x D
    let log_ls = Mat::from_fn(ls.nrows(), ls.ncols(), |i, j| ls[(i, j)].ln());
    assert_eq!(data["controller_noise"].as_f64().unwrap(), 1e-4);
    SinSquashed {
        inner: RbfController::new(centres, targets, log_ls).unwrap(),
        a: data["max_action"].as_f64().unwrap(),
    }
}

fn cost(data: &Value) -> SaturatingCost {
    let t = vector(&data["target"]);
    SaturatingCost::new(Col::from_fn(t.len(), |i| t[i]), mat(&data["W"])).unwrap()
}

fn initial(data: &Value) -> GaussianInput {
    GaussianInput::new(vector(&data["m_init"]), mat(&data["S_init"]))
}

fn check(name: &str, ours: &Mat<f64>, theirs: &Mat<f64>, tol: f64) {
    let err = rel_err(ours, theirs);
    eprintln!("{name}: relative error {err:.3e}");
    assert!(err <= tol, "{name}: relative error {err:e} > {tol:e}");
}

/// Our gradient in nrontsis's order: centres (nc x D), targets (nc), length scales (D).
fn gradient_in_reference_order(ctrl: &RbfController, g: &[f64]) -> Vec<f64> {
    let (d, f, nc) = (ctrl.state_dim(), ctrl.action_dim(), ctrl.num_centres());
    assert_eq!(f, 1);
    let hp = d + 2;
    let mut out = Vec::new();
    for i in 0..nc {
        for c in 0..d {
            out.push(g[hp * f + i + nc * c]);
        }
    }
    for i in 0..nc {
        out.push(g[hp * f + nc * d + i]);
    }
    // ∂/∂log ℓ = ℓ ∂/∂ℓ, and ℓ = 1 here.
    let ls = ctrl.log_lengthscales();
    for c in 0..d {
        assert_eq!(ls[(0, c)], 0.0, "the comparison assumes ℓ = 1");
        out.push(g[c]);
    }
    out
}

fn reference_gradient(data: &Value) -> Vec<f64> {
    let g = &data["grad_initial"];
    let centres = mat(&g["centers"]);
    let mut out = Vec::new();
    for i in 0..centres.nrows() {
        for c in 0..centres.ncols() {
            out.push(centres[(i, c)]);
        }
    }
    out.extend(vector(&g["targets"]));
    out.extend(vector(&g["lengthscales"]));
    out
}

/// `(loss, gradient in the reference's order)` with `CostedStates::BeforePropagation`.
fn loss_and_gradient(gp: &GpModel, structure: PlantStructure) -> (f64, Vec<f64>) {
    let data = data();
    let h = data["horizon"].as_f64().unwrap() as usize;
    let ctrl = controller(&data);
    let theta = ctrl.params();
    let rbf = ctrl.inner.clone();
    let mut search = PolicySearch::with_plant(structure, gp, initial(&data), cost(&data), ctrl, h)
        .unwrap()
        .with_costed_states(CostedStates::BeforePropagation);
    let (j, g) = search.value_and_grad(&theta).unwrap();
    // The fixed log σ_f, log σ_n slots of the RBF parameters get no gradient.
    assert_eq!((g[2], g[3]), (0.0, 0.0));
    (j - h as f64, gradient_in_reference_order(&rbf, &g))
}

fn run(mean: MeanKind, structure: PlantStructure) {
    let data = data();
    let h = data["horizon"].as_f64().unwrap() as usize;
    let gp = dynamics(&data, mean);
    let (loss, g) = loss_and_gradient(&gp, structure.clone());
    check(
        &format!("{mean}: loss_initial"),
        &col(&[loss]),
        &col(&[data["loss_initial"].as_f64().unwrap()]),
        TOL_VALUE,
    );
    check(
        &format!("{mean}: grad_initial"),
        &col(&g),
        &col(&reference_gradient(&data)),
        TOL_GRAD,
    );

    let ctrl = controller(&data);
    let theta = ctrl.params();
    let mut search = PolicySearch::with_plant(structure, &gp, initial(&data), cost(&data), ctrl, h)
        .unwrap()
        .with_costed_states(CostedStates::Propagated);
    let j1 = search.value(&theta).unwrap();
    check(
        &format!("{mean}: saturating_cost_x1_to_xH_initial"),
        &col(&[j1]),
        &col(&[data["saturating_cost_x1_to_xH_initial"].as_f64().unwrap()]),
        TOL_VALUE,
    );
}

#[test]
fn difference_targets_reproduce_nrontsis() {
    run(MeanKind::Zero, PlantStructure::differences(2).unwrap());
}

#[test]
fn identity_mean_with_direct_targets_reproduces_nrontsis() {
    run(MeanKind::Identity, PlantStructure::direct(2).unwrap());
}

/// Reordering the training points of the dynamics GPs leaves the model
/// unchanged in exact arithmetic; the spread of the results over orderings
/// is the rounding floor of this fixture. Every ordering must reproduce the
/// reference within the tolerances, and the spread must be what the module
/// docs claim (above 5e-9 for the loss: a tolerance of 1e-8 could not be
/// met reliably).
#[test]
fn the_fixture_has_a_rounding_floor() {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let data = data();
    let base = dynamics(&data, MeanKind::Zero);
    let (n, d, e) = (base.n(), base.input_dim(), base.output_dim());
    let ref_loss = data["loss_initial"].as_f64().unwrap();
    let ref_grad = col(&reference_gradient(&data));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut losses = Vec::new();
    let mut grads = Vec::new();
    for _ in 0..6 {
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(&mut rng);
        let x = Mat::from_fn(n, d, |i, c| base.inputs()[(perm[i], c)]);
        let y = Mat::from_fn(n, e, |i, c| base.targets()[(perm[i], c)]);
        let gp = GpModel::new(x, y, MeanKind::Zero, base.hypers().to_vec()).unwrap();
        let (loss, g) = loss_and_gradient(&gp, PlantStructure::differences(2).unwrap());
        check(
            "reordered: loss",
            &col(&[loss]),
            &col(&[ref_loss]),
            TOL_VALUE,
        );
        check("reordered: gradient", &col(&g), &ref_grad, TOL_GRAD);
        losses.push(loss);
        grads.push(col(&g));
    }
    let spread_loss = losses
        .iter()
        .map(|l| (l - losses[0]).abs() / ref_loss.abs())
        .fold(0.0, f64::max);
    let spread_grad = grads
        .iter()
        .map(|g| rel_err(g, &grads[0]))
        .fold(0.0, f64::max);
    eprintln!("rounding floor: loss spread {spread_loss:.3e}, gradient spread {spread_grad:.3e}");
    assert!(spread_loss > 5e-9, "loss spread {spread_loss:e}");
}
