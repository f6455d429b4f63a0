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
//! 1. the angle features of [`TrigAugment`] (`gTrig`), if the plant has angles;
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

use faer::linalg::matmul::matmul;
use faer::{Accum, Col, ColRef, Mat, MatRef, Par};

use crate::controller::{Controller, ControllerError};
use crate::cost::{Cost, CostError, CostMoments};
use crate::gp::{
    moment_match, moment_match_with_cache, moment_match_with_cache_threads, GaussianInput, GpError,
    GpModel, MomentCache, MomentOptions, Moments, VarianceKind,
};
use crate::linalg::vec_index;
use crate::squash::{SquashError, SquashMoments, TrigAugment};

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

/// A [`GpModel`] predicts with the full variance (PILCO's `gp0d`).
impl Dynamics for GpModel {
    fn input_dim(&self) -> usize {
        GpModel::input_dim(self)
    }
    fn output_dim(&self) -> usize {
        GpModel::output_dim(self)
    }
    fn moments(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<Moments, GpError> {
        let opts = MomentOptions {
            variance: VarianceKind::Full,
            derivatives,
        };
        moment_match(&self.parts(), mean, cov, opts)
    }
    fn moments_with_cache(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
    ) -> Result<(Moments, Option<MomentCache>), GpError> {
        let opts = MomentOptions {
            variance: VarianceKind::Full,
            derivatives: false,
        };
        let (m, cache) = moment_match_with_cache(&self.parts(), mean, cov, opts)?;
        Ok((m, Some(cache)))
    }
    /// Over output pairs on `threads` scoped threads
    /// ([`moment_match_with_cache_threads`]).
    fn moments_with_cache_threads(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        threads: usize,
    ) -> Result<(Moments, Option<MomentCache>), GpError> {
        let opts = MomentOptions {
            variance: VarianceKind::Full,
            derivatives: false,
        };
        let (m, cache) = moment_match_with_cache_threads(&self.parts(), mean, cov, opts, threads)?;
        Ok((m, Some(cache)))
    }
}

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

// ---------------------------------------------------------------------------
// Plant structure
// ---------------------------------------------------------------------------

/// The unchecked description of a plant, as PILCO's `plant` struct
/// (indices 0-based). [`PlantStructure::new`] checks it.
///
/// The *augmented state* is `[x, sin x_{a_1}, cos x_{a_1}, sin x_{a_2}, ...]`
/// (length `D + 2A` for `A` angles), the order of `propagated.m`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlantSpec {
    /// State coordinates that are angles (`angi`); each is augmented with
    /// its sine and cosine.
    pub angles: Vec<usize>,
    /// Entries of the augmented state the controller sees (`poli`);
    /// `None` means the state `x` itself.
    pub policy_inputs: Option<Vec<usize>>,
    /// Entries of the augmented state the dynamics model sees, to which the
    /// action is appended (`dyni`); `None` means the state `x` itself.
    pub dynamics_inputs: Option<Vec<usize>>,
    /// State coordinates whose model output is a change,
    /// `x_{t+1,d} = x_{t,d} + f_d` (`difi`); the others are direct,
    /// `x_{t+1,d} = f_d`.
    pub difference_targets: Vec<usize>,
}

/// A checked plant structure: how the state, the controller and the
/// dynamics model are wired (see [`PlantSpec`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PlantStructure {
    state_dim: usize,
    angles: Vec<usize>,
    trig: Option<TrigAugment>,
    policy_inputs: Vec<usize>,
    dynamics_inputs: Vec<usize>,
    difference: Vec<bool>,
}

fn check_indices(what: &str, idx: &[usize], dim: usize) -> Result<(), PropagateError> {
    for (p, &i) in idx.iter().enumerate() {
        if i >= dim {
            return Err(PropagateError::Structure(format!(
                "{what}: index {i} is out of range for dimension {dim}"
            )));
        }
        if idx[..p].contains(&i) {
            return Err(PropagateError::Structure(format!(
                "{what}: index {i} appears twice"
            )));
        }
    }
    Ok(())
}

impl PlantStructure {
    /// Check `spec` for a state of dimension `state_dim`: indices in range
    /// and distinct, a non-empty policy input.
    pub fn new(state_dim: usize, spec: PlantSpec) -> Result<Self, PropagateError> {
        if state_dim == 0 {
            return Err(PropagateError::Structure(
                "the state dimension is zero".into(),
            ));
        }
        check_indices("angles", &spec.angles, state_dim)?;
        let aug = state_dim + 2 * spec.angles.len();
        let policy_inputs = spec
            .policy_inputs
            .unwrap_or_else(|| (0..state_dim).collect());
        if policy_inputs.is_empty() {
            return Err(PropagateError::Structure(
                "the controller sees no input".into(),
            ));
        }
        check_indices("policy inputs", &policy_inputs, aug)?;
        let dynamics_inputs = spec
            .dynamics_inputs
            .unwrap_or_else(|| (0..state_dim).collect());
        check_indices("dynamics inputs", &dynamics_inputs, aug)?;
        check_indices("difference targets", &spec.difference_targets, state_dim)?;
        let mut difference = vec![false; state_dim];
        for &d in &spec.difference_targets {
            difference[d] = true;
        }
        let trig = if spec.angles.is_empty() {
            None
        } else {
            Some(TrigAugment::new(
                state_dim,
                spec.angles.clone(),
                vec![1.0; spec.angles.len()],
            )?)
        };
        Ok(Self {
            state_dim,
            angles: spec.angles,
            trig,
            policy_inputs,
            dynamics_inputs,
            difference,
        })
    }

