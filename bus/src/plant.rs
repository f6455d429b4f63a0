//! The plant-node loop that simulators and real-robot bridges share.
//!
//! Implement [`Plant`] (reset, step, dimensions, bounds, period), hand it to
//! [`PlantNode::builder`] with a cost function, and [`PlantNode::run`] it:
//!
//! 1. Wait for an [`EpisodeRequest`] on `pilco/<run>/episode`.
//! 2. `reset(seed)`, then for `step` in `0..horizon`: wait until the step's
//!    tick `t0 + step · dt` on the injected [`Clock`], publish
//!    [`StateMsg`] `(episode, step)`, wait for the [`ActionMsg`] of
//!    `(episode, step)` with the request's `policy_version`, clip it to the
//!    bounds, `step(u)`.
//! 3. At `t0 + horizon · dt` publish the [`RolloutMsg`] (`horizon + 1` states,
//!    the actions the plant reports as applied, late steps, per-state costs).
//!
//! No state is published for step `horizon`: it is the rollout's last state.
//!
//! [`StepTiming::Lockstep`] waits for each action as long as it takes (with a
//! [`SimClock`] by default, so `t_secs` is exactly `step · dt` and runs are
//! reproducible). [`StepTiming::RealTime`] gives each action a deadline
//! (`tick + action_deadline`, default one `dt`) on a [`WallClock`] by default;
//! past it the [`Fallback`] is applied and counted in `late_steps`. Both are
//! the same loop: lockstep is real-time without a deadline.
//!
//! Actions for another episode, step or policy version are ignored and logged
//! at warn level; samples that do not decode or validate are logged at error
//! level with their key and reason. A new `EpisodeRequest` with another
//! episode number preempts the running episode (no rollout is published for
//! it); a repeated request for the running episode is ignored. A failing or
//! misbehaving plant (error, wrong dimension, NaN) aborts the episode. The
//! loop keeps running in every case.

use crate::clock::{Clock, SimClock, WallClock};
use crate::codec::log_rejected;
use crate::codec::WireFormat;
use crate::error::BusError;
use crate::keys::{NodeName, RunKeys};
use crate::messages::{
    check_vec, ActionBounds, ActionMsg, Dims, EpisodeRequest, Message, RolloutMsg, StateMsg,
    ValidationError,
};
use crate::session::{declare_alive, Auth, TypedPublisher, TypedSubscriber};
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use zenoh::liveliness::LivelinessToken;
use zenoh::Session;

/// What one step of a plant produced.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The observation after the step, `state_dim` long.
    pub observation: Vec<f64>,
    /// The action the plant actually applied (after any clipping or rate
    /// limiting of its own), `action_dim` long.
    pub applied_action: Vec<f64>,
}

/// A plant failed (e.g. a robot bridge lost its connection).
#[derive(Debug, Error)]
#[error("plant error: {message}")]
#[non_exhaustive]
pub struct PlantError {
    /// What went wrong.
    pub message: String,
    /// The underlying error, if any.
    #[source]
    pub source: Option<Box<dyn std::error::Error + Send + Sync>>,
}

impl PlantError {
    /// An error with a message.
    pub fn new(message: impl Into<String>) -> Self {
        PlantError {
            message: message.into(),
            source: None,
        }
    }

    /// An error with a message and a cause.
    pub fn with_source(
        message: impl Into<String>,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        PlantError {
            message: message.into(),
            source: Some(Box::new(source)),
        }
    }
}

/// A system the loop can drive: a simulator or a bridge to a real robot.
///
/// `step` applies `action` (already clipped to [`Plant::action_bounds`]) for
/// one period and returns the observation at the end of it. In real-time
/// mode the loop calls `step` as soon as the action is known (or the
/// deadline passed) and publishes the returned observation at the next tick.
pub trait Plant: Send {
    /// Dimension of the observation.
    fn state_dim(&self) -> usize;
    /// Dimension of the action.
    fn action_dim(&self) -> usize;
    /// Bounds actions are clipped to.
    fn action_bounds(&self) -> ActionBounds;
    /// Control period, seconds.
    fn dt_secs(&self) -> f64;
    /// Resets to the initial state (randomised by `seed`) and returns the
    /// first observation.
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, PlantError>;
    /// Applies `action` for one period.
    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, PlantError>;
}

