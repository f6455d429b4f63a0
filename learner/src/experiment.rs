//! Experiment definitions: the TOML files under `experiments/`.
//!
//! ```toml
//! name = "valve"
//! seed = 1
//!
//! [plant]                 # the plant's program, and its own settings (opaque here)
//! binary = "sim-valve"
//!
//! [protocol]
//! random_episodes = 1
//! learn_episodes = 4
//! horizon = 15
//!
//! [task]
//! action_max = [20.0]     # actions in [-20, 20]
//! start_mean = [10.0, 0.0]
//! start_std = [0.2, 1.0]
//!
//! [task.success]          # mean |x₀ − 90| over the last 5 states below 3
//! states = [0]
//! target = [90.0]
//! last = 5
//! measure = "mean_abs"
//! below = 3.0
//!
//! [cost]                  # 1 - exp(-(x - target)ᵀ diag(weights) (x - target) / 2)
//! target = [90.0, 0.0]
//! weights = [0.01, 0.0]
//!
//! [model]
//! mean = "linear"         # linear | zero | identity
//!
//! [policy]
//! controller = "rbf"      # rbf | linear
//! centres = 10
//! ```
//!
//! Unknown fields are errors everywhere except in `[plant]`, which belongs
//! to the plant binary (`lab` has the plant check it). [`Experiment::validate`] checks
//! every value once and names the offending field.
//!
//! The sections a plant reads too (`[plant]`, `[protocol]`, `[task]` with
//! `[task.success]`, `[cost]`) are defined once, in the transport-free
//! `plant-spec` crate, and re-exported here.

use bus::RunName;
use pilco::gp::MeanKind;
use plant_spec::{check_vec as spec_check_vec, validate_sections, FieldError};
pub use plant_spec::{
    CostSpec, CostWeights, Measure, PlantSection, PlantView, Protocol, SuccessSpec, Task,
};
use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// Most RBF support points a policy may have (`policy.centres`): moment
/// matching the policy holds `centres x centres` matrices per step.
pub const MAX_CENTRES: usize = 1000;
/// Most transitions one run may collect (every one a training point):
/// `random_episodes x random_horizon + learn_episodes x horizon`.
pub const MAX_TRANSITIONS: u64 = 100_000;
/// Most training points of a dense GP (no `[model.sparse]`, or up to its
/// `above`): `n x n` matrices per output dimension (5000: 200 MB each).
pub const MAX_DENSE_POINTS: u64 = 5000;
/// Most inducing inputs of the sparse model (`model.sparse.inducing`).
pub const MAX_INDUCING: usize = 2000;

/// Why an experiment file was refused.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ExperimentError {
    /// The file could not be read.
    #[error("reading experiment {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML does not parse or does not fit the schema (the message names
    /// the line and the field).
    #[error("parsing experiment {path}: {message}")]
    Parse {
        /// The file (or `<string>`).
        path: String,
        /// The parser's message.
        message: String,
    },
    /// A value is out of range or inconsistent with another.
    #[error("experiment field `{field}`: {reason}")]
    Invalid {
        /// Dotted field path, e.g. `cost.weights` or `protocol.horizon`.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

impl From<FieldError> for ExperimentError {
    fn from(e: FieldError) -> Self {
        ExperimentError::Invalid {
            field: e.field,
            reason: e.reason,
        }
    }
}

fn check_vec(field: &str, v: &[f64], len: Option<usize>) -> Result<(), ExperimentError> {
    Ok(spec_check_vec(field, v, len)?)
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ExperimentError {
    ExperimentError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// A whole experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// Experiment name: the run directory and namespace start with it.
    pub name: String,
    /// Master seed; every other seed derives from it ([`derive_seed`]).
    pub seed: u64,
    /// The plant and its settings.
    pub plant: PlantSection,
    /// Episodes and horizon.
    pub protocol: Protocol,
    /// Action bounds and start state distribution.
    pub task: Task,
    /// The saturating cost.
    pub cost: CostSpec,
    /// The dynamics model.
    #[serde(default)]
    pub model: ModelSpec,
    /// The policy and its optimisation.
    #[serde(default)]
    pub policy: PolicySpec,
}

/// The prior mean of the dynamics GP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum MeanChoice {
    /// `m(x̃) = A x̃ + b`, learned with the kernel (the paper's proposal).
    Linear,
    /// `m = 0` (PILCO without prior knowledge).
    Zero,
    /// `m(x̃) = x` (PILCO's difference targets).
    Identity,
}

impl MeanChoice {
    /// The pilco mean family.
    pub fn kind(self) -> MeanKind {
        match self {
            MeanChoice::Linear => MeanKind::Linear,
            MeanChoice::Zero => MeanKind::Zero,
            MeanChoice::Identity => MeanKind::Identity,
        }
    }
}

impl std::fmt::Display for MeanChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            MeanChoice::Linear => "linear",
            MeanChoice::Zero => "zero",
            MeanChoice::Identity => "identity",
        })
    }
}

