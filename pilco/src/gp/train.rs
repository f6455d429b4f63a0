//! Hyperparameter training by (penalised) marginal likelihood, as PILCO's
//! `train.m` / `hypCurb.m` / `gpr.m`, extended to a learned linear mean.
//!
//! # Objective
//!
//! Each output `e` is trained separately. Its parameter vector is
//!
//! ```text
//! θ = [log ℓ_1 .. log ℓ_D, log σ_f, log σ_n]            (Zero, Identity)
//! θ = [log ℓ_1 .. log ℓ_D, log σ_f, log σ_n, a_1 .. a_D, b]   (Linear)
//! ```
//!
//! and the objective is the negative log marginal likelihood of the residual
//! `r = y - m(X)` (`m = 0`, `m(x) = x_e`, or `m(x) = aᵀx + b`):
//!
//! ```text
//! nlml = ½ rᵀ (K + σ_n² I)⁻¹ r + Σ_i log L_ii + ½ n log 2π,   L Lᵀ = K + σ_n² I
//! ```
//!
//! plus, by default, PILCO's `hypCurb` penalty on extreme length scales and
//! signal-to-noise ratios ([`HypPenalty`]):
//!
//! ```text
//! Σ_d ((log ℓ_d - log std(X_d)) / log ls_curb)^p + ((log σ_f - log σ_n) / log snr_curb)^p
//! ```
//!
//! with `std` the sample standard deviation (`n - 1`), `p = 30`,
//! `ls_curb = 100`, `snr_curb = 1000` (the values `train.m` uses). A constant
//! input column has `std = 0`; its `log std` is taken as 0.
//!
//! # Gradient
//!
//! With `α = (K + σ_n² I)⁻¹ r` and `W = (K + σ_n² I)⁻¹ - ααᵀ`, every kernel
//! derivative is `½ tr(W ∂K/∂θ)`. `∂K_ij/∂log ℓ_d = K_ij (x_id - x_jd)² / ℓ_d²`,
//! so one pass over the lower triangle of `K` accumulates all `D` length-scale
//! gradients (no `n x n x D` tensor). `∂K/∂log σ_n = 2σ_n² I` gives
//! `σ_n² tr W`, and `∂K/∂log σ_f = 2K` gives `tr(W K) = n - rᵀα - σ_n² tr W`
//! (exact, and free of the cancellation the direct sum suffers when
//! `σ_f / σ_n` is large). The mean parameters enter
//! only through `r`: `∂nlml/∂a = -Xᵀα`, `∂nlml/∂b = -Σ_i α_i`. One
//! evaluation costs one Cholesky factorisation, one inverse from it
//! (`O(n³)`) and `O(n² D)` for the kernel and its gradient.
//!
//! # Training ([`train`])
//!
//! * **Initialisation** (`train.m`): `log ℓ_d = log std(X_d)`,
//!   `log σ_f = log std(r0)`, `log σ_n = log(std(r0) / 10)` with `r0` the
//!   residual of the initial mean. For [`MeanKind::Linear`], `a`, `b` start
//!   at the ridge least-squares fit of `y` on `[X, 1]`: the bias is not
//!   penalised (the fit is done on centred data) and the ridge is
//!   `λ = 1e-6 · tr(X_cᵀ X_c) / D`, small enough not to bias a
//!   well-conditioned fit (relative change ≈ `1e-6 · mean eigenvalue / λ_min`)
//!   while keeping collinear inputs solvable. If `std(r0) = 0` (a residual
//!   that is exactly zero) `std(y)` is used instead, and 1 if that is zero too.
//! * **Optimiser**: [`crate::optim::minimize`] (dense BFGS, strong-Wolfe
//!   line search), `max_line_searches = 300` as in PILCO's scenarios.
//! * **Noise floor**: `σ_n ≥ noise_floor_rel · std(r0)` (default `1e-6`),
//!   enforced by clamping: the objective is evaluated at
//!   `max(log σ_n, log floor)` and its derivative w.r.t. `log σ_n` is zero
//!   below the floor; the returned model holds the clamped value. With the
//!   default penalty the signal-to-noise term already keeps `σ_n` above
//!   roughly `σ_f / 10⁴` (the penalty is 1 at `σ_f/σ_n = 10³` and 5600 at
//!   `10⁴`), so the floor matters only without a penalty, where it keeps
//!   `K + σ_n² I` factorisable on noise-free data.
//! * **Restarts** (optional): further starts perturb the initial log length
//!   scales, log σ_f and log σ_n by independent uniform draws in
//!   `[-restart_spread, restart_spread]` (ChaCha8 seeded by `seed`, one
//!   stream per output); the result with the lowest penalised objective wins.
//! * A failed evaluation (a Cholesky that fails, say) is handled by the
//!   optimiser's back-off; training an output fails only if no start could
//!   be evaluated at all.

use std::time::Instant;

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{fixed_mean_params, validate_data, GpError, GpModel, MeanKind, OutputHyper};
use crate::linalg::LinalgError;
use crate::optim::{self, Method, Objective, OptimOptions, Status};

/// `½ log 2π`.
pub(crate) const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_8;

