//! The learner on the bus: runs an experiment's protocol.
//!
//! 1. Waits for the plant's and the runner's liveliness tokens (and any
//!    other node named in [`NodeConfig::wait_for`], e.g. `lab`).
//! 2. Publishes policy version 0, random actions within the bounds, on
//!    `pilco/<run>/policy` and answers queries on that key with the current
//!    policy from then on.
//! 3. Runs `random_episodes` episodes in random mode, then `learn_episodes`
//!    times: trains the GP, optimises the policy ([`crate::improve`]),
//!    publishes it as version `k`, runs one episode with it.
//! 4. Publishes [`Phase::Done`] and returns the records.
//!
//! An episode is one [`EpisodeRequest`] and the [`RolloutMsg`] with the
//! same episode number. Episode numbers on the wire count requests: if the
//! plant or the runner (re)starts (its liveliness token appears) while an
//! episode is in flight, the request is re-issued under the next number,
//! with the same seed and policy, which preempts whatever is left of the
//! old one. Without restarts the wire numbers are the episode indices. A
//! learner restarted mid-run starts past every number used before it
//! ([`NodeConfig::first_wire`]).
//!
//! Progress goes to `pilco/<run>/status/<node>` ([`StatusMsg`]: phase,
//! episode index, optimiser evaluations, predicted `J`, nlml, timings).

use crate::experiment::Experiment;
use crate::improve::{ImproveError, Improvement, LearnConfig, Progress};
use crate::protocol::{
    EpisodePlan, Iteration, Paired, Pairing, Prepared, Protocol, ProtocolError, Step,
};
use bus::zenoh::bytes::Encoding;
use bus::zenoh::liveliness::LivelinessToken;
use bus::zenoh::query::Queryable;
use bus::zenoh::sample::SampleKind;
use bus::zenoh::{Session, Wait};
use bus::{
    declare_alive, encode, BusError, Channel, Dims, EpisodeRequest, NodeName, Phase, PolicyMsg,
    PredictionMsg, RolloutMsg, RunKeys, StatusMsg, Timing, TypedPublisher, TypedSubscriber,
    WireFormat,
};
use std::collections::BTreeSet;
use std::fmt;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};
use thiserror::Error;

/// Why the learner stopped before finishing the protocol.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum LearnerError {
    /// Talking to Zenoh failed (including nodes that never came alive).
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The experiment's settings could not be turned into maths objects.
    #[error("learning iteration {iteration}: {source}")]
    Improve {
        /// Learning iteration (0-based).
        iteration: u32,
        /// What failed.
        #[source]
        source: crate::improve::ImproveError,
    },
    /// The protocol engine refused a step.
    #[error(transparent)]
    Protocol(ProtocolError),
    /// No rollout arrived in time.
    #[error("no rollout for episode {index} (wire episode {wire}) within {waited:?}; nodes gone: {gone}")]
    EpisodeTimeout {
        /// Episode index.
        index: u32,
        /// Episode number of the last request.
        wire: u64,
        /// How long was waited.
        waited: Duration,
        /// Participants whose liveliness token had gone.
        gone: String,
    },
    /// The Zenoh session closed.
    #[error("the Zenoh session closed")]
    Closed,
    /// The learning thread panicked or was cancelled.
    #[error("the learning thread failed: {0}")]
    Join(String),
}

/// Settings of the learner node.
#[derive(Debug, Clone)]
pub struct NodeConfig {
    /// This node's name.
    pub node: NodeName,
    /// The plant's node name.
    pub plant_node: NodeName,
    /// The runner's node name.
    pub runner_node: NodeName,
    /// Further nodes to wait for before the first episode (e.g. `lab`, so
    /// that it sees every rollout).
    pub wait_for: Vec<NodeName>,
    /// How long to wait for them.
    pub alive_timeout: Duration,
    /// How long one episode may take.
    pub episode_timeout: Duration,
    /// Wire format of what the learner publishes.
    pub format: WireFormat,
    /// Sender checks and signing; `None`: off.
    pub auth: Option<bus::Auth>,
    /// The first wire episode number (at least the episode offset): past
    /// every number an earlier learner of the run requested, when one is
    /// restarted mid-run.
    pub first_wire: u64,
}

impl NodeConfig {
    /// `learner`, waiting for `sim-valve` and `policy-runner` for 30 s,
    /// 600 s per episode, bincode.
    pub fn new(node: NodeName, plant_node: NodeName, runner_node: NodeName) -> Self {
        NodeConfig {
            node,
            plant_node,
            runner_node,
            wait_for: Vec::new(),
            alive_timeout: Duration::from_secs(30),
            episode_timeout: Duration::from_secs(600),
            format: WireFormat::Bincode,
            auth: None,
            first_wire: 0,
        }
    }
}

