//! The episode protocol, once, without a transport.
//!
//! Every place that runs or reads a run drives this module instead of
//! writing the protocol again: the learner on the bus ([`crate::node`]),
//! re-learning from a log and resuming it ([`crate::offline`]), lab's
//! monitor, and the in-process runner of `lab/examples/offline_run.rs`.
//!
//! * [`Schedule`]: which episode comes when, a pure function of the
//!   experiment. Episodes `0 .. random_episodes` are random (policy version
//!   0); episode `random_episodes + k` runs the policy of learning
//!   iteration `k`, version `k + 1`. Each episode's seed is
//!   `derive_seed(master, Episode, index)`, its horizon the experiment's
//!   horizon for its mode.
//! * [`answers`]: the one rule by which a rollout answers a request: the
//!   same wire episode and policy version, and `horizon + 1` states.
//! * [`Pairing`]: requests and rollouts paired as they arrive, in whatever
//!   order a subscriber sees them (a rollout may reach a subscriber before
//!   the request it answers); a request re-issued under a new wire number
//!   (same episode: seed, mode, policy version, horizon) supersedes the
//!   earlier one, whose late rollout is then stale.
//! * [`Protocol`]: the learner's state machine. [`Protocol::next_step`]
//!   says what comes next: run an episode ([`EpisodePlan`]), learn
//!   ([`Iteration`], which runs anywhere, e.g. on a blocking thread), or
//!   done. [`Protocol::record`] takes an episode's rollout into the
//!   dataset; [`Protocol::complete`] takes a learning iteration's result
//!   and builds the policy message of its version. A failed iteration keeps
//!   the previous policy (as PILCO MATLAB does, so the run goes on with
//!   more data); only a failure with no previous policy ends the run.
//!
//! Wire episode numbers are the driver's business: the live learner counts
//! its requests (a re-issue gets the next number), a log has them.

use crate::dataset::{Dataset, DatasetError};
use crate::experiment::{derive_seed, Experiment, SeedUse};
use crate::improve::{improve, ImproveError, Improvement, LearnConfig, Progress};
use bus::{EpisodeMode, EpisodeRequest, PolicyMsg, RolloutMsg};
use policy_wire::Controller;
use std::collections::BTreeMap;
use thiserror::Error;

/// Why the protocol cannot go on.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ProtocolError {
    /// The experiment's settings could not be turned into maths objects.
    #[error("the experiment's learning settings: {0}")]
    Config(#[source] ImproveError),
    /// A learning iteration failed and there is no previous policy to keep.
    #[error("learning iteration {iteration}: {source}")]
    Improve {
        /// Learning iteration (0-based).
        iteration: u32,
        /// What failed.
        #[source]
        source: ImproveError,
    },
    /// A rollout does not fit the dataset.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A step was driven out of order (a driver's bug).
    #[error("protocol driven out of order: {0}")]
    OutOfOrder(String),
}

/// One episode of the protocol, before the driver gives it a wire number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodePlan {
    /// Episode index (0-based, random episodes first).
    pub index: u32,
    /// Random or policy.
    pub mode: EpisodeMode,
    /// The policy version it runs (0: random).
    pub policy_version: u64,
    /// Steps.
    pub horizon: u32,
    /// The episode's seed (plant noise, random actions).
    pub seed: u64,
}

impl EpisodePlan {
    /// The request for this episode under wire number `wire`.
    pub fn request(&self, wire: u64) -> EpisodeRequest {
        EpisodeRequest {
            episode: wire,
            policy_version: self.policy_version,
            horizon: self.horizon,
            mode: self.mode,
            seed: self.seed,
        }
    }

    /// Whether `request` asks for this episode (under any wire number).
    pub fn is(&self, request: &EpisodeRequest) -> bool {
        request.mode == self.mode
            && request.policy_version == self.policy_version
            && request.horizon == self.horizon
            && request.seed == self.seed
    }
}

/// Which episode comes when; see the module docs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schedule {
    seed: u64,
    random_episodes: u32,
    learn_episodes: u32,
    random_horizon: u32,
    policy_horizon: u32,
}

impl Schedule {
    /// The schedule of `exp`.
    pub fn new(exp: &Experiment) -> Self {
        Schedule {
            seed: exp.seed,
            random_episodes: exp.protocol.random_episodes,
            learn_episodes: exp.protocol.learn_episodes,
            random_horizon: exp.protocol.horizon_of(EpisodeMode::Random),
            policy_horizon: exp.protocol.horizon_of(EpisodeMode::Policy),
        }
    }

