//! Propagation of a Gaussian state distribution through a controller and a
//! GP dynamics model, and the expected long-term cost `J(θ)` with its
//! gradient by the forward chain rule (PILCO's `propagated.m` and `value.m`).
//!
//! # One step
//!
//! From `x_t ~ N(m, S)` (dimension `D`) a joint Gaussian is built over a
//! growing vector `z`, one block at a time, as in `propagated.m`:
//!
//! ```text
//! z = [ x (D) | sin, cos of the angles (2A) | u (F) | f (D) ]
//! ```
//!
//! Each block `y = g(z_i)` depends on some earlier entries `z_i` and is
//! moment matched at `N(M_i, S_ii)`, which gives `E[y]`, `Cov[y]` and
//! `C = S_ii⁻¹ Cov[z_i, y]`. Its covariance with every earlier entry `j` is
//! `Cov[z_j, y] = S_ji C` (exact when `z` is jointly Gaussian, where the
//! regression of `z_j` on `z_i` is linear; PILCO's approximation otherwise).
//! The blocks are
//!
//! 1. the angle features of [`TrigAugment`](crate::squash::TrigAugment)
//!    (`gTrig`), if the plant has angles;
//! 2. the controller at the policy inputs `z[poli]`, so that without angles
//!    `(x, u) ~ N([m; M_u], [[S, S C], [(S C)ᵀ, S_u]])`;
//! 3. the dynamics model at `z[dyni] ++ u`.
//!
//! The next state is `x_{t+1,d} = f_d` for a direct target (the GP predicts
//! the next state; with an identity or linear prior mean this is our
//! default) or `x_{t,d} + f_d` for a difference target (PILCO's `difi`, a
//! zero-mean GP on `Δx`), i.e. `m_{t+1} = P E[z]`, `S_{t+1} = P Cov[z] Pᵀ`,
//! which adds `Cov[x_t, Δ] + Cov[x_t, Δ]ᵀ` through the joint Gaussian.
//!
//! # Derivatives
//!
//! Forward mode. Every entry of the joint carries its derivatives (its
//! *tangent*) with respect to `K` seed parameters; each block maps the
//! tangents of its inputs to those of its outputs with its local Jacobians,
//! and the cross-covariance tangent is `d(S_ji C) = dS_ji C + S_ji dC`.
//!
//! * Seeding with `(m, vec S, θ)` gives PILCO's one-step Jacobians
//!   `dM/dm, dM/dS, dS/dm, dS/dS, dM/dθ, dS/dθ` ([`Propagator::step`]).
//! * Seeding with `(dm_t/dθ, dS_t/dθ)` and adding the controller's direct
//!   `∂/∂θ` carries the policy gradient along the horizon
//!   ([`Propagator::value`]), the recursion of `value.m`,
//!   `dm_{t+1}/dθ = ∂m_{t+1}/∂m_t · dm_t/dθ + ∂m_{t+1}/∂S_t · dS_t/dθ + ∂m_{t+1}/∂θ`,
//!   without forming the `D² x D²` one-step Jacobians.
//! * [`Propagator::step_tangent`] exposes the step for any seed (a later
//!   reverse-mode gradient can use it as its oracle).
//!
//! Covariance tangents are stored over the full column-major `vec` with
//! rows `(a, b)` and `(b, a)` equal; Jacobians with respect to a covariance
//! are symmetrised, as everywhere in the crate (see the crate docs).
//!
//! # The objective
//!
//! `J(θ) = Σ_t γ^t E[c(x_t)]` over the states chosen by [`CostedStates`]
//! (PILCO MATLAB: `t = 1..=H`; nrontsis/PILCO: `t = 0..H`; DESIGN.md:
//! `t = 0..=H`), and
//! `dJ/dθ = Σ_t γ^t (∂E[c]/∂m · dm_t/dθ + ⟨∂E[c]/∂S, dS_t/dθ⟩)`.
//! [`AugmentedCost`] costs the angle-augmented state (PILCO's
//! `loss_pendulum` and friends).
//!
//! # Layout
//!
//! * this module: [`PropagateError`] and the [`Dynamics`] trait;
//! * `plant`: [`PlantSpec`] and the checked [`PlantStructure`];
//! * `joint`: the joint Gaussian over `z` with forward tangents, appended
//!   block by block;
//! * `forward`: the [`Propagator`]: one step ([`Propagator::step`],
//!   [`Propagator::step_tangent`]) and the objective with its
//!   forward-mode gradient ([`Propagator::value`]), and their result types;
//! * `augmented_cost`: [`AugmentedCost`];
//! * `checks`: the shape and finiteness checks of states and blocks, shared
//!   with the reverse sweep of [`crate::adjoint`].