pub use crate::protocol::{EpisodeRecord, Outcome};

type SharedPolicy = Arc<Mutex<Option<PolicyMsg>>>;

/// The learner node; see the module docs.
pub struct LearnerNode {
    session: Session,
    keys: RunKeys,
    config: NodeConfig,
    exp: Experiment,
    dims: Dims,
    episodes: TypedPublisher<EpisodeRequest>,
    policies: TypedPublisher<PolicyMsg>,
    predictions: TypedPublisher<PredictionMsg>,
    status: TypedPublisher<StatusMsg>,
    rollouts: TypedSubscriber<RolloutMsg>,
    /// Declared once the participants are alive (see [`LearnerNode::run`]).
    liveliness: Option<
        bus::zenoh::pubsub::Subscriber<
            bus::zenoh::handlers::FifoChannelHandler<bus::zenoh::sample::Sample>,
        >,
    >,
    current: SharedPolicy,
    _queryable: Queryable<()>,
    _alive: LivelinessToken,
    gone: BTreeSet<NodeName>,
    next_wire: u64,
    started: Instant,
}

impl fmt::Debug for LearnerNode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LearnerNode")
            .field("run", &self.keys.run())
            .field("config", &self.config)
            .field("next_wire", &self.next_wire)
            .finish_non_exhaustive()
    }
}

fn zenoh_err(context: &str) -> impl FnOnce(bus::zenoh::Error) -> BusError + '_ {
    move |source| BusError::Zenoh {
        context: context.to_owned(),
        source,
    }
}

impl LearnerNode {
    /// Declares everything (publishers, the rollout subscriber, the policy
    /// queryable, the liveliness token). `exp` must be validated.
    pub async fn start(
        session: Session,
        keys: RunKeys,
        config: NodeConfig,
        exp: Experiment,
    ) -> Result<Self, LearnerError> {
        // Refuse bad learning settings before anything is declared.
        LearnConfig::from_experiment(&exp).map_err(|source| LearnerError::Improve {
            iteration: 0,
            source,
        })?;
        let dims = Dims::new(exp.state_dim(), exp.action_dim());
        let format = config.format;
        let auth = config
            .auth
            .clone()
            .unwrap_or_else(|| bus::Auth::off(keys.clone(), config.node.clone()));
        let episodes = TypedPublisher::declare(&session, keys.episode(), format, dims)
            .await?
            .signed(&auth);
        let policies = TypedPublisher::declare(&session, keys.policy(), format, dims)
            .await?
            .signed(&auth);
        let predictions = TypedPublisher::declare(&session, keys.prediction(), format, dims)
            .await?
            .signed(&auth);
        let status = TypedPublisher::declare(&session, keys.status(&config.node), format, dims)
            .await?
            .signed(&auth);
        let rollouts = TypedSubscriber::declare(&session, keys.rollout(), dims)
            .await?
            .verified(&auth);
        let current: SharedPolicy = Arc::new(Mutex::new(None));
        let queryable = {
            let current = Arc::clone(&current);
            let policy_key = keys.policy();
            session
                .declare_queryable(keys.policy())
                .callback(move |query| {
                    let policy = current
                        .lock()
                        .unwrap_or_else(PoisonError::into_inner)
                        .clone();
                    let Some(policy) = policy else { return };
                    match encode(&policy, format) {
                        Ok((payload, encoding)) => {
                            let tag = auth.sign(policy_key.as_str(), &payload.to_bytes());
                            if let Err(err) = query
                                .reply(policy_key.clone(), payload)
                                .encoding::<Encoding>(encoding)
                                .attachment(tag)
                                .wait()
                            {
                                tracing::warn!(key = %policy_key, reason = %err, "policy query not answered");
                            }
                        }
                        Err(err) => tracing::error!(reason = %err, "cannot encode the policy"),
                    }
                })
                .await
                .map_err(zenoh_err("declaring the policy queryable"))?
        };
        let alive = declare_alive(&session, &keys, &config.node).await?;
        Ok(LearnerNode {
            session,
            keys,
            config,
            exp,
            dims,
            episodes,
            policies,
            predictions,
            status,
            rollouts,
            liveliness: None,
            current,
            _queryable: queryable,
            _alive: alive,
            gone: BTreeSet::new(),
            next_wire: 0,
            started: Instant::now(),
        })
    }

