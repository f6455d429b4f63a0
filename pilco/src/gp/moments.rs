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

use std::cell::RefCell;

use faer::{Mat, MatRef};

use crate::pool;
use crate::simd::omega::{omega_columns, scratch_len, OmegaColumns};
use crate::simd::{dispatch, Kernel};

use super::{GpError, GpModel};
use crate::linalg::{
    exp_fast, exp_fma, expm1_fast, matmul_small, spd_inverse_logdet_into, symmetrise_cov_columns,
    vec_index,
};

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

impl GpModel {
    /// The parts moment matching needs, borrowed from this model.
    pub fn parts(&self) -> GpParts<'_> {
        GpParts {
            inputs: self.inputs.as_ref(),
            outputs: self
                .hypers
                .iter()
                .zip(&self.posts)
                .zip(&self.lsq_cache)
                .map(|((h, p), lsq)| OutputParts {
                    lengthscales_sq: lsq,
                    signal_var: h.signal_var(),
                    beta: &p.beta,
                    inv_k: Some(p.inv_k.as_ref()),
                    mean_weights: &h.mean_weights,
                    mean_bias: h.mean_bias,
                })
                .collect(),
        }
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

thread_local! {
    /// Set by tests to make the pair pass form the whole of `Ω` and
    /// multiply it by `V` afterwards (the route the parameter cache takes)
    /// on this thread, to check the column-at-a-time and symmetric forms
    /// against it.
    #[cfg(test)]
    static FULL_OMEGA_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    /// Set by tests to keep a mean-only model's `S = Σ Ω - m mᵀ` as it
    /// comes, to measure what [`mean_only_cov`] gains.
    #[cfg(test)]
    static STABLE_COV_OFF: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

#[inline(always)]
fn stable_cov_off() -> bool {
    #[cfg(test)]
    {
        STABLE_COV_OFF.with(|c| c.get())
    }
    #[cfg(not(test))]
    {
        false
    }
}

#[inline(always)]
fn full_omega_only() -> bool {
    #[cfg(test)]
    {
        FULL_OMEGA_ONLY.with(|c| c.get())
    }
    #[cfg(not(test))]
    {
        false
    }
}

/// Up to this input dimension the pair loop sums `Zk ζᵀ` inside its
/// exponential loop instead of forming it by a matrix product.
const FUSED_D: usize = 8;

/// Per-output quantities of the mean pass.
struct OutputMean {
    /// `(Sigma + Λ_a)^-1`.
    p: Mat<f64>,
    /// `E[g_a]`.
    m: f64,
    /// `Ṽ_a` (D).
    vt: Vec<f64>,
    /// `Σ_i w_i η_i η_iᵀ` (D x D), derivatives only.
    z: Mat<f64>,
    /// `Σ_i w_i η_i ⊗ η_i ⊗ η_i` as D x D², derivatives only.
    t3: Mat<f64>,
    /// Mean-only models: `log q_i` and `w_i = β_i q_i` (n), for the
    /// cancellation-free covariance ([`mean_only_cov`]); empty otherwise.
    lq: Vec<f64>,
    w: Vec<f64>,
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

/// The least `n x n` pair entries (`n² E (E + 1) / 2` per call) a thread
/// of [`moment_match_with_cache_threads`] is given: ~0.5 ms of work at
/// ~2 ns per entry, against 10-50 µs for spawning it. The valve model
/// (n = 75, 3 pairs: 17k entries) runs on the calling thread whatever the
/// thread count; the Robotino model (n = 200, 45 pairs: 1.8 M) uses up to 6.
const MIN_PAIR_ENTRIES_PER_THREAD: usize = 1 << 18;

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

/// Per-output quantities kept for the adjoint.
#[derive(Debug, Clone)]
struct CachedOutput {
    p: Mat<f64>,
    m: f64,
    vt: Vec<f64>,
    z: Mat<f64>,
    /// `H = ζ P` (n x D).
    h: Mat<f64>,
    /// `w_i = β_i q_i`.
    w: Vec<f64>,
    /// `q_i` (parameter adjoint only, else empty).
    q: Vec<f64>,
    /// `ℓ_c²` (parameter adjoint only, else empty).
    lsq: Vec<f64>,
}

/// The explicit derivatives of one pair's `T_ab = β_aᵀ Q^{ab} β_b` with
/// respect to the GP's own parameters (β held fixed), kept for the
/// parameter adjoint of a mean-only GP: `T̄` times each of these is the
/// pair's contribution.
#[derive(Debug, Clone)]
struct PairParams {
    /// `∂T/∂ζ` (n x D): with respect to the training inputs `x_i = ζ_i + mu`.
    g: Mat<f64>,
    /// `∂T/∂log ℓ_a` (D).
    dla: Vec<f64>,
    /// `∂T/∂log ℓ_b` (D).
    dlb: Vec<f64>,
    /// `∂T/∂β_a = Q β_b` (n).
    qb: Vec<f64>,
    /// `∂T/∂β_b = Qᵀ β_a` (n).
    qta: Vec<f64>,
}

/// Per-pair quantities kept for the adjoint: `dT/dmu = pm1`,
/// `dT/dSigma = -½ T P + ½ Y`.
#[derive(Debug, Clone)]
struct CachedPair {
    a: usize,
    b: usize,
    p: Mat<f64>,
    t: f64,
    pm1: Vec<f64>,
    y: Mat<f64>,
    params: Option<Box<PairParams>>,
}

/// What the adjoint of one moment-matching call needs (see
/// [`moment_match_with_cache`]).
#[derive(Debug, Clone)]
pub struct MomentCache {
    amat: Mat<f64>,
    sigma: Mat<f64>,
    outs: Vec<CachedOutput>,
    pairs: Vec<CachedPair>,
}

impl MomentCache {
    /// Adjoints of `(mu, Sigma)` from adjoints of the outputs: `m_bar` (E),
    /// `s_bar` (E x E, entries of S treated as independent; only its
    /// symmetric part matters) and `v_bar` (D x E). The `Sigma` adjoint is
    /// symmetrised, matching the Jacobian columns of [`MomentDerivatives`]:
    /// `mu_bar = dM/dmuᵀ m_bar + dS/dmuᵀ vec(s_bar) + dV/dmuᵀ vec(v_bar)`.
    pub fn vjp(
        &self,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        v_bar: MatRef<'_, f64>,
    ) -> Result<(Vec<f64>, Mat<f64>), GpError> {
        let (e, d) = (self.amat.nrows(), self.amat.ncols());
        let OutputAdjoints {
            sh,
            ash,
            vt_bar,
            mg_bar,
        } = self.output_adjoints(m_bar, s_bar, v_bar)?;
        let a = &self.amat;
        let vt = pool::from_fn(d, e, |c, o| self.outs[o].vt[c]);
        // Affine part: M = Mg + A mu + b, S = Sg + AΣAᵀ + A Cg + Cgᵀ Aᵀ, Cg = Σ Ṽ, V = Ṽ + Aᵀ.
        let mut mu_bar: Vec<f64> = (0..d)
            .map(|c| (0..e).map(|o| a[(o, c)] * m_bar[o]).sum())
            .collect();
        let mut sig_bar = pool::zeros(d, d);
        mm_acc(&mut sig_bar, ash.as_ref(), a.as_ref(), 1.0);
        // C̄g = 2 Aᵀ Ŝ; Σ̄ += C̄g Ṽᵀ.
        mm_acc(&mut sig_bar, ash.as_ref(), vt.transpose(), 2.0);
        let n = self.outs.first().map_or(0, |o| o.h.nrows());
        let mut hu = pool::vec_zeros(n);
        let mut wh = pool::zeros(n, d);
        for (o, c) in self.outs.iter().enumerate() {
            let ub: Vec<f64> = (0..d).map(|r| vt_bar[(r, o)]).collect();
            let pu: Vec<f64> = (0..d)
                .map(|k| (0..d).map(|r| c.p[(k, r)] * ub[r]).sum())
                .collect();
            let zu: Vec<f64> = (0..d)
                .map(|k| (0..d).map(|r| c.z[(k, r)] * ub[r]).sum())
                .collect();
            let uv: f64 = (0..d).map(|r| ub[r] * c.vt[r]).sum();
            for l in 0..d {
                mu_bar[l] += mg_bar[o] * c.vt[l] + zu[l] - c.m * pu[l];
            }
            for l in 0..d {
                for k in 0..d {
                    sig_bar[(k, l)] += mg_bar[o] * (-0.5 * c.m * c.p[(k, l)] + 0.5 * c.z[(k, l)])
                        - pu[k] * c.vt[l]
                        - 0.5 * uv * c.p[(k, l)];
                }
            }
            // ½ Σ_i w_i (ū·η_i) η_i η_iᵀ = ½ Hᵀ diag(w ∘ H ū) H.
            // hu_i = w_i Σ_r h_ir ū_r (summed over r in order, column by column).
            hu.fill(0.0);
            for (r, ubr) in ub.iter().enumerate() {
                for (acc, hv) in hu.iter_mut().zip(c.h.col_as_slice(r)) {
                    *acc += hv * ubr;
                }
            }
            for (acc, wv) in hu.iter_mut().zip(&c.w) {
                *acc *= wv;
            }
            for k in 0..d {
                for ((o, hv), huv) in wh
                    .col_as_slice_mut(k)
                    .iter_mut()
                    .zip(c.h.col_as_slice(k))
                    .zip(&hu)
                {
                    *o = huv * hv;
                }
            }
            mm_acc(&mut sig_bar, c.h.transpose(), wh.as_ref(), 0.5);
        }
        for pr in &self.pairs {
            let tau = if pr.a == pr.b {
                sh[(pr.a, pr.a)]
            } else {
                2.0 * sh[(pr.a, pr.b)]
            };
            for l in 0..d {
                mu_bar[l] += tau * pr.pm1[l];
                for k in 0..d {
                    sig_bar[(k, l)] += tau * (-0.5 * pr.t * pr.p[(k, l)] + 0.5 * pr.y[(k, l)]);
                }
            }
        }
        crate::linalg::symmetrise(&mut sig_bar);
        for m in [sh, ash, vt_bar, vt, wh] {
            pool::put(m);
        }
        pool::put_vec(hu);
        pool::put_vec(mg_bar);
        Ok((mu_bar, sig_bar))
    }
}

impl MomentCache {
    /// Give the buffers back to the per-thread pool ([`crate::pool`]) for
    /// the next moment-matching call of the same sizes.
    pub(crate) fn recycle(self) {
        pool::put(self.amat);
        pool::put(self.sigma);
        for o in self.outs {
            pool::put(o.p);
            pool::put(o.z);
            pool::put(o.h);
            pool::put_vec(o.vt);
            pool::put_vec(o.w);
            pool::put_vec(o.q);
            pool::put_vec(o.lsq);
        }
        for pr in self.pairs {
            pool::put(pr.p);
            pool::put(pr.y);
            pool::put_vec(pr.pm1);
            if let Some(pp) = pr.params {
                let PairParams {
                    g,
                    dla,
                    dlb,
                    qb,
                    qta,
                } = *pp;
                pool::put(g);
                pool::put_vec(dla);
                pool::put_vec(dlb);
                pool::put_vec(qb);
                pool::put_vec(qta);
            }
        }
    }
}

/// The adjoints of the zero-mean part's outputs, shared by [`MomentCache::vjp`]
/// and [`MomentCache::param_vjp`].
struct OutputAdjoints {
    /// `Ŝ = sym(S̄)` (E x E).
    sh: Mat<f64>,
    /// `Aᵀ Ŝ` (D x E).
    ash: Mat<f64>,
    /// `V̄t = V̄ + 2 Σ Aᵀ Ŝ` (D x E).
    vt_bar: Mat<f64>,
    /// `M̄g = M̄ - 2 Ŝ Mg` (E).
    mg_bar: Vec<f64>,
}

/// The explicit adjoints of a mean-only GP's own parameters (the `β` held
/// fixed), from [`MomentCache::param_vjp`].
#[derive(Debug, Clone)]
pub struct ParamAdjoint {
    /// `∂L/∂X` (n x D) through `ζ_i = x_i - mu`.
    pub inputs: Mat<f64>,
    /// `∂L/∂log ℓ` (D x E, column per output).
    pub log_lengthscales: Mat<f64>,
    /// `∂L/∂log σ_f` (E).
    pub log_signal_std: Vec<f64>,
    /// `∂L/∂β` (n x E).
    pub beta: Mat<f64>,
}

impl ParamAdjoint {
    /// Give the buffers back to the per-thread pool ([`crate::pool`]).
    pub(crate) fn recycle(self) {
        pool::put(self.inputs);
        pool::put(self.log_lengthscales);
        pool::put(self.beta);
        pool::put_vec(self.log_signal_std);
    }
}

impl MomentCache {
    fn output_adjoints(
        &self,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        v_bar: MatRef<'_, f64>,
    ) -> Result<OutputAdjoints, GpError> {
        let (e, d) = (self.amat.nrows(), self.amat.ncols());
        if m_bar.len() != e
            || s_bar.nrows() != e
            || s_bar.ncols() != e
            || v_bar.nrows() != d
            || v_bar.ncols() != e
        {
            return Err(GpError::Dimension(format!(
                "adjoints of sizes {}, {}x{}, {}x{} for E = {e}, D = {d}",
                m_bar.len(),
                s_bar.nrows(),
                s_bar.ncols(),
                v_bar.nrows(),
                v_bar.ncols()
            )));
        }
        let sh = pool::from_fn(e, e, |a, b| 0.5 * (s_bar[(a, b)] + s_bar[(b, a)]));
        let mut ash = pool::zeros(d, e);
        mm(&mut ash, self.amat.transpose(), sh.as_ref());
        let mut vt_bar = pool::copy(v_bar);
        mm_acc(&mut vt_bar, self.sigma.as_ref(), ash.as_ref(), 2.0);
        let mg_bar = (0..e)
            .map(|o| m_bar[o] - 2.0 * (0..e).map(|b| sh[(o, b)] * self.outs[b].m).sum::<f64>())
            .collect();
        Ok(OutputAdjoints {
            sh,
            ash,
            vt_bar,
            mg_bar,
        })
    }

    /// The adjoints of the GP's own parameters (training inputs, length
    /// scales, signal variances and `β`, the latter held fixed in the
    /// others) from the adjoints of `(M, S, V)` as in [`Self::vjp`]. Only a
    /// cache built by [`moment_match_with_param_cache`] holds what this
    /// needs. The `μ` adjoint of [`Self::vjp`] is `-Σ_i ∂L/∂x_i` (μ enters
    /// only through `ζ_i = x_i - μ`), which the tests check.
    ///
    /// Per output `a`, with `ū = V̄t_a`, `c_i = M̄g_a + ū·η_i`:
    /// `∂L/∂ζ_i = w_i (P ū - c_i η_i)`, `∂L/∂β_i = q_i c_i`, and
    /// `∂L/∂log ℓ_k = (1 - ℓ_k² P_kk)(M̄g M + ū·Ṽ) + ℓ_k² Σ_i w_i c_i η_ik²
    /// - 2 ℓ_k² (P ū)_k Ṽ_k`; each output pair adds `T̄_ab` times the
    /// explicit derivatives of `T_ab` kept by the forward pass.
    pub fn param_vjp(
        &self,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        v_bar: MatRef<'_, f64>,
    ) -> Result<ParamAdjoint, GpError> {
        let (e, d) = (self.amat.nrows(), self.amat.ncols());
        let OutputAdjoints {
            sh,
            ash,
            vt_bar,
            mg_bar,
        } = self.output_adjoints(m_bar, s_bar, v_bar)?;
        pool::put(ash);
        let n = self.outs.first().map_or(0, |o| o.h.nrows());
        let mut zb = pool::zeros(n, d);
        let mut lb = pool::zeros(d, e);
        let mut bb = pool::zeros(n, e);
        let mut sfb = pool::vec_zeros(e);
        let mut pu = pool::vec_zeros(d);
        let mut coef = pool::vec_zeros(n);
        for (o, c) in self.outs.iter().enumerate() {
            if c.q.len() != n || c.lsq.len() != d {
                return Err(GpError::Dimension(
                    "the moment cache holds no parameter adjoint".into(),
                ));
            }
            let ub = vt_bar.col(o);
            for k in 0..d {
                pu[k] = (0..d).map(|r| c.p[(k, r)] * ub[r]).sum();
            }
            for i in 0..n {
                let hu: f64 = (0..d).map(|r| c.h[(i, r)] * ub[r]).sum();
                coef[i] = mg_bar[o] + hu;
                bb[(i, o)] += c.q[i] * coef[i];
            }
            for k in 0..d {
                let hk = c.h.col_as_slice(k);
                let zk = zb.col_as_slice_mut(k);
                let mut s = 0.0;
                for i in 0..n {
                    let wc = c.w[i] * coef[i];
                    zk[i] += c.w[i] * pu[k] - wc * hk[i];
                    s += wc * hk[i] * hk[i];
                }
                let base = mg_bar[o] * c.m + (0..d).map(|r| ub[r] * c.vt[r]).sum::<f64>();
                let l2 = c.lsq[k];
                lb[(k, o)] += (1.0 - l2 * c.p[(k, k)]) * base + l2 * s - 2.0 * l2 * pu[k] * c.vt[k];
                if k == 0 {
                    sfb[o] += 2.0 * base;
                }
            }
        }
        for pr in &self.pairs {
            let pp = pr.params.as_ref().ok_or_else(|| {
                GpError::Dimension("the moment cache holds no parameter adjoint".into())
            })?;
            let tau = if pr.a == pr.b {
                sh[(pr.a, pr.a)]
            } else {
                2.0 * sh[(pr.a, pr.b)]
            };
            if tau == 0.0 {
                continue;
            }
            for k in 0..d {
                let zk = zb.col_as_slice_mut(k);
                for (z, g) in zk.iter_mut().zip(pp.g.col_as_slice(k)) {
                    *z += tau * g;
                }
                lb[(k, pr.a)] += tau * pp.dla[k];
                lb[(k, pr.b)] += tau * pp.dlb[k];
            }
            for i in 0..n {
                bb[(i, pr.a)] += tau * pp.qb[i];
                bb[(i, pr.b)] += tau * pp.qta[i];
            }
            sfb[pr.a] += 2.0 * tau * pr.t;
            sfb[pr.b] += 2.0 * tau * pr.t;
        }
        pool::put(sh);
        pool::put(vt_bar);
        pool::put_vec(mg_bar);
        pool::put_vec(pu);
        pool::put_vec(coef);
        Ok(ParamAdjoint {
            inputs: zb,
            log_lengthscales: lb,
            log_signal_std: sfb,
            beta: bb,
        })
    }
}

/// What [`pair_params`] needs from the pair loop.
struct PairInputs<'a> {
    omega: MatRef<'a, f64>,
    zeta: MatRef<'a, f64>,
    u: MatRef<'a, f64>,
    v: MatRef<'a, f64>,
    sigma: MatRef<'a, f64>,
    pab: MatRef<'a, f64>,
    r: &'a [f64],
    cs: &'a [f64],
    lab: &'a [f64],
    ca: &'a [f64],
    cb: &'a [f64],
    inv_sum: &'a [f64],
    lsq_a: &'a [f64],
    lsq_b: &'a [f64],
    t: f64,
    qb: &'a [f64],
    qta: &'a [f64],
}

/// The explicit derivatives of `T_ab = Σ_ij Ω_ij` (β fixed) with respect to
/// the training inputs and the log length scales (the closed forms of
/// `param_derivs`), with `Ω ζ`, `Ωᵀ ζ` and the length-scale products in two
/// `n x n` by `n x 2D` matrix products.
fn pair_params(p: PairInputs<'_>) -> PairParams {
    let (n, d) = (p.zeta.nrows(), p.zeta.ncols());
    let mut sp = pool::zeros(d, d); // Σ P; P Σ = spᵀ
    mm(&mut sp, p.sigma, p.pab);
    // [ζ | V P Σ] and [ζ | U P Σ].
    let mut zh = pool::zeros(n, 2 * d);
    let mut zg = pool::zeros(n, 2 * d);
    zh.as_mut().subcols_mut(0, d).copy_from(p.zeta);
    zg.as_mut().subcols_mut(0, d).copy_from(p.zeta);
    let mut hm = pool::zeros(n, d);
    mm(&mut hm, p.v, sp.transpose());
    let mut gm = pool::zeros(n, d);
    mm(&mut gm, p.u, sp.transpose());
    zh.as_mut().subcols_mut(d, d).copy_from(hm.as_ref());
    zg.as_mut().subcols_mut(d, d).copy_from(gm.as_ref());
    let mut ozh = pool::zeros(n, 2 * d); // [Ω ζ | Ω hm]
    let mut otzg = pool::zeros(n, 2 * d); // [Ωᵀ ζ | Ωᵀ gm]
    mm(&mut ozh, p.omega, zh.as_ref());
    mm(&mut otzg, p.omega.transpose(), zg.as_ref());
    // ∂T/∂ζ = (Ωζ - diag(r)ζ + Ωᵀζ - diag(c)ζ) N
    //         - (diag(r)U + Ωζ Cb) P Ca - (Ωᵀζ Ca + diag(c)V) P Cb.
    let y1 = pool::from_fn(n, d, |i, c| p.r[i] * p.u[(i, c)] + ozh[(i, c)] * p.cb[c]);
    let y2 = pool::from_fn(n, d, |i, c| otzg[(i, c)] * p.ca[c] + p.cs[i] * p.v[(i, c)]);
    let mut y1p = pool::zeros(n, d);
    let mut y2p = pool::zeros(n, d);
    mm(&mut y1p, y1.as_ref(), p.pab);
    mm(&mut y2p, y2.as_ref(), p.pab);
    let g = pool::from_fn(n, d, |k, c| {
        let z = p.zeta[(k, c)];
        (ozh[(k, c)] - p.r[k] * z + otzg[(k, c)] - p.cs[k] * z) * p.inv_sum[c]
            - y1p[(k, c)] * p.ca[c]
            - y2p[(k, c)] * p.cb[c]
    });
    let mut dla = pool::vec_zeros(d);
    let mut dlb = pool::vec_zeros(d);
    for c in 0..d {
        let xi_cc = p.lab[c] * sp[(c, c)];
        let mut sa = 0.0;
        let mut sb = 0.0;
        for i in 0..n {
            let z = p.zeta[(i, c)];
            let (gi, hi) = (gm[(i, c)], hm[(i, c)]);
            let ai = z - gi;
            let bi = z - hi;
            sa += p.r[i] * ai * ai + p.cs[i] * hi * hi - 2.0 * ai * ozh[(i, d + c)];
            sb += p.cs[i] * bi * bi + p.r[i] * gi * gi - 2.0 * bi * otzg[(i, d + c)];
        }
        dla[c] = (xi_cc * p.t + sa) / p.lsq_a[c];
        dlb[c] = (xi_cc * p.t + sb) / p.lsq_b[c];
    }
    for m in [sp, zh, zg, hm, gm, ozh, otzg, y1, y2, y1p, y2p] {
        pool::put(m);
    }
    PairParams {
        g,
        dla,
        dlb,
        qb: pool::vec_copy(p.qb),
        qta: pool::vec_copy(p.qta),
    }
}

/// The moment-matching call as a [`Kernel`], so its body is inlined
/// into code compiled with the CPU's vector extensions.
struct MomentMatch<'p, 'a> {
    parts: &'p GpParts<'a>,
    mu: &'p [f64],
    sigma: MatRef<'p, f64>,
    opts: MomentOptions,
    cache: bool,
    params: bool,
    /// Threads for the pair pass (1: the calling thread only).
    threads: usize,
}

impl Kernel for MomentMatch<'_, '_> {
    type Output = Result<(Moments, Option<MomentCache>), GpError>;

    #[inline(always)]
    fn run(self) -> Self::Output {
        moment_match_impl(
            self.parts,
            self.mu,
            self.sigma,
            self.opts,
            self.cache,
            self.params,
            self.threads,
        )
    }
}

/// The columns one entry of `Z2` reads (all of length n).
struct Z2Cols<'a> {
    r: &'a [f64],
    c: &'a [f64],
    uk: &'a [f64],
    ul: &'a [f64],
    vk: &'a [f64],
    vl: &'a [f64],
    ok: &'a [f64],
    ol: &'a [f64],
    cross: f64,
}

/// `Z2_kl = Σ_i r_i u_ik u_il + c_i v_ik v_il + cross (u_ik (ΩV)_il +
/// (ΩV)_ik u_il)`: the terms into `tmp`, then [`sum_lanes`] (two loops
/// the compiler vectorises).
#[inline(always)]
fn z2_entry(z: Z2Cols<'_>, tmp: &mut [f64]) -> f64 {
    let n = z.r.len();
    let (r, c, uk, ul) = (z.r, &z.c[..n], &z.uk[..n], &z.ul[..n]);
    let (vk, vl, ok, ol) = (&z.vk[..n], &z.vl[..n], &z.ok[..n], &z.ol[..n]);
    let tmp = &mut tmp[..n];
    for i in 0..n {
        tmp[i] =
            r[i] * uk[i] * ul[i] + c[i] * vk[i] * vl[i] + z.cross * (uk[i] * ol[i] + ok[i] * ul[i]);
    }
    sum_lanes(tmp)
}

/// Scratch buffers of the pair pass (one set per thread).
struct PairScratch {
    u: Mat<f64>,
    vm: Mat<f64>,
    zk: Mat<f64>,
    q: Mat<f64>,
    /// `Q`, for the parameter cache of a pair `(a, a)`.
    qs: Mat<f64>,
    up: Mat<f64>,
    vp: Mat<f64>,
    fi: Vec<f64>,
    gj: Vec<f64>,
    /// `ζ_iᵀ (Λ_a + Λ_b)⁻¹ ζ_i` (n).
    sq: Vec<f64>,
    qb_buf: Vec<f64>,
    qta_buf: Vec<f64>,
    r_buf: Vec<f64>,
    cs_buf: Vec<f64>,
    /// `diag(r) U`, `diag(c) V`, `Ω V` (n x D, cache or derivatives only).
    ur: Mat<f64>,
    vc: Mat<f64>,
    ov: Mat<f64>,
    /// `Λ_ab`, `Λ_ab Λ_a⁻¹`, `Λ_ab Λ_b⁻¹`, `(Λ_a + Λ_b)⁻¹` (diagonals, D).
    lab: Vec<f64>,
    ca: Vec<f64>,
    cb: Vec<f64>,
    inv_sum: Vec<f64>,
    /// `Σ + Λ_ab`, the cross-term matrix, `Z2`, `P Z2` (D x D).
    bm: Mat<f64>,
    kmat: Mat<f64>,
    z2: Mat<f64>,
    pz: Mat<f64>,
    /// Scratch of `crate::simd::omega` (`D <= FUSED_D`).
    lanes: Vec<f64>,
    /// The terms of one sum (n).
    tmp: Vec<f64>,
}

impl PairScratch {
    fn new(n: usize, d: usize, need: bool, want_params: bool) -> Self {
        let np = if want_params { n } else { 0 };
        let nr = if need { n } else { 0 };
        Self {
            u: Mat::zeros(n, d),
            vm: Mat::zeros(n, d),
            zk: Mat::zeros(n, d),
            q: Mat::zeros(n, n),
            qs: Mat::zeros(np, np),
            up: Mat::zeros(n, d),
            vp: Mat::zeros(n, d),
            fi: vec![0.0; n],
            gj: vec![0.0; n],
            sq: vec![0.0; n],
            qb_buf: vec![0.0; np],
            qta_buf: vec![0.0; np],
            r_buf: vec![0.0; nr],
            cs_buf: vec![0.0; nr],
            ur: Mat::zeros(nr, d),
            vc: Mat::zeros(nr, d),
            ov: Mat::zeros(nr, d),
            lab: vec![0.0; d],
            ca: vec![0.0; d],
            cb: vec![0.0; d],
            inv_sum: vec![0.0; d],
            bm: Mat::zeros(d, d),
            kmat: Mat::zeros(d, d),
            z2: Mat::zeros(d, d),
            pz: Mat::zeros(d, d),
            lanes: vec![0.0; if d <= FUSED_D { scratch_len(n) } else { 0 }],
            tmp: vec![0.0; n],
        }
    }
}

/// The reusable buffers of one moment-matching call: `ζ`, the mean pass's
/// `H` and `w ∘ H`, and the pair pass's [`PairScratch`]. Every entry is
/// overwritten before it is read, so reusing a workspace leaves results
/// bit for bit the same; it only saves the allocations (and the zeroing
/// of the `n x n` buffer), which are a quarter of the time at small `n`.
struct Workspace {
    key: WorkspaceKey,
    zeta: Mat<f64>,
    h: Mat<f64>,
    wh: Mat<f64>,
    pair: PairScratch,
}

/// `(n, D, need, want_params)`: what the buffer sizes depend on.
type WorkspaceKey = (usize, usize, bool, bool);

/// Workspaces kept per thread (a propagation step alternates between the
/// controller's and the dynamics model's sizes).
const KEPT_WORKSPACES: usize = 4;

/// Workspaces with `n` above this are not kept (their `n x n` buffer
/// would stay allocated, and at that size allocating is cheap by comparison).
const KEPT_WORKSPACE_MAX_N: usize = 512;

thread_local! {
    static WORKSPACES: RefCell<Vec<Workspace>> = const { RefCell::new(Vec::new()) };
}

impl Workspace {
    fn new(key: WorkspaceKey) -> Self {
        let (n, d, need, want_params) = key;
        Self {
            key,
            zeta: Mat::zeros(n, d),
            h: Mat::zeros(n, d),
            wh: Mat::zeros(if need { n } else { 0 }, d),
            pair: PairScratch::new(n, d, need, want_params),
        }
    }

