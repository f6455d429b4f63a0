//! The mean-only GP (PILCO's `gp2d`, the RBF-network view) with derivatives
//! of its moments with respect to its own parameters: the training inputs
//! `X` (n x D), the targets `Y` (n x E) and the log hyperparameters `hyp`
//! ((D+2) x E, column `e` = `[log ℓ_1..D; log σ_f; log σ_n]`), all free.
//!
//! [`MeanOnlyGp::moments`] returns the [`Moments`] of [`moment_match`] with
//! [`VarianceKind::MeanOnly`](super::VarianceKind::MeanOnly) (so `S` carries
//! no regulariser; PILCO's gp2 adds `1e-6` to the diagonal, the caller may),
//! plus, on request, [`ParamDerivatives`]: Jacobians of `M`, `vec(S)`,
//! `vec(V)` with columns over `vec(X)`, `vec(Y)` and `vec(hyp)`, all
//! column-major as in PILCO.
//!
//! # The maths
//!
//! Per output `a`, with `ζ_i = x_i - mu`, `P_a = (Sigma + Λ_a)^-1`,
//! `η_i = P_a ζ_i` and `β_a = (K_a + σ_n² I)^-1 y_a`:
//!
//! * `M_a = β_aᵀ q_a`, `q_ai = σ_a² |Λ_a|^½ |Sigma + Λ_a|^-½ exp(-½ ζ_iᵀ η_i)`;
//! * `V_ra = β_aᵀ g_ra` with `g_ra,i = q_ai η_ir`;
//! * `S_ab = β_aᵀ Q^{ab} β_b - M_a M_b` with the `Q^{ab}` of [`super::moments`].
//!
//! Each output scalar is `cᵀ β_a` (or a sum of two such terms for `S_ab`)
//! with `c` an explicit function of the parameters. Its derivative splits
//! into the explicit part (β held fixed; closed forms below, `O(n D²)` for
//! `M`, `V` and four `n x n` by `n x D` products per output pair for `S`) and
//! the implicit part through `β`, obtained with one adjoint solve per output
//! and scalar, `α = (K_a + σ_n² I)^-1 c` (all scalars of an output share one
//! multi-right-hand-side solve):
//!
//! `cᵀ dβ_a = αᵀ dy_a - αᵀ dK_a β_a - 2 σ_n² αᵀ β_a d log σ_n`.
//!
//! The kernel term `αᵀ dK β` is contracted without forming `dK`: with
//! `W = (α βᵀ + β αᵀ) ∘ K`, `αᵀ (∂K/∂x_kd) β = -ℓ_d^-2 (ζ_kd (W 1)_k -
//! (W ζ)_kd)`, and `W ζ`, `W 1` are assembled from `K (β ∘ ζ)`, `K β`,
//! `K α` and `K (α ∘ ζ)`, one matrix product for all adjoints of an output.
//! No `n x n x D` tensor is formed.
//!
//! For the explicit length-scale derivative of `Q^{ab}` the identity
//! `d log Q_ij / dλ^a_d = -½ Ξ_dd - ½ (ζ_id - w_ijd)²` is used, with
//! `λ^a = ℓ_a^-2`, `Ξ = Λ_ab (Sigma + Λ_ab)^-1 Sigma` and
//! `w_ij = Sigma (Sigma + Λ_ab)^-1 (ẑ_ij - mu)`; neither needs `Sigma^-1`.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use super::moments::{
    moment_match, moment_match_with_param_cache, GpParts, MomentCache, MomentOptions, Moments,
    OutputParts,
};
use super::{validate_data, GpError};
use crate::linalg::{check_finite, exp_fast, Cholesky};

/// Jacobians of the mean-only moments with respect to the GP's parameters.
///
/// Rows index `M` (E), `vec(S)` (E²) or `vec(V)` (DE); columns index
/// `vec(X)` (nD), `vec(Y)` (nE) or `vec(hyp)` ((D+2)E), all column-major.
#[derive(Debug, Clone)]
pub struct ParamDerivatives {
    /// `dM/dX`, `E x nD`.
    pub dm_dinputs: Mat<f64>,
    /// `dS/dX`, `E² x nD`.
    pub ds_dinputs: Mat<f64>,
    /// `dV/dX`, `DE x nD`.
    pub dv_dinputs: Mat<f64>,
    /// `dM/dY`, `E x nE`.
    pub dm_dtargets: Mat<f64>,
    /// `dS/dY`, `E² x nE`.
    pub ds_dtargets: Mat<f64>,
    /// `dV/dY`, `DE x nE`.
    pub dv_dtargets: Mat<f64>,
    /// `dM/dhyp`, `E x (D+2)E`.
    pub dm_dhyp: Mat<f64>,
    /// `dS/dhyp`, `E² x (D+2)E`.
    pub ds_dhyp: Mat<f64>,
    /// `dV/dhyp`, `DE x (D+2)E`.
    pub dv_dhyp: Mat<f64>,
}