    /// The session.
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Runs the whole protocol.
    pub async fn run(&mut self) -> Result<Outcome, LearnerError> {
        let fresh = Prepared::fresh(&self.exp);
        self.run_prepared(fresh).await
    }

    /// [`LearnerNode::run`] from earlier data ([`crate::offline::Preload`]):
    /// the dataset starts with its transitions, the protocol at its episode
    /// offset, and the first learning iteration warm-starts from its policy.
    /// The protocol itself is [`crate::protocol::Protocol`]'s; this node
    /// carries its steps over the bus.
    pub async fn run_prepared(&mut self, start: Prepared) -> Result<Outcome, LearnerError> {
        let mut waiting = vec![
            self.config.plant_node.clone(),
            self.config.runner_node.clone(),
        ];
        waiting.extend(self.config.wait_for.iter().cloned());
        self.report(Phase::Starting, None, None, "waiting for the other nodes")
            .await;
        self.wait_alive(&waiting).await?;

        self.next_wire = self
            .next_wire
            .max(u64::from(start.episode_offset))
            .max(self.config.first_wire);
        let mut protocol = Protocol::new(&self.exp, start).map_err(engine_err)?;
        for policy in protocol.policies().to_vec() {
            self.publish_policy(&policy).await?;
        }
        loop {
            match protocol.next_step() {
                Step::Done => break,
                Step::Episode(plan) => {
                    let rollout = self.run_episode(&plan, &protocol).await?;
                    let cost = rollout.cost;
                    protocol.record(&plan, rollout).map_err(engine_err)?;
                    tracing::info!(
                        index = plan.index,
                        cost,
                        transitions = protocol.data().len(),
                        "rollout received"
                    );
                }
                Step::Learn(iteration) => {
                    let result = self.learn(&iteration).await?;
                    let done = protocol.complete(&iteration, result).map_err(engine_err)?;
                    if let Some(source) = &done.failure {
                        self.report(
                            Phase::Optimising,
                            Some(iteration.index),
                            None,
                            &format!(
                                "iteration {} failed ({source}); previous policy kept",
                                iteration.iteration
                            ),
                        )
                        .await;
                    }
                    let (policy, improvement) = (done.policy.clone(), done.improvement);
                    tracing::info!(
                        version = policy.version,
                        predicted_j = improvement.predicted_j,
                        nlml = improvement.nlml,
                        model = %improvement.model_description(),
                        transitions = improvement.transitions,
                        train_secs = improvement.train_secs,
                        optimise_secs = improvement.optimise_secs,
                        status = %improvement.status,
                        "policy published"
                    );
                    // The prediction first: whoever sees the policy can
                    // already have what the model expects of it.
                    if done.failure.is_none() {
                        if let Some(p) = improvement.prediction(policy.version, iteration.index) {
                            self.predictions.put(&p).await?;
                        }
                    }
                    self.publish_policy(&policy).await?;
                }
            }
        }
        self.report(Phase::Done, None, None, "all episodes done")
            .await;
        Ok(protocol.finish().0)
    }

    /// Waits until every node of `nodes` has a liveliness token, on the
    /// learner's one liveliness subscriber (declared with history), which
    /// then keeps reporting restarts. (Not `bus::wait_for_alive`: in Zenoh
    /// 1.10 declaring and undeclaring a second liveliness subscriber of the
    /// same key in a session stops Put samples reaching the first.)
    async fn wait_alive(&mut self, nodes: &[NodeName]) -> Result<(), LearnerError> {
        let sub = self
            .session
            .liveliness()
            .declare_subscriber(self.keys.alive_all())
            .history(true)
            .await
            .map_err(zenoh_err("declaring the liveliness subscriber"))?;
        let mut missing: BTreeSet<NodeName> = nodes.iter().cloned().collect();
        let deadline = tokio::time::Instant::now() + self.config.alive_timeout;
        while !missing.is_empty() {
            match tokio::time::timeout_at(deadline, sub.recv_async()).await {
                Ok(Ok(sample)) => {
                    if let Some(Channel::Alive(node)) = self.keys.classify(sample.key_expr()) {
                        match sample.kind() {
                            SampleKind::Put => {
                                missing.remove(&node);
                            }
                            SampleKind::Delete => {
                                if nodes.contains(&node) {
                                    missing.insert(node);
                                }
                            }
                        }
                    }
                }
                Ok(Err(_)) => return Err(LearnerError::Closed),
                Err(_) => {
                    return Err(BusError::NotAlive {
                        missing: missing.iter().map(|n| n.to_string()).collect(),
                        waited: self.config.alive_timeout,
                    }
                    .into())
                }
            }
        }
        self.liveliness = Some(sub);
        Ok(())
    }

