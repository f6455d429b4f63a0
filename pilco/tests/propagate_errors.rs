//! Typed errors of propagation and policy search, and the optimiser's
//! back-off from failed evaluations inside `PolicySearch::optimise`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use faer::{Col, Mat, MatRef};
use pilco::controller::{Controller, ControllerError, ControllerMoments, LinearController};
use pilco::cost::SaturatingCost;
use pilco::gp::{GaussianInput, GpModel, MeanKind, OutputHyper};
use pilco::optim::{OptimError, OptimOptions};
use pilco::policy_search::{PolicySearch, PolicySearchError};
use pilco::propagate::{
    CostedStates, Horizon, PlantSpec, PlantStructure, PropagateError, Propagator,
};

/// A linear-mean GP `x' = 0.9 x + 0.5 u` (kernel switched off) on D states, F actions.
fn linear_gp(d: usize, f: usize) -> GpModel {
    let n = 6;
    let x = Mat::from_fn(n, d + f, |i, c| ((i * 7 + c * 3) % 5) as f64 * 0.3 - 0.6);
    let y = Mat::from_fn(n, d, |i, e| 0.9 * x[(i, e)] + 0.5 * x[(i, d)]);
    let hypers = (0..d)
        .map(|e| OutputHyper {
            log_lengthscales: vec![0.0; d + f],
            log_signal_std: -30.0,
            log_noise_std: -2.0,
            mean_weights: (0..d + f)
                .map(|c| {
                    if c == e {
                        0.9
                    } else if c == d {
                        0.5
                    } else {
                        0.0
                    }
                })
                .collect(),
            mean_bias: 0.0,
        })
        .collect();
    GpModel::new(x, y, MeanKind::Linear, hypers).unwrap()
}

fn cost(d: usize) -> SaturatingCost {
    SaturatingCost::new(Col::zeros(d), Mat::<f64>::identity(d, d)).unwrap()
}

fn initial(d: usize) -> GaussianInput {
    GaussianInput::new(
        vec![1.0; d],
        Mat::from_fn(d, d, |i, j| if i == j { 0.01 } else { 0.0 }),
    )
}

#[test]
fn plant_structures_are_checked() {
    let bad = |spec: PlantSpec| PlantStructure::new(2, spec).unwrap_err();
    assert!(matches!(
        bad(PlantSpec {
            angles: vec![2],
            ..PlantSpec::default()
        }),
        PropagateError::Structure(_)
    ));
    assert!(matches!(
        bad(PlantSpec {
            policy_inputs: Some(vec![0, 0]),
            ..PlantSpec::default()
        }),
        PropagateError::Structure(_)
    ));
    assert!(matches!(
        bad(PlantSpec {
            policy_inputs: Some(vec![]),
            ..PlantSpec::default()
        }),
        PropagateError::Structure(_)
    ));
    // Index 3 exists only once an angle adds [sin, cos].
    assert!(matches!(
        bad(PlantSpec {
            dynamics_inputs: Some(vec![0, 3]),
            ..PlantSpec::default()
        }),
        PropagateError::Structure(_)
    ));
    let ok = PlantStructure::new(
        2,
        PlantSpec {
            angles: vec![1],
            dynamics_inputs: Some(vec![0, 3]),
            difference_targets: vec![0, 1],
            ..PlantSpec::default()
        },
    )
    .unwrap();
    assert_eq!(ok.augmented_dim(), 4);
    let z = ok.augment(&[0.5, 0.3]).unwrap();
    assert_eq!(z, vec![0.5, 0.3, 0.3f64.sin(), 0.3f64.cos()]);
    assert_eq!(
        ok.dynamics_input(&[0.5, 0.3], &[2.0]).unwrap(),
        vec![0.5, 0.3f64.cos(), 2.0]
    );
    assert_eq!(
        ok.training_target(&[1.0, 2.0], &[1.5, 1.0]).unwrap(),
        vec![0.5, -1.0]
    );
    assert_eq!(
        ok.next_state(&[1.0, 2.0], &[0.5, -1.0]).unwrap(),
        vec![1.5, 1.0]
    );
    assert!(matches!(
        bad(PlantSpec {
            difference_targets: vec![5],
            ..PlantSpec::default()
        }),
        PropagateError::Structure(_)
    ));
    assert!(matches!(
        PlantStructure::direct(0),
        Err(PropagateError::Structure(_))
    ));
}

#[test]
fn mismatched_parts_are_dimension_errors() {
    let gp = linear_gp(2, 1);
    let st = PlantStructure::direct(2).unwrap();
    let wrong_ctrl = LinearController::zeros(3, 1).unwrap();
    assert!(matches!(
        Propagator::new(&st, &gp, &wrong_ctrl),
        Err(PropagateError::Dimension(_))
    ));
    let two_actions = LinearController::zeros(2, 2).unwrap();
    assert!(matches!(
        Propagator::new(&st, &gp, &two_actions),
        Err(PropagateError::Dimension(_))
    ));
    let ctrl = LinearController::zeros(2, 1).unwrap();
    let err = PolicySearch::new(&gp, initial(2), cost(3), ctrl.clone(), 5).unwrap_err();
    assert!(matches!(
        err,
        PolicySearchError::Propagate(PropagateError::Dimension(_))
    ));
    let err = PolicySearch::new(&gp, initial(3), cost(2), ctrl.clone(), 5).unwrap_err();
    assert!(matches!(
        err,
        PolicySearchError::Propagate(PropagateError::Dimension(_))
    ));
    let prop = Propagator::new(&st, &gp, &ctrl).unwrap();
    assert!(matches!(
        prop.step(&[0.0; 3], Mat::<f64>::identity(3, 3).as_ref(), false),
        Err(PropagateError::Dimension(_))
    ));
    assert!(matches!(
        prop.step(&[f64::NAN, 0.0], Mat::<f64>::identity(2, 2).as_ref(), false),
        Err(PropagateError::NonFinite(_))
    ));
}