    /// A kept workspace of these sizes, or a new one.
    fn take(key: WorkspaceKey) -> Self {
        WORKSPACES
            .try_with(|w| {
                let mut w = w.try_borrow_mut().ok()?;
                let pos = w.iter().position(|x| x.key == key)?;
                Some(w.swap_remove(pos))
            })
            .ok()
            .flatten()
            .unwrap_or_else(|| Self::new(key))
    }

    /// Keep `self` for the next call on this thread.
    fn give_back(self) {
        if self.key.0 > KEPT_WORKSPACE_MAX_N {
            return;
        }
        let _ = WORKSPACES.try_with(|w| {
            if let Ok(mut w) = w.try_borrow_mut() {
                if w.len() >= KEPT_WORKSPACES {
                    w.remove(0);
                }
                w.push(self);
            }
        });
    }
}

/// What every output pair reads.
struct PairCtx<'c, 'a> {
    parts: &'c GpParts<'a>,
    zeta: MatRef<'c, f64>,
    sigma: MatRef<'c, f64>,
    outs: &'c [OutputMean],
    need: bool,
    derivs: bool,
    want_cache: bool,
    want_params: bool,
    full: bool,
}

/// `Cov[g_a, g_b]` of a mean-only model without the cancellation of
/// `Σ_ij β_ai β_bj Q_ij - m_a m_b`: with `w_i = β_i q_i` and
/// `Q_ij = q_ai q_bj exp(δ_ij)`,
///
/// `S_ab = Σ_ij w_ai w_bj expm1(δ_ij)`, `δ_ij = L_ij - log q_ai - log q_bj`,
///
/// `L_ij = f_i + g_j + (Zk ζᵀ)_ij` the exponent of `Q_ij`. Each term is
/// then of the size of the covariance it contributes rather than of
/// `|w_ai w_bj|`: smaller by `|δ_ij|`, which is about `(spread / ℓ)²` when
/// the length scales are long. (A rounding error common to all `δ_ij`, in
/// the log-determinant terms, changes `S_ab` by that error times `Σ Ω`,
/// which is harmless.) `expm1` by [`expm1_fast`]; each column's sum by
/// [`sum_lanes`], the columns in order: the same bits at every vector width.
#[inline(always)]
fn mean_only_cov(
    oa: &OutputMean,
    ob: &OutputMean,
    fi: &[f64],
    gj: &[f64],
    zk: &Mat<f64>,
    zeta: MatRef<'_, f64>,
    tmp: &mut [f64],
) -> f64 {
    let (n, d) = (zeta.nrows(), zeta.ncols());
    let (wa, lqa, fi) = (&oa.w[..n], &oa.lq[..n], &fi[..n]);
    let t = &mut tmp[..n];
    let mut s = 0.0;
    for j in 0..n {
        let wbj = ob.w[j];
        if wbj == 0.0 {
            continue;
        }
        // δ_ij for this column: the row and column parts, then the cross
        // term over k in order, then w_ai expm1(δ_ij) (0 where w_ai is: q_ai
        // underflowed, and δ_ij may be huge).
        let gl = gj[j] - ob.lq[j];
        for ((ti, f), l) in t.iter_mut().zip(fi).zip(lqa) {
            *ti = (f - l) + gl;
        }
        for k in 0..d {
            let z = zeta[(j, k)];
            for (ti, c) in t.iter_mut().zip(&zk.col_as_slice(k)[..n]) {
                *ti += c * z;
            }
        }
        for (ti, w) in t.iter_mut().zip(wa) {
            let e = expm1_fast(*ti);
            *ti = if *w == 0.0 { 0.0 } else { w * e };
        }
        s += wbj * sum_lanes(t);
    }
    s
}

/// One output pair's results.
struct PairOut {
    a: usize,
    b: usize,
    s_ab: f64,
    /// `dS_ab/dmu` (D), derivatives only.
    ds_mu: Vec<f64>,
    /// `dS_ab/dSigma` (D², column-major), derivatives only.
    ds_sigma: Vec<f64>,
    cached: Option<CachedPair>,
}

/// The pair `(a, bidx)`, `bidx <= a`: `S_ab` and, as requested, its
/// derivatives and its cache entry.
#[inline(always)]
fn pair_pass(
    ctx: &PairCtx<'_, '_>,
    a: usize,
    bidx: usize,
    scr: &mut PairScratch,
) -> Result<PairOut, GpError> {
    let (n, d) = (ctx.zeta.nrows(), ctx.zeta.ncols());
    let e = ctx.parts.outputs.len();
    let oa = &ctx.parts.outputs[a];
    let ob = &ctx.parts.outputs[bidx];
    let zeta = ctx.zeta;
    let sigma = ctx.sigma;
    let outs = ctx.outs;
    let (need, derivs, want_cache, want_params, full) = (
        ctx.need,
        ctx.derivs,
        ctx.want_cache,
        ctx.want_params,
        ctx.full,
    );
    let PairScratch {
        u,
        vm,
        zk,
        q,
        qs,
        up,
        vp,
        fi,
        gj,
        sq,
        qb_buf,
        qta_buf,
        r_buf,
        cs_buf,
        ur,
        vc,
        ov,
        lab,
        ca,
        cb,
        inv_sum,
        bm,
        kmat,
        z2,
        pz,
        lanes: omega_lanes,
        tmp,
    } = scr;
    for c in 0..d {
        let ila = 1.0 / oa.lengthscales_sq[c];
        let ilb = 1.0 / ob.lengthscales_sq[c];
        lab[c] = 1.0 / (ila + ilb);
        ca[c] = lab[c] * ila;
        cb[c] = lab[c] * ilb;
        inv_sum[c] = 1.0 / (oa.lengthscales_sq[c] + ob.lengthscales_sq[c]);
    }
    bm.copy_from(sigma);
    for c in 0..d {
        bm[(c, c)] += lab[c];
    }
    let mut pab = pool::zeros(d, d);
    let log_det_bm = spd_inverse_logdet_into(bm.as_ref(), &mut pab, || {
        format!("Sigma + Lambda_ab of outputs ({a}, {bidx})")
    })?;
    let log_lab: f64 = lab.iter().map(|l| l.ln()).sum();
    let log_c = oa.signal_var.ln() + ob.signal_var.ln() + 0.5 * log_lab - 0.5 * log_det_bm;
    // Column slices instead of indexing (no per-entry bounds checks); every
    // sum below still runs over c = 0..d in order for each row.
    let zcols = zeta
        .try_as_col_major()
        .ok_or_else(|| GpError::Dimension("centred inputs must be column-major".into()))?;
    for c in 0..d {
        // (ca[c] read once: the stores through `u` could alias ca's buffer
        // as far as the compiler knows, which kept this loop scalar.)
        let z = zcols.col(c).as_slice();
        let (cac, cbc) = (ca[c], cb[c]);
        for (ui, zi) in u.col_as_slice_mut(c).iter_mut().zip(z) {
            *ui = cac * zi;
        }
        for (vi, zi) in vm.col_as_slice_mut(c).iter_mut().zip(z) {
            *vi = cbc * zi;
        }
    }
    mm(up, u.as_ref(), pab.as_ref());
    mm(vp, vm.as_ref(), pab.as_ref());
    // sq_i, fu_i, gv_i accumulated column by column (in fi, gj and sq).
    fi.fill(0.0);
    gj.fill(0.0);
    sq.fill(0.0);
    for c in 0..d {
        let z = zcols.col(c).as_slice();
        let isc = inv_sum[c];
        for (s, zi) in sq.iter_mut().zip(z) {
            *s += zi * zi * isc;
        }
        for ((f, a), b) in fi.iter_mut().zip(up.col_as_slice(c)).zip(u.col_as_slice(c)) {
            *f += a * b;
        }
        for ((g, a), b) in gj
            .iter_mut()
            .zip(vp.col_as_slice(c))
            .zip(vm.col_as_slice(c))
        {
            *g += a * b;
        }
    }
    for ((f, g), s) in fi.iter_mut().zip(gj.iter_mut()).zip(sq.iter()) {
        *f = log_c - 0.5 * s - 0.5 * *f;
        *g = -0.5 * s - 0.5 * *g;
    }
    // cross_ij = ζ_iᵀ (diag(inv_sum) - diag(ca) P diag(cb)) ζ_j
    for c in 0..d {
        for r in 0..d {
            let diag = if r == c { inv_sum[r] } else { 0.0 };
            kmat[(r, c)] = diag - ca[r] * pab[(r, c)] * cb[c];
        }
    }
    mm(zk, zeta, kmat.as_ref());
    // At small D the product Zk ζᵀ is summed column by column in the
    // exponential loop below (no n x n product, one pass less).
    let fused = d <= FUSED_D;
    if !fused {
        mm(q, zk.as_ref(), zeta.transpose());
    }
    let diag = a == bidx && full;
    let ik = if diag { oa.inv_k } else { None };
    // Without the parameter cache (which needs Ω stored) and with the cross
    // term summed in the loop, Ω is formed one column at a time and used at
    // once: `Ω V` by fused multiply-adds as the column comes, and for a pair
    // `(a, a)`, whose `Ω` is symmetric, only the upper triangle
    // `T` (`i ≤ j`, diagonal halved: `Ω = T + Tᵀ`), which halves the
    // exponentials; its sums are turned into `Ω`'s below. The AVX-512
    // kernel (crate::simd::omega) does this in one pass, with the general
    // loop's operations in its order, so both give the same bits.
    let by_column = fused && !full_omega_only();
    let sym = by_column && a == bidx;
    let mut t = 0.0;
    let mut one_pass = false;
    if by_column && !want_params {
        if let Some(total) = omega_columns(OmegaColumns {
            fi,
            gj,
            zk,
            zeta,
            vm,
            beta_a: oa.beta,
            beta_b: ob.beta,
            ik,
            sym,
            need,
            r: r_buf,
            cs: cs_buf,
            ov,
            lanes: omega_lanes,
        }) {
            t = total;
            one_pass = true;
        }
    }
    if want_params {
        qb_buf.fill(0.0);
    }
    // The general loop: Q column by column (for a pair (a, a) rows i ≤ j),
    // stored: the parameter cache needs Ω, and at D > FUSED_D the exponents
    // come from the Q = Zk ζᵀ product.
    if !one_pass {
        if need {
            r_buf.fill(0.0);
            if by_column {
                ov.fill(0.0);
            }
        }
        for j in 0..n {
            let len = if sym { j + 1 } else { n };
            let col = &mut q.col_as_slice_mut(j)[..len];
            let gjj = gj[j];
            if fused {
                for (c, f) in col.iter_mut().zip(fi.iter()) {
                    *c = f + gjj;
                }
                for k in 0..d {
                    let z = zeta[(j, k)];
                    for (c, zkv) in col.iter_mut().zip(zk.col_as_slice(k)) {
                        *c = zkv.mul_add(z, *c);
                    }
                }
                for c in col.iter_mut() {
                    *c = exp_fma(*c);
                }
            } else {
                for (c, f) in col.iter_mut().zip(fi.iter()) {
                    *c = exp_fma(*c + f + gjj);
                }
            }
            // Ω = W ∘ Q stored in place of Q.
            let bbj = ob.beta[j];
            if want_params && sym {
                qs.col_as_slice_mut(j)[..len].copy_from_slice(col);
            } else if want_params {
                let mut s = 0.0;
                for ((qbi, c), ba) in qb_buf.iter_mut().zip(col.iter()).zip(oa.beta) {
                    *qbi += c * bbj;
                    s += c * ba;
                }
                qta_buf[j] = s;
            }
            match ik {
                Some(ik) => {
                    let ikc = ik.col(j);
                    match ikc.try_as_col_major() {
                        Some(ikc) => {
                            for ((c, ba), k) in col.iter_mut().zip(oa.beta).zip(ikc.as_slice()) {
                                *c *= ba * bbj - k;
                            }
                        }
                        None => {
                            for ((c, ba), k) in col.iter_mut().zip(oa.beta).zip(ikc.iter()) {
                                *c *= ba * bbj - k;
                            }
                        }
                    }
                }
                None => {
                    for (c, ba) in col.iter_mut().zip(oa.beta) {
                        *c *= ba * bbj;
                    }
                }
            }
            if sym {
                col[j] *= 0.5;
            }
            let cj = sum_lanes(col);
            t += cj;
            if need {
                cs_buf[j] = cj;
                for (ri, c) in r_buf.iter_mut().zip(col.iter()) {
                    *ri += c;
                }
                if by_column {
                    for k in 0..d {
                        let v = vm[(j, k)];
                        for (o, c) in ov.col_as_slice_mut(k).iter_mut().zip(col.iter()) {
                            *o = c.mul_add(v, *o);
                        }
                    }
                }
            }
        }
    }
    if want_params && sym {
        // The parameter cache needs Q's row and column sums against β and
        // all of Ω: both mirrored from their upper triangles (Ω's diagonal
        // doubled back), the sums then as the loop above forms them.
        for j in 0..n {
            for i in j + 1..n {
                qs[(i, j)] = qs[(j, i)];
                q[(i, j)] = q[(j, i)];
            }
            q[(j, j)] *= 2.0;
        }
        for j in 0..n {
            let (col, bbj) = (qs.col_as_slice(j), ob.beta[j]);
            let mut s = 0.0;
            for ((qbi, c), ba) in qb_buf.iter_mut().zip(col.iter()).zip(oa.beta) {
                *qbi += c * bbj;
                s += c * ba;
            }
            qta_buf[j] = s;
        }
    }
    if sym {
        // Σ Ω = 2 Σ T; Ω's row sums (= its column sums) are T's row plus
        // column sums.
        t *= 2.0;
        if need {
            for (ri, ci) in r_buf.iter_mut().zip(cs_buf.iter_mut()) {
                *ri += *ci;
                *ci = *ri;
            }
        }
    }
    let (ma, mb) = (outs[a].m, outs[bidx].m);
    let mut s_ab = t - ma * mb;
    if diag {
        s_ab += oa.signal_var;
    }
    if !full && !stable_cov_off() {
        // `Σ Ω - m_a m_b` rounds with an error of order `ε Σ_ij |Ω_ij|`,
        // bounded by `ε B` with `B = σ_a² σ_b² |β_a|₁ |β_b|₁` (each
        // `Q_ij ≤ σ_a² σ_b²`). Where that could exceed 1e-10 of the result
        // (large β of both signs: an RBF policy with long length scales),
        // the covariance is summed in the cancellation-free form instead.
        let l1 = |b: &[f64]| b.iter().map(|v| v.abs()).sum::<f64>();
        let bound = oa.signal_var * ob.signal_var * l1(oa.beta) * l1(ob.beta);
        if f64::EPSILON * bound > 1e-10 * s_ab.abs() {
            s_ab = mean_only_cov(&outs[a], &outs[bidx], fi, gj, zk, zeta, tmp);
        }
    }

    let mut cached = None;
    let mut ds_mu = Vec::new();
    let mut ds_sigma = Vec::new();
    let mut m1 = Vec::new();
    let mut y = Mat::<f64>::zeros(0, 0);
    if need {
        let omega = &*q;
        // Row and column sums of Ω, accumulated in the loop above.
        let r = &r_buf[..];
        let cs = &cs_buf[..];
        m1 = pool::vec_zeros(d);
        for c in 0..d {
            let (uc, vcol) = (&u.col_as_slice(c)[..n], &vm.col_as_slice(c)[..n]);
            let (r, cs) = (&r[..n], &cs[..n]);
            let tmp = &mut tmp[..n];
            for i in 0..n {
                tmp[i] = uc[i] * r[i] + vcol[i] * cs[i];
            }
            m1[c] = sum_lanes(tmp);
        }
        // Z2 = Uᵀ diag(r) U + Vᵀ diag(c) V + Uᵀ Ω V + (Uᵀ Ω V)ᵀ, symmetric.
        if by_column {
            // Each entry k ≤ l in one pass over the rows (D² short dot
            // products per term would be latency-bound at this size). For
            // a pair (a, a), U = V and Ω = T + Tᵀ with `ov` = T V, so
            // Uᵀ Ω V = M + Mᵀ, M = Uᵀ (T V): the cross terms count twice.
            let cross = if sym { 2.0 } else { 1.0 };
            for l in 0..d {
                for k in 0..=l {
                    let v = z2_entry(
                        Z2Cols {
                            r,
                            c: cs,
                            uk: u.col_as_slice(k),
                            ul: u.col_as_slice(l),
                            vk: vm.col_as_slice(k),
                            vl: vm.col_as_slice(l),
                            ok: ov.col_as_slice(k),
                            ol: ov.col_as_slice(l),
                            cross,
                        },
                        tmp,
                    );
                    z2[(k, l)] = v;
                    z2[(l, k)] = v;
                }
            }
        } else {
            for c in 0..d {
                for ((o, ri), ui) in ur
                    .col_as_slice_mut(c)
                    .iter_mut()
                    .zip(r)
                    .zip(u.col_as_slice(c))
                {
                    *o = ri * ui;
                }
                for ((o, ci), vi) in vc
                    .col_as_slice_mut(c)
                    .iter_mut()
                    .zip(cs)
                    .zip(vm.col_as_slice(c))
                {
                    *o = ci * vi;
                }
            }
            mm(ov, omega.as_ref(), vm.as_ref());
            mm(z2, u.transpose(), ur.as_ref());
            mm_acc(z2, vm.transpose(), vc.as_ref(), 1.0);
            mm_acc(z2, u.transpose(), ov.as_ref(), 1.0);
            mm_acc(z2, ov.transpose(), u.as_ref(), 1.0);
        }
        mm(pz, pab.as_ref(), z2.as_ref());
        y = pool::zeros(d, d);
        mm(&mut y, pz.as_ref(), pab.as_ref());
        if want_cache {
            let params = want_params.then(|| {
                Box::new(pair_params(PairInputs {
                    omega: omega.as_ref(),
                    zeta,
                    u: u.as_ref(),
                    v: vm.as_ref(),
                    sigma,
                    pab: pab.as_ref(),
                    r,
                    cs,
                    lab,
                    ca,
                    cb,
                    inv_sum,
                    lsq_a: oa.lengthscales_sq,
                    lsq_b: ob.lengthscales_sq,
                    t,
                    qb: qb_buf,
                    qta: qta_buf,
                }))
            });
            let mut pm1 = pool::vec_zeros(d);
            for (l, v) in pm1.iter_mut().enumerate() {
                *v = (0..d).map(|c| pab[(l, c)] * m1[c]).sum();
            }
            // P and Y move into the cache unless the derivatives below
            // still need them.
            let keep = |m: &mut Mat<f64>| {
                if derivs {
                    pool::copy(m.as_ref())
                } else {
                    std::mem::replace(m, Mat::zeros(0, 0))
                }
            };
            cached = Some(CachedPair {
                a,
                b: bidx,
                p: keep(&mut pab),
                t,
                pm1,
                y: keep(&mut y),
                params,
            });
        }
    }
    if derivs {
        ds_mu = vec![0.0; d];
        ds_sigma = vec![0.0; d * d];
        let (oa_m, ob_m) = (&outs[a], &outs[bidx]);
        for l in 0..d {
            let dt: f64 = (0..d).map(|c| pab[(l, c)] * m1[c]).sum();
            let v = dt - ma * ob_m.vt[l] - mb * oa_m.vt[l];
            ds_mu[l] = v;
        }
        for l in 0..d {
            for k in 0..d {
                let dt = -0.5 * t * pab[(k, l)] + 0.5 * y[(k, l)];
                let dmb = -0.5 * mb * ob_m.p[(k, l)] + 0.5 * ob_m.z[(k, l)];
                let dma = -0.5 * ma * oa_m.p[(k, l)] + 0.5 * oa_m.z[(k, l)];
                let v = dt - ma * dmb - mb * dma;
                let col = vec_index(k, l, d);
                ds_sigma[col] = v;
            }
        }
    }
    let _ = (e, want_cache);
    pool::put(pab);
    pool::put(y);
    pool::put_vec(m1);
    Ok(PairOut {
        a,
        b: bidx,
        s_ab,
        ds_mu,
        ds_sigma,
        cached,
    })
}

/// A chunk of output pairs on one thread, under its own dispatch.
struct PairChunk<'c, 'a> {
    ctx: &'c PairCtx<'c, 'a>,
    pairs: &'c [(usize, usize)],
    /// The calling thread's buffers; `None`: a new set.
    scratch: Option<&'c mut PairScratch>,
}

impl Kernel for PairChunk<'_, '_> {
    type Output = Result<Vec<PairOut>, GpError>;

