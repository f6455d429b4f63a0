//! The valve as a [`bus::Plant`], so the shared plant-node loop can serve it
//! over Zenoh.
//!
//! * `reset(seed)` restarts the valve's noise stream from a seed derived
//!   from the episode seed and the plant's own seed ([`episode_seed`]), puts
//!   the valve at its start state and returns the noisy observation
//!   `[α, ω]`.
//! * `step(u)` clips the voltage to the bounds and applies it for one period;
//!   the applied action is the clipped voltage.
//! * The per-state cost ([`ValvePlant::cost_fn`]) is the specification's
//!   saturating cost on the observed state (what the learner sees too).

use bus::{ActionBounds, CostFn, Plant, PlantError, StepOutcome};

use crate::config::ValveConfig;
use crate::cost::cost;
use crate::dynamics::ValveState;
use crate::error::ValveError;
use crate::valve::{Valve, ACTION_DIM, STATE_DIM};

/// The valve behind the [`Plant`] trait.
#[derive(Debug, Clone)]
pub struct ValvePlant {
    valve: Valve,
    plant_seed: u64,
}

/// The noise seed of an episode: SplitMix64 of the plant seed mixed with the
/// episode seed, by the seed contract of [`bus::seed`] (the same rule for
/// every plant). With the same two seeds an episode's noise is the same; a
/// different plant seed (`sim-valve --seed`) gives independent noise.
pub use bus::seed::plant_noise_seed as episode_seed;

impl ValvePlant {
    /// A valve plant with `config` (validated here) whose episodes are
    /// seeded by [`episode_seed`]`(plant_seed, request seed)`.
    pub fn new(config: ValveConfig, plant_seed: u64) -> Result<Self, ValveError> {
        let valve = Valve::new(config, plant_seed)?;
        Ok(Self { valve, plant_seed })
    }

    /// The valve.
    pub fn valve(&self) -> &Valve {
        &self.valve
    }

    /// The per-state cost of the configuration, for
    /// [`bus::PlantNode::builder`]: `c(s) = 1 − exp(−½ (s−g)ᵀ W (s−g))`.
    pub fn cost_fn(&self) -> CostFn {
        let config = self.valve.config().cost.clone();
        Box::new(move |x: &[f64]| match x {
            [alpha, omega] => cost(&config, ValveState::new(*alpha, *omega)),
            // The loop only passes validated observations; anything else
            // makes the rollout invalid rather than silently scored.
            _ => f64::NAN,
        })
    }
}

fn plant_error(what: &str, err: ValveError) -> PlantError {
    PlantError::with_source(format!("valve {what} failed"), err)
}

impl Plant for ValvePlant {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    fn action_bounds(&self) -> ActionBounds {
        let [(lower, upper)] = self.valve.action_bounds();
        ActionBounds {
            lower: vec![lower],
            upper: vec![upper],
        }
    }

    fn dt_secs(&self) -> f64 {
        self.valve.dt_secs()
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, PlantError> {
        self.valve.reseed(episode_seed(self.plant_seed, seed));
        Ok(self.valve.reset().to_array().to_vec())
    }

    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, PlantError> {
        let result = self
            .valve
            .step_slice(action)
            .map_err(|e| plant_error("step", e))?;
        Ok(StepOutcome {
            observation: result.observation.to_array().to_vec(),
            applied_action: vec![result.applied_action],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_is_seeded_and_step_reports_the_clipped_voltage() {
        let mut a = ValvePlant::new(ValveConfig::default(), 0).unwrap();
        let mut b = ValvePlant::new(ValveConfig::default(), 0).unwrap();
        let xa = a.reset(7).unwrap();
        assert_eq!(xa, b.reset(7).unwrap());
        assert_ne!(xa, b.reset(8).unwrap());
        let out = a.step(&[35.0]).unwrap();
        assert_eq!(out.applied_action, vec![20.0]);
        assert_eq!(out.observation.len(), 2);
        assert!(a.step(&[1.0, 2.0]).is_err());
        assert_eq!(a.action_bounds(), ActionBounds::symmetric(&[20.0]));
        assert_eq!(a.dt_secs(), 0.2);
    }

    #[test]
    fn a_different_plant_seed_gives_different_noise() {
        let mut a = ValvePlant::new(ValveConfig::default(), 0).unwrap();
        let mut b = ValvePlant::new(ValveConfig::default(), 1).unwrap();
        assert_ne!(a.reset(7).unwrap(), b.reset(7).unwrap());
    }

    #[test]
    fn cost_is_the_specification_cost() {
        let plant = ValvePlant::new(ValveConfig::default(), 0).unwrap();
        let c = plant.cost_fn();
        assert_eq!(c(&[90.0, 50.0]), 0.0);
        let expected = 1.0 - (-0.5_f64 * 80.0 * 80.0 / 100.0).exp();
        assert!((c(&[10.0, 0.0]) - expected).abs() < 1e-15);
        assert!(c(&[1.0]).is_nan());
    }
}