/// PILCO's `hypCurb` penalty on extreme hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HypPenalty {
    /// Even power `p` (PILCO: 30).
    pub power: i32,
    /// Length scales are penalised as `((log ℓ_d - log std(X_d)) / log ls_curb)^p`
    /// (PILCO: 100).
    pub ls_curb: f64,
    /// The signal-to-noise ratio as `((log σ_f - log σ_n) / log snr_curb)^p`
    /// (PILCO's `train.m`: 1000).
    pub snr_curb: f64,
}

impl Default for HypPenalty {
    fn default() -> Self {
        Self {
            power: 30,
            ls_curb: 100.0,
            snr_curb: 1000.0,
        }
    }
}

impl HypPenalty {
    /// Check that the power is even and positive and the curbs exceed 1.
    pub fn validate(&self) -> Result<(), GpError> {
        if self.power < 2 || self.power % 2 != 0 {
            return Err(GpError::InvalidOptions(format!(
                "penalty power must be even and >= 2, got {}",
                self.power
            )));
        }
        let curb_ok = |c: f64| c > 1.0 && c.is_finite();
        if !curb_ok(self.ls_curb) || !curb_ok(self.snr_curb) {
            return Err(GpError::InvalidOptions(format!(
                "penalty curbs must be finite and > 1, got ls_curb = {}, snr_curb = {}",
                self.ls_curb, self.snr_curb
            )));
        }
        Ok(())
    }
}

/// Options of [`train`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Hyperparameter penalty (`hypCurb`); `None` trains the plain nlml.
    pub penalty: Option<HypPenalty>,
    /// Line searches per start (PILCO's scenarios: 300).
    pub max_line_searches: usize,
    /// Objective evaluations per start (10 per line search at most, as in
    /// `minimize.m`).
    pub max_evals: usize,
    /// Stop when `‖∇‖_∞` of the penalised objective is at most this.
    pub grad_tol: f64,
    /// Stop when a line search decreases the objective by at most
    /// `rel_decrease_tol · max(|f|, 1)`.
    pub rel_decrease_tol: f64,
    /// Direction method of the optimiser.
    pub method: Method,
    /// Additional random starts (0: only the `train.m` initialisation).
    pub restarts: usize,
    /// Half-width of the uniform perturbation of the log hyperparameters at
    /// a restart.
    pub restart_spread: f64,
    /// Seed of the restart perturbations.
    pub seed: u64,
    /// `σ_n ≥ noise_floor_rel · std(r0)`, by clamping (0 disables).
    pub noise_floor_rel: f64,
    /// Known lower bounds of the noise per output (`σ_n,e ≥ noise_std_min[e]`,
    /// by the same clamping), e.g. a sensor's measurement noise: the
    /// observed next state is at least that noisy, so a fit that explains
    /// the data with less noise is overfitting it. Empty: no bound; else one
    /// value `≥ 0` per output (0: none for that output).
    #[serde(default)]
    pub noise_std_min: Vec<f64>,
    /// A Gaussian prior on the linear mean's weights centred on the
    /// identity ([`NlmlProblem::with_mean_prior`]); `None`: flat (maximum
    /// likelihood, the paper's choice).
    #[serde(default)]
    pub mean_prior_scale: Option<f64>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            penalty: Some(HypPenalty::default()),
            max_line_searches: 300,
            max_evals: 3000,
            grad_tol: 1e-7,
            rel_decrease_tol: 1e-12,
            method: Method::Bfgs,
            restarts: 0,
            restart_spread: 1.0,
            seed: 0,
            noise_floor_rel: 1e-6,
            noise_std_min: Vec::new(),
            mean_prior_scale: None,
        }
    }
}

impl TrainOptions {
    /// Check the options and build the optimiser's.
    pub fn optim_options(&self) -> Result<OptimOptions, GpError> {
        if let Some(p) = &self.penalty {
            p.validate()?;
        }
        if !(self.noise_floor_rel >= 0.0 && self.noise_floor_rel < 1.0) {
            return Err(GpError::InvalidOptions(format!(
                "noise_floor_rel must be in [0, 1), got {}",
                self.noise_floor_rel
            )));
        }
        if let Some(bad) = self
            .noise_std_min
            .iter()
            .find(|v| !(v.is_finite() && **v >= 0.0))
        {
            return Err(GpError::InvalidOptions(format!(
                "noise_std_min entries must be finite and >= 0, got {bad}"
            )));
        }
        if !(self.restart_spread >= 0.0 && self.restart_spread.is_finite()) {
            return Err(GpError::InvalidOptions(format!(
                "restart_spread must be finite and >= 0, got {}",
                self.restart_spread
            )));
        }
        let o = OptimOptions {
            method: self.method,
            max_iters: self.max_line_searches,
            max_evals: self.max_evals,
            grad_tol: self.grad_tol,
            rel_decrease_tol: self.rel_decrease_tol,
            ..OptimOptions::default()
        };
        o.validate()
            .map_err(|e| GpError::InvalidOptions(e.to_string()))?;
        Ok(o)
    }
}

