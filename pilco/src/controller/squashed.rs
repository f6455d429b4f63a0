//! A controller followed by the sine saturation (PILCO's
//! `conCat(con, gSat)`).
//!
//! First the unsquashed action `v = con(x)` is moment matched:
//! `v ~ N(Mv, Sv)` with `Cov[x, v] = s Cv`. The joint
//! `N([m; Mv], [[s, s Cv], [(s Cv)ᵀ, Sv]])` of dimension `J = D + F` is then
//! pushed through `u = u_max (9 sin v + sin 3v) / 8` by [`SineSquash`] on the
//! action indices `D..D+F`, which returns `M`, `S` and `R = E[du/d(x, v)]`
//! (`J x F`; `= S_J^-1 Cov[(x, v), u]` for a non-singular joint). The
//! reported `C = s^-1 Cov[x, u] = [I Cv] R`.
//!
//! Every derivative follows by the chain rule through the joint mean and
//! covariance. For a symmetric direction `Δ` of `s` (the symmetrised column
//! convention), `dS_J` is symmetric with blocks `Δ`, `Δ Cv + s dCv`, `dSv`,
//! so contracting it with the symmetrised squash Jacobians is exact; `m` and
//! the parameters enter only through `Mv`, `Sv`, `Cv`. Then
//! `dC = dR_x + Cv dR_v + dCv R_v`.

use faer::{Col, Mat, MatRef};

use super::{
    jacobians_vjp, wrong_tape, Controller, ControllerDerivatives, ControllerError,
    ControllerMoments, ControllerTape, JacobianRefs, SquashedTape, TapeKind,
};
use crate::linalg::{symmetrise, vec_index};
use crate::squash::{SineSquash, SquashError, SquashMoments};

fn squash_error(err: SquashError) -> ControllerError {
    match err {
        SquashError::NonFinite { .. } => ControllerError::NonFinite(err.to_string()),
        SquashError::NonPositiveBound { .. } => ControllerError::InvalidParameter(err.to_string()),
        other => ControllerError::Dimension(other.to_string()),
    }
}

/// `u = u_max (9 sin v + sin 3v) / 8` applied to the output `v` of `C`.
#[derive(Debug, Clone)]
pub struct Squashed<C> {
    inner: C,
    squash: SineSquash,
}

impl<C: Controller> Squashed<C> {
    /// Squash every action of `inner` to `[-u_max_a, u_max_a]` (one finite,
    /// positive bound per action).
    pub fn new(inner: C, u_max: Vec<f64>) -> Result<Self, ControllerError> {
        let (d, f) = (inner.state_dim(), inner.action_dim());
        if u_max.len() != f {
            return Err(ControllerError::Dimension(format!(
                "{} squash bounds for {f} actions",
                u_max.len()
            )));
        }
        let squash = SineSquash::new(d + f, (d..d + f).collect(), u_max).map_err(squash_error)?;
        Ok(Self { inner, squash })
    }

    /// The unsquashed controller.
    pub fn inner(&self) -> &C {
        &self.inner
    }

    /// The unsquashed controller, mutably (its dimensions cannot change
    /// through the [`Controller`] trait).
    pub fn inner_mut(&mut self) -> &mut C {
        &mut self.inner
    }

    /// The bounds `u_max`, one per action.
    pub fn u_max(&self) -> &[f64] {
        self.squash.u_max()
    }

    /// The unsquashed controller and the bounds.
    pub fn into_parts(self) -> (C, Vec<f64>) {
        let u_max = self.squash.u_max().to_vec();
        (self.inner, u_max)
    }
}

/// How a group of differentiation variables enters the joint directly
/// (besides through `Mv`, `Sv`, `Cv`).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Direct {
    /// Parameters: only through the inner controller.
    Params,
    /// The state mean: `d m_J / d m = [I; dMv/dm]`.
    Mean,
    /// The state covariance: the `s` block and the `s` in `s Cv`.
    Cov,
}

/// Jacobians of the joint mean (J x nc) and `vec` of the joint covariance
/// (J² x nc) for one group of variables.
fn joint_jacobians(
    s: MatRef<'_, f64>,
    cv: &Mat<f64>,
    dmv: &Mat<f64>,
    dsv: &Mat<f64>,
    dcv: &Mat<f64>,
    direct: Direct,
) -> (Mat<f64>, Mat<f64>) {
    let (d, f) = (cv.nrows(), cv.ncols());
    let j = d + f;
    let nc = dmv.ncols();
    let mut dmj = Mat::<f64>::zeros(j, nc);
    let mut dsj = Mat::<f64>::zeros(j * j, nc);
    let mut dcm = Mat::<f64>::zeros(d, f);
    for col in 0..nc {
        if direct == Direct::Mean {
            dmj[(col, col)] = 1.0;
        }
        for t in 0..f {
            dmj[(d + t, col)] = dmv[(t, col)];
        }
        for t in 0..f {
            for r in 0..d {
                dcm[(r, t)] = dcv[(vec_index(r, t, d), col)];
            }
        }
        // x-v block: s dCv (+ Δ Cv for the covariance group).
        let mut xv = s * &dcm;
        if direct == Direct::Cov {
            let (k, l) = (col % d, col / d);
            // Δ = (E_kl + E_lk) / 2.
            dsj[(vec_index(k, l, j), col)] += 0.5;
            dsj[(vec_index(l, k, j), col)] += 0.5;
            for t in 0..f {
                xv[(k, t)] += 0.5 * cv[(l, t)];
                xv[(l, t)] += 0.5 * cv[(k, t)];
            }
        }
        for t in 0..f {
            for r in 0..d {
                dsj[(vec_index(r, d + t, j), col)] = xv[(r, t)];
                dsj[(vec_index(d + t, r, j), col)] = xv[(r, t)];
            }
            for u in 0..f {
                dsj[(vec_index(d + t, d + u, j), col)] = dsv[(vec_index(t, u, f), col)];
            }
        }
    }
    (dmj, dsj)
}

