//! Message types: plain data, serde, one schema version for all of them.
//!
//! Every type implements [`Message`], which gives it a wire name
//! ([`Message::TYPE_NAME`]), the delivery its publishers need
//! ([`Message::DELIVERY`]; the session layer maps it to the transport's
//! quality of service) and a structural check ([`Message::validate`]) that
//! every receiver runs after decoding. Validation rejects empty vectors, rows of
//! inconsistent length, NaN or infinite numbers and, when the receiver knows
//! them ([`Dims`]), vectors whose length is not the plant's state or action
//! dimension.
//!
//! Field names are the JSON keys (`snake_case`); enums are externally tagged
//! with `snake_case` variant names, e.g. `"mode": "random"` or
//! `"controller": {"linear": {"w": [[0.1, 0.2]], "b": [0.0]}}`.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::fmt::Debug;
use thiserror::Error;

/// Version of the message schemas. It is part of every sample's encoding tag
/// (`pilco/<Type>/v<SCHEMA_VERSION>`); receivers reject any other version.
pub const SCHEMA_VERSION: u32 = 1;

/// Largest horizon an [`EpisodeRequest`] may ask for; it bounds what a plant
/// allocates for one rollout.
pub const MAX_HORIZON: u32 = 1_000_000;

/// A structural problem in a message, naming the offending field.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ValidationError {
    /// A vector that must hold at least one element is empty.
    #[error("field `{field}` is empty")]
    Empty {
        /// Field path, e.g. `states` or `controller.rbf.centres`.
        field: String,
    },
    /// A vector's length is not the expected dimension.
    #[error("field `{field}` has the wrong dimension: expected {expected}, found {found}")]
    WrongDimension {
        /// Field path, e.g. `u` or `states[3]`.
        field: String,
        /// Expected length.
        expected: usize,
        /// Actual length.
        found: usize,
    },
    /// A number is NaN or infinite.
    #[error("field `{field}` is not finite ({value})")]
    NotFinite {
        /// Field path including the index, e.g. `x[1]`.
        field: String,
        /// The offending value.
        value: f64,
    },
    /// Two fields disagree on a length (e.g. states vs. actions).
    #[error(
        "field `{field}` has an inconsistent length: expected {expected} ({rule}), found {found}"
    )]
    InconsistentLength {
        /// Field path.
        field: String,
        /// Expected length.
        expected: usize,
        /// Actual length.
        found: usize,
        /// The rule that relates the lengths.
        rule: &'static str,
    },
    /// A value is outside its allowed range.
    #[error("field `{field}` is out of range: {reason}")]
    OutOfRange {
        /// Field path.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

/// The dimensions a receiver expects. `None` means "unknown": the check then
/// only requires internal consistency (all rows of one matrix the same length,
/// the length taken from the first row).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Dims {
    /// Dimension of the plant's observation `x`.
    pub state_dim: Option<usize>,
    /// Dimension of the action `u`.
    pub action_dim: Option<usize>,
}

impl Dims {
    /// No dimensions known: only consistency and finiteness are checked.
    pub const ANY: Dims = Dims {
        state_dim: None,
        action_dim: None,
    };

    /// Both dimensions known.
    pub const fn new(state_dim: usize, action_dim: usize) -> Self {
        Dims {
            state_dim: Some(state_dim),
            action_dim: Some(action_dim),
        }
    }
}

/// What delivery a message type needs, as plain data; the session layer
/// maps it to the transport's quality of service (for Zenoh: congestion
/// control, priority, express; see `bus::Qos`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Delivery {
    /// Never dropped, normal priority, may be batched: episode requests,
    /// rollouts, policies.
    Reliable,
    /// Never dropped (lockstep must not lose a step), sent at once at a high
    /// priority for latency: states and actions.
    Interactive,
    /// May be dropped under congestion, low priority: status and progress.
    BestEffort,
}

/// A message of the PILCO Lab protocol.
pub trait Message: Serialize + DeserializeOwned + Debug + Clone + Send + Sync + 'static {
    /// The type name used in the encoding's schema tag, e.g. `StateMsg`.
    const TYPE_NAME: &'static str;
    /// The delivery this message's publishers need.
    const DELIVERY: Delivery;
    /// Structural check run by every receiver after decoding.
    fn validate(&self, dims: &Dims) -> Result<(), ValidationError>;
}

