//! The joint Gaussian over the growing vector
//! `z = [x | sin, cos of the angles | u | f]` of one step, with the
//! tangents of every entry (see the module docs of [`super`]).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use super::checks::{
    check_block, check_block_jacobians, check_finite_mat, check_param_jacobians, BlockMoments,
};
use super::plant::PlantStructure;
use super::PropagateError;
use crate::linalg::vec_index;
use crate::squash::SquashMoments;

#[inline]
fn mm(dst: &mut Mat<f64>, lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) {
    matmul(dst.as_mut(), Accum::Replace, lhs, rhs, 1.0, Par::Seq);
}

#[inline]
fn mm_acc(dst: &mut Mat<f64>, lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) {
    matmul(dst.as_mut(), Accum::Add, lhs, rhs, 1.0, Par::Seq);
}

/// Local Jacobians of a block with respect to the parameters, added into
/// the tangent columns `offset..offset + P`.
pub(super) struct ParamJac<'a> {
    pub(super) offset: usize,
    pub(super) dm: MatRef<'a, f64>,
    pub(super) ds: MatRef<'a, f64>,
    pub(super) dc: MatRef<'a, f64>,
}

/// Local Jacobians of a block with respect to its input mean and covariance.
pub(super) struct BlockJac<'a> {
    pub(super) dm_dm: MatRef<'a, f64>,
    pub(super) dm_ds: MatRef<'a, f64>,
    pub(super) ds_dm: MatRef<'a, f64>,
    pub(super) ds_ds: MatRef<'a, f64>,
    pub(super) dc_dm: MatRef<'a, f64>,
    pub(super) dc_ds: MatRef<'a, f64>,
    pub(super) params: Option<ParamJac<'a>>,
}

/// A moment-matched block `y = g(z_i)`: mean, covariance, `C = S_ii⁻¹ Cov[z_i, y]`.
pub(super) struct Block<'a> {
    pub(super) what: &'static str,
    pub(super) mean: Vec<f64>,
    pub(super) cov: MatRef<'a, f64>,
    pub(super) c: MatRef<'a, f64>,
    pub(super) jac: Option<BlockJac<'a>>,
}

impl<'a> Block<'a> {
    pub(super) fn from_squash(
        what: &'static str,
        sm: &'a SquashMoments,
        derivatives: bool,
    ) -> Self {
        Block {
            what,
            mean: (0..sm.mean.nrows()).map(|i| sm.mean[i]).collect(),
            cov: sm.cov.as_ref(),
            c: sm.v.as_ref(),
            jac: derivatives.then(|| BlockJac {
                dm_dm: sm.dmean_dm.as_ref(),
                dm_ds: sm.dmean_ds.as_ref(),
                ds_dm: sm.dcov_dm.as_ref(),
                ds_ds: sm.dcov_ds.as_ref(),
                dc_dm: sm.dv_dm.as_ref(),
                dc_ds: sm.dv_ds.as_ref(),
                params: None,
            }),
        }
    }
}

/// Tangents of the joint: `d E[z] / dθ` (`N x K`) and `d vec Cov[z] / dθ` (`N² x K`).
pub(super) struct Tangents {
    pub(super) k: usize,
    pub(super) dmean: Mat<f64>,
    pub(super) dcov: Mat<f64>,
}

/// A Gaussian over a vector that grows block by block (capacity `cap`).
pub(super) struct Joint {
    cap: usize,
    pub(super) len: usize,
    pub(super) mean: Vec<f64>,
    pub(super) cov: Mat<f64>,
    pub(super) tan: Option<Tangents>,
}