#[test]
fn bad_parameters_and_options_are_reported() {
    let gp = linear_gp(2, 1);
    let ctrl = LinearController::zeros(2, 1).unwrap();
    let mut search = PolicySearch::new(&gp, initial(2), cost(2), ctrl, 5).unwrap();
    assert_eq!(search.num_params(), 3);
    assert_eq!(
        search.value(&[0.0; 2]).unwrap_err(),
        PolicySearchError::ParamLength {
            expected: 3,
            got: 2
        }
    );
    assert!(matches!(
        search.value(&[0.0, f64::NAN, 0.0]).unwrap_err(),
        PolicySearchError::Propagate(PropagateError::Controller(ControllerError::NonFinite(_)))
    ));
    let opts = OptimOptions {
        max_evals: 0,
        ..OptimOptions::default()
    };
    assert!(matches!(
        search.optimise(&[0.0; 3], &opts).unwrap_err(),
        PolicySearchError::Optim(OptimError::Options(_))
    ));
    assert!(matches!(
        search
            .optimise(&[0.0, f64::INFINITY, 0.0], &OptimOptions::default())
            .unwrap_err(),
        PolicySearchError::Optim(OptimError::InitialEvaluation(_))
    ));
    let gp = linear_gp(2, 1);
    let err = PolicySearch::new(
        &gp,
        initial(2),
        cost(2),
        LinearController::zeros(2, 1).unwrap(),
        5,
    )
    .unwrap()
    .with_discount(1.5)
    .unwrap_err();
    assert!(matches!(
        err,
        PolicySearchError::Propagate(PropagateError::InvalidOptions(_))
    ));
}

#[test]
fn failures_inside_the_horizon_name_their_step() {
    let gp = linear_gp(2, 1);
    let st = PlantStructure::direct(2).unwrap();
    let ctrl = LinearController::zeros(2, 1).unwrap();
    let prop = Propagator::new(&st, &gp, &ctrl).unwrap();
    // A negative variance: the GP rejects its input at the first propagation.
    let bad = GaussianInput::new(
        vec![0.0, 0.0],
        Mat::from_fn(2, 2, |i, j| if i == j { -1.0 } else { 0.0 }),
    );
    let horizon = Horizon {
        costed: CostedStates::Propagated,
        ..Horizon::new(4)
    };
    let err = prop.value(&bad, &horizon, &cost(2), true).unwrap_err();
    match &err {
        PropagateError::AtStep { step, source } => {
            assert_eq!(*step, 0);
            assert!(
                matches!(**source, PropagateError::Dynamics(_)),
                "{source:?}"
            );
        }
        other => panic!("unexpected {other:?}"),
    }
    assert!(
        err.to_string()
            .starts_with("at time step 0: dynamics model failed"),
        "{err}"
    );
}

/// A linear controller that refuses to be evaluated with a gain above 1:
/// the objective's optimum lies beyond, so the line search runs into
/// failures and must back off.
#[derive(Debug, Clone)]
struct Bounded(LinearController);

impl Controller for Bounded {
    fn state_dim(&self) -> usize {
        self.0.state_dim()
    }
    fn action_dim(&self) -> usize {
        self.0.action_dim()
    }
    fn num_params(&self) -> usize {
        self.0.num_params()
    }
    fn params(&self) -> Vec<f64> {
        self.0.params()
    }
    fn set_params(&mut self, p: &[f64]) -> Result<(), ControllerError> {
        self.0.set_params(p)
    }
    fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        self.0.action(x)
    }
    fn moments(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<ControllerMoments, ControllerError> {
        if self.0.params().iter().any(|p| p.abs() > 1.0) {
            return Err(ControllerError::Numerical("gain above 1".into()));
        }
        self.0.moments(m, s, derivatives)
    }
}

#[test]
fn optimisation_backs_off_from_failed_evaluations() {
    let gp = linear_gp(1, 1);
    let ctrl = Bounded(LinearController::zeros(1, 1).unwrap());
    let mut search = PolicySearch::new(&gp, initial(1), cost(1), ctrl, 10).unwrap();
    let theta0 = vec![0.0, 0.0];
    let j0 = search.value(&theta0).unwrap();
    let opts = OptimOptions {
        max_iters: 30,
        max_step: 10.0,
        ..OptimOptions::default()
    };
    let (theta, trace) = search.optimise(&theta0, &opts).unwrap();
    eprintln!(
        "J {j0:.4} -> {:.4}, θ = {theta:?}, {} failed of {} evaluations, {}",
        trace.final_value, trace.failed_evals, trace.evals, trace.status
    );
    assert!(
        trace.failed_evals > 0,
        "no evaluation failed: the test does not test the back-off"
    );
    assert!(trace
        .last_failure
        .as_deref()
        .is_some_and(|f| f.contains("gain above 1")));
    assert!(trace.final_value < j0);
    assert!(theta.iter().all(|p| p.abs() <= 1.0));
    assert_eq!(search.controller().params(), theta);
}