/// Whether an episode's actions come from uniform random sampling or from a policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeMode {
    /// Uniformly random actions within the bounds.
    Random,
    /// Actions from the policy of `policy_version`.
    Policy,
}

/// `pilco/<run>/episode`, learner → plant and runner: run one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRequest {
    /// Episode number, unique within a run.
    pub episode: u64,
    /// The policy version the actions must come from (`ActionMsg::policy_version`).
    pub policy_version: u64,
    /// Number of steps `H`: the rollout holds `H + 1` states and `H` actions.
    pub horizon: u32,
    /// Random or policy actions.
    pub mode: EpisodeMode,
    /// Seed for the plant's reset (and the runner's random actions).
    pub seed: u64,
}

/// `pilco/<run>/state`, plant → runner: the observation at a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateMsg {
    /// Episode number.
    pub episode: u64,
    /// Step `t` in `0..horizon`.
    pub step: u32,
    /// Time since the episode's reset, seconds.
    pub t_secs: f64,
    /// Observation, `state_dim` long.
    pub x: Vec<f64>,
}

/// `pilco/<run>/action`, runner → plant: the action for `(episode, step)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionMsg {
    /// Episode number of the state this answers.
    pub episode: u64,
    /// Step of the state this answers.
    pub step: u32,
    /// Version of the policy that computed it.
    pub policy_version: u64,
    /// Action, `action_dim` long.
    pub u: Vec<f64>,
}

/// `pilco/<run>/rollout`, plant → learner: a finished episode as the plant saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutMsg {
    /// Episode number.
    pub episode: u64,
    /// Policy version of the request.
    pub policy_version: u64,
    /// `H + 1` observations `x_0 … x_H`.
    pub states: Vec<Vec<f64>>,
    /// `H` actions the plant actually applied (after clipping, or the fallback).
    pub actions_applied: Vec<Vec<f64>>,
    /// Steps whose action did not arrive in time (real-time mode), `≤ H`.
    pub late_steps: u32,
    /// `c(x_t)` for `t = 0 … H` (`H + 1` entries).
    pub step_costs: Vec<f64>,
    /// `Σ_t c(x_t)`, the episode's cost.
    pub cost: f64,
}

/// Lower and upper bound per action dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionBounds {
    /// Lower bounds, `action_dim` long.
    pub lower: Vec<f64>,
    /// Upper bounds, `action_dim` long, `upper[i] >= lower[i]`.
    pub upper: Vec<f64>,
}

impl ActionBounds {
    /// Symmetric bounds `[-u_max, u_max]`.
    pub fn symmetric(u_max: &[f64]) -> Self {
        ActionBounds {
            lower: u_max.iter().map(|u| -u).collect(),
            upper: u_max.to_vec(),
        }
    }

    /// Number of action dimensions.
    pub fn dim(&self) -> usize {
        self.lower.len()
    }

    /// Clips `u` into the bounds (element-wise; extra elements are left alone).
    pub fn clip(&self, u: &[f64]) -> Vec<f64> {
        u.iter()
            .enumerate()
            .map(|(i, &v)| match (self.lower.get(i), self.upper.get(i)) {
                (Some(&lo), Some(&hi)) => v.clamp(lo, hi),
                _ => v,
            })
            .collect()
    }

    /// Checks lengths, finiteness and `lower <= upper`.
    pub fn validate(&self, field: &str, action_dim: Option<usize>) -> Result<(), ValidationError> {
        let n = check_vec(&format!("{field}.lower"), &self.lower, action_dim)?;
        check_vec(&format!("{field}.upper"), &self.upper, Some(n))?;
        for (i, (lo, hi)) in self.lower.iter().zip(&self.upper).enumerate() {
            if lo > hi {
                return Err(ValidationError::OutOfRange {
                    field: format!("{field}[{i}]"),
                    reason: format!("lower bound {lo} is above upper bound {hi}"),
                });
            }
        }
        Ok(())
    }
}