/// `[model]`: the GP dynamics model and its training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelSpec {
    /// Prior mean. Default linear.
    pub mean: MeanChoice,
    /// Extra random starts of the hyperparameter optimisation. Default 0.
    pub train_restarts: usize,
    /// Line searches per start. Default 300 (PILCO).
    pub train_line_searches: usize,
    /// Linear mean only: a Gaussian prior on its weights centred on the
    /// identity, with this relative width
    /// ([`pilco::gp::train::NlmlProblem::with_mean_prior`]). Absent: flat
    /// (maximum likelihood). For models whose inputs are collinear and
    /// explored only near the start, where a free fit extrapolates badly.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_prior_scale: Option<f64>,
    /// Known lower bounds of the GP's noise standard deviation, one per
    /// state dimension (the sensor's measurement noise; 0: none): the
    /// observed next state is at least that noisy, so a fit with less noise
    /// is interpolating it ([`pilco::gp::train::TrainOptions::noise_std_min`]).
    /// Absent: no bounds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_std_min: Option<Vec<f64>>,
    /// Switch to the FITC sparse GP ([`pilco::gp::SparseGpModel`]) once
    /// the data exceed a size: `sparse = { inducing = M, above = N }`.
    /// Absent: always the full GP.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sparse: Option<SparseSpec>,
}

impl Default for ModelSpec {
    fn default() -> Self {
        Self {
            mean: MeanChoice::Linear,
            train_restarts: 0,
            train_line_searches: 300,
            mean_prior_scale: None,
            noise_std_min: None,
            sparse: None,
        }
    }
}

/// `[model] sparse = { ... }`: when and how the learner uses the FITC
/// sparse model ([`pilco::gp::sparse::train::train_sparse`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SparseSpec {
    /// Inducing inputs `M` (shared by the outputs), at least 1.
    pub inducing: usize,
    /// The sparse model is used when the dataset has more than `above`
    /// transitions (at least `inducing`); the full GP otherwise.
    pub above: usize,
    /// Line searches of the joint FITC refinement of the hyperparameters
    /// and inducing inputs (0: none, the hyperparameters of the full GP on
    /// a subset and the initial inducing inputs). Default 5: at n = 2000,
    /// M = 300, E = 9 one evaluation costs ~1.5 s (docs/sparse.md).
    #[serde(default = "default_sparse_line_searches")]
    pub line_searches: usize,
    /// The hyperparameters are first trained on the full GP of a seeded
    /// subset of this many transitions (at least 2). Default: `above`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hyper_subset: Option<usize>,
}

fn default_sparse_line_searches() -> usize {
    5
}

impl SparseSpec {
    /// Whether a dataset of `n` transitions is trained sparse.
    pub fn applies(&self, n: usize) -> bool {
        n > self.above
    }
}

/// Controller family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerChoice {
    /// RBF network (PILCO's `congp`), squashed.
    Rbf,
    /// Linear controller, squashed.
    Linear,
}

