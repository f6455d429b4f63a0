//! Moment matching of a multi-output GP at an uncertain input
//! `x ~ N(mu, Sigma)`, with analytic derivatives with respect to `mu` and
//! `Sigma`, for every mean function.
//!
//! # The maths
//!
//! Per output `a` the posterior mean function is `f_a(x) = g_a(x) + A_a x + b_a`
//! where `g_a(x) = k_a(x, X) β_a` is the zero-mean GP fitted to the residual
//! `y - m(X)`. With `ζ_i = x_i - mu`, `P_a = (Sigma + Λ_a)^-1`:
//!
//! * `q_ai = σ_a² |Λ_a|^½ |Sigma + Λ_a|^-½ exp(-½ ζ_iᵀ P_a ζ_i)`,
//!   `E[g_a] = β_aᵀ q_a`;
//! * `Ṽ_a = Sigma^-1 Cov[x, g_a] = P_a Σ_i β_ai q_ai ζ_i`;
//! * `E[g_a g_b] = Σ_ij W_ij Q_ij` with `W = β_a β_bᵀ` (minus `(K_a+σ_n²I)^-1`
//!   on the diagonal `a = b` for the expected posterior variance, to which
//!   `σ_a²` is added) and
//!   `Q_ij = σ_a² σ_b² exp(-½ (x_i-x_j)ᵀ(Λ_a+Λ_b)^-1(x_i-x_j)) |Sigma Λ_ab^-1 + I|^-½
//!   exp(-½ (u_i+v_j)ᵀ (Sigma + Λ_ab)^-1 (u_i+v_j))`, where
//!   `Λ_ab = (Λ_a^-1 + Λ_b^-1)^-1`, `u_i = Λ_ab Λ_a^-1 ζ_i`, `v_j = Λ_ab Λ_b^-1 ζ_j`
//!   (the product of two Gaussian kernels is a Gaussian centred at
//!   `ẑ_ij = mu + u_i + v_j`).
//!
//! The affine mean enters exactly: `M = E[g] + A mu + b`,
//! `V = Ṽ + Aᵀ`, and, with `C_g = Sigma Ṽ`,
//! `S = Cov[g] + A Sigma Aᵀ + A C_g + C_gᵀ Aᵀ`. (The paper's printed
//! cross-output formula pairs `β^u` with `q^v`; the correct term is
//! `A^u Sigma Ṽ^v`, i.e. `A^u Σ_i β^v_i q^v_i (c^v_i - mu)`, which Monte Carlo
//! confirms in the tests.)
//!
//! Derivatives are taken in the same structure. Every `Σ_ij Ω_ij (ẑ_ij - mu)
//! (ẑ_ij - mu)ᵀ` is a sum of four matrix products of the `n x D` scaled
//! inputs, so no `n² x D` or `E² x D²`-per-point tensors are formed.
//!
//! # Layout
//!
//! * this module: the types ([`GaussianInput`], [`MomentOptions`],
//!   [`Moments`], [`GpParts`], ...), the public entry points
//!   ([`moment_match`] and its cached and threaded variants) and the input
//!   checks;
//! * `forward`: one call's forward assembly: the mean pass per output, the
//!   pair pass over output pairs (on threads if asked), the affine mean and
//!   the forward Jacobians;
//! * `pair`: the pair pass of one output pair `(a, b)`: `S_ab` from
//!   `Ω = W ∘ Q`, its derivatives and its cache entry;
//! * `cache`: the reverse-mode cache ([`MomentCache`]) and its
//!   vector-Jacobian products ([`MomentCache::vjp`],
//!   [`MomentCache::param_vjp`]).

mod cache;
mod forward;
mod pair;

use faer::{Mat, MatRef};

use crate::linalg::matmul_small;
use crate::simd::dispatch;

use super::{GpError, GpModel, OutputHyper};
use forward::MomentMatch;

pub use cache::{MomentCache, ParamAdjoint};

/// A Gaussian input `N(mean, cov)`.
#[derive(Debug, Clone)]
pub struct GaussianInput {
    /// Mean (length D).
    pub mean: Vec<f64>,
    /// Covariance (D x D, symmetric positive semi-definite).
    pub cov: Mat<f64>,
}