/// Cost of one observation, `c(x_t)`; the rollout's cost is `Σ_{t=0}^{H} c(x_t)`.
pub type CostFn = Box<dyn Fn(&[f64]) -> f64 + Send + Sync>;

/// What real-time mode applies when an action is late.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Fallback {
    /// The previous applied action (zero, clipped to the bounds, at step 0).
    #[default]
    HoldLast,
    /// Zero, clipped to the bounds.
    Zero,
}

/// When the plant steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StepTiming {
    /// Step only once the action for `(episode, step)` has arrived.
    #[default]
    Lockstep,
    /// Step on the clock every `dt`; late actions are replaced.
    RealTime {
        /// What replaces a late action.
        fallback: Fallback,
        /// How long after its tick an action may arrive, in `(0, dt]`;
        /// `None` = one `dt`.
        action_deadline: Option<Duration>,
    },
}

#[derive(Debug, Default)]
struct StatsInner {
    episodes_completed: AtomicU64,
    episodes_aborted: AtomicU64,
    rejected_messages: AtomicU64,
    stale_actions: AtomicU64,
    late_steps: AtomicU64,
}

/// Counters of a running [`PlantNode`], shareable across tasks.
#[derive(Debug, Clone, Default)]
pub struct PlantStats(Arc<StatsInner>);

/// A copy of the counters at one moment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PlantStatsSnapshot {
    /// Episodes whose rollout was published.
    pub episodes_completed: u64,
    /// Episodes preempted or aborted (no rollout).
    pub episodes_aborted: u64,
    /// Samples that did not decode or validate.
    pub rejected_messages: u64,
    /// Valid actions for another episode, step or policy version.
    pub stale_actions: u64,
    /// Steps that used the fallback action.
    pub late_steps: u64,
}

impl PlantStats {
    /// The current counter values.
    pub fn snapshot(&self) -> PlantStatsSnapshot {
        let s = &self.0;
        PlantStatsSnapshot {
            episodes_completed: s.episodes_completed.load(Ordering::Relaxed),
            episodes_aborted: s.episodes_aborted.load(Ordering::Relaxed),
            rejected_messages: s.rejected_messages.load(Ordering::Relaxed),
            stale_actions: s.stale_actions.load(Ordering::Relaxed),
            late_steps: s.late_steps.load(Ordering::Relaxed),
        }
    }

    fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

/// Builds a [`PlantNode`]; see [`PlantNode::builder`].
pub struct PlantNodeBuilder<P> {
    plant: P,
    cost: CostFn,
    timing: StepTiming,
    clock: Option<Arc<dyn Clock>>,
    format: WireFormat,
    alive_as: Option<NodeName>,
    auth: Option<Auth>,
}

impl<P> fmt::Debug for PlantNodeBuilder<P> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PlantNodeBuilder")
            .field("timing", &self.timing)
            .field("clock", &self.clock)
            .field("format", &self.format)
            .field("alive_as", &self.alive_as)
            .finish_non_exhaustive()
    }
}

impl<P: Plant> PlantNodeBuilder<P> {
    /// Lockstep (default) or real-time.
    pub fn timing(mut self, timing: StepTiming) -> Self {
        self.timing = timing;
        self
    }

    /// Real-time with `fallback` and a deadline of one `dt`.
    pub fn realtime(self, fallback: Fallback) -> Self {
        self.timing(StepTiming::RealTime {
            fallback,
            action_deadline: None,
        })
    }

    /// The clock; default [`SimClock`] in lockstep, [`WallClock`] in real time.
    pub fn clock(mut self, clock: Arc<dyn Clock>) -> Self {
        self.clock = Some(clock);
        self
    }

    /// Wire format of published states and rollouts (default bincode).
    pub fn format(mut self, format: WireFormat) -> Self {
        self.format = format;
        self
    }

    /// Declare the liveliness token `alive/<node>` once the subscribers are
    /// in place, so "alive" means "ready for episodes".
    pub fn alive_as(mut self, node: NodeName) -> Self {
        self.alive_as = Some(node);
        self
    }

    /// Sign what the plant publishes, and accept episode requests and
    /// actions only from their owners, with `auth` (see [`Auth`]).
    pub fn auth(mut self, auth: Auth) -> Self {
        self.auth = Some(auth);
        self
    }