    #[inline(always)]
    fn run(self) -> Self::Output {
        match self.scratch {
            Some(scr) => run_pairs(self.ctx, self.pairs, scr),
            None => {
                let (n, d) = (self.ctx.zeta.nrows(), self.ctx.zeta.ncols());
                let mut scr = PairScratch::new(n, d, self.ctx.need, self.ctx.want_params);
                run_pairs(self.ctx, self.pairs, &mut scr)
            }
        }
    }
}

/// The pairs in order, on the calling thread. A plain loop, no closure:
/// [`pair_pass`] must be inlined into the dispatched (FMA-enabled) caller,
/// or its `mul_add`s become library calls.
#[inline(always)]
fn run_pairs(
    ctx: &PairCtx<'_, '_>,
    pairs: &[(usize, usize)],
    scr: &mut PairScratch,
) -> Result<Vec<PairOut>, GpError> {
    let mut out = Vec::with_capacity(pairs.len());
    for &(a, b) in pairs {
        out.push(pair_pass(ctx, a, b, scr)?);
    }
    Ok(out)
}

#[inline(always)]
fn moment_match_impl(
    parts: &GpParts<'_>,
    mu: &[f64],
    sigma: MatRef<'_, f64>,
    opts: MomentOptions,
    want_cache: bool,
    want_params: bool,
    threads: usize,
) -> Result<(Moments, Option<MomentCache>), GpError> {
    // The parameter adjoint is built on top of the cache.
    let want_cache = want_cache || want_params;
    if want_params && opts.variance != VarianceKind::MeanOnly {
        return Err(GpError::Dimension(
            "the parameter adjoint is for mean-only moment matching".into(),
        ));
    }
    let x = parts.inputs;
    let (n, d) = (x.nrows(), x.ncols());
    check_input(d, mu, sigma)?;
    for (a, o) in parts.outputs.iter().enumerate() {
        if o.lengthscales_sq.len() != d || o.mean_weights.len() != d || o.beta.len() != n {
            return Err(GpError::Dimension(format!(
                "output {a}: {} length scales, {} mean weights, {} betas for n = {n}, D = {d}",
                o.lengthscales_sq.len(),
                o.mean_weights.len(),
                o.beta.len()
            )));
        }
        if opts.variance == VarianceKind::Full {
            match o.inv_k {
                Some(ik) if ik.nrows() == n && ik.ncols() == n => {}
                _ => {
                    return Err(GpError::Dimension(format!(
                        "output {a}: full variance needs the n x n inverse kernel matrix"
                    )))
                }
            }
        }
    }
    // The D x D ingredients of the derivatives: needed for the Jacobians and the cache.
    let need = opts.derivatives || want_cache;
    let mut ws = Workspace::take((n, d, need, want_params));
    let result = moment_match_body(
        parts,
        mu,
        sigma,
        opts,
        want_cache,
        want_params,
        threads,
        &mut ws,
    );
    ws.give_back();
    result
}

/// [`moment_match_impl`] after the checks, with its buffers.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn moment_match_body(
    parts: &GpParts<'_>,
    mu: &[f64],
    sigma: MatRef<'_, f64>,
    opts: MomentOptions,
    want_cache: bool,
    want_params: bool,
    threads: usize,
    ws: &mut Workspace,
) -> Result<(Moments, Option<MomentCache>), GpError> {
    let x = parts.inputs;
    let (n, d) = (x.nrows(), x.ncols());
    let e = parts.outputs.len();
    let derivs = opts.derivatives;
    let need = derivs || want_cache;
    let full = opts.variance == VarianceKind::Full;
    // Sized up front: growing them one large entry at a time made malloc
    // consolidate its free lists on every call (1 % of a valve J + ∇J).
    let (n_outs, n_pairs) = if want_cache {
        (e, e * (e + 1) / 2)
    } else {
        (0, 0)
    };
    let mut cached_outs: Vec<CachedOutput> = Vec::with_capacity(n_outs);
    let mut cached_pairs: Vec<CachedPair> = Vec::with_capacity(n_pairs);
    let Workspace {
        zeta,
        h,
        wh,
        pair: pair_scr,
        ..
    } = ws;

    // ζ = X - mu.
    for c in 0..d {
        let muc = mu[c];
        let zc = zeta.col_as_slice_mut(c);
        match x.col(c).try_as_col_major() {
            Some(xc) => {
                for (z, xv) in zc.iter_mut().zip(xc.as_slice()) {
                    *z = xv - muc;
                }
            }
            None => {
                for (i, z) in zc.iter_mut().enumerate() {
                    *z = x[(i, c)] - muc;
                }
            }
        }
    }
    let zeta = &*zeta;

    // ---- Mean pass -------------------------------------------------------
    let mut outs: Vec<OutputMean> = Vec::with_capacity(e);
    let mut w = vec![0.0; n];
    let mut qv = vec![0.0; if want_params { n } else { 0 }];
    for (a, o) in parts.outputs.iter().enumerate() {
        let mut b = pool::copy(sigma);
        for c in 0..d {
            b[(c, c)] += o.lengthscales_sq[c];
        }
        let mut p = pool::zeros(d, d);
        let log_det_b = spd_inverse_logdet_into(b.as_ref(), &mut p, || {
            format!("Sigma + Lambda of output {a}")
        })?;
        pool::put(b);
        let log_lambda: f64 = o.lengthscales_sq.iter().map(|l| l.ln()).sum();
        let log_c = o.signal_var.ln() + 0.5 * log_lambda - 0.5 * log_det_b;
        mm(h, zeta.as_ref(), p.as_ref());
        let mut m = 0.0;
        let mut vt = pool::vec_zeros(d);
        // quad_i = ζ_iᵀ P ζ_i, summed over c in order, column by column (in w).
        w.fill(0.0);
        for c in 0..d {
            let zc = zeta.col_as_slice(c);
            for ((q, z), hv) in w.iter_mut().zip(zc).zip(h.col_as_slice(c)) {
                *q += z * hv;
            }
        }
        // q_i = exp(log c - quad_i / 2) in a loop of its own (it vectorises),
        // then w = β ∘ q and its sum m in order.
        let mut lq = Vec::new();
        if !full {
            lq.extend(w.iter().map(|q| log_c - 0.5 * q));
        }
        for q in w.iter_mut() {
            *q = exp_fast(log_c - 0.5 * *q);
        }
        if want_params {
            qv.copy_from_slice(&w);
        }
        for (wi, b) in w.iter_mut().zip(o.beta) {
            *wi *= b;
            m += *wi;
        }
        // Ṽ_c = Σ_i h_ic w_i, each sum in order over i, the D sums
        // interleaved (independent chains of additions); from -0.0, where
        // `Iterator::sum` of floats starts.
        // Ṽ and (need) Z as sums of the columns of `w ∘ H` (sum_lanes:
        // eight accumulators, vectorised), Z's entries k ≤ l mirrored; the
        // same sums whether or not `w ∘ H` is kept, so that values with and
        // without derivatives agree to the bit.
        let by_lanes = d <= FUSED_D;
        if by_lanes {
            for c in 0..d {
                let col = if need {
                    wh.col_as_slice_mut(c)
                } else {
                    &mut pair_scr.tmp[..n]
                };
                for ((o, wv), hv) in col.iter_mut().zip(&w).zip(h.col_as_slice(c)) {
                    *o = wv * hv;
                }
                vt[c] = sum_lanes(col);
            }
        } else {
            for c in 0..d {
                let col = h.col_as_slice(c);
                vt[c] = col.iter().zip(&w).map(|(hv, wv)| hv * wv).sum();
            }
        }
        let (z, t3) = if need {
            let mut z = pool::zeros(d, d);
            if by_lanes {
                let tmp = &mut pair_scr.tmp[..n];
                for l in 0..d {
                    let hl = &h.col_as_slice(l)[..n];
                    for k in 0..=l {
                        let whk = &wh.col_as_slice(k)[..n];
                        for i in 0..n {
                            tmp[i] = whk[i] * hl[i];
                        }
                        let v = sum_lanes(tmp);
                        z[(k, l)] = v;
                        z[(l, k)] = v;
                    }
                }
            } else {
                for c in 0..d {
                    for ((o, wv), hv) in wh
                        .col_as_slice_mut(c)
                        .iter_mut()
                        .zip(&w)
                        .zip(h.col_as_slice(c))
                    {
                        *o = wv * hv;
                    }
                }
                mm(&mut z, h.transpose(), wh.as_ref());
                crate::linalg::symmetrise(&mut z);
            }
            let t3 = if derivs {
                // Y[i, (k, l)] = w_i η_ik η_il; T3 = Hᵀ Y.
                let y = Mat::from_fn(n, d * d, |i, kl| {
                    let (k, l) = (kl % d, kl / d);
                    wh[(i, k)] * h[(i, l)]
                });
                let mut t3 = Mat::<f64>::zeros(d, d * d);
                mm(&mut t3, h.transpose(), y.as_ref());
                t3
            } else {
                Mat::zeros(0, 0)
            };
            (z, t3)
        } else {
            (Mat::zeros(0, 0), Mat::zeros(0, 0))
        };
        if want_cache {
            cached_outs.push(CachedOutput {
                p: pool::copy(p.as_ref()),
                m,
                vt: pool::vec_copy(&vt),
                z: pool::copy(z.as_ref()),
                h: pool::copy(h.as_ref()),
                w: pool::vec_copy(&w),
                q: pool::vec_copy(&qv),
                lsq: if want_params {
                    pool::vec_copy(o.lengthscales_sq)
                } else {
                    Vec::new()
                },
            });
        }
        let w_kept = if full { Vec::new() } else { w.clone() };
        outs.push(OutputMean {
            p,
            m,
            vt,
            z,
            t3,
            lq,
            w: w_kept,
        });
    }

    // ---- Covariance pass over output pairs ------------------------------
    let mut sg = pool::zeros(e, e);
    // dS_g/dmu (E² x D) and dS_g/dSigma (E² x D²), filled for both (a,b), (b,a).
    let mut ds_dmu = if derivs {
        Mat::<f64>::zeros(e * e, d)
    } else {
        Mat::zeros(0, 0)
    };
    let mut ds_dsigma = if derivs {
        Mat::<f64>::zeros(e * e, d * d)
    } else {
        Mat::zeros(0, 0)
    };
    let ctx = PairCtx {
        parts,
        zeta: zeta.as_ref(),
        sigma,
        outs: &outs,
        need,
        derivs,
        want_cache,
        want_params,
        full,
    };
    let pairs: Vec<(usize, usize)> = (0..e).flat_map(|a| (0..=a).map(move |b| (a, b))).collect();
    // A thread only for a share of at least MIN_PAIR_ENTRIES_PER_THREAD
    // pair entries: below that, spawning costs more than it saves.
    let work = n.saturating_mul(n).saturating_mul(pairs.len());
    let threads = threads
        .min(work / MIN_PAIR_ENTRIES_PER_THREAD)
        .clamp(1, pairs.len().max(1));
    let results: Vec<PairOut> = if threads == 1 {
        run_pairs(&ctx, &pairs, pair_scr)?
    } else {
        // Contiguous chunks of (nearly) equal numbers of pairs, each pair
        // costing the same; the results are gathered in pair order, so the
        // outcome does not depend on the thread count.
        let per = pairs.len().div_ceil(threads);
        let chunks: Vec<Result<Vec<PairOut>, GpError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = pairs
                .chunks(per)
                .skip(1)
                .map(|chunk| {
                    let ctx = &ctx;
                    scope.spawn(move || {
                        dispatch(PairChunk {
                            ctx,
                            pairs: chunk,
                            scratch: None,
                        })
                    })
                })
                .collect();
            // Dispatched again: this closure is not compiled for the
            // caller's instruction set.
            let first = dispatch(PairChunk {
                ctx: &ctx,
                pairs: &pairs[..per.min(pairs.len())],
                scratch: Some(&mut *pair_scr),
            });
            std::iter::once(first)
                .chain(handles.into_iter().map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(GpError::Dimension(
                            "a moment-matching thread panicked".into(),
                        ))
                    })
                }))
                .collect()
        });
        let mut all = Vec::with_capacity(pairs.len());
        for c in chunks {
            all.extend(c?);
        }
        all
    };
    for po in results {
        let (a, b) = (po.a, po.b);
        sg[(a, b)] = po.s_ab;
        sg[(b, a)] = po.s_ab;
        if derivs {
            for l in 0..d {
                ds_dmu[(vec_index(a, b, e), l)] = po.ds_mu[l];
                ds_dmu[(vec_index(b, a, e), l)] = po.ds_mu[l];
            }
            for col in 0..d * d {
                ds_dsigma[(vec_index(a, b, e), col)] = po.ds_sigma[col];
                ds_dsigma[(vec_index(b, a, e), col)] = po.ds_sigma[col];
            }
        }
        if let Some(c) = po.cached {
            cached_pairs.push(c);
        }
    }

    // ---- Assemble with the affine mean ----------------------------------
    let amat = pool::from_fn(e, d, |a, c| parts.outputs[a].mean_weights[c]);
    let vt = pool::from_fn(d, e, |c, a| outs[a].vt[c]);
    let mean: Vec<f64> = (0..e)
        .map(|a| {
            let o = &parts.outputs[a];
            outs[a].m + o.mean_bias + (0..d).map(|c| o.mean_weights[c] * mu[c]).sum::<f64>()
        })
        .collect();
    let mut cg = pool::zeros(d, e);
    mm(&mut cg, sigma, vt.as_ref());
    let mut a_sigma = pool::zeros(e, d);
    mm(&mut a_sigma, amat.as_ref(), sigma);
    let mut cov = pool::copy(sg.as_ref());
    pool::put(sg);
    mm_acc(&mut cov, a_sigma.as_ref(), amat.transpose(), 1.0);
    mm_acc(&mut cov, amat.as_ref(), cg.as_ref(), 1.0);
    mm_acc(&mut cov, cg.transpose(), amat.transpose(), 1.0);
    crate::linalg::symmetrise(&mut cov);
    let v = pool::from_fn(d, e, |c, a| vt[(c, a)] + amat[(a, c)]);
    let mut io_cov = pool::zeros(d, e);
    mm(&mut io_cov, sigma, v.as_ref());
    pool::put(cg);

    let derivs = if derivs {
        let dm_dmu = Mat::from_fn(e, d, |a, c| outs[a].vt[c] + amat[(a, c)]);
        let dm_dsigma = Mat::from_fn(e, d * d, |a, kl| {
            let (k, l) = (kl % d, kl / d);
            -0.5 * outs[a].m * outs[a].p[(k, l)] + 0.5 * outs[a].z[(k, l)]
        });
        let dv_dmu = Mat::from_fn(d * e, d, |ra, l| {
            let (r, a) = (ra % d, ra / d);
            outs[a].z[(r, l)] - outs[a].m * outs[a].p[(r, l)]
        });
        // Unsymmetrised in (k, l); symmetrised below.
        let mut dv_dsigma = Mat::from_fn(d * e, d * d, |ra, kl| {
            let (r, a) = (ra % d, ra / d);
            let (k, l) = (kl % d, kl / d);
            let o = &outs[a];
            -o.p[(r, k)] * o.vt[l] - 0.5 * o.p[(k, l)] * o.vt[r] + 0.5 * o.t3[(r, kl)]
        });
        symmetrise_cov_columns(&mut dv_dsigma, d);

        // Affine-mean terms of dS.
        let mut ds_dmu = ds_dmu;
        let mut ds_dsigma = ds_dsigma;
        let any_mean = amat.col_iter().any(|c| c.iter().any(|v| *v != 0.0));
        if any_mean {
            // (AΣ)_a · dṼ_b/dθ + (AΣ)_b · dṼ_a/dθ for θ = mu and Sigma.
            for (dv, ds, ncols) in [
                (&dv_dmu, &mut ds_dmu, d),
                (&dv_dsigma, &mut ds_dsigma, d * d),
            ] {
                for a in 0..e {
                    for b in 0..e {
                        let row = vec_index(a, b, e);
                        for col in 0..ncols {
                            let mut s = 0.0;
                            for r in 0..d {
                                s += a_sigma[(a, r)] * dv[(vec_index(r, b, d), col)]
                                    + a_sigma[(b, r)] * dv[(vec_index(r, a, d), col)];
                            }
                            ds[(row, col)] += s;
                        }
                    }
                }
            }
            // dΣ terms: A E_kl Aᵀ + A E_kl Ṽ + Ṽᵀ E_kl Aᵀ, i.e.
            // A_ak A_bl + A_ak Ṽ_lb + Ṽ_ka A_bl.
            for a in 0..e {
                for b in 0..e {
                    let row = vec_index(a, b, e);
                    for l in 0..d {
                        for k in 0..d {
                            ds_dsigma[(row, vec_index(k, l, d))] += amat[(a, k)] * amat[(b, l)]
                                + amat[(a, k)] * vt[(l, b)]
                                + vt[(k, a)] * amat[(b, l)];
                        }
                    }
                }
            }
            symmetrise_cov_columns(&mut ds_dsigma, d);
        }
        Some(MomentDerivatives {
            dm_dmu,
            dm_dsigma,
            ds_dmu,
            ds_dsigma,
            dv_dmu,
            dv_dsigma,
        })
    } else {
        None
    };

    pool::put(a_sigma);
    pool::put(vt);
    for o in outs {
        pool::put(o.p);
        pool::put(o.z);
        pool::put_vec(o.vt);
    }
    let cache = if want_cache {
        Some(MomentCache {
            amat,
            sigma: pool::copy(sigma),
            outs: cached_outs,
            pairs: cached_pairs,
        })
    } else {
        pool::put(amat);
        None
    };
    Ok((
        Moments {
            mean,
            cov,
            io_cov,
            v,
            derivs,
        },
        cache,
    ))
}

