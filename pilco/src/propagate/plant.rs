//! The wiring of a plant: which state coordinates are angles, what the
//! controller and the dynamics model see, which model outputs are changes.

use faer::ColRef;

use super::PropagateError;
use crate::squash::TrigAugment;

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
    pub(super) state_dim: usize,
    angles: Vec<usize>,
    pub(super) trig: Option<TrigAugment>,
    pub(super) policy_inputs: Vec<usize>,
    pub(super) dynamics_inputs: Vec<usize>,
    pub(super) difference: Vec<bool>,
}

pub(super) fn check_indices(what: &str, idx: &[usize], dim: usize) -> Result<(), PropagateError> {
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
    /// Where `x_{t+1,e}` comes from in a step's joint Gaussian whose model
    /// outputs `f` start at `f_off`: `f_e`, plus `x_{t,e}` for a difference
    /// target (the entries, and how many of them are used).
    pub(crate) fn next_state_sources(&self, e: usize, f_off: usize) -> ([usize; 2], usize) {
        if self.is_difference(e) {
            ([f_off + e, e], 2)
        } else {
            ([f_off + e, 0], 1)
        }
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