    /// Episodes in all.
    pub fn total(&self) -> u32 {
        self.random_episodes.saturating_add(self.learn_episodes)
    }

    /// Random episodes (the first ones).
    pub fn random_episodes(&self) -> u32 {
        self.random_episodes
    }

    /// Episode `index`, if the experiment has it.
    pub fn plan(&self, index: u32) -> Option<EpisodePlan> {
        if index >= self.total() {
            return None;
        }
        let (mode, policy_version, horizon) = if index < self.random_episodes {
            (EpisodeMode::Random, 0, self.random_horizon)
        } else {
            let iteration = index - self.random_episodes;
            (
                EpisodeMode::Policy,
                u64::from(iteration) + 1,
                self.policy_horizon,
            )
        };
        Some(EpisodePlan {
            index,
            mode,
            policy_version,
            horizon,
            seed: derive_seed(self.seed, SeedUse::Episode, u64::from(index)),
        })
    }

    /// The episode `request` asks for, if it is one of this schedule's.
    pub fn find(&self, request: &EpisodeRequest) -> Option<EpisodePlan> {
        (0..self.total())
            .filter_map(|i| self.plan(i))
            .find(|p| p.is(request))
    }

    /// Checks that `request` is episode `index` of this schedule; the error
    /// says how it differs.
    pub fn check(&self, index: u32, request: &EpisodeRequest) -> Result<EpisodePlan, String> {
        let Some(plan) = self.plan(index) else {
            return Err(format!(
                "episode {index} is beyond the experiment's {} episodes",
                self.total()
            ));
        };
        if plan.is(request) {
            Ok(plan)
        } else {
            Err(format!(
                "logged episode {index} ({:?}, policy v{}, horizon {}, seed {}) is not episode {index} of this experiment ({:?}, policy v{}, horizon {}, seed {})",
                request.mode,
                request.policy_version,
                request.horizon,
                request.seed,
                plan.mode,
                plan.policy_version,
                plan.horizon,
                plan.seed
            ))
        }
    }
}

/// Whether `rollout` answers `request`: the same wire episode and policy
/// version, and `horizon + 1` states. The one rule; see the module docs.
pub fn answers(request: &EpisodeRequest, rollout: &RolloutMsg) -> bool {
    mismatch(request, rollout).is_none()
}

/// Why `rollout` does not answer `request`, or `None` if it does.
pub fn mismatch(request: &EpisodeRequest, rollout: &RolloutMsg) -> Option<String> {
    if rollout.episode != request.episode {
        return Some(format!(
            "rollout of wire episode {}, the request is {}",
            rollout.episode, request.episode
        ));
    }
    if rollout.policy_version != request.policy_version {
        return Some(format!(
            "rollout ran policy version {}, its request asked for {}",
            rollout.policy_version, request.policy_version
        ));
    }
    if rollout.states.len() != request.horizon as usize + 1 {
        return Some(format!(
            "rollout has {} states, its request's horizon {} needs {}",
            rollout.states.len(),
            request.horizon,
            request.horizon as usize + 1
        ));
    }
    None
}

/// Whether two requests ask for the same episode (a re-issue).
fn same_episode(a: &EpisodeRequest, b: &EpisodeRequest) -> bool {
    a.seed == b.seed
        && a.mode == b.mode
        && a.policy_version == b.policy_version
        && a.horizon == b.horizon
}

/// At most this many rollouts wait for their request, and this many
/// requests for their rollout (the oldest go first).
const MAX_WAITING: usize = 16;

/// What [`Pairing::on_rollout`] made of a rollout.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Paired {
    /// It answers this pending request (now no longer pending).
    Answered {
        /// The request.
        request: EpisodeRequest,
        /// The rollout.
        rollout: RolloutMsg,
    },
    /// Its request has not been seen yet; it is kept until it is.
    Early,
    /// It has the wire number of a pending request but does not answer it
    /// (the request stays pending).
    Mismatch {
        /// Why ([`mismatch`]).
        reason: String,
    },
    /// It answers no pending request: superseded, already answered, or
    /// unknown.
    Stale,
}