    /// No angles; controller and model see the state; the model predicts
    /// the next state directly (our default, for an identity or linear
    /// prior mean).
    pub fn direct(state_dim: usize) -> Result<Self, PropagateError> {
        Self::new(state_dim, PlantSpec::default())
    }

    /// As [`PlantStructure::direct`], but the model predicts the change of
    /// every state coordinate (PILCO's `difi = 1:D` with a zero-mean GP).
    pub fn differences(state_dim: usize) -> Result<Self, PropagateError> {
        Self::new(
            state_dim,
            PlantSpec {
                difference_targets: (0..state_dim).collect(),
                ..PlantSpec::default()
            },
        )
    }

    /// State dimension `D`.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }
    /// Angle coordinates.
    pub fn angles(&self) -> &[usize] {
        &self.angles
    }
    /// Length of the augmented state, `D + 2A`.
    pub fn augmented_dim(&self) -> usize {
        self.state_dim + 2 * self.angles.len()
    }
    /// Entries of the augmented state the controller sees.
    pub fn policy_inputs(&self) -> &[usize] {
        &self.policy_inputs
    }
    /// Entries of the augmented state the dynamics model sees (before the action).
    pub fn dynamics_inputs(&self) -> &[usize] {
        &self.dynamics_inputs
    }
    /// Whether the model output of state coordinate `d` is a change.
    pub fn is_difference(&self, d: usize) -> bool {
        self.difference.get(d).copied().unwrap_or(false)
    }
    /// The angle augmentation, if the plant has angles.
    pub(crate) fn trig(&self) -> Option<&TrigAugment> {
        self.trig.as_ref()
    }
    /// The difference-target coordinates.
    pub fn difference_targets(&self) -> Vec<usize> {
        (0..self.state_dim)
            .filter(|&d| self.difference[d])
            .collect()
    }

    fn check_state_len(&self, x: &[f64]) -> Result<(), PropagateError> {
        if x.len() != self.state_dim {
            return Err(PropagateError::Dimension(format!(
                "state of length {} for D = {}",
                x.len(),
                self.state_dim
            )));
        }
        Ok(())
    }

    /// The augmented state `[x, sin, cos, ...]` of a deterministic state.
    pub fn augment(&self, x: &[f64]) -> Result<Vec<f64>, PropagateError> {
        self.check_state_len(x)?;
        let mut z = x.to_vec();
        if let Some(trig) = &self.trig {
            let f = trig.apply(ColRef::from_slice(x))?;
            z.extend((0..f.nrows()).map(|i| f[i]));
        }
        Ok(z)
    }

    /// What the controller sees of a deterministic state.
    pub fn policy_input(&self, x: &[f64]) -> Result<Vec<f64>, PropagateError> {
        let z = self.augment(x)?;
        Ok(self.policy_inputs.iter().map(|&i| z[i]).collect())
    }

    /// The dynamics model's input for a deterministic state and action.
    pub fn dynamics_input(&self, x: &[f64], u: &[f64]) -> Result<Vec<f64>, PropagateError> {
        let z = self.augment(x)?;
        let mut v: Vec<f64> = self.dynamics_inputs.iter().map(|&i| z[i]).collect();
        v.extend_from_slice(u);
        Ok(v)
    }

    /// The model's training target for a transition `x -> x_next`:
    /// `x_next - x` on difference coordinates, `x_next` elsewhere.
    pub fn training_target(&self, x: &[f64], x_next: &[f64]) -> Result<Vec<f64>, PropagateError> {
        self.check_state_len(x)?;
        self.check_state_len(x_next)?;
        Ok((0..self.state_dim)
            .map(|d| {
                if self.difference[d] {
                    x_next[d] - x[d]
                } else {
                    x_next[d]
                }
            })
            .collect())
    }

    /// The next state from a deterministic model output `f`.
    pub fn next_state(&self, x: &[f64], f: &[f64]) -> Result<Vec<f64>, PropagateError> {
        self.check_state_len(x)?;
        self.check_state_len(f)?;
        Ok((0..self.state_dim)
            .map(|d| {
                if self.difference[d] {
                    x[d] + f[d]
                } else {
                    f[d]
                }
            })
            .collect())
    }
}

// ---------------------------------------------------------------------------
// The joint Gaussian with forward tangents
// ---------------------------------------------------------------------------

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
struct ParamJac<'a> {
    offset: usize,
    dm: MatRef<'a, f64>,
    ds: MatRef<'a, f64>,
    dc: MatRef<'a, f64>,
}