/// Controller parameters as plain numbers. The policy is
/// `u = squash(π(x))` with PILCO's sine squashing to `[-u_max, u_max]`
/// (`squash(a) = u_max · (9 sin a + sin 3a) / 8`), except for `Random`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerParams {
    /// Uniformly random actions within `bounds` (no squashing).
    Random {
        /// Sampling bounds.
        bounds: ActionBounds,
    },
    /// RBF network `π_e(x) = Σ_i w_ie exp(-½ (x - c_i)ᵀ Λ_e⁻¹ (x - c_i))`,
    /// `Λ_e = diag(exp(2 · log_lengthscales[e]))`.
    Rbf {
        /// `n × state_dim` support points `c_i`.
        centres: Vec<Vec<f64>>,
        /// `n × action_dim` weights, `weights[i][e] = w_ie`.
        weights: Vec<Vec<f64>>,
        /// `action_dim × state_dim` log length scales (ARD, per action output).
        log_lengthscales: Vec<Vec<f64>>,
    },
    /// Linear controller `π(x) = W x + b`.
    Linear {
        /// `action_dim × state_dim` matrix `W`, row-major.
        w: Vec<Vec<f64>>,
        /// `action_dim` offsets.
        b: Vec<f64>,
    },
}

/// `pilco/<run>/policy`, learner → runner (also answered by a queryable).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMsg {
    /// Policy version, increasing within a run.
    pub version: u64,
    /// Controller parameters.
    pub controller: ControllerParams,
    /// Squashing bounds: actions lie in `[-u_max, u_max]`, `action_dim` long, positive.
    pub u_max: Vec<f64>,
}

/// Phase a node reports in its [`StatusMsg`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Phase {
    /// Starting up.
    Starting,
    /// Waiting for work.
    Idle,
    /// Running an episode.
    Rollout,
    /// Training the dynamics model.
    Training,
    /// Optimising the policy.
    Optimising,
    /// Finished.
    Done,
    /// Failed; `message` says why.
    Failed,
}

/// A named duration in a [`StatusMsg`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// What was timed, e.g. `train` or `optimise`.
    pub label: String,
    /// Duration, seconds.
    pub secs: f64,
}

/// `pilco/<run>/status/<node>`, any node → lab: progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusMsg {
    /// The reporting node's name.
    pub node: String,
    /// Current phase.
    pub phase: Phase,
    /// Current episode, if any.
    #[serde(default)]
    pub episode: Option<u64>,
    /// Current learning iteration, if any.
    #[serde(default)]
    pub iteration: Option<u32>,
    /// Predicted cost `J(θ)` of the current policy, if known.
    #[serde(default)]
    pub predicted_j: Option<f64>,
    /// Negative log marginal likelihood of the dynamics model, if known.
    #[serde(default)]
    pub nlml: Option<f64>,
    /// Time since the node started, seconds.
    pub elapsed_secs: f64,
    /// Durations of the latest pieces of work.
    #[serde(default)]
    pub timings: Vec<Timing>,
    /// Free text for humans.
    #[serde(default)]
    pub message: String,
}

/// Which dynamics model made a [`PredictionMsg`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum ModelKind {
    /// The full Gaussian process (every transition a support point).
    Full,
    /// The sparse GP (FITC) with `inducing` inducing inputs.
    Sparse,
}

/// Largest state dimension a [`PredictionMsg`] may carry when the receiver
/// does not know the plant's (it bounds the covariance rows' length check).
pub const MAX_PREDICTION_STATE_DIM: usize = 1024;

/// `pilco/<run>/prediction`, learner → lab, recorder: what the learner's
/// model predicts for the policy it publishes (published just before the
/// [`PolicyMsg`] of the same version). The state distribution over the
/// horizon, `x_t ~ N(m_t, S_t)` for `t = 0..=H` (`m_0`, `S_0`: the start
/// distribution), under the optimised policy and the trained model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictionMsg {
    /// The version of the policy this prediction is of.
    pub policy_version: u64,
    /// The index of the episode the policy is learned for (as in the
    /// learner's [`StatusMsg::episode`] of the iteration).
    pub episode: u64,
    /// The model that made the prediction.
    pub model: ModelKind,
    /// Inducing inputs of the sparse model (`model = sparse` only).
    #[serde(default)]
    pub inducing: Option<u32>,
    /// Transitions the model was trained on.
    pub transitions: u64,
    /// Predicted expected cost `J(θ)` of the policy.
    pub predicted_j: f64,
    /// Negative log marginal likelihood of the trained model (FITC's for
    /// the sparse model), summed over outputs.
    pub nlml: f64,
    /// Predicted state means `m_0 .. m_H`, each `state_dim` long.
    pub means: Vec<Vec<f64>>,
    /// Predicted state covariances `S_0 .. S_H`, each row-major,
    /// `state_dim²` long, symmetric with a nonnegative diagonal.
    pub covariances: Vec<Vec<f64>>,
}

