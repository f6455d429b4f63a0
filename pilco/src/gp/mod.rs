//! Gaussian-process dynamics models: one GP per output dimension over shared
//! training inputs, SE-ARD kernels, and a prior mean that is zero, the
//! identity on the state part, or linear `m_e(x) = a_eᵀ x + b_e`.
//!
//! Every mean function is affine, so internally a model carries, per output,
//! a weight vector `a_e` and a bias `b_e` (zero for [`MeanKind::Zero`], the
//! unit vector `e_e` for [`MeanKind::Identity`]). The GP itself models the
//! residual `y - m(X)`; predictions add the mean back. At a Gaussian input
//! this makes the linear-mean moments the zero-mean moments of the residual
//! GP plus an exactly known affine term (see [`moments`]).
//!
//! * [`GpModel::new`] builds the posterior (Cholesky with jitter escalation).
//! * [`GpModel::predict`] predicts at a deterministic input.
//! * [`GpModel::moments`] predicts at `x ~ N(mu, Sigma)`, optionally with
//!   derivatives (see [`moments`]).
//! * [`train`] fits hyperparameters by maximising the marginal likelihood.
//! * [`sparse`]: the FITC sparse model ([`SparseGpModel`]) with the same
//!   means, moments and derivatives, and its training.

pub mod moments;
pub mod param_derivs;
pub mod sparse;
pub mod train;

use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::linalg::{Cholesky, LinalgError};

pub use sparse::{Inducing, SparseGpModel};

mod dynamics_model;
pub use dynamics_model::DynamicsModel;

pub use moments::{
    moment_match, moment_match_with_cache, moment_match_with_cache_threads,
    moment_match_with_param_cache, GaussianInput, GpParts, MomentCache, MomentDerivatives,
    MomentOptions, Moments, OutputParts, ParamAdjoint, VarianceKind,
};

/// The prior mean family of a GP dynamics model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum MeanKind {
    /// `m_e(x) = 0`.
    Zero,
    /// `m_e(x) = x_e`: output `e` is input `e` (the state part of `x = (state, action)`),
    /// equivalent to PILCO's difference targets.
    Identity,
    /// `m_e(x) = a_eᵀ x + b_e`, with `a_e`, `b_e` learned by marginal likelihood.
    Linear,
}

impl std::fmt::Display for MeanKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            MeanKind::Zero => "zero",
            MeanKind::Identity => "identity",
            MeanKind::Linear => "linear",
        })
    }
}

/// Hyperparameters of the GP of one output dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputHyper {
    /// `log ℓ_d`, one per input dimension.
    pub log_lengthscales: Vec<f64>,
    /// `log σ_f` (signal standard deviation).
    pub log_signal_std: f64,
    /// `log σ_n` (noise standard deviation).
    pub log_noise_std: f64,
    /// Mean weights `a_e` (length D).
    pub mean_weights: Vec<f64>,
    /// Mean bias `b_e`.
    pub mean_bias: f64,
}

impl OutputHyper {
    /// Squared length scales `ℓ_d²`.
    pub fn lengthscales_sq(&self) -> Vec<f64> {
        self.log_lengthscales
            .iter()
            .map(|l| (2.0 * l).exp())
            .collect()
    }
    /// Signal variance `σ_f²`.
    pub fn signal_var(&self) -> f64 {
        (2.0 * self.log_signal_std).exp()
    }
    /// Noise variance `σ_n²`.
    pub fn noise_var(&self) -> f64 {
        (2.0 * self.log_noise_std).exp()
    }
    /// Prior mean at `x`.
    pub fn mean_at(&self, x: &[f64]) -> f64 {
        self.mean_bias
            + self
                .mean_weights
                .iter()
                .zip(x)
                .map(|(a, xi)| a * xi)
                .sum::<f64>()
    }
}

/// Errors of GP construction, training and prediction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GpError {
    /// Shapes do not agree.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A value is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(String),
    /// The model needs at least one training point.
    #[error("no training data")]
    NoData,
    /// The identity mean needs as many inputs as outputs (state first).
    #[error("identity mean needs E <= D (E = {e}, D = {d})")]
    IdentityNeedsStateInputs {
        /// Outputs.
        e: usize,
        /// Inputs.
        d: usize,
    },
    /// A factorisation failed.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// Training options are invalid (see [`train::TrainOptions`]).
    #[error("invalid training options: {0}")]
    InvalidOptions(String),
    /// Training failed for an output.
    #[error("training output {output} failed: {reason}")]
    Training {
        /// Output index.
        output: usize,
        /// Why.
        reason: String,
    },
}

/// Posterior quantities of one output's GP.
#[derive(Debug, Clone)]
pub struct OutputPosterior {
    /// Cholesky factor of `K + σ_n² I` (with any jitter that was needed).
    pub chol: Cholesky,
    /// `β = (K + σ_n² I)^-1 (y - m(X))`.
    pub beta: Vec<f64>,
    /// `(K + σ_n² I)^-1`, needed for the posterior variance at uncertain inputs.
    pub inv_k: Mat<f64>,
}

