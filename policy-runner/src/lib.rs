//! The policy runner: evaluates the current policy on each plant state and
//! publishes the action.
//!
//! # Protocol
//!
//! * **Policies** arrive on `pilco/<run>/policy` ([`PolicyMsg`]); the runner
//!   keeps the last [`MAX_POLICIES`] it accepted, by version. At start-up,
//!   and whenever an episode asks for a version it does not hold, it queries
//!   the learner's queryable on the same key ([`bus::fetch_latest`]), so a
//!   runner started late, or restarted, catches up. Only the version an
//!   episode request names is ever run: a policy of a version nobody
//!   requested (a far-future one, say) changes nothing. An episode whose
//!   version is neither held nor answered waits for it: its states are
//!   held (a few at most) and answered once that version arrives. (The
//!   learner publishes a policy before the request for it, but the runner
//!   reads its subscribers in no fixed order, and a learner killed just
//!   then answers no query.)
//! * **Senders**: with the run secret ([`bus::Auth`]), policies and episode
//!   requests are accepted only from the learner and states only from the
//!   plant; everything else is logged at warning level and dropped, and the
//!   runner signs its actions.
//! * **Episodes** ([`EpisodeRequest`] on `pilco/<run>/episode`) fix the
//!   policy: it is built once when the request arrives and kept until the
//!   next request, so a policy published mid-episode is used from the next
//!   episode on. Random episodes, and policies of the
//!   [`bus::ControllerParams::Random`] kind, give uniform random actions
//!   seeded by the request's seed (see [`policy`]).
//! * **States** ([`StateMsg`] on `pilco/<run>/state`) of the current episode
//!   are answered with an [`ActionMsg`] carrying the same episode and step
//!   and the request's `policy_version`. A state that arrives before its
//!   episode's request is held (a few at most) and answered once the request
//!   is in. States of other episodes are ignored.
//!
//! Rejected samples (undecodable, wrong dimension, NaN) are logged at error
//! level with the key and reason by [`bus`], and the runner carries on.
//!
//! Depends on `bus` (wire contract) and `pilco` (sine squashing); no files.

pub mod policy;

use bus::zenoh::Session;
use bus::{
    declare_alive, fetch_latest, ActionMsg, BusError, Dims, EpisodeRequest, NodeName, Phase,
    PolicyMsg, RunKeys, StateMsg, StatusMsg, TypedPublisher, TypedSubscriber, WireFormat,
};
use policy::{EpisodePolicy, PolicyError};
use std::collections::{BTreeMap, VecDeque};
use std::fmt;
use std::time::{Duration, Instant};
use thiserror::Error;

pub use policy::random_action_seed;

/// Most states held while waiting for their episode's request.
pub const MAX_HELD_STATES: usize = 64;

/// Most policies kept (the oldest accepted is dropped first).
pub const MAX_POLICIES: usize = 16;

/// Errors that stop the runner.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum RunnerError {
    /// Talking to Zenoh failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// Settings of a [`Runner`].
#[derive(Debug, Clone)]
pub struct RunnerConfig {
    /// Node name (liveliness and status keys).
    pub node: NodeName,
    /// Wire format of the published actions.
    pub format: WireFormat,
    /// Dimensions every message is checked against (unknown ones unchecked).
    pub dims: Dims,
    /// Delay before each answer (tests of real-time mode).
    pub answer_delay: Option<Duration>,
    /// How long a policy query waits for the learner's answer.
    pub fetch_timeout: Duration,
    /// Sender checks and signing; `None`: off.
    pub auth: Option<bus::Auth>,
}

impl RunnerConfig {
    /// Bincode, no dimension checks, no delay, a 2 s fetch timeout.
    pub fn new(node: NodeName) -> Self {
        RunnerConfig {
            node,
            format: WireFormat::Bincode,
            dims: Dims::ANY,
            answer_delay: None,
            fetch_timeout: Duration::from_secs(2),
            auth: None,
        }
    }
}