/// Training outcome of one output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputTrainReport {
    /// Output index.
    pub output: usize,
    /// Negative log marginal likelihood at the result.
    pub nlml: f64,
    /// Penalty at the result (0 without a penalty).
    pub penalty: f64,
    /// `nlml + penalty`, the minimised objective.
    pub objective: f64,
    /// The objective at the `train.m` initialisation, if it could be evaluated.
    pub initial_objective: Option<f64>,
    /// `‖∇‖∞` of the objective at the result. [`Status::LineSearchFailed`]
    /// with a small value here means the optimum was reached to within the
    /// objective's rounding (common when `σ_f / σ_n` is large).
    pub grad_norm: f64,
    /// Why the optimiser stopped on the winning start.
    pub status: Status,
    /// Line searches of the winning start.
    pub iterations: usize,
    /// Evaluations over all starts (failed ones included).
    pub evals: usize,
    /// Failed evaluations over all starts.
    pub failed_evals: usize,
    /// Starts attempted (1 + restarts).
    pub starts: usize,
    /// Index of the winning start (0 is the `train.m` initialisation).
    pub best_start: usize,
    /// Wall time for this output.
    pub elapsed_secs: f64,
}

/// Training outcome of all outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// One entry per output.
    pub outputs: Vec<OutputTrainReport>,
    /// Wall time of [`train`].
    pub elapsed_secs: f64,
}

impl TrainReport {
    /// Sum of the per-output nlml.
    pub fn total_nlml(&self) -> f64 {
        self.outputs.iter().map(|o| o.nlml).sum()
    }
}

/// Value of the training objective, split into its parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NlmlValue {
    /// Negative log marginal likelihood.
    pub nlml: f64,
    /// Hyperparameter penalty (0 without one).
    pub penalty: f64,
}

impl NlmlValue {
    /// `nlml + penalty`.
    pub fn total(&self) -> f64 {
        self.nlml + self.penalty
    }
}

/// Length of the parameter vector θ of one output.
pub fn theta_len(mean: MeanKind, d: usize) -> usize {
    match mean {
        MeanKind::Linear => 2 * d + 3,
        _ => d + 2,
    }
}

/// The hyperparameters of output `output` encoded by θ (layout in the module
/// doc). Fixed means get their [`fixed_mean_params`]. An error if θ's
/// length is not [`theta_len`].
pub fn hyper_from_theta(
    theta: &[f64],
    mean: MeanKind,
    output: usize,
    d: usize,
) -> Result<OutputHyper, GpError> {
    if theta.len() != theta_len(mean, d) {
        return Err(GpError::Dimension(format!(
            "θ of length {} for the {mean} mean with D = {d} (expected {})",
            theta.len(),
            theta_len(mean, d)
        )));
    }
    let (mean_weights, mean_bias) = if mean == MeanKind::Linear {
        (theta[d + 2..2 * d + 2].to_vec(), theta[2 * d + 2])
    } else {
        fixed_mean_params(mean, output, d)
    };
    Ok(OutputHyper {
        log_lengthscales: theta[..d].to_vec(),
        log_signal_std: theta[d],
        log_noise_std: theta[d + 1],
        mean_weights,
        mean_bias,
    })
}

/// θ of a set of hyperparameters (inverse of [`hyper_from_theta`]).
pub fn theta_from_hyper(hyp: &OutputHyper, mean: MeanKind) -> Vec<f64> {
    let mut t = hyp.log_lengthscales.clone();
    t.push(hyp.log_signal_std);
    t.push(hyp.log_noise_std);
    if mean == MeanKind::Linear {
        t.extend_from_slice(&hyp.mean_weights);
        t.push(hyp.mean_bias);
    }
    t
}