/// Requests and rollouts paired as they arrive; see the module docs.
#[derive(Debug, Clone, Default)]
pub struct Pairing {
    /// Requests whose rollout has not arrived, by wire episode.
    pending: BTreeMap<u64, EpisodeRequest>,
    /// Rollouts newer than the latest request, by wire episode.
    early: BTreeMap<u64, RolloutMsg>,
    /// Wire number of the latest request.
    latest: Option<u64>,
}

impl Pairing {
    /// A request was seen. It supersedes pending requests of the same
    /// episode; returns the rollout that answers it if that came first.
    pub fn on_request(&mut self, request: EpisodeRequest) -> Option<(EpisodeRequest, RolloutMsg)> {
        self.pending.retain(|_, r| !same_episode(r, &request));
        self.latest = Some(request.episode);
        let early = self.early.remove(&request.episode);
        // Only rollouts newer than the latest request can still find one.
        self.early.retain(|&wire, _| wire > request.episode);
        if let Some(rollout) = early {
            if answers(&request, &rollout) {
                return Some((request, rollout));
            }
            tracing::warn!(
                episode = rollout.episode,
                reason = mismatch(&request, &rollout).unwrap_or_default(),
                "rollout that came before its request does not answer it"
            );
        }
        self.pending.insert(request.episode, request);
        while self.pending.len() > MAX_WAITING {
            self.pending.pop_first();
        }
        None
    }

    /// A rollout was seen; see [`Paired`].
    pub fn on_rollout(&mut self, rollout: RolloutMsg) -> Paired {
        if let Some(request) = self.pending.get(&rollout.episode) {
            if let Some(reason) = mismatch(request, &rollout) {
                return Paired::Mismatch { reason };
            }
            if let Some(request) = self.pending.remove(&rollout.episode) {
                return Paired::Answered { request, rollout };
            }
        }
        if self.latest.is_none_or(|latest| rollout.episode > latest) {
            self.early.insert(rollout.episode, rollout);
            while self.early.len() > MAX_WAITING {
                self.early.pop_last();
            }
            return Paired::Early;
        }
        Paired::Stale
    }

    /// The requests still waiting for their rollouts, by wire episode.
    pub fn pending(&self) -> impl Iterator<Item = &EpisodeRequest> {
        self.pending.values()
    }
}

/// One finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// Episode index (0-based, random episodes first).
    pub index: u32,
    /// Random or policy.
    pub mode: EpisodeMode,
    /// The rollout as the plant reported it.
    pub rollout: RolloutMsg,
}

/// What a finished protocol leaves.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Every episode run, in order.
    pub episodes: Vec<EpisodeRecord>,
    /// Every published policy, version 0 first.
    pub policies: Vec<PolicyMsg>,
    /// Every learning iteration's summary.
    pub improvements: Vec<Improvement>,
}

/// Where a protocol starts: a fresh run ([`Prepared::fresh`]) or a checked
/// [`crate::offline::Preload`] (resume, `--from`).
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The transitions so far.
    pub dataset: Dataset,
    /// Warm start of the first learning iteration.
    pub warm_start: Option<Controller>,
    /// Index of the first episode to run.
    pub episode_offset: u32,
}

impl Prepared {
    /// A fresh run: no data, episode 0.
    pub fn fresh(exp: &Experiment) -> Self {
        Prepared {
            dataset: Dataset::new(exp.state_dim(), exp.action_dim()),
            warm_start: None,
            episode_offset: 0,
        }
    }
}

/// What comes next; see [`Protocol::next_step`].
#[derive(Debug)]
pub enum Step {
    /// Run this episode and [`Protocol::record`] its rollout.
    Episode(EpisodePlan),
    /// Run this learning iteration and [`Protocol::complete`] it.
    Learn(Box<Iteration>),
    /// Every episode has run.
    Done,
}

/// One learning iteration with everything it needs (owned, so it can run
/// on another thread): the dataset so far, the previous controller to warm
/// start from, and the seeds derived from the master seed.
#[derive(Debug, Clone)]
pub struct Iteration {
    /// Learning iteration (0-based); its policy gets version `iteration + 1`.
    pub iteration: u32,
    /// The episode that will run its policy.
    pub index: u32,
    config: LearnConfig,
    data: Dataset,
    previous: Option<Controller>,
    train_seed: u64,
    policy_seed: u64,
}

