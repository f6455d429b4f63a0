//! The forward assembly of one moment-matching call: checks, the mean pass
//! over the outputs, the pair pass over output pairs (spread over threads
//! when asked), then the affine mean, `S`, `V` and the forward Jacobians,
//! and the cache for the reverse sweep.

use std::cell::RefCell;

use faer::{Mat, MatRef};

use super::cache::{CachedOutput, CachedPair, MomentCache};
use super::pair::{run_pairs, PairChunk, PairCtx, PairOut, PairScratch, FUSED_D};
use super::{
    check_input, mm, mm_acc, sum_lanes, GpParts, MomentDerivatives, MomentOptions, Moments,
    VarianceKind,
};
use crate::gp::GpError;
use crate::linalg::{exp_fast, spd_inverse_logdet_into, symmetrise_cov_columns, vec_index};
use crate::pool;
use crate::simd::{dispatch, Kernel};

/// Per-output quantities of the mean pass.
pub(super) struct OutputMean {
    /// `(Sigma + Λ_a)^-1`.
    pub(super) p: Mat<f64>,
    /// `E[g_a]`.
    pub(super) m: f64,
    /// `Ṽ_a` (D).
    pub(super) vt: Vec<f64>,
    /// `Σ_i w_i η_i η_iᵀ` (D x D), derivatives only.
    pub(super) z: Mat<f64>,
    /// `Σ_i w_i η_i ⊗ η_i ⊗ η_i` as D x D², derivatives only.
    pub(super) t3: Mat<f64>,
    /// Mean-only models: `log q_i` and `w_i = β_i q_i` (n), for the
    /// cancellation-free covariance (`mean_only_cov` of the pair pass);
    /// empty otherwise.
    pub(super) lq: Vec<f64>,
    pub(super) w: Vec<f64>,
}

/// The least `n x n` pair entries (`n² E (E + 1) / 2` per call) a thread
/// of [`moment_match_with_cache_threads`](super::moment_match_with_cache_threads)
/// is given: ~0.5 ms of work at ~2 ns per entry, against 10-50 µs for
/// spawning it. The valve model (n = 75, 3 pairs: 17k entries) runs on the
/// calling thread whatever the thread count; the Robotino model (n = 200,
/// 45 pairs: 1.8 M) uses up to 6.
const MIN_PAIR_ENTRIES_PER_THREAD: usize = 1 << 18;

/// The moment-matching call as a [`Kernel`], so its body is inlined
/// into code compiled with the CPU's vector extensions.
#[derive(Clone, Copy)]
pub(super) struct MomentMatch<'p, 'a> {
    pub(super) parts: &'p GpParts<'a>,
    pub(super) mu: &'p [f64],
    pub(super) sigma: MatRef<'p, f64>,
    pub(super) opts: MomentOptions,
    /// Keep what the reverse sweep needs ([`MomentCache`]).
    pub(super) cache: bool,
    /// Keep what the parameter adjoint needs as well (implies `cache`).
    pub(super) params: bool,
    /// Threads for the pair pass (1: the calling thread only).
    pub(super) threads: usize,
}

impl Kernel for MomentMatch<'_, '_> {
    type Output = Result<(Moments, Option<MomentCache>), GpError>;