/// The one-pass pair kernel (`crate::simd::omega`, AVX-512) against the
/// general loop it replaces: every output, derivative and adjoint the same
/// bits.
#[cfg(test)]
mod kernel_tests {
    use super::*;
    use crate::gp::{MeanKind, OutputHyper};
    use crate::simd::omega::tests::GENERAL_LOOP_ONLY;

    fn model(n: usize, d: usize, e: usize) -> (GpModel, Vec<f64>, Mat<f64>) {
        let x = Mat::from_fn(n, d, |i, c| ((i * 7 + c * 13) % 17) as f64 / 8.0 - 1.0);
        let y = Mat::from_fn(n, e, |i, o| {
            (x[(i, o % d)] + 0.3 * x[(i, (o + 1) % d)]).sin()
        });
        let hypers = (0..e)
            .map(|o| OutputHyper {
                log_lengthscales: (0..d).map(|c| 0.2 + 0.07 * ((c + o) % 4) as f64).collect(),
                log_signal_std: -0.1 * o as f64,
                log_noise_std: -3.0,
                mean_weights: (0..d).map(|c| if c == o { 0.8 } else { 0.05 }).collect(),
                mean_bias: 0.1,
            })
            .collect();
        let gp = GpModel::new(x, y, MeanKind::Linear, hypers).expect("model");
        let mu = (0..d).map(|c| 0.05 * c as f64 - 0.1).collect();
        let b = Mat::from_fn(d, d, |i, j| {
            0.1 * (((i * 5 + j * 3) % 7) as f64 / 7.0 - 0.4)
        });
        let mut sigma = &b * b.transpose();
        for i in 0..d {
            sigma[(i, i)] += 0.02;
        }
        (gp, mu, sigma)
    }