/// Sample standard deviation (`n - 1` normalised, as MATLAB's `std`).
pub fn sample_std(v: &[f64]) -> f64 {
    let n = v.len();
    if n < 2 {
        return 0.0;
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    let ss: f64 = v.iter().map(|x| (x - mean) * (x - mean)).sum();
    (ss / (n - 1) as f64).sqrt()
}

pub(crate) fn column(m: &Mat<f64>, c: usize) -> Vec<f64> {
    (0..m.nrows()).map(|i| m[(i, c)]).collect()
}

/// `log std(X_d)` per input column (0 for a constant column).
pub(crate) fn log_input_std(inputs: &Mat<f64>) -> Vec<f64> {
    (0..inputs.ncols())
        .map(|c| {
            let s = sample_std(&column(inputs, c));
            if s > 0.0 {
                s.ln()
            } else {
                0.0
            }
        })
        .collect()
}

pub(crate) fn check_output(mean: MeanKind, output: usize, d: usize) -> Result<(), GpError> {
    if mean == MeanKind::Identity && output >= d {
        return Err(GpError::IdentityNeedsStateInputs { e: output + 1, d });
    }
    Ok(())
}

/// Ridge least squares of `y` on `[X, 1]` with an unpenalised bias and
/// ridge `1e-6 · tr(X_cᵀX_c) / D` on the centred inputs.
fn ridge_fit(inputs: &Mat<f64>, y: &[f64]) -> Result<(Vec<f64>, f64), GpError> {
    let (n, d) = (inputs.nrows(), inputs.ncols());
    let xbar: Vec<f64> = (0..d)
        .map(|c| (0..n).map(|i| inputs[(i, c)]).sum::<f64>() / n as f64)
        .collect();
    let ybar = y.iter().sum::<f64>() / n as f64;
    let xc = Mat::from_fn(n, d, |i, c| inputs[(i, c)] - xbar[c]);
    let mut gram = xc.transpose() * &xc;
    let trace: f64 = (0..d).map(|c| gram[(c, c)]).sum();
    let lambda = if trace > 0.0 {
        1e-6 * trace / d as f64
    } else {
        1.0
    };
    for c in 0..d {
        gram[(c, c)] += lambda;
    }
    let rhs = Mat::from_fn(d, 1, |c, _| {
        (0..n).map(|i| xc[(i, c)] * (y[i] - ybar)).sum()
    });
    let llt = gram.llt(Side::Lower).map_err(|e| {
        let pivot = match e {
            faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => index,
        };
        GpError::Linalg(LinalgError::NotPositiveDefinite {
            what: "ridge Gram matrix of the linear-mean initialisation".into(),
            n: d,
            pivot,
            tried: vec![lambda],
        })
    })?;
    let w = llt.solve(&rhs);
    let a: Vec<f64> = (0..d).map(|c| w[(c, 0)]).collect();
    let b = ybar - a.iter().zip(&xbar).map(|(a, x)| a * x).sum::<f64>();
    Ok((a, b))
}

/// The `train.m` initialisation of θ for one output (see the module doc).
///
/// `targets` is the output's column `y` (length n); `output` selects the
/// input that [`MeanKind::Identity`] subtracts.
pub fn init_theta(
    inputs: &Mat<f64>,
    targets: &[f64],
    mean: MeanKind,
    output: usize,
) -> Result<Vec<f64>, GpError> {
    let (n, d) = (inputs.nrows(), inputs.ncols());
    if n == 0 {
        return Err(GpError::NoData);
    }
    if targets.len() != n {
        return Err(GpError::Dimension(format!(
            "{} targets for {n} input rows",
            targets.len()
        )));
    }
    check_output(mean, output, d)?;
    let mut theta = log_input_std(inputs);
    let (a, b) = match mean {
        MeanKind::Linear => ridge_fit(inputs, targets)?,
        _ => fixed_mean_params(mean, output, d),
    };
    let r0: Vec<f64> = (0..n)
        .map(|i| targets[i] - b - (0..d).map(|c| a[c] * inputs[(i, c)]).sum::<f64>())
        .collect();
    let mut s = sample_std(&r0);
    if !(s > 0.0 && s.is_finite()) {
        s = sample_std(targets);
    }
    if !(s > 0.0 && s.is_finite()) {
        s = 1.0;
    }
    theta.push(s.ln());
    theta.push((s / 10.0).ln());
    if mean == MeanKind::Linear {
        theta.extend_from_slice(&a);
        theta.push(b);
    }
    Ok(theta)
}

/// What every marginal-likelihood objective of one output (the full GP's
/// [`NlmlProblem`], the sparse model's
/// [`FitcProblem`](crate::gp::sparse::train::FitcProblem)) holds and does
/// alike: its checked data with the fixed mean removed, the θ layout, the
/// linear mean's residual and gradient, the `hypCurb` penalty and the mean
/// prior. Only the kernel part of the likelihood differs between them.
#[derive(Debug, Clone)]
pub(crate) struct OutputObjective {
    pub(crate) n: usize,
    pub(crate) d: usize,
    pub(crate) output: usize,
    pub(crate) mean: MeanKind,
    /// Inputs, row-major `n x D` (point `i` at `xt[i*D..]`).
    pub(crate) xt: Vec<f64>,
    /// `y - m_fixed(X)` (the Identity mean's `x_e` removed; raw `y` otherwise).
    y: Vec<f64>,
    log_std_x: Vec<f64>,
    penalty: Option<HypPenalty>,
    /// Gaussian prior on the linear mean's weights: centre and precision
    /// per weight (empty: flat).
    prior_centre: Vec<f64>,
    prior_precision: Vec<f64>,
}

impl OutputObjective {
    /// The checks every objective makes of one output's training problem:
    /// data present, one target per input row, the output fits the mean,
    /// the penalty valid, inputs and targets finite.
    pub(crate) fn new(
        inputs: &Mat<f64>,
        targets: &[f64],
        mean: MeanKind,
        output: usize,
        penalty: Option<HypPenalty>,
    ) -> Result<Self, GpError> {
        let (n, d) = (inputs.nrows(), inputs.ncols());
        if n == 0 {
            return Err(GpError::NoData);
        }
        if d == 0 {
            return Err(GpError::Dimension("zero input dimension".into()));
        }
        if targets.len() != n {
            return Err(GpError::Dimension(format!(
                "{} targets for {n} input rows",
                targets.len()
            )));
        }
        check_output(mean, output, d)?;
        if let Some(p) = &penalty {
            p.validate()?;
        }
        crate::linalg::check_finite(inputs.as_ref(), "training inputs")
            .map_err(|e| GpError::NonFinite(e.to_string()))?;
        if targets.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("training targets".into()));
        }
        let mut xt = vec![0.0; n * d];
        for i in 0..n {
            for c in 0..d {
                xt[i * d + c] = inputs[(i, c)];
            }
        }
        let y = (0..n)
            .map(|i| {
                if mean == MeanKind::Identity {
                    targets[i] - inputs[(i, output)]
                } else {
                    targets[i]
                }
            })
            .collect();
        Ok(Self {
            n,
            d,
            output,
            mean,
            xt,
            y,
            log_std_x: log_input_std(inputs),
            penalty,
            prior_centre: Vec::new(),
            prior_precision: Vec::new(),
        })
    }

    /// The prior of [`NlmlProblem::with_mean_prior`].
    pub(crate) fn with_mean_prior(
        mut self,
        inputs: &Mat<f64>,
        targets: &[f64],
        scale: f64,
    ) -> Result<Self, GpError> {
        if self.mean != MeanKind::Linear {
            return Ok(self);
        }
        if !(scale.is_finite() && scale > 0.0) {
            return Err(GpError::InvalidOptions(format!(
                "mean_prior_scale must be finite and > 0, got {scale}"
            )));
        }
        let (centre, precision) = mean_prior(inputs, targets, self.output, scale);
        self.prior_centre = centre;
        self.prior_precision = precision;
        Ok(self)
    }

    /// Length of θ.
    pub(crate) fn dim(&self) -> usize {
        theta_len(self.mean, self.d)
    }

    /// θ and its gradient buffer have the layout's length, θ is finite.
    pub(crate) fn check_theta(&self, theta: &[f64], grad: &[f64]) -> Result<(), GpError> {
        let p = self.dim();
        if theta.len() != p || grad.len() != p {
            return Err(GpError::Dimension(format!(
                "θ of length {} and gradient of length {} for {p} parameters",
                theta.len(),
                grad.len()
            )));
        }
        if theta.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("hyperparameters θ".into()));
        }
        Ok(())
    }

    /// The residual `r = y - m(X)` at θ, written to `r` (length n).
    pub(crate) fn residual(&self, theta: &[f64], r: &mut [f64]) {
        let d = self.d;
        for (i, ri) in r.iter_mut().enumerate() {
            let mut v = self.y[i];
            if self.mean == MeanKind::Linear {
                let xi = &self.xt[i * d..(i + 1) * d];
                v -= theta[2 * d + 2];
                for c in 0..d {
                    v -= theta[d + 2 + c] * xi[c];
                }
            }
            *ri = v;
        }
    }

    /// The linear mean's part of the gradient of the likelihood, which sees
    /// the weights only through the residual: `∂/∂a = -Xᵀα`,
    /// `∂/∂b = -Σ α` with `α = C⁻¹ r` (written to `grad`; nothing for the
    /// fixed means).
    pub(crate) fn mean_grad(&self, alpha: &[f64], grad: &mut [f64]) {
        if self.mean != MeanKind::Linear {
            return;
        }
        let d = self.d;
        let mut gb = 0.0;
        for c in 0..d {
            grad[d + 2 + c] = 0.0;
        }
        for (i, ai) in alpha.iter().enumerate() {
            gb -= ai;
            let xi = &self.xt[i * d..(i + 1) * d];
            for c in 0..d {
                grad[d + 2 + c] -= ai * xi[c];
            }
        }
        grad[2 * d + 2] = gb;
    }

    /// The penalty and the mean prior at θ, their gradient added to `grad`.
    pub(crate) fn penalty(&self, theta: &[f64], grad: &mut [f64]) -> f64 {
        penalty_and_grad(
            theta,
            self.d,
            self.mean,
            &self.log_std_x,
            self.penalty.as_ref(),
            &self.prior_centre,
            &self.prior_precision,
            grad,
        )
    }
}