/// Moments of a [`MeanOnlyGp`], with parameter derivatives if requested.
#[derive(Debug, Clone)]
pub struct MeanOnlyMoments {
    /// Moments and their derivatives with respect to `mu` and `Sigma`.
    pub moments: Moments,
    /// Derivatives with respect to the parameters.
    pub params: Option<ParamDerivatives>,
}

/// The gradient of a scalar with respect to a [`MeanOnlyGp`]'s parameters,
/// accumulated by [`MeanOnlyGp::vjp`].
#[derive(Debug, Clone)]
pub struct MeanOnlyGradient {
    /// With respect to the training inputs `X` (n x D).
    pub inputs: Mat<f64>,
    /// With respect to the targets `Y` (n x E).
    pub targets: Mat<f64>,
    /// With respect to `hyp` ((D+2) x E).
    pub hyp: Mat<f64>,
}

impl MeanOnlyGradient {
    /// Zeros for `gp`'s shapes.
    pub fn zeros(gp: &MeanOnlyGp) -> Self {
        let (n, d, e) = (gp.n(), gp.input_dim(), gp.output_dim());
        Self {
            inputs: Mat::zeros(n, d),
            targets: Mat::zeros(n, e),
            hyp: Mat::zeros(d + 2, e),
        }
    }
}

/// Per-output cached quantities.
#[derive(Debug, Clone)]
struct Output {
    lsq: Vec<f64>,
    signal_var: f64,
    noise_var: f64,
    /// `K` without noise.
    kern: Mat<f64>,
    /// Cholesky factor of `K + σ_n² I`.
    chol: Cholesky,
    beta: Vec<f64>,
}

/// A multi-output GP used only through its posterior mean function
/// (PILCO's gp2 / the RBF network), zero prior mean, free hyperparameters.
#[derive(Debug, Clone)]
pub struct MeanOnlyGp {
    inputs: Mat<f64>,
    targets: Mat<f64>,
    hyp: Mat<f64>,
    outs: Vec<Output>,
    zeros: Vec<f64>,
}

#[inline]
fn mm(lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) -> Mat<f64> {
    let mut dst = Mat::<f64>::zeros(lhs.nrows(), rhs.ncols());
    matmul(dst.as_mut(), Accum::Replace, lhs, rhs, 1.0, Par::Seq);
    dst
}

/// `hyp` is `(D+2) x E` and finite.
fn check_hyp(hyp: &Mat<f64>, d: usize, e: usize) -> Result<(), GpError> {
    if hyp.nrows() != d + 2 || hyp.ncols() != e {
        return Err(GpError::Dimension(format!(
            "hyperparameters are {}x{}, expected (D+2) x E = {}x{e}",
            hyp.nrows(),
            hyp.ncols(),
            d + 2
        )));
    }
    check_finite(hyp.as_ref(), "hyperparameters").map_err(|err| GpError::NonFinite(err.to_string()))
}

/// Output `a`'s hyperparameters, kernel matrix `K` and the factor of
/// `K + σ_n² I` (jittered if need be); `beta` is left empty for the caller.
fn factor_output(inputs: &Mat<f64>, hyp: &Mat<f64>, a: usize) -> Result<Output, GpError> {
    let (n, d) = (inputs.nrows(), inputs.ncols());
    let lsq: Vec<f64> = (0..d).map(|c| (2.0 * hyp[(c, a)]).exp()).collect();
    let signal_var = (2.0 * hyp[(d, a)]).exp();
    let noise_var = (2.0 * hyp[(d + 1, a)]).exp();
    if lsq.iter().any(|l| !(l.is_finite() && *l > 0.0))
        || !(signal_var.is_finite() && signal_var > 0.0)
        || !noise_var.is_finite()
    {
        return Err(GpError::NonFinite(format!(
            "hyperparameters of output {a} overflow or underflow"
        )));
    }
    let inv_lsq: Vec<f64> = lsq.iter().map(|l| 1.0 / l).collect();
    let mut kern = Mat::<f64>::zeros(n, n);
    for i in 0..n {
        kern[(i, i)] = signal_var;
        for j in 0..i {
            let mut s = 0.0;
            for c in 0..d {
                let r = inputs[(i, c)] - inputs[(j, c)];
                s += r * r * inv_lsq[c];
            }
            let v = signal_var * (-0.5 * s).exp();
            kern[(i, j)] = v;
            kern[(j, i)] = v;
        }
    }
    let mut k2 = kern.clone();
    for i in 0..n {
        k2[(i, i)] += noise_var;
    }
    let chol = Cholesky::new_jittered(k2.as_ref(), &format!("kernel matrix of output {a}"))?;
    Ok(Output {
        lsq,
        signal_var,
        noise_var,
        kern,
        chol,
        beta: Vec::new(),
    })
}

