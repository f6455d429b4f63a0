//! Policy search on a learned dynamics model: the expected long-term cost
//! `J(θ)` of a controller's parameters and its quasi-Newton minimisation.
//!
//! [`PolicySearch`] owns the pieces (a [`Dynamics`] model, the initial state
//! distribution, a [`Cost`], a [`Controller`]) and the conventions (a
//! [`PlantStructure`] and a [`Horizon`]); [`PolicySearch::value`] and
//! [`PolicySearch::value_and_grad`] evaluate `J` and `dJ/dθ` by the
//! propagation of [`crate::propagate`] (the gradient by the reverse sweep of
//! [`crate::adjoint`] by default, or in forward mode: [`GradientMode`]),
//! and [`PolicySearch::optimise`]
//! minimises `J` with [`crate::optim::minimize`] (BFGS or L-BFGS, strong
//! Wolfe line search, evaluation and line-search budgets, back-off from
//! failed evaluations).
//!
//! ```text
//! let mut search = PolicySearch::new(&model, initial, cost, controller, 40)?
//!     .with_costed_states(CostedStates::Propagated);
//! let (theta, trace) = search.optimise(&theta0, &OptimOptions::default())?;
//! ```

use std::fmt;

use crate::controller::Controller;
use crate::cost::Cost;
use crate::gp::GaussianInput;
use crate::optim::{self, EvalFailure, Objective, OptimError, OptimOptions, Status, TraceEntry};
use crate::propagate::{
    CostedStates, Dynamics, Horizon, PlantStructure, Prediction, PropagateError, Propagator,
};

