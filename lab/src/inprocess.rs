//! An experiment's protocol in one process, without Zenoh: the learner's
//! protocol engine ([`Protocol`]) driven with a plant behind the
//! [`bus::Plant`] trait, stepped in-line as the plant node steps it in
//! lockstep (the runner's action for each observed state, clipped to the
//! plant's bounds), and the policy runner's own [`EpisodePolicy`]. For
//! tuning and profiling (`lab/examples/offline_run.rs`) and for checking
//! that the distributed run is this computation: the end-to-end test
//! `tests/tests/protocol_drivers.rs` compares the two bit for bit.

use bus::{CostFn, Plant, PlantError, PolicyMsg, RolloutMsg};
use learner::improve::Improvement;
use learner::protocol::{EpisodePlan, Outcome, Prepared, Protocol, ProtocolError, Step};
use learner::{Dataset, Experiment};
use policy_runner::policy::{EpisodePolicy, PolicyError};
use thiserror::Error;

/// Why an in-process run stopped.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum InProcessError {
    /// The protocol engine stopped (e.g. the first learning iteration failed).
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// The policy could not be built or evaluated.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The plant failed.
    #[error("plant: {0}")]
    Plant(#[from] PlantError),
    /// The engine asked for an episode of a policy it does not have.
    #[error("the protocol has no policy of version {0}")]
    NoPolicy(u64),
}

/// What an in-process run reports as it goes.
#[derive(Debug)]
#[non_exhaustive]
pub enum Event<'a> {
    /// An episode ran.
    Episode {
        /// Which.
        plan: &'a EpisodePlan,
        /// Its rollout.
        rollout: &'a RolloutMsg,
    },
    /// A learning iteration finished.
    Learned {
        /// Learning iteration.
        iteration: u32,
        /// Its summary.
        improvement: &'a Improvement,
    },
}

/// One episode as the plant node runs it in lockstep, under wire number
/// `plan.index` (the learner's numbering when nothing restarts).
pub fn rollout(
    plant: &mut dyn Plant,
    cost: &CostFn,
    policy: &PolicyMsg,
    plan: &EpisodePlan,
) -> Result<RolloutMsg, InProcessError> {
    let bounds = plant.action_bounds();
    let p = EpisodePolicy::new(policy, plan.mode, plan.seed)?;
    let mut states = vec![plant.reset(plan.seed)?];
    let mut actions = Vec::new();
    for step in 0..plan.horizon {
        let x = states.last().cloned().unwrap_or_default();
        let u = bounds.clip(&p.action(step, &x)?);
        let out = plant.step(&u)?;
        actions.push(out.applied_action);
        states.push(out.observation);
    }
    let step_costs: Vec<f64> = states.iter().map(|x| cost(x)).collect();
    Ok(RolloutMsg {
        episode: u64::from(plan.index),
        policy_version: policy.version,
        cost: step_costs.iter().sum(),
        states,
        actions_applied: actions,
        late_steps: 0,
        step_costs,
    })
}

/// Runs `exp` (validated) from `start` to the end on `plant`.
pub fn run(
    exp: &Experiment,
    plant: &mut dyn Plant,
    cost: &CostFn,
    start: Prepared,
    report: &mut dyn FnMut(Event<'_>),
) -> Result<(Outcome, Dataset), InProcessError> {
    let mut protocol = Protocol::new(exp, start)?;
    loop {
        match protocol.next_step() {
            Step::Done => break,
            Step::Episode(plan) => {
                let policy = protocol
                    .policy(plan.policy_version)
                    .ok_or(InProcessError::NoPolicy(plan.policy_version))?;
                let r = rollout(plant, cost, policy, &plan)?;
                report(Event::Episode {
                    plan: &plan,
                    rollout: &r,
                });
                protocol.record(&plan, r)?;
            }
            Step::Learn(it) => {
                let result = it.run(&mut |_| {});
                let done = protocol.complete(&it, result)?;
                report(Event::Learned {
                    iteration: it.iteration,
                    improvement: done.improvement,
                });
            }
        }
    }
    Ok(protocol.finish())
}