impl MeanOnlyGp {
    /// Build the model: `inputs` n x D, `targets` n x E, `hyp` (D+2) x E
    /// (column `e` = `[log ℓ; log σ_f; log σ_n]` of output `e`).
    ///
    /// `K + σ_n² I` is factored with jitter escalation
    /// ([`Cholesky::new_jittered`]); any jitter is kept constant in the
    /// derivatives.
    pub fn new(inputs: Mat<f64>, targets: Mat<f64>, hyp: Mat<f64>) -> Result<Self, GpError> {
        validate_data(&inputs, &targets)?;
        let d = inputs.ncols();
        let e = targets.ncols();
        check_hyp(&hyp, d, e)?;
        let mut outs = Vec::with_capacity(e);
        for a in 0..e {
            let mut o = factor_output(&inputs, &hyp, a)?;
            let y: Vec<f64> = (0..inputs.nrows()).map(|i| targets[(i, a)]).collect();
            o.beta = o.chol.solve_vec(&y);
            outs.push(o);
        }
        Ok(Self {
            inputs,
            targets,
            hyp,
            outs,
            zeros: vec![0.0; d],
        })
    }

    /// Build the model from its weights `β` (n x E, column `a` =
    /// `β_a = (K_a + σ_n² I)^-1 y_a`) instead of its targets: `β` is kept
    /// exactly as given (so the mean is `Σ_i β_ai k_a(x, x_i)` with these
    /// bits), and the targets are the product `y_a = (K_a + σ_n² I) β_a`,
    /// not a solve. `inputs` and `hyp` as in [`Self::new`].
    ///
    /// `K + σ_n² I` is still factored (the derivatives and
    /// [`Self::vjp`] solve with it); should that need jitter, the targets are
    /// the product with the jittered matrix, so that targets, `β` and the
    /// factor agree.
    pub fn from_weights(
        inputs: Mat<f64>,
        weights: Mat<f64>,
        hyp: Mat<f64>,
    ) -> Result<Self, GpError> {
        let n = inputs.nrows();
        if n == 0 {
            return Err(GpError::NoData);
        }
        if weights.nrows() != n {
            return Err(GpError::Dimension(format!(
                "{n} input rows but {} weight rows",
                weights.nrows()
            )));
        }
        if inputs.ncols() == 0 || weights.ncols() == 0 {
            return Err(GpError::Dimension("zero input or output dimension".into()));
        }
        check_finite(inputs.as_ref(), "training inputs")
            .map_err(|err| GpError::NonFinite(err.to_string()))?;
        check_finite(weights.as_ref(), "weights")
            .map_err(|err| GpError::NonFinite(err.to_string()))?;
        let d = inputs.ncols();
        let e = weights.ncols();
        check_hyp(&hyp, d, e)?;
        let mut targets = Mat::<f64>::zeros(n, e);
        let mut outs = Vec::with_capacity(e);
        for a in 0..e {
            let mut o = factor_output(&inputs, &hyp, a)?;
            let beta: Vec<f64> = (0..n).map(|i| weights[(i, a)]).collect();
            // y_i = Σ_j M_ij β_j in order, M = K + σ_n² I + jitter I the
            // matrix that was factored (its diagonal rounded as there).
            for i in 0..n {
                let mut y = 0.0;
                for (j, bj) in beta.iter().enumerate() {
                    let m = if i == j {
                        (o.kern[(i, i)] + o.noise_var) + o.chol.jitter
                    } else {
                        o.kern[(i, j)]
                    };
                    y += m * bj;
                }
                targets[(i, a)] = y;
            }
            o.beta = beta;
            outs.push(o);
        }
        check_finite(targets.as_ref(), "targets (K + σ_n² I) β")
            .map_err(|err| GpError::NonFinite(err.to_string()))?;
        Ok(Self {
            inputs,
            targets,
            hyp,
            outs,
            zeros: vec![0.0; d],
        })
    }

