//! The Robotino as a [`bus::Plant`], so the shared plant-node loop can serve
//! it over Zenoh.
//!
//! * `reset(seed)` restarts the simulator's noise stream from a seed derived
//!   from the episode seed and the plant's own seed ([`episode_seed`]), puts
//!   the robot at s₀ and returns the noisy 9-D observation.
//! * `step(u)` clips the 9-D action to the bounds and applies it for one
//!   period (0.5 s); the applied action is what the simulator reports (the
//!   clipped command, and for a bellow whose set-point hit the pressure range
//!   the change that remained).
//! * The per-state cost ([`RobotinoPlant::cost_fn`]) is the task's
//!   `c_wide + c_peak` ([`TaskCost`]) on the observed state, what the learner
//!   sees too.

use bus::{ActionBounds, CostFn, Plant, PlantError, StepOutcome};

use crate::config::RobotinoConfig;
use crate::cost::TaskCost;
use crate::error::RobotinoError;
use crate::robotino::{Robotino, ACTION_DIM, STATE_DIM};

/// The Robotino behind the [`Plant`] trait.
#[derive(Debug, Clone)]
pub struct RobotinoPlant {
    robot: Robotino,
    plant_seed: u64,
}

/// The noise seed of an episode: SplitMix64 of the plant seed mixed with the
/// episode seed, by the seed contract of [`bus::seed`] (the same rule for
/// every plant). With the same two seeds an episode's noise is the same; a
/// different plant seed (`sim-robotino --seed`) gives independent noise.
pub use bus::seed::plant_noise_seed as episode_seed;

impl RobotinoPlant {
    /// A plant with `config` (validated here) whose episodes are seeded by
    /// [`episode_seed`]`(plant_seed, request seed)`.
    pub fn new(config: RobotinoConfig, plant_seed: u64) -> Result<Self, RobotinoError> {
        let robot = Robotino::new(config, episode_seed(plant_seed, 0))?;
        Ok(Self { robot, plant_seed })
    }

    /// The simulator.
    pub fn robot(&self) -> &Robotino {
        &self.robot
    }

    /// The task cost of the configuration (its target and widths).
    pub fn task_cost(&self) -> TaskCost {
        TaskCost::new(self.robot.config())
    }

    /// The per-state cost for [`bus::PlantNode::builder`]:
    /// `c_wide + c_peak` on the TCP pose error, NaN for a state that is not
    /// 9-D (the rollout is then invalid rather than silently scored).
    pub fn cost_fn(&self) -> CostFn {
        let cost = self.task_cost();
        Box::new(move |x: &[f64]| cost.evaluate_slice(x))
    }
}

fn plant_error(what: &str, err: RobotinoError) -> PlantError {
    PlantError::with_source(format!("robotino {what} failed"), err)
}

impl Plant for RobotinoPlant {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    fn action_bounds(&self) -> ActionBounds {
        let bounds = self.robot.action_bounds();
        ActionBounds {
            lower: bounds.iter().map(|b| b.0).collect(),
            upper: bounds.iter().map(|b| b.1).collect(),
        }
    }

    fn dt_secs(&self) -> f64 {
        self.robot.dt_secs()
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, PlantError> {
        self.robot
            .reset(episode_seed(self.plant_seed, seed))
            .map(|x| x.to_vec())
            .map_err(|e| plant_error("reset", e))
    }

    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, PlantError> {
        let result = self
            .robot
            .step(action)
            .map_err(|e| plant_error("step", e))?;
        Ok(StepOutcome {
            observation: result.observation.to_vec(),
            applied_action: result.applied_action.to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // test code: panics are the assertions
    use super::*;
    use crate::config::TargetId;

    #[test]
    fn reset_is_seeded_and_step_reports_the_clipped_action() {
        let mut a = RobotinoPlant::new(RobotinoConfig::default(), 0).unwrap();
        let mut b = RobotinoPlant::new(RobotinoConfig::default(), 0).unwrap();
        let xa = a.reset(7).unwrap();
        assert_eq!(xa.len(), STATE_DIM);
        assert_eq!(xa, b.reset(7).unwrap());
        assert_ne!(xa, b.reset(8).unwrap());
        let out = a
            .step(&[0.5, -0.5, 1.0, 0.3, -1.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
        assert_eq!(out.applied_action[..5], [0.1, -0.1, 0.3, 0.3, -0.3]);
        assert_eq!(out.observation.len(), STATE_DIM);
        assert!(a.step(&[0.0; 8]).is_err());
        let bounds = a.action_bounds();
        assert_eq!(
            bounds,
            ActionBounds::symmetric(&[0.1, 0.1, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3])
        );
        assert_eq!(a.dt_secs(), 0.5);
    }

    #[test]
    fn a_different_plant_seed_gives_different_noise() {
        let mut a = RobotinoPlant::new(RobotinoConfig::default(), 0).unwrap();
        let mut b = RobotinoPlant::new(RobotinoConfig::default(), 1).unwrap();
        assert_ne!(a.reset(7).unwrap(), b.reset(7).unwrap());
    }

    #[test]
    fn cost_is_the_task_cost_of_the_configured_target() {
        let mut config = RobotinoConfig::default();
        config.cost.target = TargetId::WateringCan;
        let plant = RobotinoPlant::new(config.clone(), 0).unwrap();
        let c = plant.cost_fn();
        let task = TaskCost::new(&config);
        let goal = task.goal_state();
        assert_eq!(c(&goal), 0.0);
        let x0 = plant.robot().true_observation().unwrap();
        assert_eq!(c(&x0), task.evaluate(&x0));
        assert!(c(&x0) > 1.0);
        assert!(c(&[0.0; 8]).is_nan());
    }
}
