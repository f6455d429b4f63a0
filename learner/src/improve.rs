//! One learning iteration, pure computation: train the dynamics GP on all
//! transitions, then optimise the policy on the model.
//!
//! * **Model**: [`pilco::gp::train::train`] with the configured prior mean
//!   (linear by default), inputs `x̃ = (x, u)`, targets `x'` (the GP predicts
//!   the next state; with a zero mean that is PILCO's direct targets, with
//!   the identity mean its difference targets).
//! * **Policy**: a [`Squashed`] RBF network (PILCO's `congp`) or linear
//!   controller, optimised on the model by
//!   [`pilco::policy_search::PolicySearch`]: `J(θ) = Σ_{t=0}^{H} E[c(x_t)]`
//!   from the start distribution `N(start_mean, diag(start_std²))` with
//!   analytic `∇J`, BFGS with a strong-Wolfe line search. The first
//!   iteration starts from a random controller (RBF centres drawn from the
//!   observed states, pseudo targets `N(0, init_target_std²)`, length scales
//!   the data's state standard deviations unless configured); later
//!   iterations warm-start from the previous policy, as PILCO does.
//!   `restarts` adds runs from fresh random controllers (and
//!   `first_restarts` more where there is no previous policy); the lowest
//!   `J` wins. A start whose policy search fails is skipped with a warning
//!   (and counted in the status); the iteration fails only if all do.
//!
//! Everything is seeded by the caller, and the maths gives the same bits
//! for any `threads` count, so the same data and seeds give bit-identical
//! policies.

use crate::dataset::Dataset;
use crate::experiment::{ControllerChoice, CostSpec, Experiment, SparseSpec};
use faer::{Col, Mat};
use pilco::controller::{
    Controller as PilcoController, ControllerError, LinearController, RbfController, Squashed,
};
use pilco::cost::{Cost, CostError, CostMoments, SaturatingCost, SaturatingSum};
use pilco::gp::sparse::train::{train_sparse, SparseTrainOptions};
use pilco::gp::train::{train, TrainOptions};
use pilco::gp::{DynamicsModel, GaussianInput, GpError, MeanKind};
use pilco::optim::{minimize, Objective, OptimOptions};
use pilco::propagate::{AugmentedCost, PropagateError};
use policy_wire::Controller;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use search::Search;
use std::time::Instant;
use thiserror::Error;