impl Joint {
    /// Start from `N(m, s)`; `seed` holds `dm/dθ` (`d x K`) and `d vec(s)/dθ` (`d² x K`).
    pub(super) fn new(
        cap: usize,
        m: &[f64],
        s: MatRef<'_, f64>,
        seed: Option<(MatRef<'_, f64>, MatRef<'_, f64>)>,
    ) -> Self {
        let d = m.len();
        let mut mean = vec![0.0; cap];
        mean[..d].copy_from_slice(m);
        let mut cov = Mat::<f64>::zeros(cap, cap);
        for j in 0..d {
            for i in 0..d {
                cov[(i, j)] = s[(i, j)];
            }
        }
        let tan = seed.map(|(dm, ds)| {
            let k = dm.ncols();
            let mut dmean = Mat::<f64>::zeros(cap, k);
            let mut dcov = Mat::<f64>::zeros(cap * cap, k);
            for q in 0..k {
                for i in 0..d {
                    dmean[(i, q)] = dm[(i, q)];
                }
                for b in 0..d {
                    for a in 0..d {
                        dcov[(vec_index(a, b, cap), q)] = ds[(vec_index(a, b, d), q)];
                    }
                }
            }
            Tangents { k, dmean, dcov }
        });
        Self {
            cap,
            len: d,
            mean,
            cov,
            tan,
        }
    }

    pub(super) fn gather(&self, idx: &[usize]) -> (Vec<f64>, Mat<f64>) {
        let mean = idx.iter().map(|&i| self.mean[i]).collect();
        let cov = Mat::from_fn(idx.len(), idx.len(), |a, b| self.cov[(idx[a], idx[b])]);
        (mean, cov)
    }

    /// Append the block `y = g(z[inputs])` with its cross-covariances and tangents.
    pub(super) fn append(
        &mut self,
        inputs: &[usize],
        block: &Block<'_>,
    ) -> Result<(), PropagateError> {
        let what = block.what;
        let ni = inputs.len();
        let nk = block.mean.len();
        let off = self.len;
        let cap = self.cap;
        let values = BlockMoments {
            what,
            mean: &block.mean,
            cov: block.cov,
            c: block.c,
        };
        check_block(&values, ni, off, cap)?;
        write_block(&mut self.mean, &mut self.cov, off, inputs, &values);

        if let Some(t) = &mut self.tan {
            let jac = block.jac.as_ref().ok_or_else(|| {
                PropagateError::Dimension(format!("{what}: derivatives were not returned"))
            })?;
            check_block_jacobians(
                what,
                ni,
                nk,
                [
                    jac.dm_dm, jac.dm_ds, jac.ds_dm, jac.ds_ds, jac.dc_dm, jac.dc_ds,
                ],
            )?;
            let k = t.k;
            let tm = Mat::from_fn(ni, k, |a, q| t.dmean[(inputs[a], q)]);
            let ts = Mat::from_fn(ni * ni, k, |ab, q| {
                t.dcov[(vec_index(inputs[ab % ni], inputs[ab / ni], cap), q)]
            });
            let mut dmk = Mat::<f64>::zeros(nk, k);
            let mut dsk = Mat::<f64>::zeros(nk * nk, k);
            let mut dc = Mat::<f64>::zeros(ni * nk, k);
            if k > 0 {
                mm(&mut dmk, jac.dm_dm, tm.as_ref());
                mm_acc(&mut dmk, jac.dm_ds, ts.as_ref());
                mm(&mut dsk, jac.ds_dm, tm.as_ref());
                mm_acc(&mut dsk, jac.ds_ds, ts.as_ref());
                mm(&mut dc, jac.dc_dm, tm.as_ref());
                mm_acc(&mut dc, jac.dc_ds, ts.as_ref());
            }
            if let Some(p) = &jac.params {
                let np = p.dm.ncols();
                if p.offset + np > k {
                    return Err(PropagateError::Dimension(format!(
                        "{what}: {np} parameters at column {} exceed the {k} tangent columns",
                        p.offset
                    )));
                }
                check_param_jacobians(what, ni, nk, np, [p.dm, p.ds, p.dc])?;
                for q in 0..np {
                    let col = p.offset + q;
                    for r in 0..nk {
                        dmk[(r, col)] += p.dm[(r, q)];
                    }
                    for r in 0..nk * nk {
                        dsk[(r, col)] += p.ds[(r, q)];
                    }
                    for r in 0..ni * nk {
                        dc[(r, col)] += p.dc[(r, q)];
                    }
                }
            }
            check_finite_mat(what, "mean tangent", dmk.as_ref())?;
            check_finite_mat(what, "covariance tangent", dsk.as_ref())?;
            check_finite_mat(what, "C tangent", dc.as_ref())?;
            for q in 0..k {
                for b in 0..nk {
                    t.dmean[(off + b, q)] = dmk[(b, q)];
                    for a in 0..nk {
                        t.dcov[(vec_index(off + a, off + b, cap), q)] =
                            0.5 * (dsk[(vec_index(a, b, nk), q)] + dsk[(vec_index(b, a, nk), q)]);
                    }
                }
                for b in 0..nk {
                    for j in 0..off {
                        let mut v = 0.0;
                        for (a, &ia) in inputs.iter().enumerate() {
                            v += t.dcov[(vec_index(j, ia, cap), q)] * block.c[(a, b)]
                                + self.cov[(j, ia)] * dc[(vec_index(a, b, ni), q)];
                        }
                        t.dcov[(vec_index(j, off + b, cap), q)] = v;
                        t.dcov[(vec_index(off + b, j, cap), q)] = v;
                    }
                }
            }
        }
        self.len += nk;
        Ok(())
    }
}