    async fn publish_policy(&self, policy: &PolicyMsg) -> Result<(), LearnerError> {
        *self.current.lock().unwrap_or_else(PoisonError::into_inner) = Some(policy.clone());
        self.policies.put(policy).await?;
        Ok(())
    }

    fn is_participant(&self, sample: &bus::zenoh::sample::Sample) -> bool {
        matches!(self.keys.classify(sample.key_expr()),
            Some(Channel::Alive(node)) if node == self.config.plant_node || node == self.config.runner_node)
    }

    /// Tracks which participants are gone.
    fn on_liveliness(&mut self, sample: &bus::zenoh::sample::Sample) {
        let Some(Channel::Alive(node)) = self.keys.classify(sample.key_expr()) else {
            return;
        };
        if node != self.config.plant_node && node != self.config.runner_node {
            return;
        }
        match sample.kind() {
            SampleKind::Delete => {
                tracing::warn!(%node, "node's liveliness token is gone");
                self.gone.insert(node);
            }
            SampleKind::Put => {
                if self.gone.remove(&node) {
                    tracing::warn!(%node, "node is back");
                }
            }
        }
    }

    fn drain_liveliness(&mut self) {
        let mut samples = Vec::new();
        if let Some(sub) = &self.liveliness {
            while let Ok(Some(sample)) = sub.try_recv() {
                samples.push(sample);
            }
        }
        for sample in &samples {
            self.on_liveliness(sample);
        }
    }

    async fn next_liveliness(&self) -> Option<bus::zenoh::sample::Sample> {
        match &self.liveliness {
            Some(sub) => sub.recv_async().await.ok(),
            None => std::future::pending().await,
        }
    }

    /// Publishes `request` under the next wire number and pairs by it;
    /// returns a rollout that already answers it (one that came early).
    async fn request(
        &mut self,
        request: &mut EpisodeRequest,
        pairing: &mut Pairing,
    ) -> Result<Option<RolloutMsg>, LearnerError> {
        request.episode = self.next_wire;
        self.next_wire += 1;
        let early = pairing.on_request(request.clone());
        self.episodes.put(request).await?;
        Ok(early.map(|(_, rollout)| rollout))
    }

    /// Runs episode `plan` over the bus: requests it, re-issues it when a
    /// participant restarts, and returns the rollout that answers it
    /// ([`crate::protocol::answers`]) and fits the dataset.
    async fn run_episode(
        &mut self,
        plan: &EpisodePlan,
        protocol: &Protocol,
    ) -> Result<RolloutMsg, LearnerError> {
        let index = plan.index;
        let mut request = plan.request(0);
        let mut pairing = Pairing::default();
        self.drain_liveliness();
        if let Some(rollout) = self.request(&mut request, &mut pairing).await? {
            return Ok(rollout);
        }
        self.report(Phase::Rollout, Some(index), None, "").await;
        tracing::info!(
            index,
            wire = request.episode,
            mode = ?plan.mode,
            policy_version = plan.policy_version,
            "episode requested"
        );
        let deadline = tokio::time::Instant::now() + self.config.episode_timeout;
        let rollout_key = self.keys.rollout();
        loop {
            tokio::select! {
                rollout = self.rollouts.recv_valid() => {
                    let Some(rollout) = rollout else { return Err(LearnerError::Closed) };
                    if let Err(err) = protocol.check(&rollout) {
                        tracing::error!(key = %rollout_key, reason = %err, "rejected message");
                        continue;
                    }
                    match pairing.on_rollout(rollout) {
                        Paired::Answered { rollout, .. } => return Ok(rollout),
                        Paired::Mismatch { reason } => {
                            tracing::error!(key = %rollout_key, episode = request.episode,
                                reason, "rejected message");
                        }
                        _ => {
                            tracing::warn!(key = %rollout_key, waiting_for = request.episode,
                                "rollout of another episode ignored");
                        }
                    }
                }
                sample = self.next_liveliness() => {
                    let Some(sample) = sample else { return Err(LearnerError::Closed) };
                    // A participant's token appears only when it (re)starts:
                    // whatever it missed of this episode, it gets it again.
                    self.on_liveliness(&sample);
                    if sample.kind() == SampleKind::Put && self.is_participant(&sample) {
                        let old = request.episode;
                        let early = self.request(&mut request, &mut pairing).await?;
                        tracing::warn!(index, old, new = request.episode,
                            "a participant restarted; episode re-issued");
                        if let Some(rollout) = early {
                            return Ok(rollout);
                        }
                    }
                }
                () = tokio::time::sleep_until(deadline) => {
                    return Err(LearnerError::EpisodeTimeout {
                        index,
                        wire: request.episode,
                        waited: self.config.episode_timeout,
                        gone: if self.gone.is_empty() {
                            "none".into()
                        } else {
                            self.gone.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(", ")
                        },
                    });
                }
            }
        }
    }