impl<C: Controller> Squashed<C> {
    /// The squash at the joint of `x ~ N(m, s)` and the inner controller's
    /// output: the squash moments and `C = [I Cv] R`.
    fn outer(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        inner: &ControllerMoments,
    ) -> Result<(SquashMoments, Mat<f64>), ControllerError> {
        let (d, f) = (self.state_dim(), self.action_dim());
        let j = d + f;
        if inner.mean.len() != f
            || inner.cov.nrows() != f
            || inner.cov.ncols() != f
            || inner.c.nrows() != d
            || inner.c.ncols() != f
            || s.nrows() != d
            || s.ncols() != d
            || m.len() != d
        {
            return Err(ControllerError::Dimension(
                "inner controller returned moments of the wrong shape".into(),
            ));
        }
        let cv = &inner.c;
        let sc = s * cv; // Cov[x, v]
        let mj = Col::from_fn(j, |i| if i < d { m[i] } else { inner.mean[i - d] });
        let mut sj = crate::pool::from_fn(j, j, |r, c| match (r < d, c < d) {
            (true, true) => s[(r, c)],
            (true, false) => sc[(r, c - d)],
            (false, true) => sc[(c, r - d)],
            (false, false) => inner.cov[(r - d, c - d)],
        });
        symmetrise(&mut sj);
        let sq = self
            .squash
            .moments(mj.as_ref(), sj.as_ref())
            .map_err(squash_error)?;
        let rj = &sq.v; // J x F
        let c = crate::pool::from_fn(d, f, |r, a| {
            rj[(r, a)] + (0..f).map(|t| cv[(r, t)] * rj[(d + t, a)]).sum::<f64>()
        });
        crate::pool::put(sj);
        Ok((sq, c))
    }
}