/// Why a learning iteration failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ImproveError {
    /// GP training failed.
    #[error("training the dynamics model on {n} transitions: {source}")]
    Train {
        /// Transitions.
        n: usize,
        /// pilco's error.
        #[source]
        source: GpError,
    },
    /// The controller could not be built.
    #[error("building the controller: {0}")]
    Controller(#[from] ControllerError),
    /// The cost could not be built.
    #[error("building the cost: {0}")]
    Cost(#[from] CostError),
    /// The angle-wrapped cost could not be built.
    #[error("building the angle-wrapped cost: {0}")]
    WrappedCost(#[from] PropagateError),
    /// Policy search could not start or evaluate.
    #[error("policy search: {0}")]
    Search(SearchFailure),
}

/// The learner's settings for every iteration, built once from the experiment.
#[derive(Debug, Clone)]
pub struct LearnConfig {
    /// Prior mean of the GP.
    pub mean: MeanKind,
    /// GP training options (the seed is set per iteration).
    pub train: TrainOptions,
    /// When and how to train the FITC sparse model instead of the full GP
    /// (`[model] sparse`); `None`: always the full GP.
    pub sparse: Option<SparseSpec>,
    /// Controller family.
    pub controller: ControllerChoice,
    /// RBF centres.
    pub centres: usize,
    /// Initial RBF length scales (None: the data's state std).
    pub init_lengthscales: Option<Vec<f64>>,
    /// Std of the initial pseudo targets.
    pub init_target_std: f64,
    /// Optimiser options of one run.
    pub optim: OptimOptions,
    /// Extra random restarts.
    pub restarts: usize,
    /// More extra random restarts when there is no previous policy.
    pub first_restarts: usize,
    /// Threads for the dynamics model's output pairs (same results for any
    /// count).
    pub threads: usize,
    /// Horizon `H`.
    pub horizon: usize,
    /// Start state distribution.
    pub initial: GaussianInput,
    /// Immediate cost.
    pub cost: LearnCost,
    /// Squashing bounds.
    pub u_max: Vec<f64>,
}

impl LearnConfig {
    /// The settings of an (already validated) experiment.
    pub fn from_experiment(exp: &Experiment) -> Result<Self, ImproveError> {
        let d = exp.state_dim();
        let mut cov = Mat::<f64>::zeros(d, d);
        for (i, s) in exp.task.start_std.iter().enumerate() {
            cov[(i, i)] = s * s;
        }
        let train = TrainOptions {
            restarts: exp.model.train_restarts,
            max_line_searches: exp.model.train_line_searches,
            max_evals: exp.model.train_line_searches.saturating_mul(10),
            mean_prior_scale: exp.model.mean_prior_scale,
            noise_std_min: exp.model.noise_std_min.clone().unwrap_or_default(),
            ..TrainOptions::default()
        };
        let optim = OptimOptions {
            max_iters: exp.policy.max_line_searches,
            max_evals: exp.policy.max_evals,
            ..OptimOptions::default()
        };
        Ok(LearnConfig {
            mean: exp.model.mean.kind(),
            train,
            sparse: exp.model.sparse.clone(),
            controller: exp.policy.controller,
            centres: exp.policy.centres,
            init_lengthscales: exp.policy.init_lengthscales.clone(),
            init_target_std: exp.policy.init_target_std,
            optim,
            restarts: exp.policy.restarts,
            first_restarts: exp.policy.first_restarts,
            threads: exp.policy.threads,
            horizon: exp.protocol.horizon as usize,
            initial: GaussianInput::new(exp.task.start_mean.clone(), cov),
            cost: LearnCost::new(&exp.cost)?,
            u_max: exp.task.action_max.clone(),
        })
    }
}

/// The immediate cost the policy is optimised for: the experiment's sum of
/// saturating costs, seen through the angle augmentation when angles wrap
/// (see [`CostSpec`]).
#[derive(Debug, Clone)]
pub enum LearnCost {
    /// No wrapped angles.
    Plain(SaturatingSum),
    /// A sum on the angle-augmented state `[x, sin x_a, cos x_a, …]`.
    Wrapped(AugmentedCost<SaturatingSum>),
}

impl LearnCost {
    /// The cost of a (validated) `[cost]` section.
    pub fn new(spec: &CostSpec) -> Result<Self, ImproveError> {
        let d = spec.target.len();
        let angles = &spec.wrap_angles;
        let aug = d + 2 * angles.len();
        // Augmented target: the state's, then (sin g_a, cos g_a) per angle.
        let mut target = spec.target.clone();
        for &a in angles {
            target.push(spec.target[a].sin());
            target.push(spec.target[a].cos());
        }
        let mut terms = Vec::new();
        for w in spec.weights.terms() {
            let mut diag = w.to_vec();
            for &a in angles {
                // The chord replaces the raw angle error in this term.
                diag.push(w[a]);
                diag.push(w[a]);
                diag[a] = 0.0;
            }
            let weight = Mat::from_fn(aug, aug, |i, j| if i == j { diag[i] } else { 0.0 });
            terms.push(SaturatingCost::new(
                Col::from_fn(aug, |i| target[i]),
                weight,
            )?);
        }
        let sum = SaturatingSum::new(terms)?;
        if angles.is_empty() {
            Ok(LearnCost::Plain(sum))
        } else {
            Ok(LearnCost::Wrapped(AugmentedCost::new(
                d,
                angles.clone(),
                sum,
            )?))
        }
    }

    fn inner(&self) -> &dyn Cost {
        match self {
            LearnCost::Plain(c) => c,
            LearnCost::Wrapped(c) => c,
        }
    }
}

impl Cost for LearnCost {
    fn dim(&self) -> usize {
        self.inner().dim()
    }
    fn value(&self, x: faer::ColRef<'_, f64>) -> Result<f64, CostError> {
        self.inner().value(x)
    }
    fn expected(
        &self,
        m: faer::ColRef<'_, f64>,
        s: faer::MatRef<'_, f64>,
    ) -> Result<CostMoments, CostError> {
        self.inner().expected(m, s)
    }
}

/// What the caller hears while an iteration runs.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Progress {
    /// GP training started.
    Training,
    /// GP trained.
    Trained {
        /// Total negative log marginal likelihood over the outputs.
        nlml: f64,
    },
    /// One more evaluation of `J` and `∇J`.
    Optimising {
        /// Optimisation run (0: warm start or first random start).
        start: usize,
        /// Evaluations in this run so far.
        evals: usize,
        /// Lowest `J` of this run so far.
        best_j: f64,
    },
}

/// The outcome of one iteration.
#[derive(Debug, Clone)]
pub struct Improvement {
    /// The optimised controller.
    pub controller: Controller,
    /// Predicted `J` at the optimum.
    pub predicted_j: f64,
    /// Predicted `J` of the starting controller of the winning run.
    pub initial_j: f64,
    /// Total nlml of the trained model (FITC's for the sparse model).
    pub nlml: f64,
    /// Which model was trained: `"full"` or `"sparse"` (FITC).
    pub model_kind: &'static str,
    /// Inducing inputs of the sparse model (`None` for the full GP).
    pub inducing: Option<usize>,
    /// Transitions trained on.
    pub transitions: usize,
    /// Seconds spent training.
    pub train_secs: f64,
    /// Seconds spent optimising.
    pub optimise_secs: f64,
    /// Evaluations of `J` over all runs.
    pub evals: usize,
    /// Line searches of the winning run.
    pub iterations: usize,
    /// Why the winning run stopped.
    pub status: String,
    /// Predicted state means `m_0 .. m_H` of the optimised policy.
    pub predicted_means: Vec<Vec<f64>>,
    /// Predicted state covariances `S_0 .. S_H` of the optimised policy,
    /// each row-major (`D²` long).
    pub predicted_covariances: Vec<Vec<f64>>,
}

impl Improvement {
    /// Which model was trained, for status lines and summaries:
    /// `"full GP"`, `"sparse GP (FITC, M = 200)"`, or `"no model"`.
    pub fn model_description(&self) -> String {
        let inducing = self.inducing.and_then(|m| u32::try_from(m).ok());
        match self.model_kind {
            "sparse" => bus::ModelKind::Sparse.describe(inducing),
            "full" => bus::ModelKind::Full.describe(None),
            other => format!("{other} model"),
        }
    }

    /// What the model predicts for the optimised policy, as the learner
    /// publishes it on `pilco/<run>/prediction` with the policy of version
    /// `policy_version`, learned for episode `episode`; `None` when there is
    /// no prediction (a failed iteration) or its numbers are not finite.
    pub fn prediction(&self, policy_version: u64, episode: u32) -> Option<bus::PredictionMsg> {
        if self.predicted_means.is_empty() {
            return None;
        }
        let model = match self.model_kind {
            "sparse" => bus::ModelKind::Sparse,
            "full" => bus::ModelKind::Full,
            _ => return None,
        };
        let msg = bus::PredictionMsg {
            policy_version,
            episode: u64::from(episode),
            model,
            inducing: match model {
                bus::ModelKind::Sparse => self.inducing.and_then(|m| u32::try_from(m).ok()),
                _ => None,
            },
            transitions: self.transitions as u64,
            predicted_j: self.predicted_j,
            nlml: self.nlml,
            means: self.predicted_means.clone(),
            covariances: self.predicted_covariances.clone(),
        };
        use bus::Message as _;
        msg.validate(&bus::Dims::ANY).ok().map(|()| msg)
    }

    /// The record of an iteration that failed with `reason` and kept
    /// `controller` (the previous policy): no prediction, no timings.
    pub fn kept(controller: Controller, transitions: usize, reason: &ImproveError) -> Self {
        Improvement {
            controller,
            predicted_j: f64::NAN,
            initial_j: f64::NAN,
            nlml: f64::NAN,
            model_kind: "none",
            inducing: None,
            transitions,
            train_secs: 0.0,
            optimise_secs: 0.0,
            evals: 0,
            iterations: 0,
            status: format!("failed, previous policy kept: {reason}"),
            predicted_means: Vec::new(),
            predicted_covariances: Vec::new(),
        }
    }
}

fn random_controller(
    config: &LearnConfig,
    data: &Dataset,
    rng: &mut ChaCha8Rng,
) -> Result<Controller, ImproveError> {
    let d = data.state_dim();
    let f = config.u_max.len();
    match config.controller {
        ControllerChoice::Rbf => {
            let nc = config.centres;
            let states: Vec<&[f64]> = data.states().collect();
            let centres = Mat::from_fn(nc, d, |_, _| 0.0);
            let mut centres = centres;
            for i in 0..nc {
                let pick = states[rng.gen_range(0..states.len())];
                for j in 0..d {
                    centres[(i, j)] = pick[j];
                }
            }
            let mut targets = Mat::<f64>::zeros(nc, f);
            for i in 0..nc {
                for a in 0..f {
                    let z: f64 = rng.sample(StandardNormal);
                    targets[(i, a)] = config.init_target_std * z;
                }
            }
            let ls = config
                .init_lengthscales
                .clone()
                .unwrap_or_else(|| data.state_std());
            let log_ls = Mat::from_fn(f, d, |_, j| ls[j].ln());
            let rbf = RbfController::new(centres, targets, log_ls)?;
            Ok(Controller::Rbf(Squashed::new(rbf, config.u_max.clone())?))
        }
        ControllerChoice::Linear => {
            let std = data.state_std();
            let w = Mat::from_fn(f, d, |_, j| {
                let z: f64 = rng.sample(StandardNormal);
                config.init_target_std * z / std[j]
            });
            let lin = LinearController::new(w, vec![0.0; f])?;
            Ok(Controller::Linear(Squashed::new(
                lin,
                config.u_max.clone(),
            )?))
        }
    }
}

/// `J` and `∇J` of a [`Search`], reporting each evaluation.
struct Reporting<'a, 'b, C: PilcoController> {
    search: &'a mut Search<'b, C>,
    start: usize,
    evals: usize,
    best_j: f64,
    progress: &'a mut dyn FnMut(Progress),
}

/// An evaluation failure of policy search (any error, as text).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SearchFailure(pub String);

impl std::fmt::Display for SearchFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl<C: PilcoController> Objective for Reporting<'_, '_, C> {
    type Error = SearchFailure;
    fn dim(&self) -> usize {
        self.search.num_params()
    }
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, SearchFailure> {
        let (j, g) = self.search.value_and_grad(x)?;
        grad.copy_from_slice(&g);
        self.evals += 1;
        if j < self.best_j {
            self.best_j = j;
        }
        (self.progress)(Progress::Optimising {
            start: self.start,
            evals: self.evals,
            best_j: self.best_j,
        });
        Ok(j)
    }
}

struct RunOutcome {
    theta: Vec<f64>,
    j: f64,
    initial_j: f64,
    evals: usize,
    iterations: usize,
    status: String,
    means: Vec<Vec<f64>>,
    covariances: Vec<Vec<f64>>,
}

fn optimise_one<C: PilcoController>(
    config: &LearnConfig,
    model: &DynamicsModel,
    controller: C,
    start: usize,
    progress: &mut dyn FnMut(Progress),
) -> Result<(RunOutcome, C), ImproveError> {
    let theta0 = controller.params();
    let mut search = Search::new(model, config, controller).map_err(ImproveError::Search)?;
    let result = {
        let mut objective = Reporting {
            search: &mut search,
            start,
            evals: 0,
            best_j: f64::INFINITY,
            progress,
        };
        minimize(&mut objective, &theta0, &config.optim)
            .map_err(|e| ImproveError::Search(SearchFailure(e.to_string())))?
    };
    let (means, covariances) = search.trajectory(&result.x).map_err(ImproveError::Search)?;
    let controller = search.into_controller();
    Ok((
        RunOutcome {
            initial_j: result.trace.first().map_or(result.f, |t| t.f),
            theta: result.x,
            j: result.f,
            evals: result.evals,
            iterations: result.iterations,
            status: result.status.to_string(),
            means,
            covariances,
        },
        controller,
    ))
}

fn optimise_any(
    config: &LearnConfig,
    model: &DynamicsModel,
    controller: Controller,
    start: usize,
    progress: &mut dyn FnMut(Progress),
) -> Result<(RunOutcome, Controller), ImproveError> {
    match controller {
        Controller::Rbf(c) => {
            let (out, mut c) = optimise_one(config, model, c, start, progress)?;
            c.set_params(&out.theta)?;
            Ok((out, Controller::Rbf(c)))
        }
        Controller::Linear(c) => {
            let (out, mut c) = optimise_one(config, model, c, start, progress)?;
            c.set_params(&out.theta)?;
            Ok((out, Controller::Linear(c)))
        }
    }
}

/// One iteration: train on `data`, optimise from `previous` (warm start) or
/// a random controller, plus `restarts` random ones (`restarts +
/// first_restarts` without a previous policy). `train_seed` seeds the
/// GP restarts, `policy_seed` the random controllers.
pub fn improve(
    config: &LearnConfig,
    data: &Dataset,
    previous: Option<&Controller>,
    train_seed: u64,
    policy_seed: u64,
    progress: &mut dyn FnMut(Progress),
) -> Result<Improvement, ImproveError> {
    let n = data.len();
    progress(Progress::Training);
    let t0 = Instant::now();
    let (inputs, targets) = data.matrices();
    let options = TrainOptions {
        seed: train_seed,
        ..config.train.clone()
    };
    let (model, report) = match &config.sparse {
        Some(sp) if sp.applies(n) => {
            let opts = SparseTrainOptions {
                inducing: sp.inducing,
                hyper_subset: sp.hyper_subset.unwrap_or(sp.above),
                line_searches: sp.line_searches,
                threads: config.threads,
                seed: train_seed,
                base: options,
                ..SparseTrainOptions::default()
            };
            let (m, r) = train_sparse(inputs, targets, config.mean, &opts)
                .map_err(|source| ImproveError::Train { n, source })?;
            (DynamicsModel::Sparse(m), r)
        }
        _ => {
            let (m, r) = train(inputs, targets, config.mean, &options)
                .map_err(|source| ImproveError::Train { n, source })?;
            (DynamicsModel::Full(m), r)
        }
    };
    tracing::debug!(
        model = model.kind(),
        inducing = ?model.inducing(),
        n,
        secs = report.elapsed_secs,
        "dynamics model trained"
    );
    let nlml = report.total_nlml();
    let train_secs = t0.elapsed().as_secs_f64();
    progress(Progress::Trained { nlml });

    let t1 = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(policy_seed);
    let extra = match previous {
        Some(_) => config.restarts,
        None => config.restarts + config.first_restarts,
    };
    let mut starts = Vec::with_capacity(extra + 1);
    match previous {
        Some(p) => starts.push(p.clone()),
        None => starts.push(random_controller(config, data, &mut rng)?),
    }
    for _ in 0..extra {
        starts.push(random_controller(config, data, &mut rng)?);
    }
    let mut best: Option<(RunOutcome, Controller)> = None;
    let mut evals = 0;
    // A start whose policy search fails (a degenerate warm start whose
    // propagated variance rounds negative, say) is skipped: the other
    // starts still count. The iteration fails only if every start does.
    let total = starts.len();
    let mut failed: Vec<(usize, SearchFailure)> = Vec::new();
    for (start, controller) in starts.into_iter().enumerate() {
        let (out, controller) = match optimise_any(config, &model, controller, start, progress) {
            Ok(done) => done,
            Err(ImproveError::Search(e)) => {
                tracing::warn!(start, of = total, error = %e, "optimisation start failed; skipped");
                failed.push((start, e));
                continue;
            }
            Err(e) => return Err(e),
        };
        evals += out.evals;
        tracing::debug!(start, j = out.j, status = %out.status, "optimisation run done");
        if best.as_ref().is_none_or(|(b, _)| out.j < b.j) {
            best = Some((out, controller));
        }
    }
    let Some((out, controller)) = best else {
        return match failed.into_iter().next() {
            Some((_, e)) => Err(ImproveError::Search(e)),
            None => unreachable_empty(),
        };
    };
    let status = match failed.as_slice() {
        [] => out.status,
        [(start, e), ..] => format!(
            "{}; {} of {total} starts failed (start {start}: {e})",
            out.status,
            failed.len()
        ),
    };
    Ok(Improvement {
        controller,
        predicted_j: out.j,
        initial_j: out.initial_j,
        nlml,
        model_kind: model.kind(),
        inducing: model.inducing(),
        transitions: n,
        train_secs,
        optimise_secs: t1.elapsed().as_secs_f64(),
        evals,
        iterations: out.iterations,
        status,
        predicted_means: out.means,
        predicted_covariances: out.covariances,
    })
}

/// There is always at least one start; this keeps the code free of panics.
fn unreachable_empty<T>() -> Result<T, ImproveError> {
    Err(ImproveError::Controller(ControllerError::Dimension(
        "no optimisation start".into(),
    )))
}

mod search {
    //! pilco's policy search behind the small interface the optimiser loop uses.
    use super::LearnCost;
    use super::{LearnConfig, SearchFailure};
    use pilco::controller::Controller;
    use pilco::gp::DynamicsModel;
    use pilco::policy_search::PolicySearch;

    fn fail(e: impl std::fmt::Display) -> SearchFailure {
        SearchFailure(e.to_string())
    }

    pub(super) struct Search<'a, C>(PolicySearch<&'a DynamicsModel, &'a LearnCost, C>);

    impl<'a, C: Controller> Search<'a, C> {
        pub(super) fn new(
            model: &'a DynamicsModel,
            config: &'a LearnConfig,
            controller: C,
        ) -> Result<Self, SearchFailure> {
            PolicySearch::new(
                model,
                config.initial.clone(),
                &config.cost,
                controller,
                config.horizon,
            )
            .map(|s| Search(s.with_threads(config.threads)))
            .map_err(fail)
        }
        pub(super) fn num_params(&self) -> usize {
            self.0.num_params()
        }
        pub(super) fn value_and_grad(
            &mut self,
            theta: &[f64],
        ) -> Result<(f64, Vec<f64>), SearchFailure> {
            self.0.value_and_grad(theta).map_err(fail)
        }
        /// The predicted means `m_0 .. m_H` and covariances `S_0 .. S_H`
        /// (row-major) at `theta`.
        #[allow(clippy::type_complexity)]
        pub(super) fn trajectory(
            &mut self,
            theta: &[f64],
        ) -> Result<(Vec<Vec<f64>>, Vec<Vec<f64>>), SearchFailure> {
            let p = self.0.predict_trajectory(theta).map_err(fail)?;
            let covs = p
                .covs
                .iter()
                .map(|s| {
                    (0..s.nrows())
                        .flat_map(|i| (0..s.ncols()).map(move |j| s[(i, j)]))
                        .collect()
                })
                .collect();
            Ok((p.means, covs))
        }
        pub(super) fn into_controller(self) -> C {
            self.0.into_controller()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::CostWeights;
    use faer::{ColRef, MatRef};

    fn spec(wrap: Vec<usize>) -> CostSpec {
        CostSpec {
            target: vec![0.5, 0.3],
            weights: CostWeights::Sum(vec![vec![1.0, 1.0], vec![25.0, 100.0]]),
            wrap_angles: wrap,
        }
    }

    /// The valve experiment with a small optimisation budget, and 3 short
    /// rollouts of a damped linear plant under a few fixed actions.
    fn small_valve_problem() -> (LearnConfig, Dataset) {
        let text = include_str!("../../experiments/valve.toml");
        let mut exp = Experiment::from_toml_str(text, "valve.toml").unwrap();
        exp.policy.centres = 4;
        exp.policy.max_line_searches = 4;
        exp.policy.max_evals = 40;
        exp.model.train_line_searches = 30;
        let config = LearnConfig::from_experiment(&exp).unwrap();
        let mut data = Dataset::new(2, 1);
        for (k, u0) in [0.5, -1.0, 2.0].into_iter().enumerate() {
            let mut x = vec![0.2 * k as f64, -0.1];
            let (mut states, mut actions) = (vec![x.clone()], Vec::new());
            for t in 0..8 {
                let u = u0 * (0.7_f64).powi(t) - 0.3 * x[0];
                x = vec![
                    0.9 * x[0] + 0.1 * x[1] + 0.05 * u,
                    -0.2 * x[0] + 0.8 * x[1] + 0.1 * u,
                ];
                states.push(x.clone());
                actions.push(vec![u]);
            }
            let n = actions.len();
            data.add_rollout(&bus::RolloutMsg {
                episode: k as u64,
                policy_version: 0,
                states,
                actions_applied: actions,
                late_steps: 0,
                step_costs: vec![0.0; n + 1],
                cost: 0.0,
            })
            .unwrap();
        }
        (config, data)
    }

    #[test]
    fn the_sparse_model_is_used_above_the_switch_over_and_said_so() {
        // 24 transitions: full GP at `above = 24`, FITC with 10 inducing
        // inputs at `above = 23`.
        let (mut config, data) = small_valve_problem();
        assert_eq!(data.len(), 24);
        let mut quiet = |_: Progress| {};
        config.sparse = Some(SparseSpec {
            inducing: 10,
            above: 24,
            line_searches: 5,
            hyper_subset: None,
        });
        let full = improve(&config, &data, None, 1, 2, &mut quiet).unwrap();
        assert_eq!((full.model_kind, full.inducing), ("full", None));
        assert_eq!(full.model_description(), "full GP");
        config.sparse = Some(SparseSpec {
            inducing: 10,
            above: 23,
            line_searches: 5,
            hyper_subset: None,
        });
        let sparse = improve(&config, &data, None, 1, 2, &mut quiet).unwrap();
        assert_eq!((sparse.model_kind, sparse.inducing), ("sparse", Some(10)));
        assert_eq!(sparse.model_description(), "sparse GP (FITC, M = 10)");
        assert!(sparse.predicted_j.is_finite() && sparse.nlml.is_finite());
    }

    #[test]
    fn first_restarts_add_starts_only_without_a_previous_policy() {
        let (mut config, data) = small_valve_problem();
        let mut quiet = |_: Progress| {};
        let plain = improve(&config, &data, None, 1, 2, &mut quiet).unwrap();
        config.first_restarts = 2;
        let more = improve(&config, &data, None, 1, 2, &mut quiet).unwrap();
        // The first start is the same random controller; the best of three
        // runs cannot be worse than it, and the extra runs cost evaluations.
        assert!(
            more.predicted_j <= plain.predicted_j,
            "{} > {}",
            more.predicted_j,
            plain.predicted_j
        );
        assert!(
            more.evals > plain.evals,
            "{} <= {}",
            more.evals,
            plain.evals
        );
        // With a previous policy (a warm start) first_restarts does nothing.
        let warm0 = {
            config.first_restarts = 0;
            improve(&config, &data, Some(&plain.controller), 1, 3, &mut quiet).unwrap()
        };
        config.first_restarts = 2;
        let warm2 = improve(&config, &data, Some(&plain.controller), 1, 3, &mut quiet).unwrap();
        assert_eq!(warm0.predicted_j.to_bits(), warm2.predicted_j.to_bits());
        assert_eq!(warm0.evals, warm2.evals);
        assert_eq!(warm0.controller.to_params(), warm2.controller.to_params());
    }

    #[test]
    fn a_failing_start_is_skipped_and_the_other_starts_count() {
        let (mut config, data) = small_valve_problem();
        let mut quiet = |_: Progress| {};
        let plain = improve(&config, &data, None, 1, 2, &mut quiet).unwrap();
        // A warm start whose pseudo targets are 1e160: β is finite, but
        // βᵀQβ overflows, so J cannot be evaluated at the start.
        let Controller::Rbf(mut bad) = plain.controller.clone() else {
            panic!("the valve experiment uses an RBF controller")
        };
        let mut p = bad.params();
        let targets = bad.inner().num_centres() * bad.action_dim();
        let len = p.len();
        for v in &mut p[len - targets..] {
            *v = 1e160;
        }
        bad.set_params(&p).unwrap();
        let bad = Controller::Rbf(bad);

        // Alone it fails the iteration, with the search's reason ...
        config.restarts = 0;
        let err = improve(&config, &data, Some(&bad), 1, 3, &mut quiet).unwrap_err();
        assert!(matches!(err, ImproveError::Search(_)), "{err}");
        // ... with a random restart beside it, the restart's run is kept.
        config.restarts = 1;
        let out = improve(&config, &data, Some(&bad), 1, 3, &mut quiet).unwrap();
        assert!(out.predicted_j.is_finite());
        assert!(
            out.status.contains("1 of 2 starts failed (start 0: "),
            "{}",
            out.status
        );
        // That restart is the first random controller of the policy seed,
        // the one a first iteration starts from: the same run, to the bit.
        config.restarts = 0;
        config.first_restarts = 0;
        let alone = improve(&config, &data, None, 1, 3, &mut quiet).unwrap();
        assert_eq!(out.predicted_j.to_bits(), alone.predicted_j.to_bits());
        assert_eq!(out.controller.to_params(), alone.controller.to_params());
        assert_eq!(out.evals, alone.evals);
    }

    #[test]
    fn wrapped_cost_is_periodic_and_matches_the_plain_one_near_the_goal() {
        let plain = LearnCost::new(&spec(vec![])).unwrap();
        let wrapped = LearnCost::new(&spec(vec![1])).unwrap();
        let tau = std::f64::consts::TAU;
        let at = |c: &LearnCost, x: [f64; 2]| c.value(ColRef::from_slice(&x)).unwrap();
        // 2π-periodic in the wrapped angle, not in the other dimension.
        let x = [0.7, 0.3 + 1.0];
        assert!((at(&wrapped, x) - at(&wrapped, [x[0], x[1] - tau])).abs() < 1e-12);
        assert!((at(&plain, x) - at(&plain, [x[0], x[1] - tau])).abs() > 0.1);
        // The squared chord 4 sin²(e/2) = e² (1 - e²/12 + …): at e = 0.01 the
        // angle's share of each exponent shrinks by e²/12 = 8.3e-6, so the
        // costs agree to that relative order (measured 4.1e-6), not better.
        let near = [0.52, 0.31];
        let (p, w) = (at(&plain, near), at(&wrapped, near));
        assert!((p - w).abs() < 1e-5 * p, "{p} vs {w}");
        assert!(
            (p - w).abs() > 1e-7 * p,
            "the chord is not the raw error: {p} vs {w}"
        );
        // A sum of terms: zero at the goal, the number of terms far away.
        assert!(at(&wrapped, [0.5, 0.3]).abs() < 1e-15);
        assert!((at(&plain, [50.0, 30.0]) - 2.0).abs() < 1e-12);
        // The expected cost at a narrow Gaussian is the cost at its mean.
        let s = faer::Mat::<f64>::from_fn(2, 2, |i, j| if i == j { 1e-12 } else { 0.0 });
        let e = wrapped
            .expected(ColRef::from_slice(&x), MatRef::from(s.as_ref()))
            .unwrap();
        assert!(
            (e.mean - at(&wrapped, x)).abs() < 1e-9,
            "{} vs {}",
            e.mean,
            at(&wrapped, x)
        );
    }
}