    /// Checks the plant's parameters and declares publishers, subscribers
    /// and (if asked) the liveliness token.
    pub async fn build(self, session: &Session, keys: &RunKeys) -> Result<PlantNode<P>, BusError> {
        let state_dim = self.plant.state_dim();
        let action_dim = self.plant.action_dim();
        if state_dim == 0 || action_dim == 0 {
            return Err(BusError::PlantConfig(format!(
                "state_dim {state_dim} and action_dim {action_dim} must be positive"
            )));
        }
        let dt_secs = self.plant.dt_secs();
        let dt = Duration::try_from_secs_f64(dt_secs)
            .ok()
            .filter(|dt| !dt.is_zero())
            .ok_or_else(|| {
                BusError::PlantConfig(format!("dt_secs {dt_secs} is not a positive duration"))
            })?;
        let bounds = self.plant.action_bounds();
        bounds
            .validate("action_bounds", Some(action_dim))
            .map_err(|e| BusError::PlantConfig(e.to_string()))?;
        if let StepTiming::RealTime {
            action_deadline: Some(d),
            ..
        } = self.timing
        {
            if d.is_zero() || d > dt {
                return Err(BusError::PlantConfig(format!(
                    "action_deadline {d:?} must be positive and at most dt ({dt:?})"
                )));
            }
        }
        let clock = match (self.clock, self.timing) {
            (Some(clock), _) => clock,
            (None, StepTiming::Lockstep) => Arc::new(SimClock::new()) as Arc<dyn Clock>,
            (None, StepTiming::RealTime { .. }) => Arc::new(WallClock::new()),
        };
        let dims = Dims::new(state_dim, action_dim);
        let mut state_pub =
            TypedPublisher::declare(session, keys.state(), self.format, dims).await?;
        let mut rollout_pub =
            TypedPublisher::declare(session, keys.rollout(), self.format, dims).await?;
        let mut episode_sub = TypedSubscriber::declare(session, keys.episode(), dims).await?;
        let mut action_sub = TypedSubscriber::declare(session, keys.action(), dims).await?;
        if let Some(auth) = &self.auth {
            state_pub = state_pub.signed(auth);
            rollout_pub = rollout_pub.signed(auth);
            episode_sub = episode_sub.verified(auth);
            action_sub = action_sub.verified(auth);
        }
        let alive = match &self.alive_as {
            Some(node) => Some(declare_alive(session, keys, node).await?),
            None => None,
        };
        Ok(PlantNode {
            plant: self.plant,
            cost: self.cost,
            timing: self.timing,
            clock,
            bounds,
            dims,
            dt,
            state_pub,
            rollout_pub,
            episode_sub,
            action_sub,
            stats: PlantStats::default(),
            _alive: alive,
        })
    }
}

/// A running plant node; see the module docs for the protocol.
pub struct PlantNode<P> {
    plant: P,
    cost: CostFn,
    timing: StepTiming,
    clock: Arc<dyn Clock>,
    bounds: ActionBounds,
    dims: Dims,
    dt: Duration,
    state_pub: TypedPublisher<StateMsg>,
    rollout_pub: TypedPublisher<RolloutMsg>,
    episode_sub: TypedSubscriber<EpisodeRequest>,
    action_sub: TypedSubscriber<ActionMsg>,
    stats: PlantStats,
    _alive: Option<LivelinessToken>,
}

impl<P> fmt::Debug for PlantNode<P> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PlantNode")
            .field("timing", &self.timing)
            .field("clock", &self.clock)
            .field("dims", &self.dims)
            .field("dt", &self.dt)
            .field("state_pub", &self.state_pub)
            .field("action_sub", &self.action_sub)
            .finish_non_exhaustive()
    }
}

enum Waited {
    Action(Vec<f64>),
    Late,
    Preempted(EpisodeRequest),
    Closed,
}

enum EpisodeEnd {
    Done(RolloutMsg),
    Preempted(EpisodeRequest),
    Aborted,
    Closed,
}