impl Iteration {
    /// Trains the model and optimises the policy ([`improve`]).
    pub fn run(&self, progress: &mut dyn FnMut(Progress)) -> Result<Improvement, ImproveError> {
        improve(
            &self.config,
            &self.data,
            self.previous.as_ref(),
            self.train_seed,
            self.policy_seed,
            progress,
        )
    }

    /// Transitions it learns from.
    pub fn transitions(&self) -> usize {
        self.data.len()
    }
}

/// A learning iteration taken by [`Protocol::complete`].
#[derive(Debug)]
pub struct Completed<'a> {
    /// The policy message of the iteration's version (publish it).
    pub policy: &'a PolicyMsg,
    /// The iteration's summary.
    pub improvement: &'a Improvement,
    /// Why the iteration failed, if it did (the previous policy was kept).
    pub failure: Option<ImproveError>,
}

/// The learner's protocol state machine; see the module docs.
#[derive(Debug, Clone)]
pub struct Protocol {
    schedule: Schedule,
    config: LearnConfig,
    seed: u64,
    data: Dataset,
    /// The controller of the latest policy (or the warm start).
    controller: Option<Controller>,
    /// Index of the next episode.
    next: u32,
    outcome: Outcome,
}

impl Protocol {
    /// The protocol of `exp` (validated) from `start`: its dataset, warm
    /// start and first episode. Policy version 0 (random) is ready at once
    /// ([`Protocol::policies`]).
    pub fn new(exp: &Experiment, start: Prepared) -> Result<Self, ProtocolError> {
        let config = LearnConfig::from_experiment(exp).map_err(ProtocolError::Config)?;
        let random = policy_wire::random_policy(&exp.task.action_max);
        Ok(Protocol {
            schedule: Schedule::new(exp),
            config,
            seed: exp.seed,
            data: start.dataset,
            controller: start.warm_start,
            next: start.episode_offset,
            outcome: Outcome {
                episodes: Vec::new(),
                policies: vec![random],
                improvements: Vec::new(),
            },
        })
    }

    /// The schedule.
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// What comes next.
    pub fn next_step(&self) -> Step {
        let Some(plan) = self.schedule.plan(self.next) else {
            return Step::Done;
        };
        if self.policy(plan.policy_version).is_some() {
            return Step::Episode(plan);
        }
        let iteration = u32::try_from(plan.policy_version - 1).unwrap_or(u32::MAX);
        Step::Learn(Box::new(Iteration {
            iteration,
            index: plan.index,
            config: self.config.clone(),
            data: self.data.clone(),
            previous: self.controller.clone(),
            train_seed: derive_seed(self.seed, SeedUse::Train, u64::from(iteration)),
            policy_seed: derive_seed(self.seed, SeedUse::Policy, u64::from(iteration)),
        }))
    }

    /// Whether [`Protocol::record`] would take `rollout` into the dataset.
    pub fn check(&self, rollout: &RolloutMsg) -> Result<(), DatasetError> {
        self.data.check_rollout(rollout)
    }

    /// The rollout of episode `plan` (the one [`Protocol::next_step`] gave):
    /// its transitions join the dataset.
    pub fn record(
        &mut self,
        plan: &EpisodePlan,
        rollout: RolloutMsg,
    ) -> Result<&EpisodeRecord, ProtocolError> {
        if plan.index != self.next {
            return Err(ProtocolError::OutOfOrder(format!(
                "rollout of episode {} recorded, episode {} is next",
                plan.index, self.next
            )));
        }
        self.data.add_rollout(&rollout)?;
        self.next += 1;
        self.outcome.episodes.push(EpisodeRecord {
            index: plan.index,
            mode: plan.mode,
            rollout,
        });
        self.outcome
            .episodes
            .last()
            .ok_or_else(|| ProtocolError::OutOfOrder("no episode recorded".into()))
    }