    fn bits(m: MatRef<'_, f64>) -> Vec<u64> {
        (0..m.ncols())
            .flat_map(|j| (0..m.nrows()).map(move |i| m[(i, j)].to_bits()))
            .collect()
    }

    /// Moments, derivatives, and the adjoint of fixed output adjoints.
    fn run(gp: &GpModel, mu: &[f64], sigma: &Mat<f64>, general: bool) -> Vec<Vec<u64>> {
        GENERAL_LOOP_ONLY.with(|c| c.set(general));
        let parts = gp.parts();
        let (e, d) = (parts.outputs.len(), mu.len());
        let input = GaussianInput::new(mu.to_vec(), sigma.clone());
        let full = gp
            .moments(&input, MomentOptions::FULL_WITH_DERIVATIVES)
            .expect("moments");
        let der = full.derivs.as_ref().expect("derivatives");
        let (m, cache) = moment_match_with_cache(&parts, mu, sigma.as_ref(), MomentOptions::FULL)
            .expect("cache");
        let m_bar: Vec<f64> = (0..e).map(|a| 0.3 + a as f64).collect();
        let s_bar = Mat::from_fn(e, e, |a, b| if a == b { 1.0 } else { 0.2 });
        let v_bar = Mat::from_fn(d, e, |c, a| 0.01 * (c + 2 * a) as f64 - 0.02);
        let (mu_bar, sig_bar) = cache
            .vjp(&m_bar, s_bar.as_ref(), v_bar.as_ref())
            .expect("vjp");
        GENERAL_LOOP_ONLY.with(|c| c.set(false));
        vec![
            full.mean.iter().map(|v| v.to_bits()).collect(),
            bits(full.cov.as_ref()),
            bits(full.v.as_ref()),
            bits(der.dm_dmu.as_ref()),
            bits(der.dm_dsigma.as_ref()),
            bits(der.ds_dmu.as_ref()),
            bits(der.ds_dsigma.as_ref()),
            bits(der.dv_dmu.as_ref()),
            bits(der.dv_dsigma.as_ref()),
            m.mean.iter().map(|v| v.to_bits()).collect(),
            bits(m.cov.as_ref()),
            mu_bar.iter().map(|v| v.to_bits()).collect(),
            bits(sig_bar.as_ref()),
        ]
    }