impl<P: Plant> PlantNode<P> {
    /// Starts building a node for `plant` with the per-state cost `cost`.
    pub fn builder(
        plant: P,
        cost: impl Fn(&[f64]) -> f64 + Send + Sync + 'static,
    ) -> PlantNodeBuilder<P> {
        PlantNodeBuilder {
            plant,
            cost: Box::new(cost),
            timing: StepTiming::default(),
            clock: None,
            format: WireFormat::default(),
            alive_as: None,
            auth: None,
        }
    }

    /// Counters, shareable with other tasks.
    pub fn stats(&self) -> PlantStats {
        self.stats.clone()
    }

    /// The plant.
    pub fn plant(&self) -> &P {
        &self.plant
    }

    /// Serves episodes until the session closes (`Ok`) or publishing fails.
    /// Cancel-safe: dropping the future stops the node between messages.
    pub async fn run(&mut self) -> Result<(), BusError> {
        let mut pending = None;
        loop {
            let request = match pending.take() {
                Some(request) => request,
                None => match self.idle().await {
                    Some(request) => request,
                    None => return Ok(()),
                },
            };
            match self.run_episode(&request).await? {
                EpisodeEnd::Done(rollout) => {
                    // Validate (and count) before publishing, so the counters
                    // are up to date by the time anyone receives the rollout.
                    if let Err(reason) = rollout.validate(&self.dims) {
                        PlantStats::bump(&self.stats.0.episodes_aborted);
                        tracing::error!(
                            key = %self.rollout_pub.key(),
                            %reason,
                            episode = rollout.episode,
                            "rollout is invalid (check the cost function); not published"
                        );
                        continue;
                    }
                    PlantStats::bump(&self.stats.0.episodes_completed);
                    self.rollout_pub.put(&rollout).await?;
                    tracing::info!(
                        episode = rollout.episode,
                        cost = rollout.cost,
                        late_steps = rollout.late_steps,
                        "episode done, rollout published"
                    );
                }
                EpisodeEnd::Preempted(next) => {
                    PlantStats::bump(&self.stats.0.episodes_aborted);
                    tracing::warn!(
                        episode = request.episode,
                        next = next.episode,
                        "episode preempted by a new request; no rollout"
                    );
                    pending = Some(next);
                }
                EpisodeEnd::Aborted => PlantStats::bump(&self.stats.0.episodes_aborted),
                EpisodeEnd::Closed => return Ok(()),
            }
        }
    }

    /// Waits for an episode request, draining (and logging) actions meanwhile.
    async fn idle(&self) -> Option<EpisodeRequest> {
        loop {
            tokio::select! {
                request = self.episode_sub.recv() => match request? {
                    Ok(request) => return Some(request),
                    Err(err) => self.rejected(&err),
                },
                action = self.action_sub.recv() => match action? {
                    Ok(action) => self.stale(&action, "no episode is running"),
                    Err(err) => self.rejected(&err),
                },
            }
        }
    }

    fn rejected(&self, err: &crate::codec::DecodeError) {
        PlantStats::bump(&self.stats.0.rejected_messages);
        log_rejected(err);
    }

    fn stale(&self, action: &ActionMsg, reason: &str) {
        PlantStats::bump(&self.stats.0.stale_actions);
        tracing::warn!(
            key = %self.action_sub.key(),
            episode = action.episode,
            step = action.step,
            policy_version = action.policy_version,
            reason,
            "ignored action"
        );
    }

    async fn wait_action(
        &self,
        request: &EpisodeRequest,
        step: u32,
        deadline: Option<Duration>,
    ) -> Waited {
        let clock = Arc::clone(&self.clock);
        let deadline_passed = async move {
            match deadline {
                Some(deadline) => clock.sleep_until(deadline).await,
                None => std::future::pending().await,
            }
        };
        tokio::pin!(deadline_passed);
        loop {
            tokio::select! {
                biased;
                action = self.action_sub.recv() => match action {
                    None => return Waited::Closed,
                    Some(Err(err)) => self.rejected(&err),
                    Some(Ok(action)) => {
                        if action.episode != request.episode || action.step != step {
                            self.stale(&action, &format!(
                                "stale: waiting for episode {} step {}",
                                request.episode, step
                            ));
                        } else if action.policy_version != request.policy_version {
                            self.stale(&action, &format!(
                                "wrong policy version: the episode uses {}",
                                request.policy_version
                            ));
                        } else {
                            return Waited::Action(action.u);
                        }
                    }
                },
                next = self.episode_sub.recv() => match next {
                    None => return Waited::Closed,
                    Some(Err(err)) => self.rejected(&err),
                    Some(Ok(next)) if next.episode == request.episode => {
                        tracing::debug!(episode = next.episode, "repeated episode request ignored");
                    }
                    Some(Ok(next)) => return Waited::Preempted(next),
                },
                () = &mut deadline_passed => return Waited::Late,
            }
        }
    }