/// `[policy]`: the controller and its optimisation on the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySpec {
    /// Controller family. Default rbf.
    pub controller: ControllerChoice,
    /// RBF support points. Default 10.
    pub centres: usize,
    /// Initial RBF length scales per state dimension; default: the standard
    /// deviation of each state dimension in the data.
    pub init_lengthscales: Option<Vec<f64>>,
    /// Standard deviation of the initial RBF pseudo targets (PILCO: 0.1),
    /// in units of the unsquashed action.
    pub init_target_std: f64,
    /// Line searches of one optimisation run. Default 150.
    pub max_line_searches: usize,
    /// Evaluations of `J` and `∇J` of one run. Default 1500.
    pub max_evals: usize,
    /// Extra optimisation runs from fresh random controllers; the lowest
    /// predicted `J` wins. Default 0 (PILCO warm-starts from the previous policy).
    pub restarts: usize,
    /// Extra runs from fresh random controllers at the first learning
    /// iteration only, on top of `restarts`: the one iteration that has no
    /// previous policy to warm-start from, whose optimum decides where the
    /// first learned episode (and so the next data) goes. Default 0.
    pub first_restarts: usize,
    /// Threads over which the dynamics model's output pairs are spread in
    /// every `J` / `∇J` evaluation (1 to 64). The results are the same bits
    /// for any count; it pays for large models (the Robotino's 45 pairs at
    /// n = 200: 1.5x on 2 cores), and small calls (the valve) stay on one
    /// thread whatever is set. Default 1.
    pub threads: usize,
}

impl Default for PolicySpec {
    fn default() -> Self {
        Self {
            controller: ControllerChoice::Rbf,
            centres: 10,
            init_lengthscales: None,
            init_target_std: 0.1,
            max_line_searches: 150,
            max_evals: 1500,
            restarts: 0,
            first_restarts: 0,
            threads: 1,
        }
    }
}