/// Local Jacobians of a block with respect to its input mean and covariance.
struct BlockJac<'a> {
    dm_dm: MatRef<'a, f64>,
    dm_ds: MatRef<'a, f64>,
    ds_dm: MatRef<'a, f64>,
    ds_ds: MatRef<'a, f64>,
    dc_dm: MatRef<'a, f64>,
    dc_ds: MatRef<'a, f64>,
    params: Option<ParamJac<'a>>,
}

/// A moment-matched block `y = g(z_i)`: mean, covariance, `C = S_ii⁻¹ Cov[z_i, y]`.
struct Block<'a> {
    what: &'static str,
    mean: Vec<f64>,
    cov: MatRef<'a, f64>,
    c: MatRef<'a, f64>,
    jac: Option<BlockJac<'a>>,
}

impl<'a> Block<'a> {
    fn from_squash(what: &'static str, sm: &'a SquashMoments, derivatives: bool) -> Self {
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

fn check_shape(
    what: &str,
    name: &str,
    m: MatRef<'_, f64>,
    rows: usize,
    cols: usize,
) -> Result<(), PropagateError> {
    if m.nrows() != rows || m.ncols() != cols {
        return Err(PropagateError::Dimension(format!(
            "{what}: {name} is {}x{}, expected {rows}x{cols}",
            m.nrows(),
            m.ncols()
        )));
    }
    Ok(())
}

fn check_finite_mat(what: &str, name: &str, m: MatRef<'_, f64>) -> Result<(), PropagateError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(PropagateError::NonFinite(format!(
                    "{what}: {name}[{i}, {j}] = {}",
                    m[(i, j)]
                )));
            }
        }
    }
    Ok(())
}

/// Tangents of the joint: `d E[z] / dθ` (`N x K`) and `d vec Cov[z] / dθ` (`N² x K`).
struct Tangents {
    k: usize,
    dmean: Mat<f64>,
    dcov: Mat<f64>,
}

/// A Gaussian over a vector that grows block by block (capacity `cap`).
struct Joint {
    cap: usize,
    len: usize,
    mean: Vec<f64>,
    cov: Mat<f64>,
    tan: Option<Tangents>,
}