impl ModelKind {
    /// The model for humans: `"full GP"` or `"sparse GP (FITC, M = 300)"`.
    pub fn describe(self, inducing: Option<u32>) -> String {
        match (self, inducing) {
            (ModelKind::Sparse, Some(m)) => format!("sparse GP (FITC, M = {m})"),
            (ModelKind::Sparse, None) => "sparse GP (FITC)".to_owned(),
            (ModelKind::Full, _) => "full GP".to_owned(),
        }
    }
}

impl PredictionMsg {
    /// Which model made it, for humans ([`ModelKind::describe`]).
    pub fn model_description(&self) -> String {
        self.model.describe(self.inducing)
    }

    /// The predicted variances of state `i` over the horizon (the diagonal
    /// of each `S_t`), if `i` is a state index.
    pub fn variances(&self, i: usize) -> Option<Vec<f64>> {
        let d = self.means.first()?.len();
        if i >= d {
            return None;
        }
        self.covariances
            .iter()
            .map(|s| s.get(i * d + i).copied())
            .collect()
    }
}

// ---------------------------------------------------------------------------
// Validation helpers.

fn check_finite(field: &str, v: &[f64]) -> Result<(), ValidationError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(ValidationError::NotFinite {
            field: format!("{field}[{i}]"),
            value: v[i],
        }),
        None => Ok(()),
    }
}

fn check_scalar(field: &str, v: f64) -> Result<(), ValidationError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ValidationError::NotFinite {
            field: field.to_owned(),
            value: v,
        })
    }
}

/// Non-empty, of length `expected` if given, finite. Returns the length.
pub(crate) fn check_vec(
    field: &str,
    v: &[f64],
    expected: Option<usize>,
) -> Result<usize, ValidationError> {
    if v.is_empty() {
        return Err(ValidationError::Empty {
            field: field.to_owned(),
        });
    }
    if let Some(expected) = expected {
        if v.len() != expected {
            return Err(ValidationError::WrongDimension {
                field: field.to_owned(),
                expected,
                found: v.len(),
            });
        }
    }
    check_finite(field, v)?;
    Ok(v.len())
}

/// Non-empty rows, each of length `cols` (or of the first row's length), finite.
/// Returns the column count.
fn check_rows(
    field: &str,
    rows: &[Vec<f64>],
    cols: Option<usize>,
) -> Result<usize, ValidationError> {
    if rows.is_empty() {
        return Err(ValidationError::Empty {
            field: field.to_owned(),
        });
    }
    let mut cols = cols;
    for (i, row) in rows.iter().enumerate() {
        let n = check_vec(&format!("{field}[{i}]"), row, cols)?;
        cols = Some(n);
    }
    Ok(cols.unwrap_or(0))
}

fn check_len(
    field: &str,
    found: usize,
    expected: usize,
    rule: &'static str,
) -> Result<(), ValidationError> {
    if found == expected {
        Ok(())
    } else {
        Err(ValidationError::InconsistentLength {
            field: field.to_owned(),
            expected,
            found,
            rule,
        })
    }
}

// ---------------------------------------------------------------------------
// Message impls.

impl Message for EpisodeRequest {
    const TYPE_NAME: &'static str = "EpisodeRequest";
    const DELIVERY: Delivery = Delivery::Reliable;

    fn validate(&self, _dims: &Dims) -> Result<(), ValidationError> {
        if self.horizon == 0 || self.horizon > MAX_HORIZON {
            return Err(ValidationError::OutOfRange {
                field: "horizon".into(),
                reason: format!("{} is not in 1..={MAX_HORIZON}", self.horizon),
            });
        }
        Ok(())
    }
}

impl Message for StateMsg {
    const TYPE_NAME: &'static str = "StateMsg";
    const DELIVERY: Delivery = Delivery::Interactive;

    fn validate(&self, dims: &Dims) -> Result<(), ValidationError> {
        check_scalar("t_secs", self.t_secs)?;
        check_vec("x", &self.x, dims.state_dim)?;
        Ok(())
    }
}