/// The policies a runner accepted, by version: at most [`MAX_POLICIES`],
/// the oldest accepted dropped first. Nothing here decides what runs; the
/// episode request names the version.
#[derive(Debug, Default)]
struct PolicyStore {
    by_version: BTreeMap<u64, PolicyMsg>,
    /// Versions in the order they were first accepted.
    arrival: VecDeque<u64>,
}

impl PolicyStore {
    fn insert(&mut self, policy: PolicyMsg) {
        let version = policy.version;
        if self.by_version.insert(version, policy).is_some() {
            // The same version again (a fetch after the publication): the
            // newer copy replaces the older, its arrival stays put.
            tracing::debug!(version, "policy version already held; replaced");
            return;
        }
        tracing::info!(version, "policy received");
        self.arrival.push_back(version);
        if self.arrival.len() > MAX_POLICIES {
            if let Some(oldest) = self.arrival.pop_front() {
                self.by_version.remove(&oldest);
            }
        }
    }

    fn get(&self, version: u64) -> Option<&PolicyMsg> {
        self.by_version.get(&version)
    }

    fn last(&self) -> Option<u64> {
        self.arrival.back().copied()
    }
}

/// Counters of a runner, for logs and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunnerStats {
    /// Actions published.
    pub actions: u64,
    /// Episodes started.
    pub episodes: u64,
    /// Policy queries made.
    pub fetches: u64,
}

struct Active {
    request: EpisodeRequest,
    /// `None` while no usable policy of the requested version is held:
    /// the episode's states are held until one arrives.
    policy: Option<EpisodePolicy>,
}

/// A running policy runner; see the crate docs.
pub struct Runner {
    session: Session,
    keys: RunKeys,
    config: RunnerConfig,
    auth: bus::Auth,
    held_policies: PolicyStore,
    active: Option<Active>,
    held: VecDeque<StateMsg>,
    episodes: TypedSubscriber<EpisodeRequest>,
    policies: TypedSubscriber<PolicyMsg>,
    states: TypedSubscriber<StateMsg>,
    actions: TypedPublisher<ActionMsg>,
    status: TypedPublisher<StatusMsg>,
    _alive: bus::zenoh::liveliness::LivelinessToken,
    started: Instant,
    stats: RunnerStats,
}