    #[test]
    fn one_pass_kernel_and_general_loop_agree_to_the_bit() {
        // The valve's model shape, a partial last chunk, fewer rows than a
        // vector, and the kernel's largest D.
        for (n, d, e) in [(75, 3, 2), (13, 2, 3), (5, 1, 1), (40, 8, 2), (130, 3, 2)] {
            let (gp, mu, sigma) = model(n, d, e);
            let kernel = run(&gp, &mu, &sigma, false);
            let general = run(&gp, &mu, &sigma, true);
            let names = [
                "M",
                "S",
                "V",
                "dM/dmu",
                "dM/dSigma",
                "dS/dmu",
                "dS/dSigma",
                "dV/dmu",
                "dV/dSigma",
                "M (cache)",
                "S (cache)",
                "mu_bar",
                "Sigma_bar",
            ];
            for ((k, g), name) in kernel.iter().zip(&general).zip(names) {
                assert_eq!(k, g, "n {n}, D {d}, E {e}: {name}");
            }
        }
    }

    /// A model on `n` distinct pseudo-random inputs (`K` well conditioned),
    /// unlike [`model`]'s 17 levels per input.
    fn distinct_model(n: usize, d: usize, e: usize) -> (GpModel, Vec<f64>, Mat<f64>) {
        let (gp, mu, sigma) = model(n, d, e);
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x2545_f491_4f6c_dd1d_u64);
        let mut unif = move || rng.gen_range(-1.0_f64..1.0);
        let x = Mat::from_fn(n, d, |_, _| unif());
        let y = Mat::from_fn(n, e, |i, o| {
            (x[(i, o % d)] + 0.3 * x[(i, (o + 1) % d)]).sin()
        });
        let hypers = gp.hypers().to_vec();
        let gp = GpModel::new(x, y, MeanKind::Linear, hypers).expect("model");
        (gp, mu, sigma)
    }

    /// An upper bound of `Σ_ij |Ω_ij|` over the pairs: `0 < Q_ij ≤ σ_a² σ_b²`,
    /// so `|Ω_ij| ≤ σ_a² σ_b² (|β_ai β_bj| + |K⁻¹_ij|)`.
    fn omega_abs_bound(gp: &GpModel) -> f64 {
        let parts = gp.parts();
        let mut worst = 0.0_f64;
        for oa in &parts.outputs {
            for ob in &parts.outputs {
                let l1 = |b: &[f64]| b.iter().map(|v| v.abs()).sum::<f64>();
                let mut s = l1(oa.beta) * l1(ob.beta);
                if let Some(ik) = oa.inv_k {
                    s += (0..ik.ncols())
                        .flat_map(|j| (0..ik.nrows()).map(move |i| ik[(i, j)].abs()))
                        .sum::<f64>();
                }
                worst = worst.max(oa.signal_var * ob.signal_var * s);
            }
        }
        worst
    }

    /// The column-at-a-time pass (`Ω V` fused, the pairs `(a, a)` from
    /// `Ω`'s upper triangle) against forming all of `Ω` and multiplying it
    /// by `V` afterwards: the same sums in a different rounding. `S` is a
    /// sum of terms up to `κ = Σ|Ω_ij| / max|S|` times larger than itself
    /// (10⁴ to 10⁷ here: small noise, large `β` and `K⁻¹`), so two
    /// roundings of it differ by up to about `ε κ` of its size, and the
    /// derivatives, made of the same sums, likewise. Measured: at most 0.09
    /// of `ε κ` over the outputs; a slip in the symmetric algebra (a factor
    /// 2, a missed diagonal) is of the order of `S` itself.
    #[test]
    fn symmetric_pairs_match_the_whole_omega() {
        for (n, d, e, distinct) in [
            (75, 3, 2, true),
            (75, 3, 2, false),
            (13, 2, 3, false),
            (5, 1, 1, false),
            (40, 8, 2, true),
            (130, 3, 2, true),
        ] {
            let (gp, mu, sigma) = if distinct {
                distinct_model(n, d, e)
            } else {
                model(n, d, e)
            };
            let by_column = run(&gp, &mu, &sigma, false);
            FULL_OMEGA_ONLY.with(|c| c.set(true));
            let whole = run(&gp, &mu, &sigma, false);
            FULL_OMEGA_ONLY.with(|c| c.set(false));
            let values = |b: &[u64]| b.iter().map(|v| f64::from_bits(*v)).collect::<Vec<_>>();
            let s_max = values(&whole[1])
                .iter()
                .fold(0.0_f64, |m, v| m.max(v.abs()));
            let kappa = omega_abs_bound(&gp) / s_max;
            for (i, (k, g)) in by_column.iter().zip(&whole).enumerate() {
                let (k, g) = (values(k), values(g));
                let scale = g.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
                let err = k
                    .iter()
                    .zip(&g)
                    .fold(0.0_f64, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    err <= f64::EPSILON * kappa * scale,
                    "n {n}, D {d}, E {e}, output {i}: {err:e} of {scale:e}, kappa {kappa:e}"
                );
            }
        }
    }
}