impl Joint {
    /// Start from `N(m, s)`; `seed` holds `dm/dθ` (`d x K`) and `d vec(s)/dθ` (`d² x K`).
    fn new(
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

    fn gather(&self, idx: &[usize]) -> (Vec<f64>, Mat<f64>) {
        let mean = idx.iter().map(|&i| self.mean[i]).collect();
        let cov = Mat::from_fn(idx.len(), idx.len(), |a, b| self.cov[(idx[a], idx[b])]);
        (mean, cov)
    }

    /// Append the block `y = g(z[inputs])` with its cross-covariances and tangents.
    fn append(&mut self, inputs: &[usize], block: &Block<'_>) -> Result<(), PropagateError> {
        let what = block.what;
        let ni = inputs.len();
        let nk = block.mean.len();
        let off = self.len;
        let cap = self.cap;
        if off + nk > cap {
            return Err(PropagateError::Dimension(format!(
                "{what}: {nk} outputs do not fit the joint of size {cap} at {off}"
            )));
        }
        check_shape(what, "covariance", block.cov, nk, nk)?;
        check_shape(what, "C", block.c, ni, nk)?;
        if let Some(b) = block.mean.iter().position(|v| !v.is_finite()) {
            return Err(PropagateError::NonFinite(format!(
                "{what}: mean[{b}] = {}",
                block.mean[b]
            )));
        }
        check_finite_mat(what, "covariance", block.cov)?;
        check_finite_mat(what, "C", block.c)?;

        for (b, &v) in block.mean.iter().enumerate() {
            self.mean[off + b] = v;
        }
        for b in 0..nk {
            for a in 0..nk {
                self.cov[(off + a, off + b)] = 0.5 * (block.cov[(a, b)] + block.cov[(b, a)]);
            }
        }
        for b in 0..nk {
            for j in 0..off {
                let mut v = 0.0;
                for (a, &ia) in inputs.iter().enumerate() {
                    v += self.cov[(j, ia)] * block.c[(a, b)];
                }
                self.cov[(j, off + b)] = v;
                self.cov[(off + b, j)] = v;
            }
        }

        if let Some(t) = &mut self.tan {
            let jac = block.jac.as_ref().ok_or_else(|| {
                PropagateError::Dimension(format!("{what}: derivatives were not returned"))
            })?;
            check_shape(what, "dM/dm", jac.dm_dm, nk, ni)?;
            check_shape(what, "dM/ds", jac.dm_ds, nk, ni * ni)?;
            check_shape(what, "dS/dm", jac.ds_dm, nk * nk, ni)?;
            check_shape(what, "dS/ds", jac.ds_ds, nk * nk, ni * ni)?;
            check_shape(what, "dC/dm", jac.dc_dm, ni * nk, ni)?;
            check_shape(what, "dC/ds", jac.dc_ds, ni * nk, ni * ni)?;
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
                check_shape(what, "dM/dp", p.dm, nk, np)?;
                check_shape(what, "dS/dp", p.ds, nk * nk, np)?;
                check_shape(what, "dC/dp", p.dc, ni * nk, np)?;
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

// ---------------------------------------------------------------------------
// Propagation
// ---------------------------------------------------------------------------

/// Derivatives of a state distribution `N(m, S)` (dimension `D`) with
/// respect to `K` parameters.
#[derive(Debug, Clone)]
pub struct StateTangent {
    /// `dm/dθ`, `D x K`.
    pub dm: Mat<f64>,
    /// `d vec(S)/dθ`, `D² x K`, rows `(a, b)` and `(b, a)` equal.
    pub ds: Mat<f64>,
}

impl StateTangent {
    /// Zero derivatives of a `D`-dimensional state with respect to `K` parameters.
    pub fn zeros(d: usize, k: usize) -> Self {
        Self {
            dm: Mat::zeros(d, k),
            ds: Mat::zeros(d * d, k),
        }
    }
}

/// PILCO's one-step Jacobians (`propagated.m`), all symmetrised: rows over
/// `vec(S_{t+1})` and columns over `vec(S_t)`.
#[derive(Debug, Clone)]
pub struct StepJacobians {
    /// `dm_{t+1}/dm_t`, `D x D`.
    pub dm_dm: Mat<f64>,
    /// `dm_{t+1}/dS_t`, `D x D²`.
    pub dm_ds: Mat<f64>,
    /// `dS_{t+1}/dm_t`, `D² x D`.
    pub ds_dm: Mat<f64>,
    /// `dS_{t+1}/dS_t`, `D² x D²`.
    pub ds_ds: Mat<f64>,
    /// `dm_{t+1}/dθ` (direct, at fixed `m_t`, `S_t`), `D x P`.
    pub dm_dp: Mat<f64>,
    /// `dS_{t+1}/dθ` (direct), `D² x P`.
    pub ds_dp: Mat<f64>,
}

/// The next-state distribution of one step.
#[derive(Debug, Clone)]
pub struct Step {
    /// `m_{t+1}`.
    pub mean: Vec<f64>,
    /// `S_{t+1}`, symmetric.
    pub cov: Mat<f64>,
    /// One-step Jacobians, if requested.
    pub jacobians: Option<StepJacobians>,
}

/// The next state with its tangent (see [`Propagator::step_tangent`]).
#[derive(Debug, Clone)]
pub struct TangentStep {
    /// `m_{t+1}`.
    pub mean: Vec<f64>,
    /// `S_{t+1}`.
    pub cov: Mat<f64>,
    /// Derivatives of `(m_{t+1}, S_{t+1})` with respect to the seed parameters.
    pub tangent: StateTangent,
}

/// Which states of `x_0 .. x_H` are costed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum CostedStates {
    /// `t = 1..=H`: the state after each propagation, `x_0` not costed
    /// (PILCO MATLAB `value.m`).
    Propagated,
    /// `t = 0..H`: each state before it is propagated, `x_H` not costed
    /// (nrontsis/PILCO).
    BeforePropagation,
    /// `t = 0..=H`: all `H + 1` states (DESIGN.md).
    All,
}

impl CostedStates {
    /// Whether `x_t` is costed for a horizon of `h` steps.
    pub fn includes(self, t: usize, h: usize) -> bool {
        match self {
            CostedStates::Propagated => t >= 1 && t <= h,
            CostedStates::BeforePropagation => t < h,
            CostedStates::All => t <= h,
        }
    }
}

/// Horizon and costing convention of the objective
/// `J = Σ_t γ^t E[c(x_t)]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Horizon {
    /// Number of propagation steps `H`.
    pub steps: usize,
    /// Which states are costed.
    pub costed: CostedStates,
    /// Discount `γ` in `(0, 1]` (PILCO's `cost.gamma`); state `x_t` is weighted `γ^t`.
    pub discount: f64,
}

impl Horizon {
    /// `H` steps, every state `x_0 .. x_H` costed, no discount.
    pub fn new(steps: usize) -> Self {
        Self {
            steps,
            costed: CostedStates::All,
            discount: 1.0,
        }
    }

    /// Check the discount.
    pub fn validate(&self) -> Result<(), PropagateError> {
        if !(self.discount > 0.0 && self.discount <= 1.0) {
            return Err(PropagateError::InvalidOptions(format!(
                "discount must be in (0, 1], got {}",
                self.discount
            )));
        }
        Ok(())
    }
}

/// The predicted trajectory and the objective.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// `J = Σ_t γ^t E[c(x_t)]`.
    pub value: f64,
    /// `dJ/dθ`, if requested (length `P`).
    pub gradient: Option<Vec<f64>>,
    /// `m_0 .. m_H`.
    pub means: Vec<Vec<f64>>,
    /// `S_0 .. S_H`.
    pub covs: Vec<Mat<f64>>,
    /// Undiscounted `E[c(x_t)]` for `t = 0..=H`; `None` where not costed.
    pub expected_costs: Vec<Option<f64>>,
}

/// Propagates state distributions through a controller and a dynamics
/// model wired by a [`PlantStructure`]; sizes are checked once, at
/// construction.
pub struct Propagator<'a, Dy: ?Sized, Ct: ?Sized> {
    structure: &'a PlantStructure,
    dynamics: &'a Dy,
    controller: &'a Ct,
    action_dim: usize,
    num_params: usize,
    threads: usize,
}

