//! `J(θ)` and `dJ/dθ` by a reverse (adjoint) sweep through the propagation
//! of [`crate::propagate`].
//!
//! # Forward pass
//!
//! Each step builds the joint Gaussian over
//! `z = [x | sin, cos of the angles | u | f]` block by block, exactly as
//! [`Propagator::step`] does, but without tangents. It keeps, per block
//! `y = g(z_I)` appended at offset `o`: the input indices `I`, the matrix
//! `C = S_II⁻¹ Cov[z_I, y]`, and what the block's adjoint needs: the block's
//! forward Jacobians for the angle augmentation and the controller (whose
//! parameter Jacobians are rows over the `F`-sized outputs, `O(F² P)`), and
//! for the dynamics model the [`MomentCache`] of
//! [`Dynamics::moments_with_cache`] (or its forward Jacobians when a model
//! provides no cache). The joint covariance of the step is kept as well.
//!
//! # Backward pass
//!
//! The adjoints `(m̄_t, S̄_t)` start at zero after `x_H` and collect
//! `γ^t ∂E[c]/∂m`, `γ^t ∂E[c]/∂S` at every costed state. One step back:
//!
//! 1. `x_{t+1} = P z`: `z̄ = Pᵀ m̄`, `Σ̄_z = Pᵀ S̄ P` (entries of `Σ_z` are
//!    treated as independent; only symmetric parts are ever contracted).
//! 2. Blocks in reverse order. With `X̄ = Σ̄[<o, y] + Σ̄[y, <o]ᵀ` the adjoint
//!    of the cross-covariance `Σ[<o, I] C`: `Σ̄[<o, I] += X̄ Cᵀ`,
//!    `C̄ = Σ[<o, I]ᵀ X̄`; then the block's vector-Jacobian product maps
//!    `(M̄, sym S̄, C̄)` to `(z̄_I, Σ̄_II)` and, for the controller, adds
//!    `dM/dθᵀ M̄ + dS/dθᵀ vec S̄ + dC/dθᵀ vec C̄` to `dJ/dθ`.
//! 3. `(m̄_t, S̄_t)` are the state block of `(z̄, sym Σ̄_z)`.
//!
//! Every contraction is a matrix-vector product with a Jacobian that the
//! forward pass computes anyway (controller, angles) or a handful of
//! `D x D` and `n x D` products ([`MomentCache::vjp`]); no `E² x D²`
//! Jacobian of the dynamics model and no `D² x P` state tangent is formed.
//! [`Propagator::value`] (forward mode) is the oracle in the tests.

use faer::linalg::matmul::matmul;
use faer::{Accum, ColRef, Mat, MatRef, Par};

use crate::controller::{Controller, ControllerTape};
use crate::cost::Cost;
use crate::gp::{GaussianInput, MomentCache, MomentDerivatives};
use crate::linalg::vec_index;
use crate::pool;
use crate::propagate::checks::{
    check_block, check_block_jacobians, check_gradient, check_objective, check_param_jacobians,
    check_state, expected_cost, BlockMoments,
};
use crate::propagate::joint::{next_state, write_block};
use crate::propagate::{Dynamics, Horizon, Prediction, PropagateError, Propagator};
use crate::squash::SquashMoments;

/// Forward Jacobians of a block (rows over `vec` of the outputs, columns
/// over the inputs `(m, vec s)`, and over the parameters if any).
struct BlockJacobians {
    dm_dm: Mat<f64>,
    dm_ds: Mat<f64>,
    ds_dm: Mat<f64>,
    ds_ds: Mat<f64>,
    dc_dm: Mat<f64>,
    dc_ds: Mat<f64>,
    /// `(dM/dθ, dS/dθ, dC/dθ)`.
    params: Option<(Mat<f64>, Mat<f64>, Mat<f64>)>,
}

impl BlockJacobians {
    fn from_squash(s: SquashMoments) -> Self {
        Self {
            dm_dm: s.dmean_dm,
            dm_ds: s.dmean_ds,
            ds_dm: s.dcov_dm,
            ds_ds: s.dcov_ds,
            dc_dm: s.dv_dm,
            dc_ds: s.dv_ds,
            params: None,
        }
    }