#[cfg(test)]
mod mean_only_tests {
    use super::STABLE_COV_OFF;
    use crate::controller::rbf::{NOISE_STD, S_REGULARISER};
    use crate::controller::{Controller, RbfController};
    use faer::Mat;

    /// Policy v3 of a valve run (seed 1), as logged: ten centres, β up to
    /// 4e5 of both signs, length scales e^6.0 ≈ 400 and e^8.07 ≈ 3200
    /// against centres spread over ≈ 50, so its kernel matrix is all but
    /// rank one.
    const CENTRES: [[f64; 2]; 10] = [
        [20.09315242756476, -9.151217914507514],
        [4.062305299396859, 19.219866519849532],
        [-7.653889337499564, -33.67498754079539],
        [-10.08327141995296, -25.351743227100375],
        [7.258808875627231, 18.427602772584613],
        [-0.4680961229379087, -32.2402958533449],
        [2.9381437280567813, 26.406331947728436],
        [7.543855736884383, 7.24337100292535],
        [18.55106940475055, 26.680559198036004],
        [12.303412610537368, 47.67653727021701],
    ];
    const BETA: [f64; 10] = [
        -101438.4809602894,
        -67069.18046271971,
        89872.57113975169,
        10544.090321898475,
        -61707.970723357976,
        36631.741957361344,
        200953.9600960312,
        -360458.450083202,
        412254.35209507047,
        -159388.6205786344,
    ];
    const LOG_LS: [f64; 2] = [5.999282478624195, 8.072368492094744];