impl<Dy: ?Sized, Ct: ?Sized> std::fmt::Debug for Propagator<'_, Dy, Ct> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Propagator")
            .field("structure", self.structure)
            .field("action_dim", &self.action_dim)
            .field("num_params", &self.num_params)
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

pub(crate) fn check_state(d: usize, m: &[f64], s: MatRef<'_, f64>) -> Result<(), PropagateError> {
    if m.len() != d || s.nrows() != d || s.ncols() != d {
        return Err(PropagateError::Dimension(format!(
            "state distribution of mean length {} and covariance {}x{} for D = {d}",
            m.len(),
            s.nrows(),
            s.ncols()
        )));
    }
    if let Some(i) = m.iter().position(|v| !v.is_finite()) {
        return Err(PropagateError::NonFinite(format!(
            "state mean[{i}] = {}",
            m[i]
        )));
    }
    check_finite_mat("state", "covariance", s)
}

/// The symmetrised identity seed of `(m, vec S)` followed by `p` parameter columns.
fn local_seed(d: usize, p: usize) -> (Mat<f64>, Mat<f64>) {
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

impl<'a, Dy, Ct> Propagator<'a, Dy, Ct>
where
    Dy: Dynamics + ?Sized,
    Ct: Controller + ?Sized,
{
    /// Wire `controller` and `dynamics` by `structure`: the controller must
    /// take `poli.len()` inputs, the model `dyni.len() + F` inputs and
    /// predict `D` outputs.
    pub fn new(
        structure: &'a PlantStructure,
        dynamics: &'a Dy,
        controller: &'a Ct,
    ) -> Result<Self, PropagateError> {
        let d = structure.state_dim;
        if controller.state_dim() != structure.policy_inputs.len() {
            return Err(PropagateError::Dimension(format!(
                "the controller takes {} inputs, the plant gives it {}",
                controller.state_dim(),
                structure.policy_inputs.len()
            )));
        }
        let f = controller.action_dim();
        if f == 0 {
            return Err(PropagateError::Dimension(
                "the controller has no outputs".into(),
            ));
        }
        let din = structure.dynamics_inputs.len() + f;
        if dynamics.input_dim() != din {
            return Err(PropagateError::Dimension(format!(
                "the dynamics model takes {} inputs, the plant gives it {} ({} state entries + {f} actions)",
                dynamics.input_dim(),
                din,
                structure.dynamics_inputs.len()
            )));
        }
        if dynamics.output_dim() != d {
            return Err(PropagateError::Dimension(format!(
                "the dynamics model predicts {} outputs for a state of dimension {d}",
                dynamics.output_dim()
            )));
        }
        Ok(Self {
            structure,
            dynamics,
            controller,
            action_dim: f,
            num_params: controller.num_params(),
            threads: 1,
        })
    }

    /// Let the reverse sweep ([`Propagator::value_adjoint`]) spread each
    /// dynamics-model call over up to `threads` threads
    /// ([`Dynamics::moments_with_cache_threads`]; 0 and 1 mean none, the
    /// default). The result does not depend on the thread count. Forward
    /// mode ignores it.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The thread count of [`Self::with_threads`].
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The plant structure.
    pub fn structure(&self) -> &PlantStructure {
        self.structure
    }

    /// Number of controller parameters `P`.
    pub fn num_params(&self) -> usize {
        self.num_params
    }

    /// The dynamics model.
    pub(crate) fn dynamics(&self) -> &'a Dy {
        self.dynamics
    }

    /// The controller.
    pub(crate) fn controller(&self) -> &'a Ct {
        self.controller
    }

    /// Action dimension `F`.
    pub(crate) fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// One step from `N(m, s)`, with PILCO's one-step Jacobians if `jacobians`.
    pub fn step(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        jacobians: bool,
    ) -> Result<Step, PropagateError> {
        let d = self.structure.state_dim;
        if !jacobians {
            let (mean, cov, _) = self.propagate(m, s, None)?;
            return Ok(Step {
                mean,
                cov,
                jacobians: None,
            });
        }
        let p = self.num_params;
        let (sm, ss) = local_seed(d, p);
        let (mean, cov, tan) =
            self.propagate(m, s, Some((sm.as_ref(), ss.as_ref(), Some(d + d * d))))?;
        let tan = tan.ok_or_else(|| PropagateError::Dimension("no tangent returned".into()))?;
        let cols = |x: &Mat<f64>, from: usize, n: usize| x.as_ref().subcols(from, n).to_owned();
        let jac = StepJacobians {
            dm_dm: cols(&tan.dm, 0, d),
            dm_ds: cols(&tan.dm, d, d * d),
            ds_dm: cols(&tan.ds, 0, d),
            ds_ds: cols(&tan.ds, d, d * d),
            dm_dp: cols(&tan.dm, d + d * d, p),
            ds_dp: cols(&tan.ds, d + d * d, p),
        };
        Ok(Step {
            mean,
            cov,
            jacobians: Some(jac),
        })
    }

    /// One step from `N(m, s)` whose derivatives with respect to `K`
    /// parameters are `tangent`; the controller's direct parameter
    /// derivatives are added into tangent columns
    /// `param_offset..param_offset + P` when `param_offset` is given.
    pub fn step_tangent(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        tangent: &StateTangent,
        param_offset: Option<usize>,
    ) -> Result<TangentStep, PropagateError> {
        let d = self.structure.state_dim;
        let k = tangent.dm.ncols();
        if tangent.dm.nrows() != d || tangent.ds.nrows() != d * d || tangent.ds.ncols() != k {
            return Err(PropagateError::Dimension(format!(
                "tangent of sizes {}x{} and {}x{} for D = {d}",
                tangent.dm.nrows(),
                tangent.dm.ncols(),
                tangent.ds.nrows(),
                tangent.ds.ncols()
            )));
        }
        let (mean, cov, tan) = self.propagate(
            m,
            s,
            Some((tangent.dm.as_ref(), tangent.ds.as_ref(), param_offset)),
        )?;
        let tangent = tan.ok_or_else(|| PropagateError::Dimension("no tangent returned".into()))?;
        Ok(TangentStep { mean, cov, tangent })
    }

    /// The core of one step; `seed = (dm, ds, param_offset)`.
    #[allow(clippy::type_complexity)]
    fn propagate(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        seed: Option<(MatRef<'_, f64>, MatRef<'_, f64>, Option<usize>)>,
    ) -> Result<(Vec<f64>, Mat<f64>, Option<StateTangent>), PropagateError> {
        let st = self.structure;
        let d0 = st.state_dim;
        check_state(d0, m, s)?;
        let d1 = st.augmented_dim();
        let d2 = d1 + self.action_dim;
        let cap = d2 + d0;
        let derivs = seed.is_some();
        let param_offset = seed.and_then(|(_, _, p)| p);
        let mut joint = Joint::new(cap, m, s, seed.map(|(dm, ds, _)| (dm, ds)));

        // 1. Angles -> [sin, cos] (gTrig).
        if let Some(trig) = &st.trig {
            let sm = trig.moments(ColRef::from_slice(m), s)?;
            let inputs: Vec<usize> = (0..d0).collect();
            joint.append(
                &inputs,
                &Block::from_squash("angle augmentation", &sm, derivs),
            )?;
        }

        // 2. The controller at the policy inputs.
        let (pm, ps) = joint.gather(&st.policy_inputs);
        let cm = self.controller.moments(&pm, ps.as_ref(), derivs)?;
        let block = Block {
            what: "controller",
            mean: cm.mean.clone(),
            cov: cm.cov.as_ref(),
            c: cm.c.as_ref(),
            jac: cm.derivs.as_ref().map(|dv| BlockJac {
                dm_dm: dv.dm_dm.as_ref(),
                dm_ds: dv.dm_ds.as_ref(),
                ds_dm: dv.ds_dm.as_ref(),
                ds_ds: dv.ds_ds.as_ref(),
                dc_dm: dv.dc_dm.as_ref(),
                dc_ds: dv.dc_ds.as_ref(),
                params: param_offset.map(|offset| ParamJac {
                    offset,
                    dm: dv.dm_dp.as_ref(),
                    ds: dv.ds_dp.as_ref(),
                    dc: dv.dc_dp.as_ref(),
                }),
            }),
        };
        joint.append(&st.policy_inputs, &block)?;

        // 3. The dynamics model at [z[dyni], u].
        let gin: Vec<usize> = st.dynamics_inputs.iter().copied().chain(d1..d2).collect();
        let (gm, gs) = joint.gather(&gin);
        let mo = self.dynamics.moments(&gm, gs.as_ref(), derivs)?;
        let block = Block {
            what: "dynamics model",
            mean: mo.mean.clone(),
            cov: mo.cov.as_ref(),
            c: mo.v.as_ref(),
            jac: mo.derivs.as_ref().map(|dv| BlockJac {
                dm_dm: dv.dm_dmu.as_ref(),
                dm_ds: dv.dm_dsigma.as_ref(),
                ds_dm: dv.ds_dmu.as_ref(),
                ds_ds: dv.ds_dsigma.as_ref(),
                dc_dm: dv.dv_dmu.as_ref(),
                dc_ds: dv.dv_dsigma.as_ref(),
                params: None,
            }),
        };
        joint.append(&gin, &block)?;

        // 4. x_{t+1} = P z: f, plus x_t on difference coordinates.
        let src = |e: usize| -> ([usize; 2], usize) {
            if st.difference[e] {
                ([d2 + e, e], 2)
            } else {
                ([d2 + e, 0], 1)
            }
        };
        let mean: Vec<f64> = (0..d0)
            .map(|e| {
                let (ix, n) = src(e);
                ix[..n].iter().map(|&i| joint.mean[i]).sum()
            })
            .collect();
        let mut cov = Mat::<f64>::zeros(d0, d0);
        for b in 0..d0 {
            let (ib, nb) = src(b);
            for a in 0..d0 {
                let (ia, na) = src(a);
                let mut v = 0.0;
                for &i in &ia[..na] {
                    for &j in &ib[..nb] {
                        v += joint.cov[(i, j)];
                    }
                }
                cov[(a, b)] = v;
            }
        }
        crate::linalg::symmetrise(&mut cov);
        let tangent = joint.tan.as_ref().map(|t| {
            let k = t.k;
            let mut dm = Mat::<f64>::zeros(d0, k);
            let mut ds = Mat::<f64>::zeros(d0 * d0, k);
            for q in 0..k {
                for a in 0..d0 {
                    let (ia, na) = src(a);
                    dm[(a, q)] = ia[..na].iter().map(|&i| t.dmean[(i, q)]).sum();
                    for b in 0..=a {
                        let (ib, nb) = src(b);
                        let mut v = 0.0;
                        for &i in &ia[..na] {
                            for &j in &ib[..nb] {
                                v += 0.5
                                    * (t.dcov[(vec_index(i, j, cap), q)]
                                        + t.dcov[(vec_index(j, i, cap), q)]);
                            }
                        }
                        ds[(vec_index(a, b, d0), q)] = v;
                        ds[(vec_index(b, a, d0), q)] = v;
                    }
                }
            }
            StateTangent { dm, ds }
        });
        Ok((mean, cov, tangent))
    }

    /// Predict `x_0 .. x_H` from `initial` and evaluate
    /// `J = Σ_t γ^t E[c(x_t)]`, with `dJ/dθ` if `gradient`.
    pub fn value<C: Cost + ?Sized>(
        &self,
        initial: &GaussianInput,
        horizon: &Horizon,
        cost: &C,
        gradient: bool,
    ) -> Result<Prediction, PropagateError> {
        horizon.validate()?;
        let d = self.structure.state_dim;
        if cost.dim() != d {
            return Err(PropagateError::Dimension(format!(
                "the cost is on {} dimensions, the state has {d}",
                cost.dim()
            )));
        }
        check_state(d, &initial.mean, initial.cov.as_ref())?;
        let h = horizon.steps;
        let p = self.num_params;
        let mut m = initial.mean.clone();
        let mut s = initial.cov.clone();
        let mut tan = gradient.then(|| StateTangent::zeros(d, p));
        let mut value = 0.0;
        let mut grad = vec![0.0; p];
        let mut means = Vec::with_capacity(h + 1);
        let mut covs = Vec::with_capacity(h + 1);
        let mut expected_costs = Vec::with_capacity(h + 1);
        let mut weight = 1.0;
        for t in 0..=h {
            if horizon.costed.includes(t, h) {
                let cm = cost
                    .expected(ColRef::from_slice(&m), s.as_ref())
                    .map_err(|e| PropagateError::at(t, e.into()))?;
                if !cm.mean.is_finite() {
                    return Err(PropagateError::at(
                        t,
                        PropagateError::NonFinite(format!("expected cost {}", cm.mean)),
                    ));
                }
                value += weight * cm.mean;
                if let Some(tn) = &tan {
                    accumulate_cost_gradient(&cm, tn, weight, &mut grad);
                }
                expected_costs.push(Some(cm.mean));
            } else {
                expected_costs.push(None);
            }
            if t == h {
                means.push(m);
                covs.push(s);
                break;
            }
            let seed = tan
                .as_ref()
                .map(|tn| (tn.dm.as_ref(), tn.ds.as_ref(), Some(0)));
            let (m_next, s_next, tan_next) = self
                .propagate(&m, s.as_ref(), seed)
                .map_err(|e| PropagateError::at(t, e))?;
            means.push(std::mem::replace(&mut m, m_next));
            covs.push(std::mem::replace(&mut s, s_next));
            if gradient {
                tan = tan_next;
            }
            weight *= horizon.discount;
        }
        if let Some(q) = grad.iter().position(|g| !g.is_finite()) {
            return Err(PropagateError::NonFinite(format!(
                "gradient entry {q} = {}",
                grad[q]
            )));
        }
        Ok(Prediction {
            value,
            gradient: gradient.then_some(grad),
            means,
            covs,
            expected_costs,
        })
    }
}