/// The training objective of one output with reusable work space.
#[derive(Debug, Clone)]
pub struct NlmlProblem {
    core: OutputObjective,
    k: Mat<f64>,
    r: Mat<f64>,
    inv_lsq: Vec<f64>,
    gl: Vec<f64>,
}

impl NlmlProblem {
    /// Set up the objective of output `output` with targets `targets`
    /// (that output's column, length n).
    pub fn new(
        inputs: &Mat<f64>,
        targets: &[f64],
        mean: MeanKind,
        output: usize,
        penalty: Option<HypPenalty>,
    ) -> Result<Self, GpError> {
        let core = OutputObjective::new(inputs, targets, mean, output, penalty)?;
        let (n, d) = (core.n, core.d);
        Ok(Self {
            core,
            k: Mat::zeros(n, n),
            r: Mat::zeros(n, 1),
            inv_lsq: vec![0.0; d],
            gl: vec![0.0; d],
        })
    }

    /// Length of θ.
    pub fn dim(&self) -> usize {
        self.core.dim()
    }

    /// Adds a Gaussian prior on the [`MeanKind::Linear`] weights (MAP
    /// instead of maximum likelihood for them), centred on the identity
    /// row (`a = e_output`, the next state equals the state; zeros for an
    /// output without a state input):
    ///
    /// ```text
    /// ½ Σ_c ((a_c - a0_c) / τ_c)²,   τ_c = scale · std(y - x_output) / std(X_c)
    /// ```
    ///
    /// so one prior standard deviation of `a_c` moves the mean by `scale`
    /// times the spread of the identity residual per input standard
    /// deviation. Where the data determine a weight (likelihood precision
    /// ≈ `n var(X_c) / σ_n²`, far above `1 / τ_c²`) the prior does not
    /// matter; along directions the data leave open (collinear inputs,
    /// a plant explored only near its start) it keeps the mean near the
    /// identity instead of extrapolating a fit of the noise. Constant
    /// input columns get no prior. No effect for the other means.
    ///
    /// `output` must be the problem's own output (it selects the identity
    /// row); another is an error.
    pub fn with_mean_prior(
        mut self,
        inputs: &Mat<f64>,
        targets: &[f64],
        output: usize,
        scale: f64,
    ) -> Result<Self, GpError> {
        if output != self.core.output {
            return Err(GpError::InvalidOptions(format!(
                "the mean prior of output {output} on the problem of output {}",
                self.core.output
            )));
        }
        self.core = self.core.with_mean_prior(inputs, targets, scale)?;
        Ok(self)
    }