impl GaussianInput {
    /// A new Gaussian input (shapes are checked where it is used).
    pub fn new(mean: Vec<f64>, cov: Mat<f64>) -> Self {
        Self { mean, cov }
    }
}

/// Which predictive variance to include.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VarianceKind {
    /// Full GP: the variance of the posterior mean over the input distribution
    /// plus the expected posterior variance (PILCO's gp0).
    Full,
    /// Only the variance of the posterior mean function, as for an RBF network
    /// (PILCO's gp2, without its `1e-6` diagonal regulariser).
    MeanOnly,
}

/// Options of a moment-matching call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MomentOptions {
    /// Variance kind.
    pub variance: VarianceKind,
    /// Whether to compute derivatives with respect to the input mean and covariance.
    pub derivatives: bool,
}

impl MomentOptions {
    /// Full variance, no derivatives.
    pub const FULL: Self = Self {
        variance: VarianceKind::Full,
        derivatives: false,
    };
    /// Full variance with derivatives.
    pub const FULL_WITH_DERIVATIVES: Self = Self {
        variance: VarianceKind::Full,
        derivatives: true,
    };
    /// Mean-function-only variance, no derivatives.
    pub const MEAN_ONLY: Self = Self {
        variance: VarianceKind::MeanOnly,
        derivatives: false,
    };
    /// Mean-function-only variance with derivatives.
    pub const MEAN_ONLY_WITH_DERIVATIVES: Self = Self {
        variance: VarianceKind::MeanOnly,
        derivatives: true,
    };
}

/// Derivatives of the moments with respect to the input mean `mu` (D) and
/// covariance `Sigma` (D x D, columns over column-major `vec(Sigma)`,
/// symmetrised).
#[derive(Debug, Clone)]
pub struct MomentDerivatives {
    /// `dM/dmu`, `E x D`.
    pub dm_dmu: Mat<f64>,
    /// `dM/dSigma`, `E x D²`.
    pub dm_dsigma: Mat<f64>,
    /// `dS/dmu`, `E² x D` (rows over `vec(S)`).
    pub ds_dmu: Mat<f64>,
    /// `dS/dSigma`, `E² x D²`.
    pub ds_dsigma: Mat<f64>,
    /// `dV/dmu`, `DE x D` (rows over `vec(V)`).
    pub dv_dmu: Mat<f64>,
    /// `dV/dSigma`, `DE x D²`.
    pub dv_dsigma: Mat<f64>,
}

/// Predicted moments of the outputs at a Gaussian input.
#[derive(Debug, Clone)]
pub struct Moments {
    /// Output mean `M` (length E).
    pub mean: Vec<f64>,
    /// Output covariance `S` (E x E), cross-output terms included; latent
    /// (no observation noise).
    pub cov: Mat<f64>,
    /// Input-output covariance `Cov[x, f(x)]` (D x E).
    pub io_cov: Mat<f64>,
    /// `V = Sigma^-1 Cov[x, f(x)]` (D x E), computed without inverting `Sigma`.
    pub v: Mat<f64>,
    /// Derivatives, if requested.
    pub derivs: Option<MomentDerivatives>,
}

/// One output of a GP, as moment matching needs it.
#[derive(Debug, Clone, Copy)]
pub struct OutputParts<'a> {
    /// Squared length scales `ℓ_d²` (length D).
    pub lengthscales_sq: &'a [f64],
    /// Signal variance `σ_f²`.
    pub signal_var: f64,
    /// `β = (K + σ_n² I)^-1 (y - m(X))` (length n).
    pub beta: &'a [f64],
    /// `(K + σ_n² I)^-1` (n x n); needed for [`VarianceKind::Full`].
    pub inv_k: Option<MatRef<'a, f64>>,
    /// Mean weights `a` (length D).
    pub mean_weights: &'a [f64],
    /// Mean bias `b`.
    pub mean_bias: f64,
}

/// A multi-output GP (or RBF network) as moment matching needs it.
#[derive(Debug, Clone)]
pub struct GpParts<'a> {
    /// Training inputs / support points (n x D).
    pub inputs: MatRef<'a, f64>,
    /// One entry per output.
    pub outputs: Vec<OutputParts<'a>>,
}