/// `grad += w (∂E[c]/∂m · dm + ⟨∂E[c]/∂S, dS⟩)`.
fn accumulate_cost_gradient(cm: &CostMoments, tn: &StateTangent, w: f64, grad: &mut [f64]) {
    let d = tn.dm.nrows();
    for (q, g) in grad.iter_mut().enumerate() {
        let mut v = 0.0;
        for a in 0..d {
            v += cm.dmean_dm[a] * tn.dm[(a, q)];
        }
        for b in 0..d {
            for a in 0..d {
                v += cm.dmean_ds[(a, b)] * tn.ds[(vec_index(a, b, d), q)];
            }
        }
        *g += w * v;
    }
}

// ---------------------------------------------------------------------------
// Costs of the angle-augmented state
// ---------------------------------------------------------------------------

/// A cost of the angle-augmented state `[x, sin x_{a_1}, cos x_{a_1}, ...]`
/// seen as a cost of `x` (PILCO's `loss_pendulum`, `loss_cp`, ...: a
/// saturating cost on the sine and cosine of an angle).
///
/// The augmented distribution is moment matched with [`TrigAugment`] and
/// the inner cost's derivatives are pulled back to `(m, s)` by the chain
/// rule. [`Cost::expected_with_variance`] is the default (no variance).
#[derive(Debug, Clone)]
pub struct AugmentedCost<C> {
    state_dim: usize,
    trig: TrigAugment,
    inner: C,
}