/// A trained multi-output GP dynamics model.
#[derive(Debug, Clone)]
pub struct GpModel {
    inputs: Mat<f64>,
    targets: Mat<f64>,
    mean: MeanKind,
    hypers: Vec<OutputHyper>,
    posts: Vec<OutputPosterior>,
    /// `ℓ²` per output, cached for moment matching.
    lsq_cache: Vec<Vec<f64>>,
}

/// Squared-exponential ARD kernel `σ_f² exp(-½ Σ_d (x_d - x'_d)² / ℓ_d²)`.
pub fn se_ard(x1: &[f64], x2: &[f64], inv_lsq: &[f64], signal_var: f64) -> f64 {
    let mut s = 0.0;
    for d in 0..inv_lsq.len() {
        let r = x1[d] - x2[d];
        s += r * r * inv_lsq[d];
    }
    signal_var * crate::linalg::exp_fast(-0.5 * s)
}

/// Kernel matrix `K(X, X)` of one output (no noise).
pub fn kernel_matrix(inputs: &Mat<f64>, hyp: &OutputHyper) -> Mat<f64> {
    let n = inputs.nrows();
    let d = inputs.ncols();
    let inv_lsq: Vec<f64> = hyp.lengthscales_sq().iter().map(|l| 1.0 / l).collect();
    let sf2 = hyp.signal_var();
    let mut k = Mat::<f64>::zeros(n, n);
    let mut xi = vec![0.0; d];
    let mut xj = vec![0.0; d];
    for i in 0..n {
        for c in 0..d {
            xi[c] = inputs[(i, c)];
        }
        k[(i, i)] = sf2;
        for j in 0..i {
            for c in 0..d {
                xj[c] = inputs[(j, c)];
            }
            let v = se_ard(&xi, &xj, &inv_lsq, sf2);
            k[(i, j)] = v;
            k[(j, i)] = v;
        }
    }
    k
}

/// The mean weights and bias implied by a fixed mean family for output `e`.
pub fn fixed_mean_params(kind: MeanKind, e: usize, d: usize) -> (Vec<f64>, f64) {
    let mut a = vec![0.0; d];
    if kind == MeanKind::Identity && e < d {
        a[e] = 1.0;
    }
    (a, 0.0)
}

impl GpModel {
    /// Build the posterior of a model from training data and hyperparameters.
    ///
    /// `inputs` is `n x D`, `targets` `n x E`, `hypers` has `E` entries each
    /// with `D` length scales and `D` mean weights. For [`MeanKind::Zero`] and
    /// [`MeanKind::Identity`] the mean weights must be the fixed ones
    /// ([`fixed_mean_params`]); they are checked.
    pub fn new(
        inputs: Mat<f64>,
        targets: Mat<f64>,
        mean: MeanKind,
        hypers: Vec<OutputHyper>,
    ) -> Result<Self, GpError> {
        let (n, d) = (inputs.nrows(), inputs.ncols());
        let e = targets.ncols();
        validate_data(&inputs, &targets)?;
        check_hypers(mean, &hypers, d, e)?;
        let mut posts = Vec::with_capacity(e);
        for (o, h) in hypers.iter().enumerate() {
            let mut k = kernel_matrix(&inputs, h);
            let sn2 = h.noise_var();
            for i in 0..n {
                k[(i, i)] += sn2;
            }
            let chol = Cholesky::new_jittered(k.as_ref(), &format!("kernel matrix of output {o}"))?;
            let resid = residual(&inputs, &targets, h, o);
            let beta = chol.solve_vec(&resid);
            let inv_k = chol.inverse();
            posts.push(OutputPosterior { chol, beta, inv_k });
        }
        let lsq_cache = hypers.iter().map(OutputHyper::lengthscales_sq).collect();
        Ok(Self {
            inputs,
            targets,
            mean,
            hypers,
            posts,
            lsq_cache,
        })
    }

    /// Training inputs (`n x D`).
    pub fn inputs(&self) -> &Mat<f64> {
        &self.inputs
    }
    /// Training targets (`n x E`).
    pub fn targets(&self) -> &Mat<f64> {
        &self.targets
    }
    /// Mean family.
    pub fn mean_kind(&self) -> MeanKind {
        self.mean
    }
    /// Hyperparameters, one entry per output.
    pub fn hypers(&self) -> &[OutputHyper] {
        &self.hypers
    }
    /// Posterior quantities, one entry per output.
    pub fn posteriors(&self) -> &[OutputPosterior] {
        &self.posts
    }
    /// Number of training points.
    pub fn n(&self) -> usize {
        self.inputs.nrows()
    }
    /// Input dimension D.
    pub fn input_dim(&self) -> usize {
        self.inputs.ncols()
    }
    /// Output dimension E.
    pub fn output_dim(&self) -> usize {
        self.targets.ncols()
    }