    /// Training inputs / support points (n x D).
    pub fn inputs(&self) -> &Mat<f64> {
        &self.inputs
    }
    /// Targets (n x E).
    pub fn targets(&self) -> &Mat<f64> {
        &self.targets
    }
    /// Log hyperparameters ((D+2) x E).
    pub fn hyp(&self) -> &Mat<f64> {
        &self.hyp
    }
    /// Number of training points n.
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
    /// `β_a = (K_a + σ_n² I)^-1 y_a` of output `a` (length n).
    pub fn beta(&self, a: usize) -> Option<&[f64]> {
        self.outs.get(a).map(|o| o.beta.as_slice())
    }

    /// The parts [`moment_match`] needs (no inverse kernel matrix: mean only).
    pub fn parts(&self) -> GpParts<'_> {
        GpParts {
            inputs: self.inputs.as_ref(),
            outputs: self
                .outs
                .iter()
                .map(|o| OutputParts {
                    lengthscales_sq: &o.lsq,
                    signal_var: o.signal_var,
                    beta: &o.beta,
                    inv_k: None,
                    mean_weights: &self.zeros,
                    mean_bias: 0.0,
                })
                .collect(),
        }
    }

    /// The posterior mean `Σ_i β_ai k_a(x, x_i)` of every output at a
    /// deterministic `x` (length D).
    pub fn mean_at(&self, x: &[f64]) -> Result<Vec<f64>, GpError> {
        let (n, d) = (self.n(), self.input_dim());
        super::check_input(x, d)?;
        Ok(self
            .outs
            .iter()
            .map(|o| {
                (0..n)
                    .map(|i| {
                        let mut s = 0.0;
                        for c in 0..d {
                            let r = self.inputs[(i, c)] - x[c];
                            s += r * r / o.lsq[c];
                        }
                        o.beta[i] * o.signal_var * (-0.5 * s).exp()
                    })
                    .sum()
            })
            .collect())
    }

    /// Mean-only moments at `x ~ N(mu, sigma)`; with `derivatives`, also the
    /// derivatives with respect to `mu`, `sigma` (in [`Moments::derivs`]) and
    /// the parameters.
    pub fn moments(
        &self,
        mu: &[f64],
        sigma: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<MeanOnlyMoments, GpError> {
        let opts = if derivatives {
            MomentOptions::MEAN_ONLY_WITH_DERIVATIVES
        } else {
            MomentOptions::MEAN_ONLY
        };
        // moment_match validates mu and sigma before anything below uses them.
        let moments = moment_match(&self.parts(), mu, sigma, opts)?;
        let params = if derivatives {
            Some(self.param_derivatives(mu, sigma)?)
        } else {
            None
        };
        Ok(MeanOnlyMoments { moments, params })
    }

    /// Mean-only moments at `x ~ N(mu, sigma)` with the cache that
    /// [`Self::vjp`] needs (no forward Jacobians).
    pub fn moments_with_cache(
        &self,
        mu: &[f64],
        sigma: MatRef<'_, f64>,
    ) -> Result<(Moments, MomentCache), GpError> {
        moment_match_with_param_cache(&self.parts(), mu, sigma)
    }

    /// Reverse mode: from the adjoints `m_bar` (E), `s_bar` (E x E) and
    /// `v_bar` (D x E) of the moments returned with `cache`, the adjoints of
    /// `(mu, sigma)` (the latter symmetrised, as [`MomentCache::vjp`]), and
    /// the parameter adjoint added to `grad`, without forming any parameter
    /// Jacobian.
    ///
    /// The explicit part comes from [`MomentCache::param_vjp`]; the part
    /// through `β_a = (K_a + σ_n² I)^-1 y_a` from one solve per output,
    /// `α_a = (K_a + σ_n² I)^-1 β̄_a`: `ȳ_a = α_a`, and with
    /// `G = (α βᵀ) ∘ K`, `G⁺ = G + Gᵀ`,
    /// `x̄_kc += ℓ_c^-2 (x_kc (G⁺ 1)_k - (G⁺ X)_kc)`,
    /// `log ℓ̄_c -= ℓ_c^-2 Σ_ij G_ij (x_ic - x_jc)²`,
    /// `log σ̄_f -= 2 αᵀ K β`, `log σ̄_n -= 2 σ_n² αᵀ β`.
    pub fn vjp(
        &self,
        cache: &MomentCache,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        v_bar: MatRef<'_, f64>,
        grad: &mut MeanOnlyGradient,
    ) -> Result<(Vec<f64>, Mat<f64>), GpError> {
        let x = self.inputs.as_ref();
        let (n, d) = (x.nrows(), x.ncols());
        let e = self.outs.len();
        if grad.inputs.nrows() != n
            || grad.inputs.ncols() != d
            || grad.targets.nrows() != n
            || grad.targets.ncols() != e
            || grad.hyp.nrows() != d + 2
            || grad.hyp.ncols() != e
        {
            return Err(GpError::Dimension(
                "gradient accumulator of the wrong shape".into(),
            ));
        }
        let state = cache.vjp(m_bar, s_bar, v_bar)?;
        let pa = cache.param_vjp(m_bar, s_bar, v_bar)?;
        if pa.inputs.nrows() != n || pa.beta.ncols() != e {
            return Err(GpError::Dimension(
                "the moment cache belongs to another model".into(),
            ));
        }
        for c in 0..d {
            for i in 0..n {
                grad.inputs[(i, c)] += pa.inputs[(i, c)];
            }
        }
        let mut gsum = crate::pool::zeros(n, n);
        let mut gx = crate::pool::zeros(n, d);
        for (a, o) in self.outs.iter().enumerate() {
            for c in 0..d {
                grad.hyp[(c, a)] += pa.log_lengthscales[(c, a)];
            }
            grad.hyp[(d, a)] += pa.log_signal_std[a];
            let bbar: Vec<f64> = (0..n).map(|i| pa.beta[(i, a)]).collect();
            if bbar.iter().all(|v| *v == 0.0) {
                continue;
            }
            let alpha = o.chol.solve_vec(&bbar);
            for i in 0..n {
                grad.targets[(i, a)] += alpha[i];
            }
            // G⁺ = (α βᵀ + β αᵀ) ∘ K; αᵀ K β = ½ Σ G⁺.
            let mut akb = 0.0;
            let mut ab = 0.0;
            for j in 0..n {
                for i in 0..n {
                    gsum[(i, j)] = (alpha[i] * o.beta[j] + o.beta[i] * alpha[j]) * o.kern[(i, j)];
                    akb += alpha[i] * o.kern[(i, j)] * o.beta[j];
                }
                ab += alpha[j] * o.beta[j];
            }
            matmul(gx.as_mut(), Accum::Replace, gsum.as_ref(), x, 1.0, Par::Seq);
            for c in 0..d {
                let lam = 1.0 / o.lsq[c];
                let mut acc = 0.0;
                for k in 0..n {
                    let rowsum: f64 = (0..n).map(|j| gsum[(k, j)]).sum();
                    grad.inputs[(k, c)] += lam * (x[(k, c)] * rowsum - gx[(k, c)]);
                    for j in 0..k {
                        let r = x[(k, c)] - x[(j, c)];
                        acc += gsum[(k, j)] * r * r;
                    }
                }
                grad.hyp[(c, a)] -= lam * acc;
            }
            grad.hyp[(d, a)] -= 2.0 * akb;
            grad.hyp[(d + 1, a)] -= 2.0 * o.noise_var * ab;
        }
        crate::pool::put(gsum);
        crate::pool::put(gx);
        pa.recycle();
        Ok(state)
    }

    fn param_derivatives(
        &self,
        mu: &[f64],
        sigma: MatRef<'_, f64>,
    ) -> Result<ParamDerivatives, GpError> {
        let x = self.inputs.as_ref();
        let (n, d) = (x.nrows(), x.ncols());
        let e = self.outs.len();
        let hp = d + 2;
        let rows = e + e * e + d * e;
        let row_s = |a: usize, b: usize| e + a + e * b;
        let row_v = |r: usize, a: usize| e + e * e + r + d * a;
        let col_x = |k: usize, c: usize| k + n * c;
        let col_l = |c: usize, a: usize| c + hp * a;
        let col_sf = |a: usize| d + hp * a;
        let col_sn = |a: usize| d + 1 + hp * a;

        // Combined Jacobians over the stacked output [M; vec(S); vec(V)].
        let mut jx = Mat::<f64>::zeros(rows, n * d);
        let mut jy = Mat::<f64>::zeros(rows, n * e);
        let mut jh = Mat::<f64>::zeros(rows, hp * e);
        // Adjoint right-hand sides per output: (row, c).
        let mut adj: Vec<Vec<(usize, Vec<f64>)>> = vec![Vec::new(); e];
        let mut means = vec![0.0; e];

        let zeta = Mat::from_fn(n, d, |i, c| x[(i, c)] - mu[c]);

        // ---- M and V: explicit parts ------------------------------------
        for (a, o) in self.outs.iter().enumerate() {
            let mut b = sigma.to_owned();
            for c in 0..d {
                b[(c, c)] += o.lsq[c];
            }
            let ch = Cholesky::new_exact(b.as_ref(), &format!("Sigma + Lambda of output {a}"))?;
            let p = ch.inverse();
            let log_lambda: f64 = o.lsq.iter().map(|l| l.ln()).sum();
            let log_c = o.signal_var.ln() + 0.5 * log_lambda - 0.5 * ch.log_det();
            let h = mm(zeta.as_ref(), p.as_ref());
            let q: Vec<f64> = (0..n)
                .map(|i| {
                    let quad: f64 = (0..d).map(|c| zeta[(i, c)] * h[(i, c)]).sum();
                    exp_fast(log_c - 0.5 * quad)
                })
                .collect();
            let w: Vec<f64> = (0..n).map(|i| o.beta[i] * q[i]).collect();
            let m: f64 = w.iter().sum();
            let v: Vec<f64> = (0..d)
                .map(|r| (0..n).map(|i| w[i] * h[(i, r)]).sum())
                .collect();
            means[a] = m;

            for c in 0..d {
                for k in 0..n {
                    jx[(a, col_x(k, c))] = -w[k] * h[(k, c)];
                }
                for r in 0..d {
                    let prc = p[(r, c)];
                    for k in 0..n {
                        jx[(row_v(r, a), col_x(k, c))] = w[k] * (prc - h[(k, r)] * h[(k, c)]);
                    }
                }
            }
            for c in 0..d {
                let l2 = o.lsq[c];
                let base = 1.0 - l2 * p[(c, c)];
                let s2: f64 = (0..n).map(|i| w[i] * h[(i, c)] * h[(i, c)]).sum();
                jh[(a, col_l(c, a))] = base * m + l2 * s2;
                for r in 0..d {
                    let t_rc: f64 = (0..n)
                        .map(|i| w[i] * h[(i, r)] * h[(i, c)] * h[(i, c)])
                        .sum();
                    jh[(row_v(r, a), col_l(c, a))] =
                        base * v[r] + l2 * t_rc - 2.0 * l2 * p[(r, c)] * v[c];
                }
            }
            jh[(a, col_sf(a))] = 2.0 * m;
            for r in 0..d {
                jh[(row_v(r, a), col_sf(a))] = 2.0 * v[r];
            }
            for r in 0..d {
                adj[a].push((row_v(r, a), (0..n).map(|i| q[i] * h[(i, r)]).collect()));
            }
            adj[a].push((a, q));
        }

        // ---- S: explicit parts over output pairs b <= a ------------------
        for a in 0..e {
            let oa = &self.outs[a];
            for b in 0..=a {
                let ob = &self.outs[b];
                let mut lab = vec![0.0; d];
                let mut ca = vec![0.0; d];
                let mut cb = vec![0.0; d];
                let mut inv_sum = vec![0.0; d];
                for c in 0..d {
                    let ila = 1.0 / oa.lsq[c];
                    let ilb = 1.0 / ob.lsq[c];
                    lab[c] = 1.0 / (ila + ilb);
                    ca[c] = lab[c] * ila;
                    cb[c] = lab[c] * ilb;
                    inv_sum[c] = 1.0 / (oa.lsq[c] + ob.lsq[c]);
                }
                let mut bm = sigma.to_owned();
                for c in 0..d {
                    bm[(c, c)] += lab[c];
                }
                let ch = Cholesky::new_exact(
                    bm.as_ref(),
                    &format!("Sigma + Lambda_ab of outputs ({a}, {b})"),
                )?;
                let pab = ch.inverse();
                let log_lab: f64 = lab.iter().map(|l| l.ln()).sum();
                let log_c =
                    oa.signal_var.ln() + ob.signal_var.ln() + 0.5 * log_lab - 0.5 * ch.log_det();
                let u = Mat::from_fn(n, d, |i, c| ca[c] * zeta[(i, c)]);
                let vm = Mat::from_fn(n, d, |i, c| cb[c] * zeta[(i, c)]);
                let up = mm(u.as_ref(), pab.as_ref());
                let vp = mm(vm.as_ref(), pab.as_ref());
                let mut fi = vec![0.0; n];
                let mut gj = vec![0.0; n];
                for i in 0..n {
                    let mut sq = 0.0;
                    let mut fu = 0.0;
                    let mut gv = 0.0;
                    for c in 0..d {
                        let z = zeta[(i, c)];
                        sq += z * z * inv_sum[c];
                        fu += up[(i, c)] * u[(i, c)];
                        gv += vp[(i, c)] * vm[(i, c)];
                    }
                    fi[i] = log_c - 0.5 * sq - 0.5 * fu;
                    gj[i] = -0.5 * sq - 0.5 * gv;
                }
                let kmat = Mat::from_fn(d, d, |r, c| {
                    let diag = if r == c { inv_sum[r] } else { 0.0 };
                    diag - ca[r] * pab[(r, c)] * cb[c]
                });
                let zk = mm(zeta.as_ref(), kmat.as_ref());
                let mut qm = mm(zk.as_ref(), zeta.transpose());
                for j in 0..n {
                    for i in 0..n {
                        qm[(i, j)] = exp_fast(fi[i] + gj[j] + qm[(i, j)]);
                    }
                }
                let qb: Vec<f64> = (0..n)
                    .map(|i| (0..n).map(|j| qm[(i, j)] * ob.beta[j]).sum())
                    .collect();
                let qta: Vec<f64> = (0..n)
                    .map(|j| (0..n).map(|i| qm[(i, j)] * oa.beta[i]).sum())
                    .collect();
                let s_t: f64 = (0..n).map(|i| oa.beta[i] * qb[i]).sum();
                let omega = Mat::from_fn(n, n, |i, j| oa.beta[i] * qm[(i, j)] * ob.beta[j]);
                let r: Vec<f64> = (0..n).map(|i| oa.beta[i] * qb[i]).collect();
                let cs: Vec<f64> = (0..n).map(|j| ob.beta[j] * qta[j]).collect();
                let oz = mm(omega.as_ref(), zeta.as_ref());
                let otz = mm(omega.transpose(), zeta.as_ref());
                let row = row_s(a, b);

                // Inputs: dS̃/dX = (Ωζ - diag(r)ζ + Ωᵀζ - diag(c)ζ) N
                //                 - (diag(r)U + Ωζ Cb) P Ca - (Ωᵀζ Ca + diag(c)V) P Cb.
                let y1 = Mat::from_fn(n, d, |i, c| r[i] * u[(i, c)] + oz[(i, c)] * cb[c]);
                let y2 = Mat::from_fn(n, d, |i, c| otz[(i, c)] * ca[c] + cs[i] * vm[(i, c)]);
                let y1p = mm(y1.as_ref(), pab.as_ref());
                let y2p = mm(y2.as_ref(), pab.as_ref());
                for c in 0..d {
                    for k in 0..n {
                        let z = zeta[(k, c)];
                        let g = (oz[(k, c)] - r[k] * z + otz[(k, c)] - cs[k] * z) * inv_sum[c]
                            - y1p[(k, c)] * ca[c]
                            - y2p[(k, c)] * cb[c];
                        jx[(row, col_x(k, c))] += g;
                    }
                }

                // Length scales and signal variances.
                let sp = mm(sigma, pab.as_ref()); // Sigma P; P Sigma = spᵀ
                let gm = mm(u.as_ref(), sp.transpose());
                let hm = mm(vm.as_ref(), sp.transpose());
                let oh = mm(omega.as_ref(), hm.as_ref());
                let otg = mm(omega.transpose(), gm.as_ref());
                for c in 0..d {
                    let xi_cc = lab[c] * sp[(c, c)];
                    let mut sa = 0.0;
                    let mut sb = 0.0;
                    for i in 0..n {
                        let ai = zeta[(i, c)] - gm[(i, c)];
                        let bi = zeta[(i, c)] - hm[(i, c)];
                        sa += r[i] * ai * ai + cs[i] * hm[(i, c)] * hm[(i, c)]
                            - 2.0 * ai * oh[(i, c)];
                        sb += cs[i] * bi * bi + r[i] * gm[(i, c)] * gm[(i, c)]
                            - 2.0 * bi * otg[(i, c)];
                    }
                    jh[(row, col_l(c, a))] += (xi_cc * s_t + sa) / oa.lsq[c];
                    jh[(row, col_l(c, b))] += (xi_cc * s_t + sb) / ob.lsq[c];
                }
                jh[(row, col_sf(a))] += 2.0 * s_t;
                jh[(row, col_sf(b))] += 2.0 * s_t;

                if a == b {
                    adj[a].push((row, qb.iter().zip(&qta).map(|(x, y)| x + y).collect()));
                } else {
                    adj[a].push((row, qb));
                    adj[b].push((row, qta));
                }
            }
        }

        // ---- Implicit parts through β: one multi-RHS solve per output ----
        for (a, o) in self.outs.iter().enumerate() {
            let list = &adj[a];
            let m = list.len();
            let cm = Mat::from_fn(n, m, |i, j| list[j].1[i]);
            let alpha = o.chol.solve(cm.as_ref());
            let beta = Mat::from_fn(n, 1, |i, _| o.beta[i]);
            let kb = mm(o.kern.as_ref(), beta.as_ref());
            let bz = Mat::from_fn(n, d, |i, c| o.beta[i] * zeta[(i, c)]);
            let kbz = mm(o.kern.as_ref(), bz.as_ref());
            let kal = mm(o.kern.as_ref(), alpha.as_ref());
            let az = Mat::from_fn(n, m * d, |i, jc| alpha[(i, jc / d)] * zeta[(i, jc % d)]);
            let kaz = mm(o.kern.as_ref(), az.as_ref());
            for (j, (row, _)) in list.iter().enumerate() {
                let row = *row;
                let mut akb = 0.0;
                let mut ab = 0.0;
                for i in 0..n {
                    jy[(row, i + n * a)] += alpha[(i, j)];
                    akb += alpha[(i, j)] * kb[(i, 0)];
                    ab += alpha[(i, j)] * o.beta[i];
                }
                for c in 0..d {
                    let lam = 1.0 / o.lsq[c];
                    let mut acc = 0.0;
                    for k in 0..n {
                        let w1 = alpha[(k, j)] * kb[(k, 0)] + o.beta[k] * kal[(k, j)];
                        let wz = alpha[(k, j)] * kbz[(k, c)] + o.beta[k] * kaz[(k, j * d + c)];
                        let g = lam * (zeta[(k, c)] * w1 - wz);
                        jx[(row, col_x(k, c))] += g;
                        acc += zeta[(k, c)] * g;
                    }
                    jh[(row, col_l(c, a))] -= acc;
                }
                jh[(row, col_sf(a))] -= 2.0 * akb;
                jh[(row, col_sn(a))] -= 2.0 * o.noise_var * ab;
            }
        }

        // ---- Centre S: S_ab = S̃_ab - M_a M_b, and mirror (a, b) -> (b, a) --
        for jac in [&mut jx, &mut jy, &mut jh] {
            for col in 0..jac.ncols() {
                for a in 0..e {
                    for b in 0..a {
                        jac[(row_s(b, a), col)] = jac[(row_s(a, b), col)];
                    }
                }
                for a in 0..e {
                    for b in 0..e {
                        let v = means[a] * jac[(b, col)] + means[b] * jac[(a, col)];
                        jac[(row_s(a, b), col)] -= v;
                    }
                }
            }
        }

        let split = |jac: &Mat<f64>| {
            let m = jac.subrows(0, e).to_owned();
            let s = jac.subrows(e, e * e).to_owned();
            let v = jac.subrows(e + e * e, d * e).to_owned();
            (m, s, v)
        };
        let (dm_dinputs, ds_dinputs, dv_dinputs) = split(&jx);
        let (dm_dtargets, ds_dtargets, dv_dtargets) = split(&jy);
        let (dm_dhyp, ds_dhyp, dv_dhyp) = split(&jh);
        Ok(ParamDerivatives {
            dm_dinputs,
            ds_dinputs,
            dv_dinputs,
            dm_dtargets,
            ds_dtargets,
            dv_dtargets,
            dm_dhyp,
            ds_dhyp,
            dv_dhyp,
        })
    }
}