    fn from_moments(d: MomentDerivatives) -> Self {
        Self {
            dm_dm: d.dm_dmu,
            dm_ds: d.dm_dsigma,
            ds_dm: d.ds_dmu,
            ds_ds: d.ds_dsigma,
            dc_dm: d.dv_dmu,
            dc_ds: d.dv_dsigma,
            params: None,
        }
    }
}

/// How a block's vector-Jacobian product is computed.
enum Adjoint {
    /// Transposed forward Jacobians.
    Jacobians(Box<BlockJacobians>),
    /// The adjoint of moment matching.
    Cache(MomentCache),
    /// The controller's own reverse mode ([`Controller::vjp`]).
    Controller(ControllerTape),
}

/// One block `y = g(z[inputs])` of a step, as the backward pass needs it.
struct BlockTape {
    what: &'static str,
    inputs: Vec<usize>,
    offset: usize,
    /// `C` (`inputs.len() x nk`).
    c: Mat<f64>,
    adjoint: Adjoint,
}

/// One step `x_t -> x_{t+1}`: the joint covariance and its blocks.
struct StepTape {
    cov: Mat<f64>,
    blocks: Vec<BlockTape>,
}

impl StepTape {
    /// Give the buffers back to the per-thread pool ([`crate::pool`]).
    fn recycle(self) {
        pool::put(self.cov);
        for blk in self.blocks {
            pool::put(blk.c);
            match blk.adjoint {
                Adjoint::Cache(c) => c.recycle(),
                Adjoint::Controller(t) => t.recycle(),
                Adjoint::Jacobians(j) => {
                    let BlockJacobians {
                        dm_dm,
                        dm_ds,
                        ds_dm,
                        ds_ds,
                        dc_dm,
                        dc_ds,
                        params,
                    } = *j;
                    for m in [dm_dm, dm_ds, ds_dm, ds_ds, dc_dm, dc_ds] {
                        pool::put(m);
                    }
                    drop(params);
                }
            }
        }
    }
}

/// Adjoint of a cost term: `γ^t ∂E[c]/∂m`, `γ^t ∂E[c]/∂S`.
struct CostTape {
    dm: Vec<f64>,
    ds: Mat<f64>,
}

/// The joint Gaussian of one step, values only.
struct Joint {
    len: usize,
    mean: Vec<f64>,
    cov: Mat<f64>,
}

impl Joint {
    fn new(cap: usize, m: &[f64], s: MatRef<'_, f64>) -> Self {
        let d = m.len();
        let mut mean = pool::vec_zeros(cap);
        mean[..d].copy_from_slice(m);
        let mut cov = pool::zeros(cap, cap);
        cov.as_mut().submatrix_mut(0, 0, d, d).copy_from(s);
        Self { len: d, mean, cov }
    }

    fn gather(&self, idx: &[usize]) -> (Vec<f64>, Mat<f64>) {
        let mean = idx.iter().map(|&i| self.mean[i]).collect();
        let cov = pool::from_fn(idx.len(), idx.len(), |a, b| self.cov[(idx[a], idx[b])]);
        (mean, cov)
    }

    /// Append `y = g(z[inputs])` with mean `mean`, covariance `cov` and `C = c`;
    /// returns the offset of `y`.
    fn append(
        &mut self,
        what: &str,
        inputs: &[usize],
        mean: &[f64],
        cov: MatRef<'_, f64>,
        c: MatRef<'_, f64>,
    ) -> Result<usize, PropagateError> {
        let off = self.len;
        let block = BlockMoments { what, mean, cov, c };
        check_block(&block, inputs.len(), off, self.mean.len())?;
        // The forward mode's write, so that both give the same trajectory
        // bit for bit.
        write_block(&mut self.mean, &mut self.cov, off, inputs, &block);
        self.len += mean.len();
        Ok(off)
    }
}

/// `dst += jacᵀ v` for a column `v`.
fn add_jt_v(dst: &mut Mat<f64>, jac: &Mat<f64>, v: &Mat<f64>) {
    if jac.nrows() > 0 && jac.ncols() > 0 {
        matmul(
            dst.as_mut(),
            Accum::Add,
            jac.as_ref().transpose(),
            v.as_ref(),
            1.0,
            Par::Seq,
        );
    }
}