impl<C: Controller> Controller for Squashed<C> {
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }

    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    fn num_params(&self) -> usize {
        self.inner.num_params()
    }

    fn params(&self) -> Vec<f64> {
        self.inner.params()
    }

    fn set_params(&mut self, p: &[f64]) -> Result<(), ControllerError> {
        self.inner.set_params(p)
    }

    fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        let v = self.inner.action(x)?;
        let joint = Col::from_fn(x.len() + v.len(), |i| {
            if i < x.len() {
                x[i]
            } else {
                v[i - x.len()]
            }
        });
        let u = self.squash.apply(joint.as_ref()).map_err(squash_error)?;
        Ok(u.iter().copied().collect())
    }

    fn moments(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<ControllerMoments, ControllerError> {
        let (d, f) = (self.state_dim(), self.action_dim());
        let j = d + f;
        let inner = self.inner.moments(m, s, derivatives)?;
        let (sq, c) = self.outer(m, s, &inner)?;
        let cv = &inner.c;
        let rj = &sq.v; // J x F

        let derivs = match &inner.derivs {
            None if derivatives => {
                return Err(ControllerError::Numerical(
                    "inner controller returned no derivatives".into(),
                ))
            }
            None => None,
            Some(id) => {
                let chain = |dmv: &Mat<f64>, dsv: &Mat<f64>, dcv: &Mat<f64>, direct: Direct| {
                    let (dmj, dsj) = joint_jacobians(s, cv, dmv, dsv, dcv, direct);
                    let dm = &sq.dmean_dm * &dmj + &sq.dmean_ds * &dsj;
                    let ds = &sq.dcov_dm * &dmj + &sq.dcov_ds * &dsj;
                    let dr = &sq.dv_dm * &dmj + &sq.dv_ds * &dsj;
                    let nc = dmv.ncols();
                    // dC = dR_x + Cv dR_v + dCv R_v.
                    let dc = Mat::from_fn(d * f, nc, |ra, col| {
                        let (r, a) = (ra % d, ra / d);
                        let mut v = dr[(vec_index(r, a, j), col)];
                        for t in 0..f {
                            v += cv[(r, t)] * dr[(vec_index(d + t, a, j), col)]
                                + dcv[(vec_index(r, t, d), col)] * rj[(d + t, a)];
                        }
                        v
                    });
                    (dm, ds, dc)
                };
                let (dm_dm, ds_dm, dc_dm) = chain(&id.dm_dm, &id.ds_dm, &id.dc_dm, Direct::Mean);
                let (dm_ds, ds_ds, dc_ds) = chain(&id.dm_ds, &id.ds_ds, &id.dc_ds, Direct::Cov);
                let (dm_dp, ds_dp, dc_dp) = chain(&id.dm_dp, &id.ds_dp, &id.dc_dp, Direct::Params);
                Some(ControllerDerivatives {
                    dm_dm,
                    ds_dm,
                    dc_dm,
                    dm_ds,
                    ds_ds,
                    dc_ds,
                    dm_dp,
                    ds_dp,
                    dc_dp,
                })
            }
        };
        Ok(ControllerMoments {
            mean: sq.mean.iter().copied().collect(),
            cov: sq.cov,
            c,
            derivs,
        })
    }
    fn moments_for_adjoint(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
    ) -> Result<(ControllerMoments, ControllerTape), ControllerError> {
        let (inner, inner_tape) = self.inner.moments_for_adjoint(m, s)?;
        let (sq, c) = self.outer(m, s, &inner)?;
        let mo = ControllerMoments {
            mean: sq.mean.iter().copied().collect(),
            cov: crate::pool::copy(sq.cov.as_ref()),
            c,
            derivs: None,
        };
        let tape = SquashedTape {
            inner: inner_tape,
            squash: sq,
            cv: inner.c,
            s: crate::pool::copy(s),
        };
        Ok((mo, ControllerTape(TapeKind::Squashed(Box::new(tape)))))
    }

    /// `C = R_x + Cv R_v` gives `R̄ = [C̄; Cvᵀ C̄]` and `C̄v = C̄ R_vᵀ`; the
    /// squash's transposed Jacobians give `(m̄_J, S̄_J)` of the joint
    /// `N([m; Mv], [[s, s Cv], [Cvᵀ s, Sv]])`, whose blocks give
    /// `m̄ = m̄_J,x`, `M̄v = m̄_J,v`, `S̄v = S̄_J,vv`, `X̄ = S̄_J,xv + S̄_J,vxᵀ`,
    /// `s̄ = S̄_J,xx + X̄ Cvᵀ`, `C̄v += s X̄`; the inner controller's reverse
    /// mode does the rest.
    fn vjp(
        &self,
        tape: &ControllerTape,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        c_bar: MatRef<'_, f64>,
        grad: &mut [f64],
    ) -> Result<(Vec<f64>, Mat<f64>), ControllerError> {
        let TapeKind::Squashed(t) = &tape.0 else {
            return Err(wrong_tape("a squashed controller's"));
        };
        let (d, f) = (self.state_dim(), self.action_dim());
        let j = d + f;
        if c_bar.nrows() != d || c_bar.ncols() != f || t.cv.nrows() != d || t.cv.ncols() != f {
            return Err(ControllerError::Dimension(
                "adjoints of the wrong shape for the squashed controller".into(),
            ));
        }
        let cv = &t.cv;
        let rj = &t.squash.v;
        let mut rbar = crate::pool::zeros(j, f);
        for a in 0..f {
            for r in 0..d {
                rbar[(r, a)] = c_bar[(r, a)];
            }
            for u in 0..f {
                rbar[(d + u, a)] = (0..d).map(|r| cv[(r, u)] * c_bar[(r, a)]).sum();
            }
        }
        let mut cv_bar = crate::pool::from_fn(d, f, |r, u| {
            (0..f).map(|a| c_bar[(r, a)] * rj[(d + u, a)]).sum::<f64>()
        });
        let sq = &t.squash;
        let (mj_bar, sj_bar) = jacobians_vjp(
            JacobianRefs {
                dm_dm: sq.dmean_dm.as_ref(),
                dm_ds: sq.dmean_ds.as_ref(),
                ds_dm: sq.dcov_dm.as_ref(),
                ds_ds: sq.dcov_ds.as_ref(),
                dc_dm: sq.dv_dm.as_ref(),
                dc_ds: sq.dv_ds.as_ref(),
            },
            m_bar,
            s_bar,
            rbar.as_ref(),
        )?;
        let mv_bar = &mj_bar[d..];
        let sv_bar = crate::pool::from_fn(f, f, |a, b| sj_bar[(d + a, d + b)]);
        let xbar = crate::pool::from_fn(d, f, |r, a| sj_bar[(r, d + a)] + sj_bar[(d + a, r)]);
        cv_bar += &t.s * &xbar;
        let (mi, si) = self
            .inner
            .vjp(&t.inner, mv_bar, sv_bar.as_ref(), cv_bar.as_ref(), grad)?;
        let xc = &xbar * cv.transpose();
        let mu: Vec<f64> = (0..d).map(|k| mj_bar[k] + mi[k]).collect();
        let mut sig = crate::pool::from_fn(d, d, |k, l| sj_bar[(k, l)] + xc[(k, l)] + si[(k, l)]);
        symmetrise(&mut sig);
        for m in [rbar, cv_bar, sv_bar, xbar, sj_bar, si] {
            crate::pool::put(m);
        }
        Ok((mu, sig))
    }
}