/// The symmetrised identity seed of `(m, vec S)` followed by `p` parameter columns.
pub(super) fn local_seed(d: usize, p: usize) -> (Mat<f64>, Mat<f64>) {
    let k = d + d * d + p;
    let mut dm = Mat::<f64>::zeros(d, k);
    let mut ds = Mat::<f64>::zeros(d * d, k);
    for i in 0..d {
        dm[(i, i)] = 1.0;
    }
    for b in 0..d {
        for a in 0..d {
            let row = vec_index(a, b, d);
            ds[(row, d + vec_index(a, b, d))] += 0.5;
            ds[(row, d + vec_index(b, a, d))] += 0.5;
        }
    }
    (dm, ds)
}

/// Write the block `y = g(z[inputs])` into a joint Gaussian's `mean` and
/// `cov` at `offset`: its mean, its covariance (symmetrised) and its
/// cross-covariances `Cov[z_j, y] = Σ_{j,inputs} C` with every earlier entry
/// `j < offset`. The reverse sweep ([`crate::adjoint`]) builds its joint by
/// this too, so that both modes give the same trajectory bit for bit.
pub(crate) fn write_block(
    mean: &mut [f64],
    cov: &mut Mat<f64>,
    offset: usize,
    inputs: &[usize],
    block: &BlockMoments<'_>,
) {
    let nk = block.mean.len();
    mean[offset..offset + nk].copy_from_slice(block.mean);
    for b in 0..nk {
        for a in 0..nk {
            cov[(offset + a, offset + b)] = 0.5 * (block.cov[(a, b)] + block.cov[(b, a)]);
        }
    }
    for b in 0..nk {
        for j in 0..offset {
            let mut v = 0.0;
            for (a, &ia) in inputs.iter().enumerate() {
                v += cov[(j, ia)] * block.c[(a, b)];
            }
            cov[(j, offset + b)] = v;
            cov[(offset + b, j)] = v;
        }
    }
}

/// `x_{t+1} = P z` of a step whose model outputs `f` start at `f_off` in
/// the joint `N(mean, cov)`: the next mean, and the next covariance written
/// to `next_cov` (`D x D`, zeros on entry) and symmetrised.
pub(crate) fn next_state(
    st: &PlantStructure,
    f_off: usize,
    mean: &[f64],
    cov: &Mat<f64>,
    next_cov: &mut Mat<f64>,
) -> Vec<f64> {
    let d0 = st.state_dim();
    let next_mean = (0..d0)
        .map(|e| {
            let (ix, n) = st.next_state_sources(e, f_off);
            ix[..n].iter().map(|&i| mean[i]).sum()
        })
        .collect();
    for b in 0..d0 {
        let (ib, nb) = st.next_state_sources(b, f_off);
        for a in 0..d0 {
            let (ia, na) = st.next_state_sources(a, f_off);
            let mut v = 0.0;
            for &i in &ia[..na] {
                for &j in &ib[..nb] {
                    v += cov[(i, j)];
                }
            }
            next_cov[(a, b)] = v;
        }
    }
    crate::linalg::symmetrise(next_cov);
    next_mean
}