impl<C: Cost> AugmentedCost<C> {
    /// `inner` on the augmented state of a `state_dim`-dimensional state with
    /// `angles` (0-based, distinct, non-empty); `inner.dim()` must be
    /// `state_dim + 2 * angles.len()`.
    pub fn new(state_dim: usize, angles: Vec<usize>, inner: C) -> Result<Self, PropagateError> {
        check_indices("angles", &angles, state_dim.max(1))?;
        let aug = state_dim + 2 * angles.len();
        if inner.dim() != aug {
            return Err(PropagateError::Dimension(format!(
                "the inner cost is on {} dimensions, the augmented state has {aug}",
                inner.dim()
            )));
        }
        let n = angles.len();
        let trig = TrigAugment::new(state_dim, angles, vec![1.0; n])?;
        Ok(Self {
            state_dim,
            trig,
            inner,
        })
    }

    /// The cost of the augmented state.
    pub fn inner(&self) -> &C {
        &self.inner
    }

    fn check(&self, m: ColRef<'_, f64>, s: Option<MatRef<'_, f64>>) -> Result<(), CostError> {
        let d = self.state_dim;
        if m.nrows() != d {
            return Err(CostError::DimensionMismatch {
                what: "input mean",
                expected: d,
                found: m.nrows(),
            });
        }
        for row in 0..d {
            if !m[row].is_finite() {
                return Err(CostError::NonFinite {
                    what: "input mean",
                    row,
                    col: 0,
                    value: m[row],
                });
            }
        }
        if let Some(s) = s {
            if s.nrows() != d || s.ncols() != d {
                return Err(CostError::DimensionMismatch {
                    what: "input covariance",
                    expected: d,
                    found: if s.nrows() != d { s.nrows() } else { s.ncols() },
                });
            }
            for col in 0..d {
                for row in 0..d {
                    if !s[(row, col)].is_finite() {
                        return Err(CostError::NonFinite {
                            what: "input covariance",
                            row,
                            col,
                            value: s[(row, col)],
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// The augmentation cannot fail once the input is checked; should it, the
/// failure is reported against the augmented state.
fn augmentation_failed(expected: usize, found: usize) -> CostError {
    CostError::DimensionMismatch {
        what: "angle-augmented state",
        expected,
        found,
    }
}

impl<C: Cost> Cost for AugmentedCost<C> {
    fn dim(&self) -> usize {
        self.state_dim
    }

    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError> {
        self.check(x, None)?;
        let d = self.state_dim;
        let aug = self.inner.dim();
        let f = self
            .trig
            .apply(x)
            .map_err(|_| augmentation_failed(aug, d))?;
        let z = Col::from_fn(aug, |i| if i < d { x[i] } else { f[i - d] });
        self.inner.value(z.as_ref())
    }

    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError> {
        self.check(m, Some(s))?;
        let d = self.state_dim;
        let aug = self.inner.dim();
        let mv: Vec<f64> = (0..d).map(|i| m[i]).collect();
        let (sm_seed, ss_seed) = local_seed(d, 0);
        let mut joint = Joint::new(aug, &mv, s, Some((sm_seed.as_ref(), ss_seed.as_ref())));
        let sm = self
            .trig
            .moments(m, s)
            .map_err(|_| augmentation_failed(aug, d))?;
        let inputs: Vec<usize> = (0..d).collect();
        joint
            .append(
                &inputs,
                &Block::from_squash("angle augmentation", &sm, true),
            )
            .map_err(|_| augmentation_failed(aug, joint.len))?;
        let inner = self
            .inner
            .expected(ColRef::from_slice(&joint.mean), joint.cov.as_ref())?;
        let t = joint
            .tan
            .as_ref()
            .ok_or_else(|| augmentation_failed(aug, joint.len))?;
        let k = d + d * d;
        let mut g = vec![0.0; k];
        for (q, gq) in g.iter_mut().enumerate() {
            let mut v = 0.0;
            for a in 0..aug {
                v += inner.dmean_dm[a] * t.dmean[(a, q)];
            }
            for b in 0..aug {
                for a in 0..aug {
                    v += inner.dmean_ds[(a, b)] * t.dcov[(vec_index(a, b, aug), q)];
                }
            }
            *gq = v;
        }
        Ok(CostMoments {
            mean: inner.mean,
            dmean_dm: Col::from_fn(d, |i| g[i]),
            dmean_ds: Mat::from_fn(d, d, |a, b| g[d + vec_index(a, b, d)]),
            variance: None,
        })
    }
}