    fn check_plant_vec(&self, what: &str, field: &str, v: &[f64], dim: usize) -> bool {
        match check_vec(field, v, Some(dim)) {
            Ok(_) => true,
            Err(err) => {
                self.plant_failed(what, &err);
                false
            }
        }
    }

    fn plant_failed(&self, what: &str, err: &dyn std::fmt::Display) {
        tracing::error!(reason = %err, "plant {what} failed; episode aborted");
    }

    fn fallback_action(&self, last: Option<&Vec<f64>>, fallback: Fallback) -> Vec<f64> {
        match (fallback, last) {
            (Fallback::HoldLast, Some(last)) => last.clone(),
            _ => self.bounds.clip(&vec![0.0; self.bounds.dim()]),
        }
    }

    async fn run_episode(&mut self, request: &EpisodeRequest) -> Result<EpisodeEnd, BusError> {
        let state_dim = self.plant.state_dim();
        let action_dim = self.plant.action_dim();
        tracing::info!(
            episode = request.episode,
            horizon = request.horizon,
            mode = ?request.mode,
            seed = request.seed,
            "episode started"
        );
        let x0 = match self.plant.reset(request.seed) {
            Ok(x0) => x0,
            Err(err) => {
                self.plant_failed("reset", &err);
                return Ok(EpisodeEnd::Aborted);
            }
        };
        if !self.check_plant_vec("reset", "observation", &x0, state_dim) {
            return Ok(EpisodeEnd::Aborted);
        }
        let horizon = request.horizon as usize;
        let mut states = Vec::with_capacity(horizon + 1);
        let mut actions: Vec<Vec<f64>> = Vec::with_capacity(horizon);
        states.push(x0);
        let mut late_steps = 0u32;
        let t0 = self.clock.now();
        let dt = self.dt;
        let tick_at = |step: u32| {
            dt.checked_mul(step)
                .and_then(|offset| t0.checked_add(offset))
        };
        let Some(end) = tick_at(request.horizon) else {
            let reason = ValidationError::OutOfRange {
                field: "horizon".into(),
                reason: format!(
                    "{} steps of {:?} overflow the clock",
                    request.horizon, self.dt
                ),
            };
            self.plant_failed("timing", &reason);
            return Ok(EpisodeEnd::Aborted);
        };
        for step in 0..request.horizon {
            // `end` did not overflow, so no earlier tick does.
            let tick = tick_at(step).unwrap_or(end);
            self.clock.sleep_until(tick).await;
            let now = self.clock.now();
            let x = states.last().cloned().unwrap_or_default();
            self.state_pub
                .put(&StateMsg {
                    episode: request.episode,
                    step,
                    t_secs: now.saturating_sub(t0).as_secs_f64(),
                    x,
                })
                .await?;
            let (deadline, fallback) = match self.timing {
                StepTiming::Lockstep => (None, Fallback::Zero),
                StepTiming::RealTime {
                    fallback,
                    action_deadline,
                } => {
                    if now >= tick + self.dt {
                        tracing::warn!(episode = request.episode, step, late_by = ?(now - tick),
                            "tick overrun: the state was published late");
                    }
                    (Some(tick + action_deadline.unwrap_or(self.dt)), fallback)
                }
            };
            let u = match self.wait_action(request, step, deadline).await {
                Waited::Action(u) => self.bounds.clip(&u),
                Waited::Late => {
                    late_steps += 1;
                    PlantStats::bump(&self.stats.0.late_steps);
                    let u = self.fallback_action(actions.last(), fallback);
                    tracing::warn!(
                        key = %self.action_sub.key(),
                        episode = request.episode,
                        step,
                        fallback = ?fallback,
                        "action late; fallback applied"
                    );
                    u
                }
                Waited::Preempted(next) => return Ok(EpisodeEnd::Preempted(next)),
                Waited::Closed => return Ok(EpisodeEnd::Closed),
            };
            let outcome = match self.plant.step(&u) {
                Ok(outcome) => outcome,
                Err(err) => {
                    self.plant_failed("step", &err);
                    return Ok(EpisodeEnd::Aborted);
                }
            };
            if !self.check_plant_vec("step", "observation", &outcome.observation, state_dim)
                || !self.check_plant_vec(
                    "step",
                    "applied_action",
                    &outcome.applied_action,
                    action_dim,
                )
            {
                return Ok(EpisodeEnd::Aborted);
            }
            states.push(outcome.observation);
            actions.push(outcome.applied_action);
        }
        self.clock.sleep_until(end).await;
        let step_costs: Vec<f64> = states.iter().map(|x| (self.cost)(x)).collect();
        let cost = step_costs.iter().sum();
        Ok(EpisodeEnd::Done(RolloutMsg {
            episode: request.episode,
            policy_version: request.policy_version,
            states,
            actions_applied: actions,
            late_steps,
            step_costs,
            cost,
        }))
    }
}

