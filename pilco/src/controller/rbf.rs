//! The RBF-network controller (PILCO's `congp`): the posterior mean of a GP
//! with `nc` support points ("pseudo inputs", `nc x D`), pseudo targets
//! (`nc x F`) and per-output log length scales (`F x D`), with the signal
//! standard deviation fixed at 1 and the noise standard deviation at 0.01,
//! as `congp` overrides them:
//!
//! `π_a(x) = Σ_i β_ai exp(-½ (x - c_i)ᵀ Λ_a^-1 (x - c_i))`,
//! `β_a = (K_a + 1e-4 I)^-1 y_a`.
//!
//! # Constructors
//!
//! * [`RbfController::new`] (and [`RbfController::from_params`], PILCO's
//!   parameter vector): from the pseudo targets `y_a`, the parametrisation
//!   the optimiser works in. `β_a` is then the solve `(K_a + σ_n² I)^-1 y_a`.
//! * [`RbfController::from_weights`]: from the weights `β_a` themselves, as
//!   the wire form of a policy carries them (what a policy runner receives):
//!   `β` is kept bit for bit, so the actions are `Σ_i β_ai k_a(x, c_i)` with
//!   exactly the weights that were sent, and the targets are the product
//!   `y_a = (K_a + σ_n² I) β_a` (no solve), available through
//!   [`RbfController::targets`] and [`Controller::params`] to warm-start
//!   the optimiser. Rebuilding `y` and calling `new` instead would give back
//!   `β` only up to the rounding of a factorisation and a solve.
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
use crate::linalg::check_finite;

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
        let hyp = Self::hyp(&log_lengthscales);
        let gp = MeanOnlyGp::new(centres, targets, hyp).map_err(gp_error)?;
        Ok(Self { gp })
    }

    /// A network with support points `centres` (nc x D), weights `weights`
    /// (nc x F, column `a` = `β_a = (K_a + σ_n² I)^-1 y_a`, kept exactly)
    /// and log length scales `log_lengthscales` (F x D, row `a` for action
    /// `a`); the pseudo targets are `y_a = (K_a + σ_n² I) β_a` (see the
    /// module docs).
    ///
    /// Errors: [`ControllerError::Dimension`] for empty or mismatched shapes,
    /// [`ControllerError::NonFinite`] naming the first non-finite entry of
    /// the centres, the weights or the log length scales (or of the targets,
    /// should the product overflow), [`ControllerError::Numerical`] if
    /// `K + σ_n² I` cannot be factored.
    pub fn from_weights(
        centres: Mat<f64>,
        weights: Mat<f64>,
        log_lengthscales: Mat<f64>,
    ) -> Result<Self, ControllerError> {
        let (nc, d) = (centres.nrows(), centres.ncols());
        let f = weights.ncols();
        if nc == 0 || d == 0 || f == 0 {
            return Err(ControllerError::Dimension(format!(
                "{nc} centres of dimension {d} with {f} actions; all must be >= 1"
            )));
        }
        if weights.nrows() != nc {
            return Err(ControllerError::Dimension(format!(
                "{} weight rows for {nc} centres",
                weights.nrows()
            )));
        }
        if log_lengthscales.nrows() != f || log_lengthscales.ncols() != d {
            return Err(ControllerError::Dimension(format!(
                "log length scales are {}x{}, expected F x D = {f}x{d}",
                log_lengthscales.nrows(),
                log_lengthscales.ncols()
            )));
        }
        for (m, what) in [
            (&centres, "RBF centres"),
            (&weights, "RBF weights"),
            (&log_lengthscales, "RBF log length scales"),
        ] {
            check_finite(m.as_ref(), what)
                .map_err(|err| ControllerError::NonFinite(err.to_string()))?;
        }
        let hyp = Self::hyp(&log_lengthscales);
        let gp = MeanOnlyGp::from_weights(centres, weights, hyp).map_err(gp_error)?;
        Ok(Self { gp })
    }

    /// The network's `(D+2) x F` hyperparameters: column `a` =
    /// `[log ℓ_a; log σ_f; log σ_n]` with the fixed `σ_f`, `σ_n`.
    fn hyp(log_lengthscales: &Mat<f64>) -> Mat<f64> {
        let (f, d) = (log_lengthscales.nrows(), log_lengthscales.ncols());
        Mat::from_fn(d + 2, f, |r, a| match r {
            r if r < d => log_lengthscales[(a, r)],
            r if r == d => SIGNAL_STD.ln(),
            _ => NOISE_STD.ln(),
        })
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

    /// Weights `β` (nc x F, column `a` = `β_a = (K_a + σ_n² I)^-1 y_a`):
    /// the network's action is `π_a(x) = Σ_i β_ai k_a(x, c_i)`. For a
    /// controller built by [`Self::from_weights`] these are the given
    /// weights, bit for bit.
    pub fn weights(&self) -> Mat<f64> {
        let (nc, f) = (self.num_centres(), self.action_dim());
        Mat::from_fn(nc, f, |i, a| self.gp.beta(a).map_or(f64::NAN, |b| b[i]))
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

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Side;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const NC: usize = 10;
    const D: usize = 3;
    const F: usize = 2;

    /// Ten centres spread over `[-3, 3]³`, two actions with length scales
    /// around 1, and targets of size 1.
    fn network() -> (Mat<f64>, Mat<f64>, Mat<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_f4bf);
        let centres = Mat::from_fn(NC, D, |_, _| rng.gen_range(-3.0..3.0));
        let targets = Mat::from_fn(NC, F, |_, _| rng.gen_range(-1.0..1.0));
        let log_ls = Mat::from_fn(F, D, |_, _| rng.gen_range(-0.2..0.3));
        (centres, targets, log_ls)
    }

    /// The condition number of `K_a + σ_n² I`, the matrix `new` solves with
    /// and `from_weights` multiplies by.
    fn condition(centres: &Mat<f64>, log_ls: &Mat<f64>, a: usize) -> f64 {
        let ls: Vec<f64> = (0..D).map(|c| log_ls[(a, c)].exp()).collect();
        let k = Mat::from_fn(NC, NC, |i, j| {
            let q: f64 = (0..D)
                .map(|c| ((centres[(i, c)] - centres[(j, c)]) / ls[c]).powi(2))
                .sum();
            SIGNAL_STD * SIGNAL_STD * (-0.5 * q).exp()
                + if i == j { NOISE_STD * NOISE_STD } else { 0.0 }
        });
        let ev = k
            .self_adjoint_eigenvalues(Side::Lower)
            .expect("eigenvalues");
        ev[NC - 1] / ev[0]
    }

    /// Probe states around and between the centres.
    fn probes() -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        (0..50)
            .map(|_| (0..D).map(|_| rng.gen_range(-3.5..3.5)).collect())
            .collect()
    }

    /// `max |a - b| / max |b|` over the probes' actions.
    fn action_rel_err(a: &RbfController, b: &RbfController) -> f64 {
        let (mut err, mut scale) = (0.0_f64, 0.0_f64);
        for x in probes() {
            let (ua, ub) = (a.action(&x).expect("action"), b.action(&x).expect("action"));
            for k in 0..F {
                err = err.max((ua[k] - ub[k]).abs());
                scale = scale.max(ub[k].abs());
            }
        }
        err / scale
    }

    fn rel_err(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
        let (mut err, mut scale) = (0.0_f64, 0.0_f64);
        for j in 0..b.ncols() {
            for i in 0..b.nrows() {
                err = err.max((a[(i, j)] - b[(i, j)]).abs());
                scale = scale.max(b[(i, j)].abs());
            }
        }
        err / scale
    }

    #[test]
    fn from_weights_keeps_the_weights_bit_for_bit() {
        let (centres, _, log_ls) = network();
        // Weights of both signs over ten orders of magnitude, as a trained
        // network's can be; they need not come from any solve.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let weights = Mat::from_fn(NC, F, |_, _| {
            rng.gen_range(-1.0..1.0) * 10f64.powi(rng.gen_range(-4..6))
        });
        let ctrl = RbfController::from_weights(centres.clone(), weights.clone(), log_ls.clone())
            .expect("from_weights");
        let got = ctrl.weights();
        for a in 0..F {
            let beta = ctrl.model().beta(a).expect("output");
            for i in 0..NC {
                assert_eq!(got[(i, a)].to_bits(), weights[(i, a)].to_bits());
                assert_eq!(beta[i].to_bits(), weights[(i, a)].to_bits());
            }
        }
        assert_eq!(ctrl.centres(), &centres);
        assert_eq!(ctrl.log_lengthscales(), log_ls);
        // The action is Σ_i β_ai k_a(x, c_i) with exactly these weights.
        let x = [0.3, -1.2, 2.0];
        let u = ctrl.action(&x).expect("action");
        for a in 0..F {
            let direct: f64 = (0..NC)
                .map(|i| {
                    let q: f64 = (0..D)
                        .map(|c| {
                            let r = centres[(i, c)] - x[c];
                            r * r / (2.0 * log_ls[(a, c)]).exp()
                        })
                        .sum();
                    weights[(i, a)] * (-0.5 * q).exp()
                })
                .sum();
            assert_eq!(u[a].to_bits(), direct.to_bits());
        }
    }

    /// `from_weights(c, β, ℓ)` with the `β` of `new(c, y, ℓ)` is that network.
    ///
    /// Its actions are the same bits (the same `β`); what differs is in the
    /// targets: `y' = (K + σ_n² I) β̂` against the `y` that `β̂` was solved
    /// from. A Cholesky solve is backward stable, so
    /// `|y - (K + σ_n² I) β̂| ≤ c n ε |K + σ_n² I| |β̂| ≤ c n ε κ |y|`, with
    /// `κ` the condition number of `K + σ_n² I`, and the product adds
    /// `n ε κ` more; rebuilding the network from `y'` (the warm start) moves
    /// `β` by `κ` times that again. Here `n = 10`, `ε = 1.1e-16` and the
    /// centres are spread enough that `κ < 10` (asserted; measured: 5.7 and
    /// 4.4), so each error is below `(c + 1) n ε κ² ≈ 5.5e-13` for `c = 4`:
    /// 1e-12 holds with room (measured: 4e-16 at most), while a wrong matrix
    /// in the product would not: leaving out `σ_n² = 1e-4` moves the targets
    /// by `σ_n² |β| ≈ 1e-4 |y|` here.
    #[test]
    fn from_weights_agrees_with_new() {
        let (centres, targets, log_ls) = network();
        for a in 0..F {
            let kappa = condition(&centres, &log_ls, a);
            println!("output {a}: condition number of K + σ_n² I {kappa:.3}");
            assert!(kappa < 10.0, "output {a}: condition number {kappa}");
        }
        let by_targets =
            RbfController::new(centres.clone(), targets.clone(), log_ls.clone()).expect("new");
        let beta = by_targets.weights();
        let by_weights = RbfController::from_weights(centres.clone(), beta.clone(), log_ls.clone())
            .expect("from_weights");
        let actions = action_rel_err(&by_weights, &by_targets);
        assert!(actions <= 1e-12, "actions: {actions:e}");
        let ys = rel_err(by_weights.targets(), &targets);
        assert!(ys <= 1e-12, "targets: {ys:e}");
        // The warm start: a network rebuilt from from_weights' targets.
        let rebuilt = RbfController::new(centres, by_weights.targets().clone(), log_ls)
            .expect("new from the derived targets");
        let round_trip = action_rel_err(&rebuilt, &by_targets);
        assert!(round_trip <= 1e-12, "round trip: {round_trip:e}");
        let betas = rel_err(&rebuilt.weights(), &beta);
        println!(
            "relative errors: actions {actions:.1e}, targets {ys:.1e}, \
             round-trip actions {round_trip:.1e}, round-trip weights {betas:.1e}"
        );
        assert!(betas <= 1e-12, "weights after the round trip: {betas:e}");
        // The moments and every derivative read β, the centres, the length
        // scales and the factor of K + σ_n² I, all the same: the same bits.
        let m = [0.2, -0.4, 1.0];
        let s = Mat::from_fn(D, D, |i, j| if i == j { 0.3 } else { 0.05 });
        let mw = by_weights.moments(&m, s.as_ref(), true).expect("moments");
        let mt = by_targets.moments(&m, s.as_ref(), true).expect("moments");
        let bits = |x: &Mat<f64>| -> Vec<u64> {
            (0..x.ncols())
                .flat_map(|j| (0..x.nrows()).map(move |i| x[(i, j)].to_bits()))
                .collect()
        };
        let (dw, dt) = (
            mw.derivs.as_ref().expect("derivatives"),
            mt.derivs.as_ref().expect("derivatives"),
        );
        assert_eq!(
            mw.mean.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            mt.mean.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        for (x, y) in [
            (&mw.cov, &mt.cov),
            (&mw.c, &mt.c),
            (&dw.dm_dm, &dt.dm_dm),
            (&dw.ds_ds, &dt.ds_ds),
            (&dw.dc_ds, &dt.dc_ds),
            (&dw.dm_dp, &dt.dm_dp),
            (&dw.ds_dp, &dt.ds_dp),
            (&dw.dc_dp, &dt.dc_dp),
        ] {
            assert_eq!(bits(x), bits(y));
        }
        // Both parametrise the same network for the optimiser.
        assert_eq!(by_weights.num_params(), by_targets.num_params());
        assert_eq!(
            by_weights.free_param_indices(),
            by_targets.free_param_indices()
        );
    }

    #[test]
    fn from_weights_names_what_is_wrong() {
        let (centres, targets, log_ls) = network();
        let message = |r: Result<RbfController, ControllerError>| match r {
            Ok(_) => panic!("accepted"),
            Err(e) => e.to_string(),
        };
        let dim = |r: Result<RbfController, ControllerError>| {
            assert!(matches!(r, Err(ControllerError::Dimension(_))));
            message(r)
        };
        let non_finite = |r: Result<RbfController, ControllerError>| {
            assert!(matches!(r, Err(ControllerError::NonFinite(_))));
            message(r)
        };

        let err = dim(RbfController::from_weights(
            Mat::zeros(0, D),
            Mat::zeros(0, F),
            log_ls.clone(),
        ));
        assert!(err.contains("0 centres"), "{err}");
        let err = dim(RbfController::from_weights(
            centres.clone(),
            Mat::zeros(NC - 1, F),
            log_ls.clone(),
        ));
        assert!(err.contains("9 weight rows for 10 centres"), "{err}");
        let err = dim(RbfController::from_weights(
            centres.clone(),
            targets.clone(),
            Mat::zeros(F, D + 1),
        ));
        assert!(
            err.contains("log length scales are 2x4, expected F x D = 2x3"),
            "{err}"
        );

        let mut bad = centres.clone();
        bad[(2, 1)] = f64::NAN;
        let err = non_finite(RbfController::from_weights(
            bad,
            targets.clone(),
            log_ls.clone(),
        ));
        assert!(
            err.contains("RBF centres") && err.contains("(2, 1)"),
            "{err}"
        );
        let mut bad = targets.clone();
        bad[(4, 0)] = f64::INFINITY;
        let err = non_finite(RbfController::from_weights(
            centres.clone(),
            bad,
            log_ls.clone(),
        ));
        assert!(
            err.contains("RBF weights") && err.contains("(4, 0)"),
            "{err}"
        );
        let mut bad = log_ls.clone();
        bad[(1, 2)] = f64::NEG_INFINITY;
        let err = non_finite(RbfController::from_weights(
            centres.clone(),
            targets.clone(),
            bad,
        ));
        assert!(
            err.contains("RBF log length scales") && err.contains("(1, 2)"),
            "{err}"
        );
        // Finite weights whose targets overflow.
        let huge = Mat::from_fn(NC, F, |_, _| f64::MAX);
        let err = non_finite(RbfController::from_weights(centres, huge, log_ls));
        assert!(err.contains("targets"), "{err}");
    }
}