    fn degenerate_policy() -> RbfController {
        let ls = LOG_LS.map(f64::exp);
        let nc = CENTRES.len();
        // Targets y = (K + σ_n² I) β, so that the network's β is (up to the
        // solve's rounding) the logged one.
        let k = |i: usize, j: usize| {
            let q: f64 = (0..2)
                .map(|c| ((CENTRES[i][c] - CENTRES[j][c]) / ls[c]).powi(2))
                .sum();
            (-0.5 * q).exp() + if i == j { NOISE_STD * NOISE_STD } else { 0.0 }
        };
        let y: Vec<f64> = (0..nc)
            .map(|i| (0..nc).map(|j| k(i, j) * BETA[j]).sum())
            .collect();
        let mut p = vec![LOG_LS[0], LOG_LS[1], 0.0, NOISE_STD.ln()];
        for c in 0..2 {
            p.extend(CENTRES.iter().map(|x| x[c]));
        }
        p.extend(&y);
        RbfController::from_params(2, 1, nc, &p).unwrap()
    }

    /// `Var[π(x)]`, `x ~ N(mu, diag(sd²))`, by the trapezoid rule on
    /// ±12 sd with steps of sd / 8 in each dimension, using the network's
    /// own β. The integrand is analytic and Gaussian-weighted, for which the
    /// rule's error falls like exp(-2π² / h²) (h = 1/8 in units of sd:
    /// below 1e-300), and the cut at 12 sd leaves e^-72 of the mass; what
    /// remains is evaluating π, whose terms (≤ 4e5) round to ≈ 1e-10 at
    /// each node, which moves the variance by ≈ 1e-10 sd(π) at most. Two
    /// passes (mean, then squared deviations).
    fn quadrature_variance(rbf: &RbfController, mu: [f64; 2], sd: [f64; 2]) -> f64 {
        let beta = rbf.model().beta(0).unwrap().to_vec();
        let centres = rbf.centres();
        let ls = rbf.log_lengthscales();
        let ls = [ls[(0, 0)].exp(), ls[(0, 1)].exp()];
        let f = |x: [f64; 2]| -> f64 {
            (0..beta.len())
                .map(|i| {
                    let q: f64 = (0..2)
                        .map(|c| ((x[c] - centres[(i, c)]) / ls[c]).powi(2))
                        .sum();
                    beta[i] * (-0.5 * q).exp()
                })
                .sum()
        };
        let steps = 96_i32;
        let h = 12.0 / f64::from(steps);
        let mut nodes = Vec::new();
        for a in -steps..=steps {
            for b in -steps..=steps {
                let (ua, ub) = (f64::from(a) * h, f64::from(b) * h);
                let w = (-0.5 * (ua * ua + ub * ub)).exp();
                nodes.push((w, f([mu[0] + sd[0] * ua, mu[1] + sd[1] * ub])));
            }
        }
        let total: f64 = nodes.iter().map(|n| n.0).sum();
        let mean = nodes.iter().map(|n| n.0 * n.1).sum::<f64>() / total;
        nodes
            .iter()
            .map(|n| n.0 * (n.1 - mean).powi(2))
            .sum::<f64>()
            / total
    }

    /// The cancellation-free covariance against quadrature, and what it
    /// replaced. Measured relative errors: 3.0e-10 to 7.1e-9 (at the
    /// tightest inputs that is ≈ 5e-12 absolute, the quadrature's own
    /// level), against 2e-6 to 0.10 for `Σ Ω - m²` as it comes, whose
    /// rounding (≈ ε |β|₁² ≈ 5e-4) is of the size of the variance itself
    /// where the input is tight. The bound, 1e-7, leaves a margin of 14.
    #[test]
    fn a_degenerate_rbf_policy_keeps_its_variance() {
        let rbf = degenerate_policy();
        for (mu, sd, plain_off) in [
            ([90.0, 0.0], [0.2, 1.0], true),
            ([90.0, 0.0], [2.0, 10.0], false),
            ([60.0, 20.0], [5.0, 30.0], false),
            ([10.0, 0.0], [0.2, 1.0], true),
        ] {
            let s = Mat::from_fn(2, 2, |i, j| if i == j { sd[i] * sd[i] } else { 0.0 });
            let truth = quadrature_variance(&rbf, mu, sd) + S_REGULARISER;
            let stable = rbf.moments(&mu, s.as_ref(), false).unwrap().cov[(0, 0)];
            STABLE_COV_OFF.with(|c| c.set(true));
            let plain = rbf.moments(&mu, s.as_ref(), false).unwrap().cov[(0, 0)];
            STABLE_COV_OFF.with(|c| c.set(false));
            let rel = |v: f64| ((v - truth) / truth).abs();
            assert!(
                rel(stable) < 1e-7,
                "mu {mu:?}, sd {sd:?}: {stable:e} vs {truth:e}"
            );
            // The test sees the difference: the plain form is far off here.
            if plain_off {
                assert!(
                    rel(plain) > 1e-3,
                    "mu {mu:?}, sd {sd:?}: plain {plain:e} vs {truth:e}"
                );
            }
        }
    }
}
