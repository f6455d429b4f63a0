//! Controllers (policies) moment matched at a Gaussian state.
//!
//! A [`Controller`] maps a state `x` (length D) to an action `u` (length F).
//! At `x ~ N(m, s)` it returns the action mean `M` (F), covariance `S`
//! (F x F), `C = s^-1 Cov[x, u]` (D x F), and, on request, their derivatives
//! with respect to `m` (D), `s` (D x D, symmetrised columns over `vec(s)`),
//! and the controller's parameter vector `p` (P), in the Jacobian layout of
//! the crate (rows over column-major `vec` of the output).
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
}
