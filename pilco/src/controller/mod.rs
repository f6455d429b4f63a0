//! Controllers (policies) moment matched at a Gaussian state.
//!
//! A [`Controller`] maps a state `x` (length D) to an action `u` (length F).
//! At `x ~ N(m, s)` it returns the action mean `M` (F), covariance `S`
//! (F x F), `C = s^-1 Cov[x, u]` (D x F), and, on request, their derivatives
//! with respect to `m` (D), `s` (D x D, symmetrised columns over `vec(s)`),
//! and the controller's parameter vector `p` (P), in the Jacobian layout of
//! the crate (rows over column-major `vec` of the output).
//!
//! For a reverse (adjoint) sweep, [`Controller::moments_for_adjoint`]
//! keeps what the backward pass needs in a [`ControllerTape`], and
//! [`Controller::vjp`] maps the adjoints `(M̄, S̄, C̄)` to the adjoints of
//! `(m, s)` and adds `∂L/∂p` to a gradient, without forming the parameter
//! Jacobians (the RBF network, the linear controller and the squash do
//! this; the default goes through the forward Jacobians).
//!
//! Implementations: the RBF network (PILCO's congp) in `rbf`, the linear
//! controller (conlin) in `linear`, and [`Squashed`]-style composition with
//! the sine saturation of [`crate::squash`].

pub mod linear;
pub mod rbf;
pub mod squashed;

pub use linear::LinearController;
pub use rbf::RbfController;
pub use squashed::Squashed;

use faer::{Mat, MatRef};

use crate::gp::MomentCache;
use crate::linalg::vec_index;
use crate::squash::SquashMoments;

/// Errors of controllers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ControllerError {
    /// Shapes do not agree.
    #[error("controller dimension mismatch: {0}")]
    Dimension(String),
    /// A value is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(String),
    /// A numerical failure inside the controller's moment matching.
    #[error("controller moment matching failed: {0}")]
    Numerical(String),
    /// A parameter or setting is outside its valid range (e.g. a squash
    /// bound that is not positive).
    #[error("invalid controller parameter: {0}")]
    InvalidParameter(String),
}

/// Derivatives of a controller's moments.
#[derive(Debug, Clone)]
pub struct ControllerDerivatives {
    /// `dM/dm` (F x D).
    pub dm_dm: Mat<f64>,
    /// `dS/dm` (F² x D).
    pub ds_dm: Mat<f64>,
    /// `dC/dm` (DF x D).
    pub dc_dm: Mat<f64>,
    /// `dM/ds` (F x D²).
    pub dm_ds: Mat<f64>,
    /// `dS/ds` (F² x D²).
    pub ds_ds: Mat<f64>,
    /// `dC/ds` (DF x D²).
    pub dc_ds: Mat<f64>,
    /// `dM/dp` (F x P).
    pub dm_dp: Mat<f64>,
    /// `dS/dp` (F² x P).
    pub ds_dp: Mat<f64>,
    /// `dC/dp` (DF x P).
    pub dc_dp: Mat<f64>,
}

/// A controller's action distribution at a Gaussian state.
#[derive(Debug, Clone)]
pub struct ControllerMoments {
    /// Action mean `M` (F).
    pub mean: Vec<f64>,
    /// Action covariance `S` (F x F).
    pub cov: Mat<f64>,
    /// `C = s^-1 Cov[x, u]` (D x F).
    pub c: Mat<f64>,
    /// Derivatives, if requested.
    pub derivs: Option<ControllerDerivatives>,
}