impl<Dy, Ct> Propagator<'_, Dy, Ct>
where
    Dy: Dynamics + ?Sized,
    Ct: Controller + ?Sized,
{
    /// One forward step with the tape for the backward pass.
    fn forward_step(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
    ) -> Result<(Vec<f64>, Mat<f64>, StepTape), PropagateError> {
        let st = self.structure();
        let d0 = st.state_dim();
        check_state(d0, m, s)?;
        let d1 = st.augmented_dim();
        let d2 = d1 + self.action_dim();
        let cap = d2 + d0;
        let mut joint = Joint::new(cap, m, s);
        let mut blocks = Vec::with_capacity(3);

        if let Some(trig) = st.trig() {
            let sm = trig.moments(ColRef::from_slice(m), s)?;
            let inputs: Vec<usize> = (0..d0).collect();
            let mean: Vec<f64> = (0..sm.mean.nrows()).map(|i| sm.mean[i]).collect();
            let what = "angle augmentation";
            let offset = joint.append(what, &inputs, &mean, sm.cov.as_ref(), sm.v.as_ref())?;
            let c = pool::copy(sm.v.as_ref());
            blocks.push(BlockTape {
                what,
                inputs,
                offset,
                c,
                adjoint: Adjoint::Jacobians(Box::new(BlockJacobians::from_squash(sm))),
            });
        }

        let (pm, ps) = joint.gather(st.policy_inputs());
        let (cm, ctape) = self.controller().moments_for_adjoint(&pm, ps.as_ref())?;
        pool::put(ps);
        let what = "controller";
        let offset = joint.append(
            what,
            st.policy_inputs(),
            &cm.mean,
            cm.cov.as_ref(),
            cm.c.as_ref(),
        )?;
        pool::put(cm.cov);
        blocks.push(BlockTape {
            what,
            inputs: st.policy_inputs().to_vec(),
            offset,
            c: cm.c,
            adjoint: Adjoint::Controller(ctape),
        });

        let gin: Vec<usize> = st.dynamics_inputs().iter().copied().chain(d1..d2).collect();
        let (gm, gs) = joint.gather(&gin);
        let (mo, cache) =
            self.dynamics()
                .moments_with_cache_threads(&gm, gs.as_ref(), self.threads())?;
        pool::put(gs);
        let what = "dynamics model";
        let offset = joint.append(what, &gin, &mo.mean, mo.cov.as_ref(), mo.v.as_ref())?;
        pool::put(mo.cov);
        pool::put(mo.io_cov);
        let adjoint = match cache {
            Some(c) => Adjoint::Cache(c),
            None => {
                let derivs = mo.derivs.ok_or_else(|| {
                    PropagateError::Dimension(format!("{what}: derivatives were not returned"))
                })?;
                Adjoint::Jacobians(Box::new(BlockJacobians::from_moments(derivs)))
            }
        };
        blocks.push(BlockTape {
            what,
            inputs: gin,
            offset,
            c: mo.v,
            adjoint,
        });

        let mut cov = pool::zeros(d0, d0);
        let mean = next_state(st, d2, &joint.mean, &joint.cov, &mut cov);
        Ok((
            mean,
            cov,
            StepTape {
                cov: joint.cov,
                blocks,
            },
        ))
    }

    /// Adjoints of `(m_t, S_t)` from those of `(m_{t+1}, S_{t+1})`; the
    /// parameter adjoint is added to `grad`.
    fn backward_step(
        &self,
        tape: &StepTape,
        m_bar: &[f64],
        s_bar: &Mat<f64>,
        grad: &mut [f64],
    ) -> Result<(Vec<f64>, Mat<f64>), PropagateError> {
        let st = self.structure();
        let d0 = st.state_dim();
        let d2 = st.augmented_dim() + self.action_dim();
        let cap = tape.cov.nrows();
        let mut zm = pool::vec_zeros(cap);
        let mut zs = pool::zeros(cap, cap);
        for a in 0..d0 {
            let (ia, na) = st.next_state_sources(a, d2);
            for &i in &ia[..na] {
                zm[i] += m_bar[a];
            }
            for b in 0..d0 {
                let (ib, nb) = st.next_state_sources(b, d2);
                let w = 0.5 * (s_bar[(a, b)] + s_bar[(b, a)]);
                for &i in &ia[..na] {
                    for &j in &ib[..nb] {
                        zs[(i, j)] += w;
                    }
                }
            }
        }
        for blk in tape.blocks.iter().rev() {
            let off = blk.offset;
            let ni = blk.inputs.len();
            let nk = blk.c.ncols();
            let inp = &blk.inputs;
            let mb: Vec<f64> = zm[off..off + nk].to_vec();
            let sb = pool::from_fn(nk, nk, |a, b| {
                0.5 * (zs[(off + a, off + b)] + zs[(off + b, off + a)])
            });
            // Cross-covariance Σ[<o, y] = Σ[<o, I] C, written to both triangles.
            let xb = pool::from_fn(off, nk, |j, b| zs[(j, off + b)] + zs[(off + b, j)]);
            let g = pool::from_fn(off, ni, |j, a| tape.cov[(j, inp[a])]);
            let mut cb = pool::zeros(ni, nk);
            let mut xc = pool::zeros(off, ni);
            if off > 0 {
                matmul(
                    cb.as_mut(),
                    Accum::Replace,
                    g.as_ref().transpose(),
                    xb.as_ref(),
                    1.0,
                    Par::Seq,
                );
                matmul(
                    xc.as_mut(),
                    Accum::Replace,
                    xb.as_ref(),
                    blk.c.as_ref().transpose(),
                    1.0,
                    Par::Seq,
                );
            }
            for (a, &ia) in inp.iter().enumerate() {
                for j in 0..off {
                    zs[(j, ia)] += xc[(j, a)];
                }
            }
            let (mu_bar, sig_bar) = match &blk.adjoint {
                Adjoint::Cache(cache) => cache.vjp(&mb, sb.as_ref(), cb.as_ref())?,
                Adjoint::Controller(tape) => {
                    self.controller()
                        .vjp(tape, &mb, sb.as_ref(), cb.as_ref(), grad)?
                }
                Adjoint::Jacobians(jac) => jacobian_vjp(blk.what, jac, &mb, &sb, &cb, grad)?,
            };
            for (a, &ia) in inp.iter().enumerate() {
                zm[ia] += mu_bar[a];
                for (b, &ib) in inp.iter().enumerate() {
                    zs[(ia, ib)] += sig_bar[(a, b)];
                }
            }
            for m in [sb, xb, g, cb, xc, sig_bar] {
                pool::put(m);
            }
            pool::put_vec(mu_bar);
        }
        let m_prev = pool::vec_copy(&zm[..d0]);
        let s_prev = pool::from_fn(d0, d0, |a, b| 0.5 * (zs[(a, b)] + zs[(b, a)]));
        pool::put(zs);
        pool::put_vec(zm);
        Ok((m_prev, s_prev))
    }

    /// Predict `x_0 .. x_H` from `initial` and evaluate
    /// `J = Σ_t γ^t E[c(x_t)]` with `dJ/dθ` by the reverse sweep (see the
    /// module docs). Same result as [`Propagator::value`] with `gradient`,
    /// to rounding.
    pub fn value_adjoint<C: Cost + ?Sized>(
        &self,
        initial: &GaussianInput,
        horizon: &Horizon,
        cost: &C,
    ) -> Result<Prediction, PropagateError> {
        let d = self.structure().state_dim();
        check_objective(horizon, cost.dim(), d, initial)?;
        let h = horizon.steps;
        let p = self.num_params();
        let mut m = initial.mean.clone();
        let mut s = initial.cov.clone();
        let mut value = 0.0;
        let mut means = Vec::with_capacity(h + 1);
        let mut covs = Vec::with_capacity(h + 1);
        let mut expected_costs = Vec::with_capacity(h + 1);
        let mut cost_tapes: Vec<Option<CostTape>> = Vec::with_capacity(h + 1);
        let mut tapes = Vec::with_capacity(h);
        let mut weight = 1.0;
        for t in 0..=h {
            if horizon.costed.includes(t, h) {
                let cm = expected_cost(cost, t, &m, s.as_ref())?;
                value += weight * cm.mean;
                cost_tapes.push(Some(CostTape {
                    dm: (0..d).map(|a| weight * cm.dmean_dm[a]).collect(),
                    ds: pool::from_fn(d, d, |a, b| weight * cm.dmean_ds[(a, b)]),
                }));
                expected_costs.push(Some(cm.mean));
            } else {
                cost_tapes.push(None);
                expected_costs.push(None);
            }
            if t == h {
                means.push(m);
                covs.push(s);
                break;
            }
            let (m_next, s_next, tape) = self
                .forward_step(&m, s.as_ref())
                .map_err(|e| PropagateError::at(t, e))?;
            tapes.push(tape);
            means.push(std::mem::replace(&mut m, m_next));
            covs.push(std::mem::replace(&mut s, s_next));
            weight *= horizon.discount;
        }

        let mut grad = vec![0.0; p];
        let mut m_bar = vec![0.0; d];
        let mut s_bar = Mat::<f64>::zeros(d, d);
        for t in (0..=h).rev() {
            if t < h {
                let (mb, sb) = self
                    .backward_step(&tapes[t], &m_bar, &s_bar, &mut grad)
                    .map_err(|e| PropagateError::at(t, e))?;
                pool::put_vec(std::mem::replace(&mut m_bar, mb));
                pool::put(std::mem::replace(&mut s_bar, sb));
            }
            if let Some(ct) = &cost_tapes[t] {
                for a in 0..d {
                    m_bar[a] += ct.dm[a];
                }
                for b in 0..d {
                    for a in 0..d {
                        s_bar[(a, b)] += ct.ds[(a, b)];
                    }
                }
            }
        }
        pool::put_vec(m_bar);
        pool::put(s_bar);
        for ct in cost_tapes.into_iter().flatten() {
            pool::put(ct.ds);
        }
        for tape in tapes {
            tape.recycle();
        }
        check_gradient(&grad)?;
        Ok(Prediction {
            value,
            gradient: Some(grad),
            means,
            covs,
            expected_costs,
        })
    }
}