    /// `log std(X_d)` used by the penalty.
    pub fn log_input_std(&self) -> &[f64] {
        &self.core.log_std_x
    }

    /// Objective at θ; the gradient of `nlml + penalty` is written to `grad`.
    pub fn eval(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<NlmlValue, GpError> {
        self.core.check_theta(theta, grad)?;
        let (n, d) = (self.core.n, self.core.d);
        let xt = &self.core.xt;
        for c in 0..d {
            self.inv_lsq[c] = (-2.0 * theta[c]).exp();
        }
        let sf2 = (2.0 * theta[d]).exp();
        let sn2 = (2.0 * theta[d + 1]).exp();
        self.core.residual(theta, self.r.col_as_slice_mut(0));

        // K + σ_n² I (lower triangle; faer's LLᵀ reads only that side).
        for j in 0..n {
            let xj = &xt[j * d..(j + 1) * d];
            self.k[(j, j)] = sf2 + sn2;
            for i in (j + 1)..n {
                let xi = &xt[i * d..(i + 1) * d];
                let mut q = 0.0;
                for c in 0..d {
                    let t = xi[c] - xj[c];
                    q += t * t * self.inv_lsq[c];
                }
                self.k[(i, j)] = sf2 * (-0.5 * q).exp();
            }
        }
        let llt = self.k.llt(Side::Lower).map_err(|e| {
            let pivot = match e {
                faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => index,
            };
            GpError::Linalg(LinalgError::NotPositiveDefinite {
                what: "training kernel matrix K + σ_n² I".into(),
                n,
                pivot,
                tried: vec![0.0],
            })
        })?;
        let alpha = llt.solve(&self.r);
        let l = llt.L();
        let mut half_logdet = 0.0;
        let mut fit = 0.0;
        for i in 0..n {
            half_logdet += l[(i, i)].ln();
            fit += self.r[(i, 0)] * alpha[(i, 0)];
        }
        let nlml = 0.5 * fit + half_logdet + n as f64 * HALF_LOG_2PI;
        if !nlml.is_finite() {
            return Err(GpError::NonFinite(format!("nlml = {nlml}")));
        }

        // Gradients: ½ tr(W ∂K/∂θ), W = K⁻¹ - ααᵀ, one pass over the lower triangle.
        let kinv = llt.inverse();
        self.gl.iter_mut().for_each(|v| *v = 0.0);
        let mut tr_w = 0.0;
        for j in 0..n {
            let aj = alpha[(j, 0)];
            tr_w += kinv[(j, j)] - aj * aj;
            let xj = &xt[j * d..(j + 1) * d];
            for i in (j + 1)..n {
                let wk = (kinv[(i, j)] - alpha[(i, 0)] * aj) * self.k[(i, j)];
                let xi = &xt[i * d..(i + 1) * d];
                for c in 0..d {
                    let t = xi[c] - xj[c];
                    self.gl[c] += wk * t * t;
                }
            }
        }
        for c in 0..d {
            grad[c] = self.gl[c] * self.inv_lsq[c];
        }
        // ∂/∂log σ_f = ½ tr(W·2K) = tr(W (K_y - σ_n² I)) = n - rᵀα - σ_n² tr W
        // exactly (tr(K_y⁻¹K_y) = n, tr(ααᵀK_y) = rᵀα). This form avoids the
        // cancellation between Σ_{i≠j} W_ij K_ij and σ_f² tr W, which costs
        // ~10x accuracy when σ_f/σ_n is large (see tests/train_reference.rs).
        grad[d + 1] = sn2 * tr_w;
        grad[d] = n as f64 - fit - grad[d + 1];
        self.core.mean_grad(alpha.col_as_slice(0), grad);
        let penalty = self.core.penalty(theta, grad);
        Ok(NlmlValue { nlml, penalty })
    }
}

/// The centre and precision per weight of the Gaussian prior of
/// [`NlmlProblem::with_mean_prior`] (`scale` already checked).
pub(crate) fn mean_prior(
    inputs: &Mat<f64>,
    targets: &[f64],
    output: usize,
    scale: f64,
) -> (Vec<f64>, Vec<f64>) {
    let (n, d) = (inputs.nrows(), inputs.ncols());
    let r: Vec<f64> = (0..n)
        .map(|i| {
            if output < d {
                targets[i] - inputs[(i, output)]
            } else {
                targets[i]
            }
        })
        .collect();
    let mut sr = sample_std(&r);
    if !(sr > 0.0 && sr.is_finite()) {
        sr = sample_std(targets);
    }
    if !(sr > 0.0 && sr.is_finite()) {
        sr = 1.0;
    }
    let centre = (0..d)
        .map(|c| if c == output { 1.0 } else { 0.0 })
        .collect();
    let precision = (0..d)
        .map(|c| {
            let sx = sample_std(&column(inputs, c));
            if sx > 0.0 {
                let tau = scale * sr / sx;
                1.0 / (tau * tau)
            } else {
                0.0
            }
        })
        .collect();
    (centre, precision)
}

/// The `hypCurb` penalty and the mean prior at θ (layout in the module doc),
/// their gradient added to `grad`; shared by the full and the sparse
/// (FITC) objectives.
#[allow(clippy::too_many_arguments)]
pub(crate) fn penalty_and_grad(
    theta: &[f64],
    d: usize,
    mean: MeanKind,
    log_std_x: &[f64],
    penalty: Option<&HypPenalty>,
    prior_centre: &[f64],
    prior_precision: &[f64],
    grad: &mut [f64],
) -> f64 {
    let mut value = 0.0;
    if let Some(pen) = penalty {
        let pw = pen.power;
        let lls = pen.ls_curb.ln();
        for c in 0..d {
            let u = (theta[c] - log_std_x[c]) / lls;
            value += u.powi(pw);
            grad[c] += f64::from(pw) * u.powi(pw - 1) / lls;
        }
        let lsnr = pen.snr_curb.ln();
        let u = (theta[d] - theta[d + 1]) / lsnr;
        value += u.powi(pw);
        let gs = f64::from(pw) * u.powi(pw - 1) / lsnr;
        grad[d] += gs;
        grad[d + 1] -= gs;
    }
    if mean == MeanKind::Linear && !prior_precision.is_empty() {
        for c in 0..d {
            let dev = theta[d + 2 + c] - prior_centre[c];
            value += 0.5 * prior_precision[c] * dev * dev;
            grad[d + 2 + c] += prior_precision[c] * dev;
        }
    }
    value
}

/// Negative log marginal likelihood (and penalty) of one output at θ, with
/// the gradient of their sum written to `grad` (layout in the module doc).
///
/// `targets` is that output's column; `output` selects the input that
/// [`MeanKind::Identity`] subtracts. Builds an [`NlmlProblem`] each call;
/// reuse one to evaluate repeatedly.
pub fn nlml_and_grad(
    inputs: &Mat<f64>,
    targets: &[f64],
    mean: MeanKind,
    output: usize,
    theta: &[f64],
    penalty: Option<&HypPenalty>,
    grad: &mut [f64],
) -> Result<NlmlValue, GpError> {
    NlmlProblem::new(inputs, targets, mean, output, penalty.copied())?.eval(theta, grad)
}

/// [`NlmlProblem`] as an optimiser objective, with the noise floor clamp.
#[derive(Debug)]
struct TrainObjective {
    problem: NlmlProblem,
    noise_index: usize,
    log_floor: f64,
    buf: Vec<f64>,
}

impl TrainObjective {
    fn effective(&mut self, theta: &[f64]) -> bool {
        self.buf.copy_from_slice(theta);
        clamp_noise(&mut self.buf[self.noise_index], self.log_floor)
    }