/// Errors of policy search.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PolicySearchError {
    /// Propagation or costing failed.
    #[error(transparent)]
    Propagate(#[from] PropagateError),
    /// A parameter vector of the wrong length.
    #[error("parameter vector has {got} entries, the controller has {expected}")]
    ParamLength {
        /// `Controller::num_params()`.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// The optimiser could not start (bad options, or `J` could not be
    /// evaluated at the starting point).
    #[error("policy optimisation could not start: {0}")]
    Optim(#[from] OptimError<PropagateError>),
}

/// How [`PolicySearch::value_and_grad`] (and the optimiser) computes `dJ/dθ`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum GradientMode {
    /// Forward mode: state tangents `dm_t/dθ`, `dS_t/dθ` carried along the
    /// horizon ([`Propagator::value`]); `O(D² P)` per step. The oracle.
    Forward,
    /// Reverse mode: one backward sweep of adjoints through the cost, the
    /// dynamics model, the joint Gaussian and the controller
    /// ([`Propagator::value_adjoint`]). Same result to rounding, much faster
    /// for large `D` and `P`.
    #[default]
    Adjoint,
}

/// The record of one [`PolicySearch::optimise`] run.
#[derive(Debug, Clone)]
pub struct PolicyTrace {
    /// One entry for the start and one per line search: `J`, `‖∇J‖_∞`,
    /// evaluations so far, wall time.
    pub entries: Vec<TraceEntry>,
    /// Why the optimiser stopped.
    pub status: Status,
    /// Line searches done.
    pub iterations: usize,
    /// Evaluations of `J` and `∇J` (failed ones included).
    pub evals: usize,
    /// Evaluations that failed and were backed off.
    pub failed_evals: usize,
    /// The most recent evaluation failure, if any.
    pub last_failure: Option<String>,
    /// `J` at the start.
    pub initial_value: f64,
    /// `J` at the returned parameters.
    pub final_value: f64,
    /// Wall time of the run.
    pub elapsed_secs: f64,
}

impl PolicyTrace {
    /// `J` after each iteration (the start first).
    pub fn values(&self) -> Vec<f64> {
        self.entries.iter().map(|e| e.f).collect()
    }
}

/// Policy search: `J(θ) = Σ_t γ^t E[c(x_t)]` of a controller on a dynamics
/// model, its gradient, and its minimisation.
///
/// Defaults: [`PlantStructure::direct`] (the model predicts the next state,
/// the controller sees the state), every state `x_0 .. x_H` costed
/// ([`CostedStates::All`], DESIGN.md), no discount, gradients by the
/// reverse sweep ([`GradientMode::Adjoint`]).
pub struct PolicySearch<Dy, Co, Ct> {
    dynamics: Dy,
    initial: GaussianInput,
    cost: Co,
    controller: Ct,
    structure: PlantStructure,
    horizon: Horizon,
    gradient_mode: GradientMode,
    threads: usize,
}

impl<Dy, Co, Ct> fmt::Debug for PolicySearch<Dy, Co, Ct> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PolicySearch")
            .field("initial", &self.initial)
            .field("structure", &self.structure)
            .field("horizon", &self.horizon)
            .field("gradient_mode", &self.gradient_mode)
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

impl<Dy, Co, Ct> PolicySearch<Dy, Co, Ct>
where
    Dy: Dynamics,
    Co: Cost,
    Ct: Controller,
{
    /// Policy search over `horizon` steps from `initial`, with the direct
    /// plant structure ([`PlantStructure::direct`]). Sizes are checked here.
    pub fn new(
        dynamics: Dy,
        initial: GaussianInput,
        cost: Co,
        controller: Ct,
        horizon: usize,
    ) -> Result<Self, PolicySearchError> {
        let structure = PlantStructure::direct(initial.mean.len())?;
        Self::with_plant(structure, dynamics, initial, cost, controller, horizon)
    }

    /// As [`PolicySearch::new`] with the plant wired by `structure`
    /// (angles, policy and model inputs, difference targets).
    pub fn with_plant(
        structure: PlantStructure,
        dynamics: Dy,
        initial: GaussianInput,
        cost: Co,
        controller: Ct,
        horizon: usize,
    ) -> Result<Self, PolicySearchError> {
        let search = Self {
            dynamics,
            initial,
            cost,
            controller,
            structure,
            horizon: Horizon::new(horizon),
            gradient_mode: GradientMode::default(),
            threads: 1,
        };
        search.check()?;
        Ok(search)
    }

    fn check(&self) -> Result<(), PolicySearchError> {
        let d = self.structure.state_dim();
        if self.initial.mean.len() != d {
            return Err(PropagateError::Dimension(format!(
                "initial mean of length {} for a plant of state dimension {d}",
                self.initial.mean.len()
            ))
            .into());
        }
        if self.cost.dim() != d {
            return Err(PropagateError::Dimension(format!(
                "the cost is on {} dimensions, the state has {d}",
                self.cost.dim()
            ))
            .into());
        }
        self.horizon.validate()?;
        Propagator::new(&self.structure, &self.dynamics, &self.controller)?;
        Ok(())
    }

    /// Cost the states `costed`.
    pub fn with_costed_states(mut self, costed: CostedStates) -> Self {
        self.horizon.costed = costed;
        self
    }

    /// Weight `x_t` by `discount^t` (in `(0, 1]`).
    pub fn with_discount(mut self, discount: f64) -> Result<Self, PolicySearchError> {
        self.horizon.discount = discount;
        self.check()?;
        Ok(self)
    }

    /// Compute `dJ/dθ` by `mode`.
    pub fn with_gradient_mode(mut self, mode: GradientMode) -> Self {
        self.gradient_mode = mode;
        self
    }

    /// Change how `dJ/dθ` is computed.
    pub fn set_gradient_mode(&mut self, mode: GradientMode) {
        self.gradient_mode = mode;
    }

    /// The thread count of [`Self::with_threads`].
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Spread each dynamics-model call of the reverse sweep over up to
    /// `threads` threads (see [`Propagator::with_threads`]; 1, the default,
    /// uses none). Same results for every thread count.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// As [`Self::with_threads`], in place.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// How `dJ/dθ` is computed.
    pub fn gradient_mode(&self) -> GradientMode {
        self.gradient_mode
    }

    /// The horizon and costing convention.
    pub fn horizon(&self) -> &Horizon {
        &self.horizon
    }
    /// The plant structure.
    pub fn structure(&self) -> &PlantStructure {
        &self.structure
    }
    /// The controller (with the parameters of the last evaluation).
    pub fn controller(&self) -> &Ct {
        &self.controller
    }
    /// The dynamics model.
    pub fn dynamics(&self) -> &Dy {
        &self.dynamics
    }
    /// The cost.
    pub fn cost(&self) -> &Co {
        &self.cost
    }
    /// The initial state distribution.
    pub fn initial(&self) -> &GaussianInput {
        &self.initial
    }
    /// Give back the controller.
    pub fn into_controller(self) -> Ct {
        self.controller
    }
    /// Number of policy parameters.
    pub fn num_params(&self) -> usize {
        self.controller.num_params()
    }

    fn predict(&mut self, theta: &[f64], gradient: bool) -> Result<Prediction, PropagateError> {
        let p = self.controller.num_params();
        if theta.len() != p {
            return Err(PropagateError::Dimension(format!(
                "parameter vector has {} entries, the controller has {p}",
                theta.len()
            )));
        }
        self.controller.set_params(theta)?;
        let prop = Propagator::new(&self.structure, &self.dynamics, &self.controller)?
            .with_threads(self.threads);
        match (gradient, self.gradient_mode) {
            (true, GradientMode::Adjoint) => {
                prop.value_adjoint(&self.initial, &self.horizon, &self.cost)
            }
            _ => prop.value(&self.initial, &self.horizon, &self.cost, gradient),
        }
    }

    fn check_len(&self, theta: &[f64]) -> Result<(), PolicySearchError> {
        let expected = self.controller.num_params();
        if theta.len() != expected {
            return Err(PolicySearchError::ParamLength {
                expected,
                got: theta.len(),
            });
        }
        Ok(())
    }

    /// `J(θ)`.
    pub fn value(&mut self, theta: &[f64]) -> Result<f64, PolicySearchError> {
        self.check_len(theta)?;
        Ok(self.predict(theta, false)?.value)
    }

    /// `J(θ)` and `dJ/dθ`.
    pub fn value_and_grad(&mut self, theta: &[f64]) -> Result<(f64, Vec<f64>), PolicySearchError> {
        self.check_len(theta)?;
        let pred = self.predict(theta, true)?;
        let grad = pred.gradient.ok_or_else(|| {
            PropagateError::Dimension("the propagation returned no gradient".into())
        })?;
        Ok((pred.value, grad))
    }

    /// The predicted trajectory `x_0 .. x_H` and expected costs at `θ`
    /// (no gradient).
    pub fn predict_trajectory(&mut self, theta: &[f64]) -> Result<Prediction, PolicySearchError> {
        self.check_len(theta)?;
        Ok(self.predict(theta, false)?)
    }

    /// Minimise `J` from `theta0`. Returns the best parameters found (also
    /// left in the controller) and the trace. Fails only if the optimiser
    /// cannot start; budgets running out and failed evaluations are
    /// reported in [`PolicyTrace::status`].
    pub fn optimise(
        &mut self,
        theta0: &[f64],
        opts: &OptimOptions,
    ) -> Result<(Vec<f64>, PolicyTrace), PolicySearchError> {
        self.check_len(theta0)?;
        let res = {
            let mut obj = SearchObjective { search: self };
            optim::minimize(&mut obj, theta0, opts)?
        };
        self.controller
            .set_params(&res.x)
            .map_err(PropagateError::from)?;
        let trace = PolicyTrace {
            initial_value: res.trace.first().map_or(res.f, |e| e.f),
            final_value: res.f,
            entries: res.trace,
            status: res.status,
            iterations: res.iterations,
            evals: res.evals,
            failed_evals: res.failed_evals,
            last_failure: res.last_failure.as_ref().map(describe_failure),
            elapsed_secs: res.elapsed_secs,
        };
        Ok((res.x, trace))
    }
}

fn describe_failure(f: &EvalFailure<PropagateError>) -> String {
    f.to_string()
}

/// `J` and `∇J` as an [`Objective`] of the optimiser.
struct SearchObjective<'a, Dy, Co, Ct> {
    search: &'a mut PolicySearch<Dy, Co, Ct>,
}

impl<Dy, Co, Ct> Objective for SearchObjective<'_, Dy, Co, Ct>
where
    Dy: Dynamics,
    Co: Cost,
    Ct: Controller,
{
    type Error = PropagateError;

    fn dim(&self) -> usize {
        self.search.controller.num_params()
    }

    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, PropagateError> {
        let pred = self.search.predict(x, true)?;
        let g = pred.gradient.ok_or_else(|| {
            PropagateError::Dimension("the propagation returned no gradient".into())
        })?;
        grad.copy_from_slice(&g);
        Ok(pred.value)
    }
}