/// The vector-Jacobian product of a block with forward Jacobians: adjoints
/// of the inputs `(m, s)` (the latter symmetrised) from `(M̄, S̄, C̄)`; the
/// parameter adjoint is added to `grad`.
fn jacobian_vjp(
    what: &str,
    jac: &BlockJacobians,
    m_bar: &[f64],
    s_bar: &Mat<f64>,
    c_bar: &Mat<f64>,
    grad: &mut [f64],
) -> Result<(Vec<f64>, Mat<f64>), PropagateError> {
    let nk = m_bar.len();
    let ni = c_bar.nrows();
    check_block_jacobians(
        what,
        ni,
        nk,
        [
            jac.dm_dm.as_ref(),
            jac.dm_ds.as_ref(),
            jac.ds_dm.as_ref(),
            jac.ds_ds.as_ref(),
            jac.dc_dm.as_ref(),
            jac.dc_ds.as_ref(),
        ],
    )?;
    let vm = Mat::from_fn(nk, 1, |r, _| m_bar[r]);
    let vs = Mat::from_fn(nk * nk, 1, |r, _| s_bar[(r % nk, r / nk)]);
    let vc = Mat::from_fn(ni * nk, 1, |r, _| c_bar[(r % ni, r / ni)]);
    let mut om = Mat::<f64>::zeros(ni, 1);
    add_jt_v(&mut om, &jac.dm_dm, &vm);
    add_jt_v(&mut om, &jac.ds_dm, &vs);
    add_jt_v(&mut om, &jac.dc_dm, &vc);
    let mut os = Mat::<f64>::zeros(ni * ni, 1);
    add_jt_v(&mut os, &jac.dm_ds, &vm);
    add_jt_v(&mut os, &jac.ds_ds, &vs);
    add_jt_v(&mut os, &jac.dc_ds, &vc);
    if let Some((pm, ps, pc)) = &jac.params {
        let np = grad.len();
        check_param_jacobians(what, ni, nk, np, [pm.as_ref(), ps.as_ref(), pc.as_ref()])?;
        let mut op = Mat::<f64>::zeros(np, 1);
        add_jt_v(&mut op, pm, &vm);
        add_jt_v(&mut op, ps, &vs);
        add_jt_v(&mut op, pc, &vc);
        for (q, g) in grad.iter_mut().enumerate() {
            *g += op[(q, 0)];
        }
    }
    let mu_bar = (0..ni).map(|a| om[(a, 0)]).collect();
    let sig_bar = Mat::from_fn(ni, ni, |a, b| {
        0.5 * (os[(vec_index(a, b, ni), 0)] + os[(vec_index(b, a, ni), 0)])
    });
    Ok((mu_bar, sig_bar))
}
