//! The RBF-network controller (PILCO's `congp`): the posterior mean of a GP
//! with `nc` support points ("pseudo inputs", `nc x D`), pseudo targets
//! (`nc x F`) and per-output log length scales (`F x D`), with the signal
//! standard deviation fixed at 1 and the noise standard deviation at 0.01,
//! as `congp` overrides them:
//!
//! `π_a(x) = Σ_i β_ai exp(-½ (x - c_i)ᵀ Λ_a^-1 (x - c_i))`,
//! `β_a = (K_a + 1e-4 I)^-1 y_a`.
//!
//! At `x ~ N(m, s)` the moments are those of the mean function (PILCO's gp2,
//! [`VarianceKind::MeanOnly`](crate::gp::VarianceKind::MeanOnly)), with
//! [`S_REGULARISER`] `= 1e-6` added to the diagonal of `S` as gp2 does.
//!
//! # Parameters
//!
//! The layout is PILCO's (`controllers.json`, `conventions.params_congp`):
//! `p = [vec(hyp); vec(inputs); vec(targets)]`, each column-major, with
//! `hyp` the `(D+2) x F` matrix whose column `a` is
//! `[log ℓ_a1..log ℓ_aD; log σ_f; log σ_n]`, so
//! `P = (D+2) F + nc (D + F)`.
//!
//! The `log σ_f`, `log σ_n` rows are fixed: [`Controller::params`] reports
//! them as `log 1 = 0` and `ln 0.01`, [`Controller::set_params`] ignores
//! whatever is passed in those slots (as `congp` overwrites them), and every
//! derivative with respect to them is exactly zero. An optimiser may work
//! on the full vector (the zero gradient leaves those entries unused) or on
//! the free entries only: [`RbfController::free_param_indices`],
//! [`RbfController::free_params`], [`RbfController::set_free_params`].

use faer::{Mat, MatRef};

use super::linear::{check_params, check_state};
use super::{
    wrong_tape, Controller, ControllerDerivatives, ControllerError, ControllerMoments,
    ControllerTape, TapeKind,
};
use crate::gp::param_derivs::{MeanOnlyGp, MeanOnlyGradient};
use crate::gp::GpError;

/// Added to the diagonal of the action covariance, as PILCO's gp2 does.
pub const S_REGULARISER: f64 = 1e-6;

/// The fixed signal standard deviation of the RBF network (`congp`: 1).
pub const SIGNAL_STD: f64 = 1.0;

/// The fixed noise standard deviation of the RBF network (`congp`: 0.01).
pub const NOISE_STD: f64 = 0.01;

/// Map a GP error of the underlying network to a controller error.
pub(super) fn gp_error(err: GpError) -> ControllerError {
    match err {
        GpError::Dimension(msg) => ControllerError::Dimension(msg),
        GpError::NonFinite(msg) => ControllerError::NonFinite(msg),
        other => ControllerError::Numerical(other.to_string()),
    }
}

/// PILCO's `congp`: the mean of a GP with fixed `σ_f = 1`, `σ_n = 0.01`.
#[derive(Debug, Clone)]
pub struct RbfController {
    gp: MeanOnlyGp,
}

impl RbfController {
    /// A network with support points `centres` (nc x D), targets
    /// `targets` (nc x F) and log length scales `log_lengthscales` (F x D,
    /// row `a` for action `a`).
    pub fn new(
        centres: Mat<f64>,
        targets: Mat<f64>,
        log_lengthscales: Mat<f64>,
    ) -> Result<Self, ControllerError> {
        let (nc, d) = (centres.nrows(), centres.ncols());
        let f = targets.ncols();
        if nc == 0 || d == 0 || f == 0 {
            return Err(ControllerError::Dimension(format!(
                "{nc} centres of dimension {d} with {f} actions; all must be >= 1"
            )));
        }
        if targets.nrows() != nc {
            return Err(ControllerError::Dimension(format!(
                "{} target rows for {nc} centres",
                targets.nrows()
            )));
        }
        if log_lengthscales.nrows() != f || log_lengthscales.ncols() != d {
            return Err(ControllerError::Dimension(format!(
                "log length scales are {}x{}, expected F x D = {f}x{d}",
                log_lengthscales.nrows(),
                log_lengthscales.ncols()
            )));
        }
        let hyp = Mat::from_fn(d + 2, f, |r, a| match r {
            r if r < d => log_lengthscales[(a, r)],
            r if r == d => SIGNAL_STD.ln(),
            _ => NOISE_STD.ln(),
        });
        let gp = MeanOnlyGp::new(centres, targets, hyp).map_err(gp_error)?;
        Ok(Self { gp })
    }