impl<'a> GpParts<'a> {
    /// The parts of a GP model (full or sparse) with support points
    /// `inputs`: per output its hyperparameters, their squared length
    /// scales, and its posterior `(β, iK)` over the support points.
    pub(crate) fn of_model(
        inputs: MatRef<'a, f64>,
        hypers: &'a [OutputHyper],
        lengthscales_sq: &'a [Vec<f64>],
        posterior: impl Iterator<Item = (&'a [f64], MatRef<'a, f64>)>,
    ) -> Self {
        GpParts {
            inputs,
            outputs: hypers
                .iter()
                .zip(lengthscales_sq)
                .zip(posterior)
                .map(|((h, lsq), (beta, inv_k))| OutputParts {
                    lengthscales_sq: lsq,
                    signal_var: h.signal_var(),
                    beta,
                    inv_k: Some(inv_k),
                    mean_weights: &h.mean_weights,
                    mean_bias: h.mean_bias,
                })
                .collect(),
        }
    }
}

impl GpModel {
    /// The parts moment matching needs, borrowed from this model.
    pub fn parts(&self) -> GpParts<'_> {
        GpParts::of_model(
            self.inputs.as_ref(),
            &self.hypers,
            &self.lsq_cache,
            self.posts
                .iter()
                .map(|p| (p.beta.as_slice(), p.inv_k.as_ref())),
        )
    }

    /// Moments of the outputs at `x ~ N(input.mean, input.cov)`.
    pub fn moments(&self, input: &GaussianInput, opts: MomentOptions) -> Result<Moments, GpError> {
        moment_match(&self.parts(), &input.mean, input.cov.as_ref(), opts)
    }
}

fn check_input(d: usize, mu: &[f64], sigma: MatRef<'_, f64>) -> Result<(), GpError> {
    if mu.len() != d || sigma.nrows() != d || sigma.ncols() != d {
        return Err(GpError::Dimension(format!(
            "Gaussian input of mean length {} and covariance {}x{} for D = {d}",
            mu.len(),
            sigma.nrows(),
            sigma.ncols()
        )));
    }
    if mu.iter().any(|v| !v.is_finite()) {
        return Err(GpError::NonFinite("input mean".into()));
    }
    let mut scale = 0.0_f64;
    for j in 0..d {
        for i in 0..d {
            let v = sigma[(i, j)];
            if !v.is_finite() {
                return Err(GpError::NonFinite(format!(
                    "input covariance at ({i}, {j})"
                )));
            }
            scale = scale.max(v.abs());
        }
    }
    for j in 0..d {
        for i in 0..j {
            if (sigma[(i, j)] - sigma[(j, i)]).abs() > 1e-10 * scale.max(1e-300) {
                return Err(GpError::Dimension(format!(
                    "input covariance is not symmetric at ({i}, {j}): {} vs {}",
                    sigma[(i, j)],
                    sigma[(j, i)]
                )));
            }
        }
        // Propagated covariances carry rounding: a variance of -1e-14 next to
        // entries of order one is a zero variance, not an error.
        if sigma[(j, j)] < -1e-10 * scale.max(1.0) {
            return Err(GpError::Dimension(format!(
                "input covariance has a negative variance {} at ({j}, {j})",
                sigma[(j, j)]
            )));
        }
    }
    Ok(())
}

