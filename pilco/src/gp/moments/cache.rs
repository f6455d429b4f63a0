//! The reverse-mode cache of a moment-matching call ([`MomentCache`]): what
//! the forward pass keeps per output and per output pair, and the
//! vector-Jacobian products that map adjoints of `(M, S, V)` to adjoints of
//! `(mu, Sigma)` ([`MomentCache::vjp`]) or, for a mean-only GP, of its own
//! parameters ([`MomentCache::param_vjp`], with the explicit pair
//! derivatives of [`pair_params`]).

use faer::{Mat, MatRef};

use super::{mm, mm_acc};
#[cfg(doc)]
use super::{moment_match_with_cache, moment_match_with_param_cache, MomentDerivatives};
use crate::gp::GpError;
use crate::pool;

/// Per-output quantities kept for the adjoint.
#[derive(Debug, Clone)]
pub(super) struct CachedOutput {
    pub(super) p: Mat<f64>,
    pub(super) m: f64,
    pub(super) vt: Vec<f64>,
    pub(super) z: Mat<f64>,
    /// `H = ζ P` (n x D).
    pub(super) h: Mat<f64>,
    /// `w_i = β_i q_i`.
    pub(super) w: Vec<f64>,
    /// `q_i` (parameter adjoint only, else empty).
    pub(super) q: Vec<f64>,
    /// `ℓ_c²` (parameter adjoint only, else empty).
    pub(super) lsq: Vec<f64>,
}

/// The explicit derivatives of one pair's `T_ab = β_aᵀ Q^{ab} β_b` with
/// respect to the GP's own parameters (β held fixed), kept for the
/// parameter adjoint of a mean-only GP: `T̄` times each of these is the
/// pair's contribution.
#[derive(Debug, Clone)]
pub(super) struct PairParams {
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
pub(super) struct CachedPair {
    pub(super) a: usize,
    pub(super) b: usize,
    pub(super) p: Mat<f64>,
    pub(super) t: f64,
    pub(super) pm1: Vec<f64>,
    pub(super) y: Mat<f64>,
    pub(super) params: Option<Box<PairParams>>,
}

/// What the adjoint of one moment-matching call needs (see
/// [`moment_match_with_cache`]).
#[derive(Debug, Clone)]
pub struct MomentCache {
    pub(super) amat: Mat<f64>,
    pub(super) sigma: Mat<f64>,
    pub(super) outs: Vec<CachedOutput>,
    pub(super) pairs: Vec<CachedPair>,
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
pub(super) struct PairInputs<'a> {
    pub(super) omega: MatRef<'a, f64>,
    pub(super) zeta: MatRef<'a, f64>,
    pub(super) u: MatRef<'a, f64>,
    pub(super) v: MatRef<'a, f64>,
    pub(super) sigma: MatRef<'a, f64>,
    pub(super) pab: MatRef<'a, f64>,
    pub(super) r: &'a [f64],
    pub(super) cs: &'a [f64],
    pub(super) lab: &'a [f64],
    pub(super) ca: &'a [f64],
    pub(super) cb: &'a [f64],
    pub(super) inv_sum: &'a [f64],
    pub(super) lsq_a: &'a [f64],
    pub(super) lsq_b: &'a [f64],
    pub(super) t: f64,
    pub(super) qb: &'a [f64],
    pub(super) qta: &'a [f64],
}

/// The explicit derivatives of `T_ab = Σ_ij Ω_ij` (β fixed) with respect to
/// the training inputs and the log length scales (the closed forms of
/// `param_derivs`), with `Ω ζ`, `Ωᵀ ζ` and the length-scale products in two
/// `n x n` by `n x 2D` matrix products.
pub(super) fn pair_params(p: PairInputs<'_>) -> PairParams {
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