    #[inline(always)]
    fn run(self) -> Self::Output {
        moment_match_impl(self)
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

#[inline(always)]
fn moment_match_impl(call: MomentMatch<'_, '_>) -> Result<(Moments, Option<MomentCache>), GpError> {
    // The parameter adjoint is built on top of the cache.
    let call = MomentMatch {
        cache: call.cache || call.params,
        ..call
    };
    let MomentMatch {
        parts,
        mu,
        sigma,
        opts,
        cache: want_cache,
        params: want_params,
        ..
    } = call;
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
    let result = moment_match_body(call, &mut ws);
    ws.give_back();
    result
}

/// [`moment_match_impl`] after the checks (`call.cache` set whenever
/// `call.params` is), with its buffers.
#[inline(always)]
fn moment_match_body(
    call: MomentMatch<'_, '_>,
    ws: &mut Workspace,
) -> Result<(Moments, Option<MomentCache>), GpError> {
    let MomentMatch { parts, mu, .. } = call;
    let x = parts.inputs;
    let d = x.ncols();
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

    let mean = mean_pass(&call, zeta, h, wh, &mut pair_scr.tmp)?;
    let pairs = pair_covariances(&call, zeta, &mean.outs, pair_scr)?;
    assemble(&call, mean, pairs)
}

/// What the mean pass gives the pair pass and the assembly: per output its
/// [`OutputMean`] and, for the cache, its [`CachedOutput`].
struct MeanPass {
    outs: Vec<OutputMean>,
    cached: Vec<CachedOutput>,
}

/// The mean pass: per output `a`, `P_a = (Sigma + Λ_a)^-1`, `q_a`, `E[g_a]`,
/// `Ṽ_a` and (derivatives or cache) `Z_a`, `T3_a`; `h`, `wh` and `tmp` are
/// the workspace's `H`, `w ∘ H` and scratch.
#[inline(always)]
fn mean_pass(
    call: &MomentMatch<'_, '_>,
    zeta: &Mat<f64>,
    h: &mut Mat<f64>,
    wh: &mut Mat<f64>,
    tmp: &mut [f64],
) -> Result<MeanPass, GpError> {
    let MomentMatch {
        parts,
        sigma,
        opts,
        cache: want_cache,
        params: want_params,
        ..
    } = *call;
    let (n, d) = (zeta.nrows(), zeta.ncols());
    let e = parts.outputs.len();
    let derivs = opts.derivatives;
    let need = derivs || want_cache;
    let full = opts.variance == VarianceKind::Full;
    // Sized up front: growing them one large entry at a time made malloc
    // consolidate its free lists on every call (1 % of a valve J + ∇J).
    let mut cached_outs: Vec<CachedOutput> = Vec::with_capacity(if want_cache { e } else { 0 });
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
                    &mut tmp[..n]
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
                let tmp = &mut tmp[..n];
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

    Ok(MeanPass {
        outs,
        cached: cached_outs,
    })
}

/// The zero-mean part's `S_g` (E x E) and, with derivatives, its Jacobians
/// `dS_g/dmu` (E² x D) and `dS_g/dSigma` (E² x D²), gathered from the output
/// pairs (their cache entries too).
struct PairSums {
    sg: Mat<f64>,
    ds_dmu: Mat<f64>,
    ds_dsigma: Mat<f64>,
    cached: Vec<CachedPair>,
}

/// The pair pass over all output pairs `(a, b)`, `b <= a`, on the calling
/// thread or spread over `call.threads` scoped threads.
#[inline(always)]
fn pair_covariances(
    call: &MomentMatch<'_, '_>,
    zeta: &Mat<f64>,
    outs: &[OutputMean],
    pair_scr: &mut PairScratch,
) -> Result<PairSums, GpError> {
    let MomentMatch {
        parts,
        sigma,
        opts,
        cache: want_cache,
        params: want_params,
        threads,
        ..
    } = *call;
    let (n, d) = (zeta.nrows(), zeta.ncols());
    let e = parts.outputs.len();
    let derivs = opts.derivatives;
    let need = derivs || want_cache;
    let full = opts.variance == VarianceKind::Full;
    let mut cached_pairs: Vec<CachedPair> =
        Vec::with_capacity(if want_cache { e * (e + 1) / 2 } else { 0 });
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
        outs,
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

    Ok(PairSums {
        sg,
        ds_dmu,
        ds_dsigma,
        cached: cached_pairs,
    })
}

/// The affine mean added to the zero-mean part's moments: `M`, `S`, `V`,
/// `Cov[x, f]`, the Jacobians if asked, and the cache.
#[inline(always)]
fn assemble(
    call: &MomentMatch<'_, '_>,
    mean_pass: MeanPass,
    pairs: PairSums,
) -> Result<(Moments, Option<MomentCache>), GpError> {
    let MomentMatch {
        parts,
        mu,
        sigma,
        opts,
        cache: want_cache,
        ..
    } = *call;
    let (d, e) = (mu.len(), parts.outputs.len());
    let derivs = opts.derivatives;
    let MeanPass {
        outs,
        cached: cached_outs,
    } = mean_pass;
    let PairSums {
        sg,
        ds_dmu,
        ds_dsigma,
        cached: cached_pairs,
    } = pairs;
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