impl Message for ActionMsg {
    const TYPE_NAME: &'static str = "ActionMsg";
    const DELIVERY: Delivery = Delivery::Interactive;

    fn validate(&self, dims: &Dims) -> Result<(), ValidationError> {
        check_vec("u", &self.u, dims.action_dim)?;
        Ok(())
    }
}

impl Message for RolloutMsg {
    const TYPE_NAME: &'static str = "RolloutMsg";
    const DELIVERY: Delivery = Delivery::Reliable;

    fn validate(&self, dims: &Dims) -> Result<(), ValidationError> {
        check_rows("states", &self.states, dims.state_dim)?;
        let horizon = self.states.len() - 1;
        if horizon == 0 {
            return Err(ValidationError::Empty {
                field: "actions_applied".into(),
            });
        }
        check_len(
            "actions_applied",
            self.actions_applied.len(),
            horizon,
            "one per step: states - 1",
        )?;
        check_rows("actions_applied", &self.actions_applied, dims.action_dim)?;
        check_len(
            "step_costs",
            self.step_costs.len(),
            self.states.len(),
            "one per state",
        )?;
        check_finite("step_costs", &self.step_costs)?;
        check_scalar("cost", self.cost)?;
        if self.late_steps as usize > horizon {
            return Err(ValidationError::OutOfRange {
                field: "late_steps".into(),
                reason: format!("{} exceeds the {horizon} steps", self.late_steps),
            });
        }
        Ok(())
    }
}

impl ControllerParams {
    /// Checks shapes against `dims` (and against each other), and finiteness.
    pub fn validate(&self, dims: &Dims) -> Result<(), ValidationError> {
        match self {
            ControllerParams::Random { bounds } => {
                bounds.validate("controller.random.bounds", dims.action_dim)
            }
            ControllerParams::Rbf {
                centres,
                weights,
                log_lengthscales,
            } => {
                let d = check_rows("controller.rbf.centres", centres, dims.state_dim)?;
                check_len(
                    "controller.rbf.weights",
                    weights.len(),
                    centres.len(),
                    "one row per centre",
                )?;
                let e = check_rows("controller.rbf.weights", weights, dims.action_dim)?;
                check_len(
                    "controller.rbf.log_lengthscales",
                    log_lengthscales.len(),
                    e,
                    "one row per action dimension",
                )?;
                check_rows("controller.rbf.log_lengthscales", log_lengthscales, Some(d))?;
                Ok(())
            }
            ControllerParams::Linear { w, b } => {
                check_rows("controller.linear.w", w, dims.state_dim)?;
                if let Some(e) = dims.action_dim {
                    check_len(
                        "controller.linear.w",
                        w.len(),
                        e,
                        "one row per action dimension",
                    )?;
                }
                check_vec("controller.linear.b", b, Some(w.len()))?;
                Ok(())
            }
        }
    }

    /// Number of action dimensions the parameters produce.
    pub fn action_dim(&self) -> usize {
        match self {
            ControllerParams::Random { bounds } => bounds.dim(),
            ControllerParams::Rbf { weights, .. } => weights.first().map_or(0, Vec::len),
            ControllerParams::Linear { b, .. } => b.len(),
        }
    }
}

impl Message for PolicyMsg {
    const TYPE_NAME: &'static str = "PolicyMsg";
    const DELIVERY: Delivery = Delivery::Reliable;

    fn validate(&self, dims: &Dims) -> Result<(), ValidationError> {
        self.controller.validate(dims)?;
        let e = self.controller.action_dim();
        check_vec("u_max", &self.u_max, Some(dims.action_dim.unwrap_or(e)))?;
        if let Some(i) = self.u_max.iter().position(|&u| u <= 0.0) {
            return Err(ValidationError::OutOfRange {
                field: format!("u_max[{i}]"),
                reason: format!("{} is not positive", self.u_max[i]),
            });
        }
        check_len(
            "u_max",
            self.u_max.len(),
            e,
            "one per action dimension of the controller",
        )?;
        Ok(())
    }
}

impl Message for StatusMsg {
    const TYPE_NAME: &'static str = "StatusMsg";
    const DELIVERY: Delivery = Delivery::BestEffort;

