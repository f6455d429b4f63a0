//! The pair pass: for one output pair `(a, b)`, `S_ab = Σ_ij Ω_ij - m_a m_b`
//! with `Ω = W ∘ Q` (see the module docs of [`super`]), its derivatives
//! with respect to `(mu, Sigma)` and its entry of the reverse-mode cache.
//! `Ω` is formed one column at a time (or, for a pair `(a, a)`, its upper
//! triangle), by the AVX-512 kernel of [`crate::simd::omega`] where it
//! applies and by the general loop otherwise, with the same bits.

use faer::{Mat, MatRef};

use super::cache::{pair_params, CachedPair, PairInputs};
use super::forward::OutputMean;
use super::{mm, mm_acc, sum_lanes, GpParts};
use crate::gp::GpError;
use crate::linalg::{exp_fma, expm1_fast, spd_inverse_logdet_into, vec_index};
use crate::pool;
use crate::simd::omega::{omega_columns, scratch_len, OmegaColumns};
use crate::simd::Kernel;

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
pub(super) const FUSED_D: usize = 8;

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
pub(super) struct PairScratch {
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
    pub(super) tmp: Vec<f64>,
}

impl PairScratch {
    pub(super) fn new(n: usize, d: usize, need: bool, want_params: bool) -> Self {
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

/// What every output pair reads.
pub(super) struct PairCtx<'c, 'a> {
    pub(super) parts: &'c GpParts<'a>,
    pub(super) zeta: MatRef<'c, f64>,
    pub(super) sigma: MatRef<'c, f64>,
    pub(super) outs: &'c [OutputMean],
    pub(super) need: bool,
    pub(super) derivs: bool,
    pub(super) want_cache: bool,
    pub(super) want_params: bool,
    pub(super) full: bool,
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
pub(super) struct PairOut {
    pub(super) a: usize,
    pub(super) b: usize,
    pub(super) s_ab: f64,
    /// `dS_ab/dmu` (D), derivatives only.
    pub(super) ds_mu: Vec<f64>,
    /// `dS_ab/dSigma` (D², column-major), derivatives only.
    pub(super) ds_sigma: Vec<f64>,
    pub(super) cached: Option<CachedPair>,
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
pub(super) struct PairChunk<'c, 'a> {
    pub(super) ctx: &'c PairCtx<'c, 'a>,
    pub(super) pairs: &'c [(usize, usize)],
    /// The calling thread's buffers; `None`: a new set.
    pub(super) scratch: Option<&'c mut PairScratch>,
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
pub(super) fn run_pairs(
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

#[cfg(test)]
mod kernel_tests;
#[cfg(test)]
mod mean_only_tests;