/// A differentiable policy.
pub trait Controller {
    /// State (input) dimension D.
    fn state_dim(&self) -> usize;
    /// Action dimension F.
    fn action_dim(&self) -> usize;
    /// Number of parameters P.
    fn num_params(&self) -> usize;
    /// The parameter vector.
    fn params(&self) -> Vec<f64>;
    /// Replace the parameter vector (length P).
    fn set_params(&mut self, p: &[f64]) -> Result<(), ControllerError>;
    /// The action at a deterministic state.
    fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError>;
    /// Moments at `x ~ N(m, s)`, with derivatives if `derivatives`.
    fn moments(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<ControllerMoments, ControllerError>;

    /// Moments at `x ~ N(m, s)` (without [`ControllerMoments::derivs`]) and
    /// the tape [`Self::vjp`] needs. By default the tape holds the forward
    /// Jacobians.
    fn moments_for_adjoint(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
    ) -> Result<(ControllerMoments, ControllerTape), ControllerError> {
        let mut mo = self.moments(m, s, true)?;
        let derivs = mo.derivs.take().ok_or_else(|| {
            ControllerError::Numerical("derivatives were requested but not returned".into())
        })?;
        Ok((mo, ControllerTape::from_jacobians(derivs)))
    }

    /// Reverse mode at the point of `tape`: from the adjoints `m_bar` (F),
    /// `s_bar` (F x F, entries treated as independent) and `c_bar` (D x F)
    /// of `(M, S, C)`, return the adjoints of `(m, s)` (the latter
    /// symmetrised, matching the symmetrised Jacobian columns) and add
    /// `∂L/∂p` to `grad` (length P):
    /// `m̄ = dM/dmᵀ M̄ + dS/dmᵀ vec S̄ + dC/dmᵀ vec C̄`, and so on.
    fn vjp(
        &self,
        tape: &ControllerTape,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        c_bar: MatRef<'_, f64>,
        grad: &mut [f64],
    ) -> Result<(Vec<f64>, Mat<f64>), ControllerError> {
        tape.jacobian_vjp(m_bar, s_bar, c_bar, grad)
    }
}

/// What [`Controller::vjp`] needs from the forward pass of
/// [`Controller::moments_for_adjoint`]. Opaque; a controller without a
/// reverse mode of its own keeps its forward Jacobians
/// ([`ControllerTape::from_jacobians`]).
#[derive(Debug, Clone)]
pub struct ControllerTape(pub(crate) TapeKind);

#[derive(Debug, Clone)]
pub(crate) enum TapeKind {
    /// Forward Jacobians, applied transposed.
    Jacobians(Box<ControllerDerivatives>),
    /// The RBF network's moment cache.
    Rbf(Box<MomentCache>),
    /// The linear controller's input.
    Linear { m: Vec<f64>, s: Mat<f64> },
    /// A squashed controller.
    Squashed(Box<SquashedTape>),
}

/// The tape of [`Squashed`].
#[derive(Debug, Clone)]
pub(crate) struct SquashedTape {
    pub(crate) inner: ControllerTape,
    pub(crate) squash: SquashMoments,
    /// `Cv` of the inner controller (D x F).
    pub(crate) cv: Mat<f64>,
    /// The state covariance `s`.
    pub(crate) s: Mat<f64>,
}

impl ControllerTape {
    /// Give the tape's buffers back to the per-thread pool
    /// ([`crate::pool`]) for the next evaluation.
    pub(crate) fn recycle(self) {
        match self.0 {
            TapeKind::Rbf(c) => c.recycle(),
            TapeKind::Squashed(t) => {
                let SquashedTape {
                    inner,
                    squash,
                    cv,
                    s,
                } = *t;
                inner.recycle();
                squash.recycle();
                crate::pool::put(cv);
                crate::pool::put(s);
            }
            TapeKind::Linear { m, s } => {
                crate::pool::put_vec(m);
                crate::pool::put(s);
            }
            TapeKind::Jacobians(_) => {}
        }
    }

    /// A tape holding a controller's forward Jacobians (what the default
    /// [`Controller::vjp`] applies).
    pub fn from_jacobians(derivs: ControllerDerivatives) -> Self {
        Self(TapeKind::Jacobians(Box::new(derivs)))
    }