    /// Runs `it` on a blocking thread, reporting its progress; the
    /// iteration's own failure is returned for the protocol to judge.
    async fn learn(
        &mut self,
        it: &Iteration,
    ) -> Result<Result<Improvement, ImproveError>, LearnerError> {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<Progress>(64);
        let job = it.clone();
        let index = it.index;
        let handle = tokio::task::spawn_blocking(move || {
            let mut progress = |p: Progress| {
                // Progress may be dropped; the result may not.
                let _ = tx.try_send(p);
            };
            job.run(&mut progress)
        });
        tokio::pin!(handle);
        let mut nlml = None;
        let mut last_report = Instant::now() - Duration::from_secs(1);
        let result = loop {
            tokio::select! {
                result = &mut handle => break result,
                progress = rx.recv() => match progress {
                    Some(Progress::Training) => {
                        self.report(Phase::Training, Some(index), None, "training the dynamics model").await;
                    }
                    Some(Progress::Trained { nlml: v }) => nlml = Some(v),
                    Some(Progress::Optimising { start, evals, best_j })
                        if last_report.elapsed() >= Duration::from_millis(100) => {
                            last_report = Instant::now();
                            let status = StatusMsg {
                                node: self.config.node.to_string(),
                                phase: Phase::Optimising,
                                episode: Some(u64::from(index)),
                                iteration: Some(u32::try_from(evals).unwrap_or(u32::MAX)),
                                predicted_j: Some(best_j).filter(|j| j.is_finite()),
                                nlml: nlml.filter(|v: &f64| v.is_finite()),
                                elapsed_secs: self.started.elapsed().as_secs_f64(),
                                timings: Vec::new(),
                                message: format!("optimisation run {start}"),
                            };
                            self.put_status(&status).await;
                    }
                    Some(_) | None => {}
                },
            }
        };
        let result = result.map_err(|e| LearnerError::Join(e.to_string()))?;
        if let Ok(improvement) = &result {
            let status = StatusMsg {
                node: self.config.node.to_string(),
                phase: Phase::Optimising,
                episode: Some(u64::from(index)),
                iteration: Some(u32::try_from(improvement.evals).unwrap_or(u32::MAX)),
                predicted_j: Some(improvement.predicted_j).filter(|j| j.is_finite()),
                nlml: Some(improvement.nlml).filter(|v| v.is_finite()),
                elapsed_secs: self.started.elapsed().as_secs_f64(),
                timings: vec![
                    Timing {
                        label: "train".into(),
                        secs: improvement.train_secs,
                    },
                    Timing {
                        label: "optimise".into(),
                        secs: improvement.optimise_secs,
                    },
                ],
                message: format!(
                    "{} on {} transitions; optimised: {}",
                    improvement.model_description(),
                    improvement.transitions,
                    improvement.status
                ),
            };
            self.put_status(&status).await;
        }
        Ok(result)
    }

    async fn report(
        &self,
        phase: Phase,
        episode: Option<u32>,
        iteration: Option<u32>,
        message: &str,
    ) {
        let status = StatusMsg {
            node: self.config.node.to_string(),
            phase,
            episode: episode.map(u64::from),
            iteration,
            predicted_j: None,
            nlml: None,
            elapsed_secs: self.started.elapsed().as_secs_f64(),
            timings: Vec::new(),
            message: message.to_owned(),
        };
        self.put_status(&status).await;
    }

    async fn put_status(&self, status: &StatusMsg) {
        if let Err(err) = self.status.put(status).await {
            tracing::warn!(reason = %err, "status not published");
        }
    }

    /// Publishes a failure status (before exiting on an error).
    pub async fn report_failure(&self, err: &LearnerError) {
        self.report(Phase::Failed, None, None, &err.to_string())
            .await;
    }

    /// The dimensions messages are checked against.
    pub fn dims(&self) -> Dims {
        self.dims
    }
}

/// A protocol error as the node reports it.
fn engine_err(err: ProtocolError) -> LearnerError {
    match err {
        ProtocolError::Improve { iteration, source } => LearnerError::Improve { iteration, source },
        ProtocolError::Config(source) => LearnerError::Improve {
            iteration: 0,
            source,
        },
        other => LearnerError::Protocol(other),
    }
}
