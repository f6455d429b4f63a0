//! The stateful, seeded plant: the dynamics kernel plus clipping, noise and
//! episode bookkeeping.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::config::ValveConfig;
use crate::dynamics::{advance, ValveState};
use crate::error::ValveError;

/// Dimension of the state and of the observation: `(α, ω)`.
pub const STATE_DIM: usize = 2;
/// Dimension of the action: the motor voltage.
pub const ACTION_DIM: usize = 1;

/// What one control step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// Noisy observation of the state at the end of the step.
    pub observation: ValveState,
    /// The voltage actually applied over the step, after clipping to the
    /// action bounds. This is what a rollout must record.
    pub applied_action: f64,
}

/// A throttle valve: Eq. 17 in degrees and seconds, with observation noise
/// and optional torque noise drawn from a seeded ChaCha8 stream.
///
/// Two valves built with the same config and seed and driven by the same
/// calls return bit-identical results.
///
/// Random draws, in order: [`Valve::reset`] and [`Valve::reset_to`] draw the
/// observation noise (α then ω); [`Valve::step`] draws the torque noise if
/// enabled, then the observation noise. `reset` does not reseed: successive
/// episodes continue the stream. Use [`Valve::reseed`] to start an episode
/// from a given seed.
#[derive(Debug, Clone)]
pub struct Valve {
    config: ValveConfig,
    state: ValveState,
    rng: ChaCha8Rng,
    steps_taken: usize,
}

impl Valve {
    /// Validates `config` and builds a valve at the start state
    /// (`alpha0_deg`, `omega0_deg_per_s`), noise seeded by `seed`.
    pub fn new(config: ValveConfig, seed: u64) -> Result<Self, ValveError> {
        config.validate()?;
        let state = ValveState::new(config.alpha0_deg, config.omega0_deg_per_s);
        Ok(Self {
            config,
            state,
            rng: ChaCha8Rng::seed_from_u64(seed),
            steps_taken: 0,
        })
    }

    /// Restarts the noise stream from `seed`, as if the valve were new. The
    /// state is left alone; call [`Valve::reset`] next.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Puts the valve back at the configured start state, zeroes the step
    /// counter and returns a noisy observation of the start.
    pub fn reset(&mut self) -> ValveState {
        self.state = ValveState::new(self.config.alpha0_deg, self.config.omega0_deg_per_s);
        self.steps_taken = 0;
        self.observe()
    }

    /// Like [`Valve::reset`] but from an arbitrary true state, which must be
    /// finite and within the stops (for tests and scripted experiments).
    pub fn reset_to(&mut self, state: ValveState) -> Result<ValveState, ValveError> {
        let reject = |reason| ValveError::InvalidState {
            alpha_deg: state.alpha_deg,
            omega_deg_per_s: state.omega_deg_per_s,
            reason,
        };
        if !state.alpha_deg.is_finite() || !state.omega_deg_per_s.is_finite() {
            return Err(reject("not finite"));
        }
        if !(self.config.alpha_min_deg..=self.config.alpha_max_deg).contains(&state.alpha_deg) {
            return Err(reject("angle outside the stops"));
        }
        self.state = state;
        self.steps_taken = 0;
        Ok(self.observe())
    }

    /// Applies voltage `u_volts`, clipped to the action bounds, for one
    /// control period and returns the noisy observation and the applied
    /// voltage. A non-finite voltage is rejected and the valve is unchanged.
    pub fn step(&mut self, u_volts: f64) -> Result<StepResult, ValveError> {
        let applied_action = self.clip_action(u_volts)?;
        let torque = if self.config.torque_noise_enabled {
            self.config.torque_noise_std_deg_per_s2 * self.rng.sample::<f64, _>(StandardNormal)
        } else {
            0.0
        };
        self.state = advance(&self.config, self.state, applied_action, torque);
        self.steps_taken += 1;
        Ok(StepResult {
            observation: self.observe(),
            applied_action,
        })
    }

    /// [`Valve::step`] for an action vector, checking its length is
    /// [`ACTION_DIM`].
    pub fn step_slice(&mut self, action: &[f64]) -> Result<StepResult, ValveError> {
        match action {
            [u] => self.step(*u),
            _ => Err(ValveError::ActionDimension {
                expected: ACTION_DIM,
                got: action.len(),
            }),
        }
    }

    /// The voltage [`Valve::step`] would apply for `u_volts`: clipped to
    /// the action bounds, or an error if not finite.
    pub fn clip_action(&self, u_volts: f64) -> Result<f64, ValveError> {
        if !u_volts.is_finite() {
            return Err(ValveError::NonFiniteAction { value: u_volts });
        }
        Ok(u_volts.clamp(self.config.u_min_volts, self.config.u_max_volts))
    }

    /// The true, noise-free state.
    pub fn true_state(&self) -> ValveState {
        self.state
    }

    /// Control steps since the last reset.
    pub fn steps_taken(&self) -> usize {
        self.steps_taken
    }

    /// Simulated time since the last reset, seconds.
    pub fn t_secs(&self) -> f64 {
        self.steps_taken as f64 * self.config.dt_secs
    }

    /// The (validated) configuration.
    pub fn config(&self) -> &ValveConfig {
        &self.config
    }

    /// State (and observation) dimension, 2.
    pub fn state_dim(&self) -> usize {
        STATE_DIM
    }

    /// Action dimension, 1.
    pub fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    /// `(low, high)` in volts for each action dimension; `[(−20, 20)]` by
    /// default.
    pub fn action_bounds(&self) -> [(f64, f64); ACTION_DIM] {
        [(self.config.u_min_volts, self.config.u_max_volts)]
    }

    /// Control period in seconds, 0.2 by default.
    pub fn dt_secs(&self) -> f64 {
        self.config.dt_secs
    }

    /// Default episode length in steps, 15.
    pub fn horizon_steps(&self) -> usize {
        self.config.horizon_steps
    }

    fn observe(&mut self) -> ValveState {
        let na: f64 = self.rng.sample(StandardNormal);
        let nw: f64 = self.rng.sample(StandardNormal);
        ValveState::new(
            self.state.alpha_deg + self.config.obs_noise_alpha_deg * na,
            self.state.omega_deg_per_s + self.config.obs_noise_omega_deg_per_s * nw,
        )
    }
}