    /// Predictive mean and latent variance (no noise) of every output at a
    /// deterministic input `x` (length D).
    pub fn predict(&self, x: &[f64]) -> Result<(Vec<f64>, Vec<f64>), GpError> {
        let d = self.input_dim();
        check_input(x, d)?;
        let n = self.n();
        let mut means = Vec::with_capacity(self.output_dim());
        let mut vars = Vec::with_capacity(self.output_dim());
        let mut xi = vec![0.0; d];
        for (h, p) in self.hypers.iter().zip(&self.posts) {
            let inv_lsq: Vec<f64> = h.lengthscales_sq().iter().map(|l| 1.0 / l).collect();
            let sf2 = h.signal_var();
            let kx = Mat::from_fn(n, 1, |i, _| {
                for c in 0..d {
                    xi[c] = self.inputs[(i, c)];
                }
                se_ard(&xi, x, &inv_lsq, sf2)
            });
            let mean: f64 = (0..n).map(|i| kx[(i, 0)] * p.beta[i]).sum::<f64>() + h.mean_at(x);
            let v = p.chol.solve(kx.as_ref());
            let quad: f64 = (0..n).map(|i| kx[(i, 0)] * v[(i, 0)]).sum();
            means.push(mean);
            vars.push((sf2 - quad).max(0.0));
        }
        Ok((means, vars))
    }
}

/// Residual targets `y_e - m_e(X)` of output `e`, what the GP of output
/// `e` models.
pub(crate) fn residual(
    inputs: &Mat<f64>,
    targets: &Mat<f64>,
    h: &OutputHyper,
    e: usize,
) -> Vec<f64> {
    let (n, d) = (inputs.nrows(), inputs.ncols());
    let mut xi = vec![0.0; d];
    (0..n)
        .map(|i| {
            for (c, v) in xi.iter_mut().enumerate() {
                *v = inputs[(i, c)];
            }
            targets[(i, e)] - h.mean_at(&xi)
        })
        .collect()
}

/// Check a deterministic prediction input: length `d`, finite.
pub(crate) fn check_input(x: &[f64], d: usize) -> Result<(), GpError> {
    if x.len() != d {
        return Err(GpError::Dimension(format!(
            "input of length {} for D = {d}",
            x.len()
        )));
    }
    if x.iter().any(|v| !v.is_finite()) {
        return Err(GpError::NonFinite("prediction input".into()));
    }
    Ok(())
}

/// Check training data shapes and finiteness.
pub fn validate_data(inputs: &Mat<f64>, targets: &Mat<f64>) -> Result<(), GpError> {
    let n = inputs.nrows();
    if n == 0 {
        return Err(GpError::NoData);
    }
    if targets.nrows() != n {
        return Err(GpError::Dimension(format!(
            "{n} input rows but {} target rows",
            targets.nrows()
        )));
    }
    if inputs.ncols() == 0 || targets.ncols() == 0 {
        return Err(GpError::Dimension("zero input or output dimension".into()));
    }
    crate::linalg::check_finite(inputs.as_ref(), "training inputs")
        .map_err(|e| GpError::NonFinite(e.to_string()))?;
    crate::linalg::check_finite(targets.as_ref(), "training targets")
        .map_err(|e| GpError::NonFinite(e.to_string()))?;
    Ok(())
}
/// Checks hyperparameters against the data shapes and the mean family: the
/// rule [`GpModel::new`] and the sparse model's constructor share.
pub(crate) fn check_hypers(
    mean: MeanKind,
    hypers: &[OutputHyper],
    d: usize,
    e: usize,
) -> Result<(), GpError> {
    if mean == MeanKind::Identity && e > d {
        return Err(GpError::IdentityNeedsStateInputs { e, d });
    }
    if hypers.len() != e {
        return Err(GpError::Dimension(format!(
            "{} hyperparameter sets for {e} outputs",
            hypers.len()
        )));
    }
    for (o, h) in hypers.iter().enumerate() {
        if h.log_lengthscales.len() != d || h.mean_weights.len() != d {
            return Err(GpError::Dimension(format!(
                "output {o}: {} length scales and {} mean weights for D = {d}",
                h.log_lengthscales.len(),
                h.mean_weights.len()
            )));
        }
        let finite = h.log_lengthscales.iter().all(|v| v.is_finite())
            && h.mean_weights.iter().all(|v| v.is_finite())
            && h.log_signal_std.is_finite()
            && h.log_noise_std.is_finite()
            && h.mean_bias.is_finite();
        if !finite {
            return Err(GpError::NonFinite(format!("hyperparameters of output {o}")));
        }
        if mean != MeanKind::Linear {
            let (a, b) = fixed_mean_params(mean, o, d);
            if a != h.mean_weights || b != h.mean_bias {
                return Err(GpError::Dimension(format!(
                    "output {o}: mean parameters differ from the fixed {mean} mean"
                )));
            }
        }
    }
    Ok(())
}