    /// The vector-Jacobian product with the forward Jacobians of a tape from
    /// [`Self::from_jacobians`].
    pub fn jacobian_vjp(
        &self,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        c_bar: MatRef<'_, f64>,
        grad: &mut [f64],
    ) -> Result<(Vec<f64>, Mat<f64>), ControllerError> {
        let TapeKind::Jacobians(j) = &self.0 else {
            return Err(wrong_tape("Jacobians"));
        };
        let (mu, sig) = jacobians_vjp(
            JacobianRefs {
                dm_dm: j.dm_dm.as_ref(),
                dm_ds: j.dm_ds.as_ref(),
                ds_dm: j.ds_dm.as_ref(),
                ds_ds: j.ds_ds.as_ref(),
                dc_dm: j.dc_dm.as_ref(),
                dc_ds: j.dc_ds.as_ref(),
            },
            m_bar,
            s_bar,
            c_bar,
        )?;
        let np = grad.len();
        let (nk, ni) = (m_bar.len(), c_bar.nrows());
        if j.dm_dp.nrows() != nk
            || j.dm_dp.ncols() != np
            || j.ds_dp.nrows() != nk * nk
            || j.ds_dp.ncols() != np
            || j.dc_dp.nrows() != ni * nk
            || j.dc_dp.ncols() != np
        {
            return Err(ControllerError::Dimension(format!(
                "parameter Jacobians do not match {np} parameters"
            )));
        }
        for (q, g) in grad.iter_mut().enumerate() {
            let mut v = 0.0;
            for a in 0..nk {
                v += j.dm_dp[(a, q)] * m_bar[a];
            }
            for b in 0..nk {
                for a in 0..nk {
                    v += j.ds_dp[(vec_index(a, b, nk), q)] * s_bar[(a, b)];
                }
            }
            for b in 0..nk {
                for a in 0..ni {
                    v += j.dc_dp[(vec_index(a, b, ni), q)] * c_bar[(a, b)];
                }
            }
            *g += v;
        }
        Ok((mu, sig))
    }
}

pub(crate) fn wrong_tape(expected: &str) -> ControllerError {
    ControllerError::Dimension(format!(
        "the adjoint tape was not made by this controller (expected {expected})"
    ))
}

/// Borrowed Jacobians of `(M, vec S, vec C)` with respect to `(m, vec s)`.
#[derive(Clone, Copy)]
pub(crate) struct JacobianRefs<'a> {
    pub(crate) dm_dm: MatRef<'a, f64>,
    pub(crate) dm_ds: MatRef<'a, f64>,
    pub(crate) ds_dm: MatRef<'a, f64>,
    pub(crate) ds_ds: MatRef<'a, f64>,
    pub(crate) dc_dm: MatRef<'a, f64>,
    pub(crate) dc_ds: MatRef<'a, f64>,
}

/// `(m̄, s̄)` from `(M̄, S̄, C̄)` through forward Jacobians: `m̄ = Jᵀ v` over
/// the stacked `v = [M̄; vec S̄; vec C̄]`, and `s̄` symmetrised.
pub(crate) fn jacobians_vjp(
    j: JacobianRefs<'_>,
    m_bar: &[f64],
    s_bar: MatRef<'_, f64>,
    c_bar: MatRef<'_, f64>,
) -> Result<(Vec<f64>, Mat<f64>), ControllerError> {
    let nk = m_bar.len();
    let ni = c_bar.nrows();
    let shapes = [
        (j.dm_dm, nk, ni),
        (j.dm_ds, nk, ni * ni),
        (j.ds_dm, nk * nk, ni),
        (j.ds_ds, nk * nk, ni * ni),
        (j.dc_dm, ni * nk, ni),
        (j.dc_ds, ni * nk, ni * ni),
    ];
    if s_bar.nrows() != nk
        || s_bar.ncols() != nk
        || c_bar.ncols() != nk
        || shapes
            .iter()
            .any(|(m, r, c)| m.nrows() != *r || m.ncols() != *c)
    {
        return Err(ControllerError::Dimension(format!(
            "Jacobians do not match {ni} inputs and {nk} outputs"
        )));
    }
    let contract = |dm: MatRef<'_, f64>, ds: MatRef<'_, f64>, dc: MatRef<'_, f64>, col: usize| {
        let mut v = 0.0;
        for a in 0..nk {
            v += dm[(a, col)] * m_bar[a];
        }
        for b in 0..nk {
            for a in 0..nk {
                v += ds[(vec_index(a, b, nk), col)] * s_bar[(a, b)];
            }
        }
        for b in 0..nk {
            for a in 0..ni {
                v += dc[(vec_index(a, b, ni), col)] * c_bar[(a, b)];
            }
        }
        v
    };
    let mu: Vec<f64> = (0..ni)
        .map(|k| contract(j.dm_dm, j.ds_dm, j.dc_dm, k))
        .collect();
    let mut raw = crate::pool::zeros(ni, ni);
    for l in 0..ni {
        for k in 0..ni {
            raw[(k, l)] = contract(j.dm_ds, j.ds_ds, j.dc_ds, vec_index(k, l, ni));
        }
    }
    let sig = crate::pool::from_fn(ni, ni, |k, l| 0.5 * (raw[(k, l)] + raw[(l, k)]));
    crate::pool::put(raw);
    Ok((mu, sig))
}