    /// Build from a PILCO parameter vector `p` (see the module docs) for
    /// `d` states, `f` actions and `nc` centres.
    /// The fixed `log σ_f`, `log σ_n` slots are ignored.
    pub fn from_params(d: usize, f: usize, nc: usize, p: &[f64]) -> Result<Self, ControllerError> {
        let np = (d + 2) * f + nc * (d + f);
        if p.len() != np {
            return Err(ControllerError::Dimension(format!(
                "{} parameters, expected {np} for D = {d}, F = {f}, nc = {nc}",
                p.len()
            )));
        }
        let hp = d + 2;
        let mut p = p.to_vec();
        for a in 0..f {
            p[d + hp * a] = SIGNAL_STD.ln();
            p[d + 1 + hp * a] = NOISE_STD.ln();
        }
        check_params(np, &p)?;
        let off_in = hp * f;
        let off_t = off_in + nc * d;
        let log_ls = Mat::from_fn(f, d, |a, c| p[c + hp * a]);
        let centres = Mat::from_fn(nc, d, |i, c| p[off_in + i + nc * c]);
        let targets = Mat::from_fn(nc, f, |i, a| p[off_t + i + nc * a]);
        Self::new(centres, targets, log_ls)
    }

    /// Number of support points `nc`.
    pub fn num_centres(&self) -> usize {
        self.gp.n()
    }

    /// Support points (nc x D).
    pub fn centres(&self) -> &Mat<f64> {
        self.gp.inputs()
    }

    /// Pseudo targets (nc x F).
    pub fn targets(&self) -> &Mat<f64> {
        self.gp.targets()
    }

    /// Log length scales (F x D, row `a` for action `a`).
    pub fn log_lengthscales(&self) -> Mat<f64> {
        let hyp = self.gp.hyp();
        Mat::from_fn(hyp.ncols(), hyp.nrows() - 2, |a, c| hyp[(c, a)])
    }

    /// The underlying mean-only GP (hyp rows `log σ_f`, `log σ_n` fixed).
    pub fn model(&self) -> &MeanOnlyGp {
        &self.gp
    }

    /// Indices into the parameter vector of the free parameters: everything
    /// except the fixed `log σ_f`, `log σ_n` rows of `hyp`, in order.
    pub fn free_param_indices(&self) -> Vec<usize> {
        let (d, f) = (self.state_dim(), self.action_dim());
        let hp = d + 2;
        (0..self.num_params())
            .filter(|&k| k >= hp * f || k % hp < d)
            .collect()
    }

    /// The free parameters (see [`Self::free_param_indices`]).
    pub fn free_params(&self) -> Vec<f64> {
        let p = self.params();
        self.free_param_indices().iter().map(|&k| p[k]).collect()
    }

    /// Replace the free parameters (length `P - 2F`).
    pub fn set_free_params(&mut self, free: &[f64]) -> Result<(), ControllerError> {
        let idx = self.free_param_indices();
        check_params(idx.len(), free)?;
        let mut p = self.params();
        for (&k, &v) in idx.iter().zip(free) {
            p[k] = v;
        }
        self.set_params(&p)
    }

    /// The columns of a Jacobian over the full parameter vector that belong
    /// to the free parameters.
    pub fn free_columns(&self, jac: &Mat<f64>) -> Result<Mat<f64>, ControllerError> {
        if jac.ncols() != self.num_params() {
            return Err(ControllerError::Dimension(format!(
                "Jacobian has {} columns, expected P = {}",
                jac.ncols(),
                self.num_params()
            )));
        }
        let idx = self.free_param_indices();
        Ok(Mat::from_fn(jac.nrows(), idx.len(), |r, k| {
            jac[(r, idx[k])]
        }))
    }
}

impl Controller for RbfController {
    fn state_dim(&self) -> usize {
        self.gp.input_dim()
    }

    fn action_dim(&self) -> usize {
        self.gp.output_dim()
    }

    fn num_params(&self) -> usize {
        let (d, f, nc) = (self.state_dim(), self.action_dim(), self.num_centres());
        (d + 2) * f + nc * (d + f)
    }

    fn params(&self) -> Vec<f64> {
        let hyp = self.gp.hyp();
        let x = self.gp.inputs();
        let y = self.gp.targets();
        let mut p = Vec::with_capacity(self.num_params());
        p.extend((0..hyp.nrows() * hyp.ncols()).map(|k| hyp[(k % hyp.nrows(), k / hyp.nrows())]));
        p.extend((0..x.nrows() * x.ncols()).map(|k| x[(k % x.nrows(), k / x.nrows())]));
        p.extend((0..y.nrows() * y.ncols()).map(|k| y[(k % y.nrows(), k / y.nrows())]));
        p
    }

    /// Replace the parameters; the fixed `log σ_f`, `log σ_n` slots are
    /// ignored (they may hold anything, even non-finite values). On error the
    /// controller is unchanged.
    fn set_params(&mut self, p: &[f64]) -> Result<(), ControllerError> {
        let (d, f, nc) = (self.state_dim(), self.action_dim(), self.num_centres());
        *self = Self::from_params(d, f, nc, p)?;
        Ok(())
    }

    fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        self.gp.mean_at(x).map_err(gp_error)
    }

    fn moments(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<ControllerMoments, ControllerError> {
        let (d, f) = (self.state_dim(), self.action_dim());
        check_state(d, m, s)?;
        let r = self.gp.moments(m, s, derivatives).map_err(gp_error)?;
        let mom = r.moments;
        let mut cov = mom.cov;
        for a in 0..f {
            cov[(a, a)] += S_REGULARISER;
        }
        let derivs = match (mom.derivs, r.params) {
            (Some(md), Some(pd)) => {
                let hp = d + 2;
                // [dX/dhyp (fixed rows zeroed) | dX/dinputs | dX/dtargets].
                let join = |dh: &Mat<f64>, di: &Mat<f64>, dt: &Mat<f64>| {
                    let (nh, ni) = (dh.ncols(), di.ncols());
                    Mat::from_fn(dh.nrows(), nh + ni + dt.ncols(), |row, col| {
                        if col < nh {
                            if col % hp < d {
                                dh[(row, col)]
                            } else {
                                0.0
                            }
                        } else if col < nh + ni {
                            di[(row, col - nh)]
                        } else {
                            dt[(row, col - nh - ni)]
                        }
                    })
                };
                Some(ControllerDerivatives {
                    dm_dp: join(&pd.dm_dhyp, &pd.dm_dinputs, &pd.dm_dtargets),
                    ds_dp: join(&pd.ds_dhyp, &pd.ds_dinputs, &pd.ds_dtargets),
                    dc_dp: join(&pd.dv_dhyp, &pd.dv_dinputs, &pd.dv_dtargets),
                    dm_dm: md.dm_dmu,
                    ds_dm: md.ds_dmu,
                    dc_dm: md.dv_dmu,
                    dm_ds: md.dm_dsigma,
                    ds_ds: md.ds_dsigma,
                    dc_ds: md.dv_dsigma,
                })
            }
            (None, None) => None,
            _ => {
                return Err(ControllerError::Numerical(
                    "moment matching returned only part of the requested derivatives".into(),
                ))
            }
        };
        Ok(ControllerMoments {
            mean: mom.mean,
            cov,
            c: mom.v,
            derivs,
        })
    }
    fn moments_for_adjoint(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
    ) -> Result<(ControllerMoments, ControllerTape), ControllerError> {
        check_state(self.state_dim(), m, s)?;
        let (mom, cache) = self.gp.moments_with_cache(m, s).map_err(gp_error)?;
        let mut cov = mom.cov;
        for a in 0..self.action_dim() {
            cov[(a, a)] += S_REGULARISER;
        }
        Ok((
            ControllerMoments {
                mean: mom.mean,
                cov,
                c: mom.v,
                derivs: None,
            },
            ControllerTape(TapeKind::Rbf(Box::new(cache))),
        ))
    }

    /// Through [`MeanOnlyGp::vjp`]; the fixed `log σ_f`, `log σ_n` slots
    /// get zero.
    fn vjp(
        &self,
        tape: &ControllerTape,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        c_bar: MatRef<'_, f64>,
        grad: &mut [f64],
    ) -> Result<(Vec<f64>, Mat<f64>), ControllerError> {
        let TapeKind::Rbf(cache) = &tape.0 else {
            return Err(wrong_tape("an RBF network's"));
        };
        if grad.len() != self.num_params() {
            return Err(ControllerError::Dimension(format!(
                "gradient of length {}, expected P = {}",
                grad.len(),
                self.num_params()
            )));
        }
        let (n, di, e) = (self.gp.n(), self.gp.input_dim(), self.gp.output_dim());
        let mut g = MeanOnlyGradient {
            inputs: crate::pool::zeros(n, di),
            targets: crate::pool::zeros(n, e),
            hyp: crate::pool::zeros(di + 2, e),
        };
        let out = self
            .gp
            .vjp(cache, m_bar, s_bar, c_bar, &mut g)
            .map_err(gp_error)?;
        let (d, f, nc) = (self.state_dim(), self.action_dim(), self.num_centres());
        let hp = d + 2;
        for a in 0..f {
            for c in 0..d {
                grad[c + hp * a] += g.hyp[(c, a)];
            }
        }
        let off_in = hp * f;
        for c in 0..d {
            for i in 0..nc {
                grad[off_in + i + nc * c] += g.inputs[(i, c)];
            }
        }
        let off_t = off_in + nc * d;
        for a in 0..f {
            for i in 0..nc {
                grad[off_t + i + nc * a] += g.targets[(i, a)];
            }
        }
        crate::pool::put(g.inputs);
        crate::pool::put(g.targets);
        crate::pool::put(g.hyp);
        Ok(out)
    }
}