    fn value(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<NlmlValue, GpError> {
        let clamped = self.effective(theta);
        let v = self.problem.eval(&self.buf, grad)?;
        if clamped {
            grad[self.noise_index] = 0.0;
        }
        Ok(v)
    }
}

impl Objective for TrainObjective {
    type Error = GpError;
    fn dim(&self) -> usize {
        self.problem.dim()
    }
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, GpError> {
        self.value(x, grad).map(|v| v.total())
    }
}

/// The noise floor of output `output` as `log σ_n` (see the module doc):
/// `noise_floor_rel` times the initial residual spread (`log_std_r0`, θ₀'s
/// `log σ_f`) and the known minimum `noise_std_min[output]`, whichever is
/// higher; `-∞` when neither applies.
pub(crate) fn log_noise_floor(opts: &TrainOptions, log_std_r0: f64, output: usize) -> f64 {
    let rel = if opts.noise_floor_rel > 0.0 {
        log_std_r0 + opts.noise_floor_rel.ln()
    } else {
        f64::NEG_INFINITY
    };
    let abs = match opts.noise_std_min.get(output) {
        Some(&v) if v > 0.0 => v.ln(),
        _ => f64::NEG_INFINITY,
    };
    rel.max(abs)
}

/// The noise floor's clamp (see the module doc): `log σ_n` raised to
/// `log_floor` in place. Returns whether it was raised; the objective's
/// derivative w.r.t. `log σ_n` is then 0.
pub(crate) fn clamp_noise(log_noise_std: &mut f64, log_floor: f64) -> bool {
    let clamped = *log_noise_std < log_floor;
    if clamped {
        *log_noise_std = log_floor;
    }
    clamped
}

/// Train a GP dynamics model: one output at a time, by minimising the
/// penalised nlml over θ with BFGS (see the module doc).
///
/// `inputs` is `n x D` (`n ≥ 2`), `targets` `n x E`. Returns the model
/// built from the trained hyperparameters and a report per output.
pub fn train(
    inputs: Mat<f64>,
    targets: Mat<f64>,
    mean: MeanKind,
    opts: &TrainOptions,
) -> Result<(GpModel, TrainReport), GpError> {
    train_threads(inputs, targets, mean, opts, 1)
}

/// [`train`] with the outputs trained on up to `threads` threads (each
/// output's training is independent of the others', so the result is the
/// same for any count; `elapsed_secs` per output is then its own wall time).
pub fn train_threads(
    inputs: Mat<f64>,
    targets: Mat<f64>,
    mean: MeanKind,
    opts: &TrainOptions,
    threads: usize,
) -> Result<(GpModel, TrainReport), GpError> {
    let t0 = Instant::now();
    validate_data(&inputs, &targets)?;
    let (n, d, e) = (inputs.nrows(), inputs.ncols(), targets.ncols());
    if n < 2 {
        return Err(GpError::Dimension(format!(
            "training needs at least 2 points (sample standard deviations), got {n}"
        )));
    }
    if mean == MeanKind::Identity && e > d {
        return Err(GpError::IdentityNeedsStateInputs { e, d });
    }
    let oo = opts.optim_options()?;
    if !opts.noise_std_min.is_empty() && opts.noise_std_min.len() != e {
        return Err(GpError::InvalidOptions(format!(
            "noise_std_min has {} entries for {e} outputs",
            opts.noise_std_min.len()
        )));
    }
    let results = crate::threads::map_indexed(e, threads, |out| {
        train_output(&inputs, &targets, mean, opts, &oo, out)
    })
    .map_err(|_| GpError::Training {
        output: 0,
        reason: "a training thread panicked".into(),
    })?;
    let mut hypers = Vec::with_capacity(e);
    let mut reports = Vec::with_capacity(e);
    for r in results {
        let (h, rep) = r?;
        hypers.push(h);
        reports.push(rep);
    }
    let model = GpModel::new(inputs, targets, mean, hypers)?;
    Ok((
        model,
        TrainReport {
            outputs: reports,
            elapsed_secs: t0.elapsed().as_secs_f64(),
        },
    ))
}

/// The training of output `out` (checked data and options).
fn train_output(
    inputs: &Mat<f64>,
    targets: &Mat<f64>,
    mean: MeanKind,
    opts: &TrainOptions,
    oo: &OptimOptions,
    out: usize,
) -> Result<(OutputHyper, OutputTrainReport), GpError> {
    let d = inputs.ncols();
    let t_out = Instant::now();
    let y = column(targets, out);
    let mut problem = NlmlProblem::new(inputs, &y, mean, out, opts.penalty)?;
    if let Some(scale) = opts.mean_prior_scale {
        problem = problem.with_mean_prior(inputs, &y, out, scale)?;
    }
    let theta0 = init_theta(inputs, &y, mean, out)?;
    // theta0[d] = log std(r0) (with its fallbacks).
    let log_floor = log_noise_floor(opts, theta0[d], out);
    let p = theta0.len();
    let mut obj = TrainObjective {
        problem,
        noise_index: d + 1,
        log_floor,
        buf: vec![0.0; p],
    };
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    rng.set_stream(out as u64);

    let mut best: Option<(usize, optim::OptimResult<GpError>)> = None;
    let mut evals = 0usize;
    let mut failed_evals = 0usize;
    let mut initial_objective = None;
    let mut last_error = String::new();
    for start in 0..=opts.restarts {
        let mut x0 = theta0.clone();
        if start > 0 && opts.restart_spread > 0.0 {
            let s = opts.restart_spread;
            for v in x0.iter_mut().take(d + 2) {
                *v += rng.gen_range(-s..=s);
            }
        }
        match optim::minimize(&mut obj, &x0, oo) {
            Ok(r) => {
                evals += r.evals;
                failed_evals += r.failed_evals;
                if start == 0 {
                    initial_objective = r.trace.first().map(|t| t.f);
                }
                let better = best.as_ref().is_none_or(|(_, b)| r.f < b.f);
                if better {
                    best = Some((start, r));
                }
            }
            Err(err) => {
                evals += 1;
                failed_evals += 1;
                last_error = err.to_string();
            }
        }
    }
    let Some((best_start, r)) = best else {
        return Err(GpError::Training {
            output: out,
            reason: format!(
                "no start could be evaluated ({} starts); last error: {last_error}",
                opts.restarts + 1
            ),
        });
    };
    let mut theta = r.x.clone();
    clamp_noise(&mut theta[d + 1], log_floor);
    let mut g = vec![0.0; p];
    let parts = obj.value(&theta, &mut g)?;
    let hyper = hyper_from_theta(&theta, mean, out, d)?;
    let report = OutputTrainReport {
        output: out,
        nlml: parts.nlml,
        penalty: parts.penalty,
        objective: parts.total(),
        initial_objective,
        grad_norm: g.iter().fold(0.0, |m: f64, v| m.max(v.abs())),
        status: r.status,
        iterations: r.iterations,
        evals,
        failed_evals,
        starts: opts.restarts + 1,
        best_start,
        elapsed_secs: t_out.elapsed().as_secs_f64(),
    };
    Ok((hyper, report))
}