    /// The result of `iteration` (the one [`Protocol::next_step`] gave): its
    /// policy (or, if it failed, the previous one) under the iteration's
    /// version.
    pub fn complete(
        &mut self,
        iteration: &Iteration,
        result: Result<Improvement, ImproveError>,
    ) -> Result<Completed<'_>, ProtocolError> {
        let version = u64::from(iteration.iteration) + 1;
        if self.policy(version).is_some() || iteration.index != self.next {
            return Err(ProtocolError::OutOfOrder(format!(
                "learning iteration {} completed twice or out of turn",
                iteration.iteration
            )));
        }
        let (improvement, failure) = match result {
            Ok(improvement) => (improvement, None),
            Err(source) => match &self.controller {
                Some(kept) => {
                    tracing::error!(iteration = iteration.iteration, reason = %source,
                        "learning iteration failed; the previous policy is kept");
                    (
                        Improvement::kept(kept.clone(), self.data.len(), &source),
                        Some(source),
                    )
                }
                None => {
                    return Err(ProtocolError::Improve {
                        iteration: iteration.iteration,
                        source,
                    })
                }
            },
        };
        let policy = PolicyMsg {
            version,
            controller: improvement.controller.to_params(),
            u_max: self.config.u_max.clone(),
        };
        self.controller = Some(improvement.controller.clone());
        self.outcome.policies.push(policy);
        self.outcome.improvements.push(improvement);
        match (
            self.outcome.policies.last(),
            self.outcome.improvements.last(),
        ) {
            (Some(policy), Some(improvement)) => Ok(Completed {
                policy,
                improvement,
                failure,
            }),
            _ => Err(ProtocolError::OutOfOrder("no policy recorded".into())),
        }
    }

    /// The policy of `version`, if it exists yet.
    pub fn policy(&self, version: u64) -> Option<&PolicyMsg> {
        self.outcome.policies.iter().find(|p| p.version == version)
    }

    /// Every policy so far, version 0 first.
    pub fn policies(&self) -> &[PolicyMsg] {
        &self.outcome.policies
    }

    /// The transitions so far.
    pub fn data(&self) -> &Dataset {
        &self.data
    }

    /// The controller of the latest policy (or the warm start).
    pub fn controller(&self) -> Option<&Controller> {
        self.controller.as_ref()
    }

    /// What the run so far leaves.
    pub fn outcome(&self) -> &Outcome {
        &self.outcome
    }

    /// What the run leaves, and its dataset.
    pub fn finish(self) -> (Outcome, Dataset) {
        (self.outcome, self.data)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions
    use super::*;

    fn request(wire: u64, seed: u64) -> EpisodeRequest {
        EpisodeRequest {
            episode: wire,
            policy_version: 0,
            horizon: 2,
            mode: EpisodeMode::Random,
            seed,
        }
    }

    fn rollout(wire: u64, states: usize) -> RolloutMsg {
        RolloutMsg {
            episode: wire,
            policy_version: 0,
            states: vec![vec![10.0, 0.0]; states],
            actions_applied: vec![vec![0.0]; states.saturating_sub(1)],
            late_steps: 0,
            step_costs: vec![0.0; states],
            cost: 0.0,
        }
    }

    #[test]
    fn the_rule_checks_wire_number_version_and_horizon() {
        let r = request(4, 1);
        assert!(answers(&r, &rollout(4, 3)));
        assert!(!answers(&r, &rollout(5, 3)));
        assert!(mismatch(&r, &rollout(4, 2))
            .unwrap()
            .contains("horizon 2 needs 3"));
        let mut other = rollout(4, 3);
        other.policy_version = 1;
        assert!(mismatch(&r, &other).unwrap().contains("policy version 1"));
    }

    #[test]
    fn pairing_takes_any_arrival_order_and_drops_superseded_rollouts() {
        let mut p = Pairing::default();
        p.on_request(request(0, 10));
        assert!(matches!(
            p.on_rollout(rollout(0, 3)),
            Paired::Answered { .. }
        ));
        // A duplicate of an answered rollout is stale.
        assert_eq!(p.on_rollout(rollout(0, 3)), Paired::Stale);
        // Early rollout, then its request.
        assert_eq!(p.on_rollout(rollout(1, 3)), Paired::Early);
        let (req, got) = p.on_request(request(1, 11)).unwrap();
        assert_eq!((req.episode, got.episode), (1, 1));
        // A mismatching rollout leaves the request pending.
        p.on_request(request(2, 12));
        assert!(matches!(
            p.on_rollout(rollout(2, 2)),
            Paired::Mismatch { .. }
        ));
        // Re-issued under a new number: the old number's rollout is stale.
        p.on_request(request(3, 12));
        assert_eq!(p.on_rollout(rollout(2, 3)), Paired::Stale);
        assert!(matches!(
            p.on_rollout(rollout(3, 3)),
            Paired::Answered { .. }
        ));
        assert_eq!(p.pending().count(), 0);
    }
}