    fn validate(&self, _dims: &Dims) -> Result<(), ValidationError> {
        if self.node.is_empty() {
            return Err(ValidationError::Empty {
                field: "node".into(),
            });
        }
        if let Some(j) = self.predicted_j {
            check_scalar("predicted_j", j)?;
        }
        if let Some(n) = self.nlml {
            check_scalar("nlml", n)?;
        }
        check_scalar("elapsed_secs", self.elapsed_secs)?;
        for (i, t) in self.timings.iter().enumerate() {
            check_scalar(&format!("timings[{i}].secs"), t.secs)?;
        }
        Ok(())
    }
}

impl Message for PredictionMsg {
    const TYPE_NAME: &'static str = "PredictionMsg";
    const DELIVERY: Delivery = Delivery::Reliable;

    fn validate(&self, dims: &Dims) -> Result<(), ValidationError> {
        let d = check_rows("means", &self.means, dims.state_dim)?;
        if dims.state_dim.is_none() && d > MAX_PREDICTION_STATE_DIM {
            return Err(ValidationError::OutOfRange {
                field: "means[0]".into(),
                reason: format!(
                    "{d} states, more than the {MAX_PREDICTION_STATE_DIM} a prediction may carry"
                ),
            });
        }
        check_len(
            "covariances",
            self.covariances.len(),
            self.means.len(),
            "one covariance per mean",
        )?;
        check_rows("covariances", &self.covariances, Some(d * d))?;
        for (t, s) in self.covariances.iter().enumerate() {
            for i in 0..d {
                if s[i * d + i] < 0.0 {
                    return Err(ValidationError::OutOfRange {
                        field: format!("covariances[{t}][{}]", i * d + i),
                        reason: format!("variance {} is negative", s[i * d + i]),
                    });
                }
                for j in 0..i {
                    let (a, b) = (s[i * d + j], s[j * d + i]);
                    let scale = a.abs().max(b.abs()).max(f64::MIN_POSITIVE);
                    if (a - b).abs() > 1e-9 * scale {
                        return Err(ValidationError::OutOfRange {
                            field: format!("covariances[{t}][{}]", i * d + j),
                            reason: format!("not symmetric: {a} against {b} at [{}]", j * d + i),
                        });
                    }
                }
            }
        }
        check_scalar("predicted_j", self.predicted_j)?;
        check_scalar("nlml", self.nlml)?;
        match (self.model, self.inducing) {
            (ModelKind::Sparse, None) => Err(ValidationError::Empty {
                field: "inducing".into(),
            }),
            (ModelKind::Sparse, Some(0)) => Err(ValidationError::OutOfRange {
                field: "inducing".into(),
                reason: "a sparse model has at least one inducing input".into(),
            }),
            (ModelKind::Full, Some(m)) => Err(ValidationError::OutOfRange {
                field: "inducing".into(),
                reason: format!("{m} inducing inputs given for the full GP, which has none"),
            }),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout() -> RolloutMsg {
        RolloutMsg {
            episode: 1,
            policy_version: 0,
            states: vec![vec![0.0, 1.0], vec![0.5, 1.0], vec![1.0, 1.0]],
            actions_applied: vec![vec![0.1], vec![0.2]],
            late_steps: 0,
            step_costs: vec![1.0, 0.5, 0.0],
            cost: 1.5,
        }
    }

    fn prediction() -> PredictionMsg {
        PredictionMsg {
            policy_version: 1,
            episode: 1,
            model: ModelKind::Full,
            inducing: None,
            transitions: 15,
            predicted_j: 4.5,
            nlml: -20.0,
            means: vec![vec![10.0, 0.0], vec![31.5, 60.0]],
            covariances: vec![vec![0.04, 0.0, 0.0, 1.0], vec![2.25, 0.5, 0.5, 16.0]],
        }
    }

    #[test]
    fn prediction_validation_names_what_is_wrong() {
        prediction().validate(&Dims::new(2, 1)).unwrap();
        prediction().validate(&Dims::ANY).unwrap();
        assert_eq!(prediction().variances(1), Some(vec![1.0, 16.0]));
        assert_eq!(prediction().variances(2), None);
        let sparse = PredictionMsg {
            model: ModelKind::Sparse,
            inducing: Some(40),
            ..prediction()
        };
        sparse.validate(&Dims::ANY).unwrap();
        assert_eq!(sparse.model_description(), "sparse GP (FITC, M = 40)");
        assert_eq!(prediction().model_description(), "full GP");
        let err = |m: PredictionMsg, dims: Dims| m.validate(&dims).unwrap_err().to_string();
        let mut m = prediction();
        m.covariances[1][3] = -1.0;
        assert!(err(m, Dims::ANY).contains("covariances[1][3]"));
        let mut m = prediction();
        m.covariances[1][1] = 0.7;
        let e = err(m, Dims::ANY);
        assert!(
            e.contains("covariances[1][2]") && e.contains("not symmetric"),
            "{e}"
        );
        let mut m = prediction();
        m.covariances.pop();
        assert!(err(m, Dims::ANY).contains("one covariance per mean"));
        let mut m = prediction();
        m.covariances[0].pop();
        assert!(err(m, Dims::ANY).contains("covariances[0]"));
        assert!(err(prediction(), Dims::new(3, 1)).contains("means[0]"));
        let mut m = prediction();
        m.means[1][0] = f64::NAN;
        assert!(err(m, Dims::ANY).contains("means[1][0]"));
        let mut m = prediction();
        m.predicted_j = f64::INFINITY;
        assert!(err(m, Dims::ANY).contains("predicted_j"));
        let m = PredictionMsg {
            model: ModelKind::Sparse,
            ..prediction()
        };
        assert!(err(m, Dims::ANY).contains("inducing"));
        let m = PredictionMsg {
            inducing: Some(3),
            ..prediction()
        };
        assert!(err(m, Dims::ANY).contains("full GP"));
        let m = PredictionMsg {
            means: Vec::new(),
            covariances: Vec::new(),
            ..prediction()
        };
        assert!(err(m, Dims::ANY).contains("`means` is empty"));
    }

    #[test]
    fn rollout_valid_with_and_without_dims() {
        rollout().validate(&Dims::new(2, 1)).unwrap();
        rollout().validate(&Dims::ANY).unwrap();
    }

    #[test]
    fn rollout_inconsistent_rows_name_the_row() {
        let mut r = rollout();
        r.states[2] = vec![1.0];
        let err = r.validate(&Dims::ANY).unwrap_err();
        assert_eq!(
            err,
            ValidationError::WrongDimension {
                field: "states[2]".into(),
                expected: 2,
                found: 1
            }
        );
    }

    #[test]
    fn rollout_action_count_must_be_states_minus_one() {
        let mut r = rollout();
        r.actions_applied.pop();
        let err = r.validate(&Dims::ANY).unwrap_err().to_string();
        assert!(err.contains("actions_applied"), "{err}");
        assert!(err.contains("expected 2"), "{err}");
        assert!(err.contains("found 1"), "{err}");
    }

    #[test]
    fn rollout_late_steps_bounded_and_costs_finite() {
        let mut r = rollout();
        r.late_steps = 3;
        let err = r.validate(&Dims::ANY).unwrap_err().to_string();
        assert!(err.contains("late_steps"), "{err}");
        let mut r = rollout();
        r.step_costs[1] = f64::INFINITY;
        let err = r.validate(&Dims::ANY).unwrap_err().to_string();
        assert!(
            err.contains("step_costs[1]") && err.contains("not finite"),
            "{err}"
        );
        let mut r = rollout();
        r.step_costs.pop();
        assert!(r
            .validate(&Dims::ANY)
            .unwrap_err()
            .to_string()
            .contains("step_costs"));
    }

    #[test]
    fn rollout_with_a_single_state_is_rejected() {
        let mut r = rollout();
        r.states.truncate(1);
        r.actions_applied.clear();
        r.step_costs.truncate(1);
        let err = r.validate(&Dims::ANY).unwrap_err();
        assert!(matches!(err, ValidationError::Empty { ref field } if field == "actions_applied"));
    }

    #[test]
    fn action_wrong_dimension_and_nan() {
        let a = ActionMsg {
            episode: 0,
            step: 0,
            policy_version: 0,
            u: vec![0.0, f64::NAN],
        };
        let err = a.validate(&Dims::new(3, 1)).unwrap_err().to_string();
        assert_eq!(
            err,
            "field `u` has the wrong dimension: expected 1, found 2"
        );
        let err = a.validate(&Dims::ANY).unwrap_err().to_string();
        assert_eq!(err, "field `u[1]` is not finite (NaN)");
        let empty = ActionMsg { u: vec![], ..a };
        assert_eq!(
            empty.validate(&Dims::ANY).unwrap_err().to_string(),
            "field `u` is empty"
        );
    }

    #[test]
    fn episode_horizon_range() {
        let mut e = EpisodeRequest {
            episode: 0,
            policy_version: 0,
            horizon: 0,
            mode: EpisodeMode::Random,
            seed: 1,
        };
        assert!(e
            .validate(&Dims::ANY)
            .unwrap_err()
            .to_string()
            .contains("horizon"));
        e.horizon = MAX_HORIZON + 1;
        assert!(e.validate(&Dims::ANY).is_err());
        e.horizon = 30;
        e.validate(&Dims::ANY).unwrap();
    }

    #[test]
    fn policy_shapes() {
        let rbf = PolicyMsg {
            version: 3,
            controller: ControllerParams::Rbf {
                centres: vec![vec![0.0, 0.0], vec![1.0, 1.0], vec![2.0, 0.0]],
                weights: vec![vec![0.1], vec![0.2], vec![0.3]],
                log_lengthscales: vec![vec![0.0, 0.1]],
            },
            u_max: vec![20.0],
        };
        rbf.validate(&Dims::new(2, 1)).unwrap();
        rbf.validate(&Dims::ANY).unwrap();
        let err = rbf.validate(&Dims::new(3, 1)).unwrap_err().to_string();
        assert!(err.contains("controller.rbf.centres[0]"), "{err}");
        let err = rbf.validate(&Dims::new(2, 2)).unwrap_err().to_string();
        assert!(err.contains("controller.rbf.weights[0]"), "{err}");

        let mut bad = rbf.clone();
        if let ControllerParams::Rbf { weights, .. } = &mut bad.controller {
            weights.pop();
        }
        let err = bad.validate(&Dims::ANY).unwrap_err().to_string();
        assert!(err.contains("one row per centre"), "{err}");

        let mut bad = rbf.clone();
        bad.u_max = vec![-1.0];
        assert!(bad
            .validate(&Dims::ANY)
            .unwrap_err()
            .to_string()
            .contains("not positive"));
        bad.u_max = vec![1.0, 1.0];
        assert!(bad
            .validate(&Dims::ANY)
            .unwrap_err()
            .to_string()
            .contains("u_max"));

        let lin = PolicyMsg {
            version: 1,
            controller: ControllerParams::Linear {
                w: vec![vec![1.0, 2.0]],
                b: vec![0.5, 0.1],
            },
            u_max: vec![1.0],
        };
        let err = lin.validate(&Dims::new(2, 1)).unwrap_err().to_string();
        assert!(err.contains("controller.linear.b"), "{err}");

        let random = PolicyMsg {
            version: 0,
            controller: ControllerParams::Random {
                bounds: ActionBounds {
                    lower: vec![1.0],
                    upper: vec![-1.0],
                },
            },
            u_max: vec![1.0],
        };
        let err = random.validate(&Dims::new(2, 1)).unwrap_err().to_string();
        assert!(
            err.contains("lower bound 1 is above upper bound -1"),
            "{err}"
        );
    }

    #[test]
    fn status_checks_numbers() {
        let mut s = StatusMsg {
            node: "learner".into(),
            phase: Phase::Training,
            episode: Some(2),
            iteration: Some(1),
            predicted_j: Some(3.0),
            nlml: Some(f64::NEG_INFINITY),
            elapsed_secs: 1.0,
            timings: vec![],
            message: String::new(),
        };
        let err = s.validate(&Dims::ANY).unwrap_err().to_string();
        assert!(err.contains("nlml"), "{err}");
        s.nlml = None;
        s.validate(&Dims::ANY).unwrap();
        s.node.clear();
        assert!(s.validate(&Dims::ANY).is_err());
    }

    #[test]
    fn bounds_clip() {
        let b = ActionBounds::symmetric(&[1.0, 2.0]);
        assert_eq!(b.clip(&[3.0, -5.0]), vec![1.0, -2.0]);
        assert_eq!(b.clip(&[0.5, 0.5]), vec![0.5, 0.5]);
    }
}