/// Sum with eight independent accumulators, so the loop vectorises and is
/// not bound by the latency of one long chain of additions.
#[inline(always)]
pub(crate) fn sum_lanes(xs: &[f64]) -> f64 {
    let mut acc = [0.0_f64; 8];
    let chunks = xs.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..8 {
            acc[k] += c[k];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for v in rest {
        s += v;
    }
    s
}

/// `dst = lhs rhs`: hand loops for small products, faer otherwise
/// ([`matmul_small`]).
#[inline(always)]
fn mm(dst: &mut Mat<f64>, lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) {
    matmul_small(dst.as_mut(), false, lhs, rhs, 1.0);
}

/// `dst += alpha lhs rhs` ([`matmul_small`]).
#[inline(always)]
fn mm_acc(dst: &mut Mat<f64>, lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>, alpha: f64) {
    matmul_small(dst.as_mut(), true, lhs, rhs, alpha);
}

/// Moment matching of `parts` at `x ~ N(mu, sigma)`.
///
/// The body is compiled for the best instruction set the CPU offers
/// (runtime dispatch, [`crate::simd`]), so the exponential loops over the
/// `n x n` matrices run on full-width SIMD registers.
pub fn moment_match(
    parts: &GpParts<'_>,
    mu: &[f64],
    sigma: MatRef<'_, f64>,
    opts: MomentOptions,
) -> Result<Moments, GpError> {
    dispatch(MomentMatch {
        parts,
        mu,
        sigma,
        opts,
        cache: false,
        params: false,
        threads: 1,
    })
    .map(|(m, _)| m)
}

/// Moment matching that also keeps what a reverse (adjoint) sweep needs:
/// [`MomentCache::vjp`] then maps adjoints of `(M, S, V)` to adjoints of
/// `(mu, Sigma)` with a few `D x D` products per output and output pair,
/// without forming any `E² x D²` Jacobian. `opts.derivatives` still selects
/// whether the forward Jacobians are computed as well.
pub fn moment_match_with_cache(
    parts: &GpParts<'_>,
    mu: &[f64],
    sigma: MatRef<'_, f64>,
    opts: MomentOptions,
) -> Result<(Moments, MomentCache), GpError> {
    moment_match_with_cache_threads(parts, mu, sigma, opts, 1)
}

/// [`moment_match_with_cache`] with the output pairs (the `E (E + 1) / 2`
/// `n x n` passes that dominate at large `n`) spread over `threads` scoped
/// threads (1: none). The result does not depend on `threads`: every pair
/// is computed the same way and gathered in order. Spawning costs some
/// 10-50 µs per call, so calls with little pair work stay on one thread
/// (`MIN_PAIR_ENTRIES_PER_THREAD`).
pub fn moment_match_with_cache_threads(
    parts: &GpParts<'_>,
    mu: &[f64],
    sigma: MatRef<'_, f64>,
    opts: MomentOptions,
    threads: usize,
) -> Result<(Moments, MomentCache), GpError> {
    let (m, cache) = dispatch(MomentMatch {
        parts,
        mu,
        sigma,
        opts,
        cache: true,
        params: false,
        threads,
    })?;
    match cache {
        Some(c) => Ok((m, c)),
        None => Err(GpError::Dimension("moment cache was not built".into())),
    }
}

/// [`moment_match_with_cache`] for a mean-only GP (an RBF network) whose
/// cache also serves [`MomentCache::param_vjp`]: the forward pass keeps,
/// per output pair, the explicit derivatives of `T_ab` with respect to the
/// training inputs and length scales (`O(n² D)` per pair, two matrix
/// products), so the backward pass only scales and adds them.
pub fn moment_match_with_param_cache(
    parts: &GpParts<'_>,
    mu: &[f64],
    sigma: MatRef<'_, f64>,
) -> Result<(Moments, MomentCache), GpError> {
    let (m, cache) = dispatch(MomentMatch {
        parts,
        mu,
        sigma,
        opts: MomentOptions::MEAN_ONLY,
        cache: true,
        params: true,
        threads: 1,
    })?;
    match cache {
        Some(c) => Ok((m, c)),
        None => Err(GpError::Dimension("moment cache was not built".into())),
    }
}

#[cfg(test)]
mod input_tests {
    use super::check_input;
    use faer::Mat;

    #[test]
    fn rounding_sized_negative_variances_are_accepted_real_ones_rejected() {
        let mut s = Mat::<f64>::identity(3, 3);
        s[(2, 2)] = -5.7e-14;
        assert!(check_input(3, &[0.0; 3], s.as_ref()).is_ok());
        s[(2, 2)] = -1e-3;
        let err = check_input(3, &[0.0; 3], s.as_ref())
            .unwrap_err()
            .to_string();
        assert!(err.contains("negative variance"), "{err}");
    }
}