mod augmented_cost;
pub(crate) mod checks;
mod forward;
pub(crate) mod joint;
mod plant;

use faer::MatRef;

use crate::controller::ControllerError;
use crate::cost::CostError;
use crate::gp::{
    moment_match, moment_match_with_cache_threads, DynamicsModel, GpError, GpModel, GpParts,
    MomentCache, MomentOptions, Moments, SparseGpModel, VarianceKind,
};
use crate::squash::SquashError;

pub use augmented_cost::AugmentedCost;
pub use forward::{
    CostedStates, Horizon, Prediction, Propagator, StateTangent, Step, StepJacobians, TangentStep,
};
pub use plant::{PlantSpec, PlantStructure};

/// What went wrong while propagating a state distribution or costing it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PropagateError {
    /// The plant structure is inconsistent (an index out of range or repeated).
    #[error("invalid plant structure: {0}")]
    Structure(String),
    /// The sizes of the parts (state, controller, dynamics, cost) do not agree.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A NaN or an infinity in an input or an intermediate result.
    #[error("non-finite value in {0}")]
    NonFinite(String),
    /// Horizon or discount options are invalid.
    #[error("invalid options: {0}")]
    InvalidOptions(String),
    /// The controller failed.
    #[error("controller failed: {0}")]
    Controller(#[from] ControllerError),
    /// The dynamics model failed (e.g. an input covariance that is not positive definite).
    #[error("dynamics model failed: {0}")]
    Dynamics(#[from] GpError),
    /// The cost failed.
    #[error("cost failed: {0}")]
    Cost(#[from] CostError),
    /// The angle augmentation failed.
    #[error("angle augmentation failed: {0}")]
    Trig(#[from] SquashError),
    /// A failure while costing `x_step` or propagating it to `x_{step+1}`.
    #[error("at time step {step}: {source}")]
    AtStep {
        /// The time step `t` of the state being costed or propagated.
        step: usize,
        /// What failed.
        source: Box<PropagateError>,
    },
}

impl PropagateError {
    pub(crate) fn at(step: usize, err: PropagateError) -> Self {
        PropagateError::AtStep {
            step,
            source: Box::new(err),
        }
    }
}

// ---------------------------------------------------------------------------
// Dynamics models
// ---------------------------------------------------------------------------

/// A dynamics model moment matched at a Gaussian input, with derivatives
/// with respect to the input mean and covariance: what propagation needs.
///
/// The output is the model's latent prediction (no observation noise): the
/// next state for a direct target, its change for a difference target.
pub trait Dynamics {
    /// Input dimension (the selected state entries, then the action).
    fn input_dim(&self) -> usize;
    /// Output dimension (the state dimension).
    fn output_dim(&self) -> usize;
    /// Moments at `N(mean, cov)`; `derivs` is filled when `derivatives`.
    fn moments(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<Moments, GpError>;

    /// Moments at `N(mean, cov)` for a reverse (adjoint) sweep: either the
    /// moments with a [`MomentCache`] (no forward Jacobians), or, by
    /// default, the moments with their forward Jacobians and no cache, whose
    /// transposes the sweep then applies.
    fn moments_with_cache(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
    ) -> Result<(Moments, Option<MomentCache>), GpError> {
        Ok((self.moments(mean, cov, true)?, None))
    }

    /// [`Self::moments_with_cache`] allowed to use up to `threads` threads
    /// (the default ignores the hint). The result must not depend on
    /// `threads`.
    fn moments_with_cache_threads(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        threads: usize,
    ) -> Result<(Moments, Option<MomentCache>), GpError> {
        let _ = threads;
        self.moments_with_cache(mean, cov)
    }
}

/// [`Dynamics::moments`] of a GP given by its parts, with the full
/// variance (PILCO's `gp0d` for the full GP, `gp1d` for the sparse one).
fn parts_moments(
    parts: &GpParts<'_>,
    mean: &[f64],
    cov: MatRef<'_, f64>,
    derivatives: bool,
) -> Result<Moments, GpError> {
    let opts = MomentOptions {
        variance: VarianceKind::Full,
        derivatives,
    };
    moment_match(parts, mean, cov, opts)
}

/// [`Dynamics::moments_with_cache_threads`] of a GP given by its parts:
/// the output pairs on `threads` scoped threads
/// ([`moment_match_with_cache_threads`]).
fn parts_moments_with_cache(
    parts: &GpParts<'_>,
    mean: &[f64],
    cov: MatRef<'_, f64>,
    threads: usize,
) -> Result<(Moments, Option<MomentCache>), GpError> {
    let opts = MomentOptions {
        variance: VarianceKind::Full,
        derivatives: false,
    };
    let (m, cache) = moment_match_with_cache_threads(parts, mean, cov, opts, threads)?;
    Ok((m, Some(cache)))
}

/// The [`Dynamics`] of a model whose moments are those of its
/// [`GpParts`] with the full variance.
macro_rules! dynamics_from_parts {
    ($model:ty) => {
        impl Dynamics for $model {
            fn input_dim(&self) -> usize {
                <$model>::input_dim(self)
            }
            fn output_dim(&self) -> usize {
                <$model>::output_dim(self)
            }
            fn moments(
                &self,
                mean: &[f64],
                cov: MatRef<'_, f64>,
                derivatives: bool,
            ) -> Result<Moments, GpError> {
                parts_moments(&self.parts(), mean, cov, derivatives)
            }
            fn moments_with_cache(
                &self,
                mean: &[f64],
                cov: MatRef<'_, f64>,
            ) -> Result<(Moments, Option<MomentCache>), GpError> {
                parts_moments_with_cache(&self.parts(), mean, cov, 1)
            }
            fn moments_with_cache_threads(
                &self,
                mean: &[f64],
                cov: MatRef<'_, f64>,
                threads: usize,
            ) -> Result<(Moments, Option<MomentCache>), GpError> {
                parts_moments_with_cache(&self.parts(), mean, cov, threads)
            }
        }
    };
}

// A [`GpModel`] predicts with the full variance (PILCO's `gp0d`), a
// [`SparseGpModel`] with FITC's (PILCO's `gp1d`), a [`DynamicsModel`] with
// whichever it holds: the same moment-matching code on each one's parts.
dynamics_from_parts!(GpModel);
dynamics_from_parts!(SparseGpModel);
dynamics_from_parts!(DynamicsModel);

impl<T: Dynamics + ?Sized> Dynamics for &T {
    fn input_dim(&self) -> usize {
        (**self).input_dim()
    }
    fn output_dim(&self) -> usize {
        (**self).output_dim()
    }
    fn moments(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<Moments, GpError> {
        (**self).moments(mean, cov, derivatives)
    }
    fn moments_with_cache(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
    ) -> Result<(Moments, Option<MomentCache>), GpError> {
        (**self).moments_with_cache(mean, cov)
    }
    fn moments_with_cache_threads(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        threads: usize,
    ) -> Result<(Moments, Option<MomentCache>), GpError> {
        (**self).moments_with_cache_threads(mean, cov, threads)
    }
}