impl fmt::Debug for Runner {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Runner")
            .field("run", &self.keys.run())
            .field("config", &self.config)
            .field("versions", &self.held_policies.arrival)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Runner {
    /// Declares subscribers and publishers, fetches the current policy (if
    /// a learner answers within the fetch timeout) and then declares the
    /// liveliness token, so "alive" means "ready to answer".
    pub async fn start(
        session: Session,
        keys: RunKeys,
        config: RunnerConfig,
    ) -> Result<Self, RunnerError> {
        let dims = config.dims;
        let auth = config
            .auth
            .clone()
            .unwrap_or_else(|| bus::Auth::off(keys.clone(), config.node.clone()));
        let episodes = TypedSubscriber::declare(&session, keys.episode(), dims)
            .await?
            .verified(&auth);
        let policies = TypedSubscriber::declare(&session, keys.policy(), dims)
            .await?
            .verified(&auth);
        let states = TypedSubscriber::declare(&session, keys.state(), dims)
            .await?
            .verified(&auth);
        let actions = TypedPublisher::declare(&session, keys.action(), config.format, dims)
            .await?
            .signed(&auth);
        let status = TypedPublisher::declare(
            &session,
            keys.status(&config.node),
            WireFormat::Bincode,
            dims,
        )
        .await?
        .signed(&auth);
        let alive = declare_alive(&session, &keys, &config.node).await?;
        let mut runner = Runner {
            session,
            keys,
            config,
            auth,
            held_policies: PolicyStore::default(),
            active: None,
            held: VecDeque::new(),
            episodes,
            policies,
            states,
            actions,
            status,
            _alive: alive,
            started: Instant::now(),
            stats: RunnerStats::default(),
        };
        runner.fetch().await?;
        runner.report(Phase::Idle, None, "ready").await;
        Ok(runner)
    }

    /// The counters.
    pub fn stats(&self) -> RunnerStats {
        self.stats
    }

    /// The version of the policy accepted last.
    pub fn policy_version(&self) -> Option<u64> {
        self.held_policies.last()
    }

    /// Whether the policy of `version` is held.
    pub fn holds(&self, version: u64) -> bool {
        self.held_policies.get(version).is_some()
    }

    /// Serves until the session closes. Cancel-safe between messages.
    pub async fn run(&mut self) -> Result<(), RunnerError> {
        loop {
            tokio::select! {
                request = self.episodes.recv_valid() => match request {
                    Some(request) => self.on_request(request).await?,
                    None => return Ok(()),
                },
                policy = self.policies.recv_valid() => match policy {
                    Some(policy) => self.on_policy(policy).await?,
                    None => return Ok(()),
                },
                state = self.states.recv_valid() => match state {
                    Some(state) => self.on_state(state).await?,
                    None => return Ok(()),
                },
            }
        }
    }

    async fn fetch(&mut self) -> Result<(), RunnerError> {
        self.stats.fetches += 1;
        let fetched: Option<PolicyMsg> = fetch_latest(
            &self.session,
            self.keys.policy(),
            &self.config.dims,
            self.config.fetch_timeout,
            &self.auth,
        )
        .await?;
        match fetched {
            Some(policy) => self.held_policies.insert(policy),
            None => tracing::info!(key = %self.keys.policy(), "no policy queryable answered"),
        }
        Ok(())
    }

    /// Keeps `policy`; if the episode in progress waits for its version,
    /// starts answering it (its held states first).
    async fn on_policy(&mut self, policy: PolicyMsg) -> Result<(), RunnerError> {
        let version = policy.version;
        self.held_policies.insert(policy);
        let Some(active) = &self.active else {
            return Ok(());
        };
        if active.policy.is_some() || active.request.policy_version != version {
            return Ok(());
        }
        let episode = active.request.episode;
        match self.policy_for(&active.request) {
            Ok(policy) => {
                tracing::info!(
                    episode,
                    policy_version = version,
                    "the policy the episode waited for arrived; answering it"
                );
                if let Some(active) = &mut self.active {
                    active.policy = policy;
                }
                self.answer_held(episode).await
            }
            Err(err) => {
                tracing::error!(episode, reason = %err, "policy unusable; this episode is not answered");
                Ok(())
            }
        }
    }

    /// Answers the held states of `episode` (the active one).
    async fn answer_held(&mut self, episode: u64) -> Result<(), RunnerError> {
        let held: Vec<StateMsg> = std::mem::take(&mut self.held).into_iter().collect();
        for state in held {
            if state.episode == episode {
                self.on_state(state).await?;
            }
        }
        Ok(())
    }

    fn policy_for(&self, request: &EpisodeRequest) -> Result<Option<EpisodePolicy>, PolicyError> {
        match self.held_policies.get(request.policy_version) {
            Some(p) => EpisodePolicy::new(p, request.mode, request.seed).map(Some),
            None => Ok(None),
        }
    }

    async fn on_request(&mut self, request: EpisodeRequest) -> Result<(), RunnerError> {
        if let Some(active) = &self.active {
            if active.request.episode == request.episode {
                tracing::debug!(
                    episode = request.episode,
                    "repeated episode request ignored"
                );
                return Ok(());
            }
        }
        if !self.holds(request.policy_version) {
            self.fetch().await?;
        }
        let policy = match self.policy_for(&request) {
            Ok(Some(policy)) => Some(policy),
            Ok(None) => {
                // Published but not read yet, say, or its publisher died
                // before answering the query: the episode's states wait
                // for the version (a publication, a later answer).
                tracing::warn!(
                    key = %self.keys.policy(),
                    episode = request.episode,
                    requested = request.policy_version,
                    held = ?self.held_policies.arrival,
                    "no policy of the requested version yet; the episode waits for it"
                );
                None
            }
            Err(err) => {
                tracing::error!(episode = request.episode, reason = %err, "policy unusable; this episode is not answered");
                None
            }
        };
        self.stats.episodes += 1;
        tracing::info!(
            episode = request.episode,
            policy_version = request.policy_version,
            mode = ?request.mode,
            "episode"
        );
        let episode = request.episode;
        self.active = Some(Active { request, policy });
        self.report(Phase::Rollout, Some(episode), "").await;
        self.answer_held(episode).await
    }

    async fn on_state(&mut self, state: StateMsg) -> Result<(), RunnerError> {
        let Some(active) = &self.active else {
            self.hold(state);
            return Ok(());
        };
        if state.episode != active.request.episode {
            self.hold(state);
            return Ok(());
        }
        let Some(policy) = &active.policy else {
            // Waiting for the requested version (see `on_request`).
            self.hold(state);
            return Ok(());
        };
        let u = match policy.action(state.step, &state.x) {
            Ok(u) => u,
            Err(err) => {
                tracing::error!(key = %self.keys.state(), episode = state.episode, step = state.step,
                    reason = %err, "cannot compute an action");
                return Ok(());
            }
        };
        let action = ActionMsg {
            episode: state.episode,
            step: state.step,
            policy_version: active.request.policy_version,
            u,
        };
        if let Some(delay) = self.config.answer_delay {
            tokio::time::sleep(delay).await;
        }
        match self.actions.put(&action).await {
            Ok(()) => self.stats.actions += 1,
            // An action that fails validation (dimension) is this policy's
            // fault, not the bus's: log it and keep serving.
            Err(BusError::Invalid { key, source }) => {
                tracing::error!(%key, reason = %source, "computed action is invalid; not sent");
            }
            Err(err) => return Err(err.into()),
        }
        Ok(())
    }

    /// Keeps a state whose episode has not been requested (yet).
    fn hold(&mut self, state: StateMsg) {
        let stale = self
            .active
            .as_ref()
            .is_some_and(|a| state.episode < a.request.episode);
        if stale {
            tracing::debug!(
                episode = state.episode,
                step = state.step,
                "state of a past episode ignored"
            );
            return;
        }
        if self.held.len() == MAX_HELD_STATES {
            self.held.pop_front();
        }
        self.held.push_back(state);
    }

    async fn report(&self, phase: Phase, episode: Option<u64>, message: &str) {
        let status = StatusMsg {
            node: self.config.node.to_string(),
            phase,
            episode,
            iteration: None,
            predicted_j: None,
            nlml: None,
            elapsed_secs: self.started.elapsed().as_secs_f64(),
            timings: Vec::new(),
            message: message.to_owned(),
        };
        if let Err(err) = self.status.put(&status).await {
            tracing::warn!(reason = %err, "status not published");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(version: u64, b: f64) -> PolicyMsg {
        PolicyMsg {
            version,
            controller: bus::ControllerParams::Linear {
                w: vec![vec![0.0, 0.0]],
                b: vec![b],
            },
            u_max: vec![1.0],
        }
    }

    #[test]
    fn a_far_future_version_does_not_hide_the_requested_one() {
        let mut store = PolicyStore::default();
        store.insert(policy(1_000_000, 9.0));
        store.insert(policy(2, 0.5));
        assert_eq!(store.get(2), Some(&policy(2, 0.5)));
        assert_eq!(store.get(1_000_000).map(|p| p.version), Some(1_000_000));
        assert_eq!(store.get(3), None);
        assert_eq!(store.last(), Some(2));
    }

    #[test]
    fn the_store_is_bounded_and_drops_the_oldest() {
        let mut store = PolicyStore::default();
        for v in 0..(MAX_POLICIES as u64 + 3) {
            store.insert(policy(v, 0.0));
        }
        assert_eq!(store.by_version.len(), MAX_POLICIES);
        assert_eq!(store.get(0), None);
        assert_eq!(store.get(2), None);
        assert!(store.get(3).is_some());
        // A repeated version replaces its copy without a new arrival.
        store.insert(policy(5, 1.0));
        assert_eq!(store.get(5), Some(&policy(5, 1.0)));
        assert_eq!(store.arrival.len(), MAX_POLICIES);
    }
}