/// The flags every plant binary takes (`#[command(flatten)]` them): the
/// bus, lockstep or real time, the plant seed, the wire format and the
/// node name. With [`serve_plant`] they are all a bridge's `main` needs
/// besides its own plant.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct PlantArgs {
    /// The Zenoh session and run namespace.
    #[command(flatten)]
    pub zenoh: crate::ZenohArgs,
    /// Step on the wall clock every dt instead of waiting for each action
    /// (lockstep, the default, exactly reproducible); a late action is
    /// replaced by the fallback and counted in the rollout's late_steps.
    #[arg(long)]
    pub realtime: bool,
    /// What replaces a late action in real-time mode.
    #[arg(long, value_enum, default_value_t = Fallback::HoldLast, requires = "realtime")]
    pub fallback: Fallback,
    /// Deadline for an action after its state, milliseconds (real-time mode;
    /// default one control period).
    #[arg(long, value_name = "MS", requires = "realtime")]
    pub action_deadline_ms: Option<u64>,
    /// Plant seed, mixed with every episode's seed to seed the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    // Wire format of the published states and rollouts (`--format`).
    #[command(flatten)]
    pub format: crate::cli::FormatArg,
    /// Node name (status and liveliness keys); default the program's own
    /// name.
    #[arg(long)]
    pub node: Option<NodeName>,
}

impl PlantArgs {
    /// Lockstep, or real time with the fallback and deadline asked for.
    pub fn timing(&self) -> StepTiming {
        if self.realtime {
            StepTiming::RealTime {
                fallback: self.fallback,
                action_deadline: self.action_deadline_ms.map(Duration::from_millis),
            }
        } else {
            StepTiming::Lockstep
        }
    }
}

/// Serves `plant` (with per-state cost `cost`) on the bus as `args` say,
/// under the node name `--node` or `default_node`, until the node ends or
/// the process gets Ctrl-C or SIGTERM; then closes the session.
pub async fn serve_plant<P: Plant>(
    plant: P,
    cost: impl Fn(&[f64]) -> f64 + Send + Sync + 'static,
    args: &PlantArgs,
    default_node: &str,
) -> Result<(), BusError> {
    let node_name = match &args.node {
        Some(n) => n.clone(),
        None => NodeName::new(default_node)?,
    };
    let keys = args.zenoh.keys()?;
    let session = crate::open_node_session(&args.zenoh, &node_name).await?;
    let timing = args.timing();
    let mut node = PlantNode::builder(plant, cost)
        .timing(timing)
        .format(args.format.format)
        .alive_as(node_name.clone())
        .auth(args.zenoh.auth(&node_name)?)
        .build(&session, &keys)
        .await?;
    tracing::info!(run = %keys.run(), node = %node_name, ?timing, "plant ready");
    let result = tokio::select! {
        r = node.run() => r,
        r = crate::cli::shutdown_signal() => r,
    };
    drop(node);
    let closed = session.close().await.map_err(|e| BusError::Zenoh {
        context: "closing the Zenoh session".into(),
        source: e,
    });
    result.and(closed)
}