impl Experiment {
    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ExperimentError> {
        let exp: Experiment = toml::from_str(text).map_err(|e| ExperimentError::Parse {
            path: origin.to_owned(),
            message: e.to_string(),
        })?;
        exp.validate()?;
        Ok(exp)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Self, ExperimentError> {
        let text = std::fs::read_to_string(path).map_err(|source| ExperimentError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The TOML text of the experiment (what `lab` writes as `config.toml`).
    pub fn to_toml_string(&self) -> Result<String, ExperimentError> {
        toml::to_string_pretty(self).map_err(|e| ExperimentError::Parse {
            path: "<serialise>".into(),
            message: e.to_string(),
        })
    }

    /// The experiment as a plant sees it (what a plant's resolution reads).
    pub fn plant_view(&self) -> PlantView {
        PlantView {
            plant: self.plant.clone(),
            protocol: self.protocol.clone(),
            task: self.task.clone(),
            cost: self.cost.clone(),
        }
    }

    /// State dimension (`task.start_mean`).
    pub fn state_dim(&self) -> usize {
        self.task.start_mean.len()
    }

    /// Action dimension (`task.action_max`).
    pub fn action_dim(&self) -> usize {
        self.task.action_max.len()
    }

    /// Total number of episodes.
    pub fn total_episodes(&self) -> u32 {
        self.protocol.random_episodes + self.protocol.learn_episodes
    }

    /// [`Experiment::validate`], and that the random episodes give the
    /// first model something to train on (a run that starts from another
    /// run's data checks only [`Experiment::validate`]).
    pub fn validate_standalone(&self) -> Result<(), ExperimentError> {
        self.validate()?;
        let p = &self.protocol;
        if p.random_episodes == 0 {
            return Err(invalid(
                "protocol.random_episodes",
                "must be at least 1: the first model is trained on random data \
                 (or start from another run's data)",
            ));
        }
        if u64::from(p.random_episodes) * u64::from(p.random_horizon()) < 2 {
            return Err(invalid(
                "protocol.random_horizon",
                "the random episodes must give at least 2 transitions to train on",
            ));
        }
        Ok(())
    }

    /// The transitions the run collects: `random_episodes x random_horizon
    /// + learn_episodes x horizon`.
    pub fn transitions(&self) -> u64 {
        let p = &self.protocol;
        u64::from(p.random_episodes) * u64::from(p.random_horizon())
            + u64::from(p.learn_episodes) * u64::from(p.horizon)
    }

    /// The sizes that would exhaust the machine long before a result:
    /// the limit is in the error.
    fn check_sizes(&self) -> Result<(), ExperimentError> {
        let n = self.transitions();
        if n > MAX_TRANSITIONS {
            return Err(invalid(
                "protocol",
                format!(
                    "the run collects {n} transitions (random_episodes x random_horizon + \
                     learn_episodes x horizon), more than the limit of {MAX_TRANSITIONS}"
                ),
            ));
        }
        let (field, dense) = match &self.model.sparse {
            Some(sp) => ("model.sparse.above", n.min(sp.above as u64)),
            None => ("model.sparse", n),
        };
        if dense > MAX_DENSE_POINTS {
            return Err(invalid(
                field,
                format!(
                    "a dense GP on {dense} transitions is more than the limit of \
                     {MAX_DENSE_POINTS} (its matrices grow as n x n per output): use the sparse \
                     model, [model.sparse] with above <= {MAX_DENSE_POINTS}"
                ),
            ));
        }
        if let Some(sp) = &self.model.sparse {
            if sp.inducing > MAX_INDUCING {
                return Err(invalid(
                    "model.sparse.inducing",
                    format!("is {}, more than the limit of {MAX_INDUCING}", sp.inducing),
                ));
            }
        }
        let centres = self.policy.centres;
        if self.policy.controller == ControllerChoice::Rbf && centres > MAX_CENTRES {
            return Err(invalid(
                "policy.centres",
                format!("is {centres}, more than the limit of {MAX_CENTRES}"),
            ));
        }
        Ok(())
    }

    /// Checks every value; the error names the first bad field.
    pub fn validate(&self) -> Result<(), ExperimentError> {
        RunName::new(&self.name).map_err(|e| invalid("name", e.to_string()))?;
        self.plant.validate()?;
        self.protocol.validate(bus::messages::MAX_HORIZON)?;
        validate_sections(&self.protocol, &self.task, &self.cost)?;
        let d = self.state_dim();
        if self.model.mean == MeanChoice::Identity && d == 0 {
            return Err(invalid("model.mean", "identity needs a state"));
        }
        if self.model.train_line_searches == 0 {
            return Err(invalid("model.train_line_searches", "must be at least 1"));
        }
        if let Some(s) = self.model.mean_prior_scale {
            if !(s.is_finite() && s > 0.0) {
                return Err(invalid(
                    "model.mean_prior_scale",
                    format!("must be finite and > 0, got {s}"),
                ));
            }
        }
        if let Some(floors) = &self.model.noise_std_min {
            check_vec("model.noise_std_min", floors, Some(d))?;
            if let Some(i) = floors.iter().position(|&v| v < 0.0) {
                return Err(invalid(
                    format!("model.noise_std_min[{i}]"),
                    format!("must be >= 0, got {}", floors[i]),
                ));
            }
        }
        self.check_sizes()?;
        if let Some(sp) = &self.model.sparse {
            if sp.inducing == 0 {
                return Err(invalid("model.sparse.inducing", "must be at least 1"));
            }
            if sp.above < sp.inducing {
                return Err(invalid(
                    "model.sparse.above",
                    format!(
                        "must be at least model.sparse.inducing ({}), got {}: \
                         a sparse model needs fewer inducing inputs than data",
                        sp.inducing, sp.above
                    ),
                ));
            }
            if let Some(k) = sp.hyper_subset {
                if k < 2 {
                    return Err(invalid(
                        "model.sparse.hyper_subset",
                        format!("must be at least 2, got {k}"),
                    ));
                }
            }
        }
        let pol = &self.policy;
        if pol.controller == ControllerChoice::Rbf && pol.centres == 0 {
            return Err(invalid("policy.centres", "must be at least 1"));
        }
        if let Some(ls) = &pol.init_lengthscales {
            check_vec("policy.init_lengthscales", ls, Some(d))?;
            if let Some(i) = ls.iter().position(|&l| l <= 0.0) {
                return Err(invalid(
                    format!("policy.init_lengthscales[{i}]"),
                    "is not positive",
                ));
            }
        }
        if !(pol.init_target_std.is_finite() && pol.init_target_std >= 0.0) {
            return Err(invalid(
                "policy.init_target_std",
                "must be finite and non-negative",
            ));
        }
        if pol.max_line_searches == 0 {
            return Err(invalid("policy.max_line_searches", "must be at least 1"));
        }
        if pol.max_evals == 0 {
            return Err(invalid("policy.max_evals", "must be at least 1"));
        }
        if !(1..=64).contains(&pol.threads) {
            return Err(invalid(
                "policy.threads",
                format!("is {}, must be 1 to 64", pol.threads),
            ));
        }
        Ok(())
    }
}

/// What a derived seed is for, and the derivation from the master seed:
/// the run's seed contract lives in [`bus::seed`].
pub use bus::seed::{derive_seed, SeedUse};

#[cfg(test)]
mod tests {
    use super::*;
    use bus::messages::EpisodeMode;

    const GOOD: &str = r#"
name = "valve"
seed = 1
[plant]
binary = "sim-valve"
kd = 3.0
[protocol]
random_episodes = 1
learn_episodes = 4
horizon = 15
[task]
action_max = [20.0]
start_mean = [10.0, 0.0]
start_std = [0.2, 1.0]
[cost]
target = [90.0, 0.0]
weights = [0.01, 0.0]
"#;

    fn with(replace: &str, by: &str) -> Result<Experiment, ExperimentError> {
        assert!(GOOD.contains(replace), "{replace}");
        let e = Experiment::from_toml_str(&GOOD.replace(replace, by), "test")?;
        e.validate_standalone()?;
        Ok(e)
    }

    fn field_of(err: ExperimentError) -> String {
        match err {
            ExperimentError::Invalid { field, .. } => field,
            other => panic!("not a field error: {other}"),
        }
    }

    #[test]
    fn robotino_long_switches_to_the_sparse_model_above_300_transitions() {
        let text = include_str!("../../experiments/robotino-long.toml");
        let e = Experiment::from_toml_str(text, "robotino-long.toml").unwrap();
        e.validate_standalone().unwrap();
        let sp = e.model.sparse.clone().unwrap();
        assert_eq!((sp.inducing, sp.above), (250, 300));
        let (r, h) = (
            e.protocol.random_episodes as usize,
            e.protocol.horizon as usize,
        );
        let first = r * e.protocol.random_horizon.map_or(h, |v| v as usize);
        let sizes: Vec<usize> = (0..e.protocol.learn_episodes as usize)
            .map(|k| first + k * h)
            .collect();
        assert_eq!((sizes[0], sizes[15]), (120, 420));
        let sparse_from = sizes.iter().position(|&n| sp.applies(n)).unwrap();
        assert_eq!(sparse_from, 10);
    }

    #[test]
    fn defaults_and_round_trip() {
        let e = Experiment::from_toml_str(GOOD, "test").unwrap();
        assert_eq!(e.model.mean, MeanChoice::Linear);
        assert_eq!(e.policy.centres, 10);
        assert_eq!(
            (e.state_dim(), e.action_dim(), e.total_episodes()),
            (2, 1, 5)
        );
        assert_eq!(e.plant.binary, "sim-valve");
        assert!(e.plant.settings.contains_key("kd"));
        let again = Experiment::from_toml_str(&e.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again, e);
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            (
                "random_episodes = 1",
                "random_episodes = 0",
                "protocol.random_episodes",
            ),
            ("horizon = 15", "horizon = 0", "protocol.horizon"),
            (
                "action_max = [20.0]",
                "action_max = [-1.0]",
                "task.action_max[0]",
            ),
            (
                "start_std = [0.2, 1.0]",
                "start_std = [0.2]",
                "task.start_std",
            ),
            // A wrong length is blamed on the vector that disagrees with
            // the others, not on the next one checked.
            (
                "start_mean = [10.0, 0.0]",
                "start_mean = [10.0, 0.0, 0.0]",
                "task.start_mean",
            ),
            ("target = [90.0, 0.0]", "target = [90.0]", "cost.target"),
            // Sizes that would exhaust the machine.
            (
                "[cost]",
                "[policy]\ncentres = 1000000000\n[cost]",
                "policy.centres",
            ),
            ("horizon = 15", "horizon = 1000000", "protocol"),
            ("horizon = 15", "horizon = 2000", "model.sparse"),
            (
                "weights = [0.01, 0.0]",
                "weights = [0.01, -1.0]",
                "cost.weights[1]",
            ),
            (
                "weights = [0.01, 0.0]",
                "weights = [0.0, 0.0]",
                "cost.weights",
            ),
            (
                "target = [90.0, 0.0]",
                "target = [90.0, nan]",
                "cost.target[1]",
            ),
            ("name = \"valve\"", "name = \"a/b\"", "name"),
        ];
        for (from, to, field) in cases {
            assert_eq!(field_of(with(from, to).unwrap_err()), field, "{to}");
        }
        let e = with("[cost]", "[policy]\ncentres = 0\n[cost]").unwrap_err();
        assert_eq!(field_of(e), "policy.centres");
        let e = with(
            "weights = [0.01, 0.0]",
            "weights = [[0.01, 0.0], [0.1, -2.0]]",
        );
        assert_eq!(field_of(e.unwrap_err()), "cost.weights[1][1]");
        let e = with("weights = [0.01, 0.0]", "weights = [[0.01, 0.0], [0.1]]");
        assert_eq!(field_of(e.unwrap_err()), "cost.weights[1]");
        let e = with(
            "weights = [0.01, 0.0]",
            "weights = [0.01, 0.0]\nwrap_angles = [2]",
        );
        assert_eq!(field_of(e.unwrap_err()), "cost.wrap_angles[0]");
        let e = with(
            "weights = [0.01, 0.0]",
            "weights = [0.01, 0.0]\nwrap_angles = [1, 1]",
        );
        assert_eq!(field_of(e.unwrap_err()), "cost.wrap_angles[1]");
        let e = with("horizon = 15", "horizon = 15\nrandom_horizon = 0");
        assert_eq!(field_of(e.unwrap_err()), "protocol.random_horizon");
        for bad in ["0.0", "-0.1", "nan", "inf"] {
            let e = with(
                "[cost]",
                &format!("[model]\nmean_prior_scale = {bad}\n[cost]"),
            );
            assert_eq!(field_of(e.unwrap_err()), "model.mean_prior_scale", "{bad}");
        }
        let ok = with("[cost]", "[model]\nmean_prior_scale = 0.1\n[cost]").unwrap();
        assert_eq!(ok.model.mean_prior_scale, Some(0.1));
        let again = Experiment::from_toml_str(&ok.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again.model.mean_prior_scale, Some(0.1));
        for (bad, field) in [
            ("[0.01]", "model.noise_std_min"),
            ("[0.01, -0.1]", "model.noise_std_min[1]"),
            ("[0.01, nan]", "model.noise_std_min[1]"),
        ] {
            let e = with("[cost]", &format!("[model]\nnoise_std_min = {bad}\n[cost]"));
            assert_eq!(field_of(e.unwrap_err()), field, "{bad}");
        }
        let ok = with("[cost]", "[model]\nnoise_std_min = [0.003, 0.0]\n[cost]").unwrap();
        assert_eq!(ok.model.noise_std_min, Some(vec![0.003, 0.0]));
        let again = Experiment::from_toml_str(&ok.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again.model.noise_std_min, Some(vec![0.003, 0.0]));
        for bad in ["0", "65"] {
            let e = with("[cost]", &format!("[policy]\nthreads = {bad}\n[cost]"));
            let err = e.unwrap_err();
            assert!(err.to_string().contains(&format!("is {bad}")), "{err}");
            assert_eq!(field_of(err), "policy.threads", "{bad}");
        }
        for (bad, field) in [
            ("{ inducing = 0, above = 10 }", "model.sparse.inducing"),
            ("{ inducing = 50, above = 10 }", "model.sparse.above"),
            (
                "{ inducing = 5, above = 10, hyper_subset = 1 }",
                "model.sparse.hyper_subset",
            ),
        ] {
            let e = with("[cost]", &format!("[model]\nsparse = {bad}\n[cost]"));
            assert_eq!(field_of(e.unwrap_err()), field, "{bad}");
        }
        assert!(with("[cost]", "[model]\nsparse = { inducing = 5 }\n[cost]").is_err());
        let ok = with(
            "[cost]",
            "[model]\nsparse = { inducing = 200, above = 300 }\n[cost]",
        )
        .unwrap();
        let sp = ok.model.sparse.clone().unwrap();
        assert_eq!((sp.inducing, sp.above, sp.line_searches), (200, 300, 5));
        assert!(!sp.applies(300) && sp.applies(301));
        let again = Experiment::from_toml_str(&ok.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again.model.sparse, ok.model.sparse);
        let ok = with("[cost]", "[policy]\nthreads = 2\n[cost]").unwrap();
        assert_eq!(ok.policy.threads, 2);
        let again = Experiment::from_toml_str(&ok.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again.policy.threads, 2);
    }

    #[test]
    fn per_phase_horizons_and_cost_sums_parse() {
        let e = with("horizon = 15", "horizon = 15\nrandom_horizon = 30").unwrap();
        assert_eq!(e.protocol.horizon_of(EpisodeMode::Random), 30);
        assert_eq!(e.protocol.horizon_of(EpisodeMode::Policy), 15);
        let e = with(
            "weights = [0.01, 0.0]",
            "weights = [[0.01, 0.0], [1.0, 0.0]]\nwrap_angles = [0]",
        )
        .unwrap();
        assert_eq!(e.cost.weights.terms().len(), 2);
        let again = Experiment::from_toml_str(&e.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again, e);
        // Without the random phase the file is valid, but not on its own.
        let e = Experiment::from_toml_str(
            &GOOD.replace("random_episodes = 1", "random_episodes = 0"),
            "t",
        )
        .unwrap();
        assert_eq!(
            field_of(e.validate_standalone().unwrap_err()),
            "protocol.random_episodes"
        );
    }

    #[test]
    fn unknown_fields_are_errors_outside_plant() {
        let err = with("horizon = 15", "horizon = 15\nhorizn = 3").unwrap_err();
        assert!(err.to_string().contains("horizn"), "{err}");
        let err = with("[cost]", "[model]\nmean = \"quadratic\"\n[cost]").unwrap_err();
        assert!(err.to_string().contains("quadratic"), "{err}");
    }

    #[test]
    fn the_success_criterion_and_the_plant_binary_are_checked() {
        let success = "[task.success]\nstates = [0]\ntarget = [90.0]\nlast = 5\nmeasure = \"mean_abs\"\nbelow = 3.0\n[cost]";
        let e = with("[cost]", success).unwrap();
        let s = e.task.success.clone().unwrap();
        assert_eq!(
            (s.last, s.measure, s.below),
            (5, Measure::MeanAbs, Some(3.0))
        );
        let again = Experiment::from_toml_str(&e.to_toml_string().unwrap(), "again").unwrap();
        assert_eq!(again, e);
        let e = with("[cost]", &success.replace("last = 5", "last = 17"));
        assert_eq!(field_of(e.unwrap_err()), "task.success.last");
        let e = with("[cost]", &success.replace("states = [0]", "states = [2]"));
        assert_eq!(field_of(e.unwrap_err()), "task.success.states[0]");
        let e = with("binary = \"sim-valve\"", "binary = \"\"");
        assert_eq!(field_of(e.unwrap_err()), "plant.binary");
        let err = with("binary = \"sim-valve\"", "kind = \"valve\"").unwrap_err();
        assert!(err.to_string().contains("plant.kind"), "{err}");
        let view = with("[cost]", success).unwrap().plant_view();
        view.validate(bus::messages::MAX_HORIZON).unwrap();
        assert_eq!(view.plant.settings["kd"].as_float(), Some(3.0));
    }

    #[test]
    fn derived_seeds_differ_by_use_and_index() {
        let a = derive_seed(1, SeedUse::Episode, 0);
        assert_eq!(a, derive_seed(1, SeedUse::Episode, 0));
        assert_ne!(a, derive_seed(1, SeedUse::Episode, 1));
        assert_ne!(a, derive_seed(1, SeedUse::Train, 0));
        assert_ne!(a, derive_seed(2, SeedUse::Episode, 0));
    }
}
