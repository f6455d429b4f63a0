//! Learning from a recorded run: read an MCAP log back into the run's
//! episodes, policies and experiment ([`read_run`]), re-learn every policy
//! offline without a plant ([`relearn`]), and start the protocol from
//! earlier data ([`Preload`]) for `lab run --resume` and `--from`.
//!
//! # Reading a log
//!
//! [`read_run`] reads what the recorder wrote (`runs/<…>/log.mcap`): the
//! experiment configuration (metadata `pilco.experiment`), the run
//! namespace (`pilco.recording`), and, in file order, the episode requests,
//! rollouts, policies and statuses of that run. A rollout counts as an
//! episode exactly when the learner would have accepted it: it answers the
//! latest request (same wire episode and policy version, `horizon + 1`
//! states), once; so the episodes come out with the indices the learner
//! gave them. A log written by a resumed run names the log it continues
//! (metadata `pilco.recording` key [`RESUMED_FROM`], a file in the same
//! directory); [`read_run`] reads that chain oldest first, so a resumed
//! run reads as one. (An earlier log of the chain is read up to its cut if
//! it was left unfinished, as the resumed run did.)
//!
//! Bad input gives an error naming the file: empty, not MCAP, damaged, no
//! experiment configuration. An unfinished file (recorder killed) is an
//! error unless `allow_truncated`, and is then read up to its cut with a
//! warning. Channels of unknown encodings or types are skipped; messages
//! that do not decode or validate are logged and skipped, as a live
//! subscriber would.
//!
//! # Re-learning
//!
//! [`relearn`] runs learning iteration `k` on the transitions of episodes
//! `0 .. random_episodes + k`, warm-started from its own iteration `k - 1`,
//! with the seeds the learner derives from the master seed (a failed
//! iteration keeps the previous policy): the same computation as the live
//! learner, so for a lockstep run it reproduces the
//! logged policies bit for bit ([`Relearned::identical`]).
//!
//! # Preload: starting the protocol from earlier data
//!
//! ```text
//! pub struct Preload {
//!     /// Transitions to train on before the first episode, in order: the
//!     /// run's own completed episodes (--resume) or another run's (--from).
//!     pub rollouts: Vec<RolloutMsg>,
//!     /// Warm start of the first learning iteration (instead of a random
//!     /// controller). None: random, as a fresh run.
//!     pub warm_start: Option<LearnedController>,
//!     /// Index of the first episode to run. Episodes index < random_episodes
//!     /// are random; index = random_episodes + k is learning iteration k,
//!     /// policy version k + 1. Resume: the number of completed episodes.
//!     /// --from: usually 0 (with random_episodes = 0 in the new experiment).
//!     pub episode_offset: u32,
//! }
//! ```
//!
//! Build it with [`Preload::from_run`] (another run's episodes and final
//! policy, from episode 0: `learner --from LOG`), [`Preload::resume`] (a
//! [`LoggedRun`] of this experiment:
//! its completed episodes, the policy of the last one, offset = their
//! number), [`Preload::resume_exact`] (the same, with the warm start
//! re-learned bit for bit instead of rebuilt from the logged parameters),
//! or [`Preload::from_policy`] (any rollouts, any logged policy, any
//! offset: `--from`). [`Preload::prepare`] checks it against the
//! experiment (dimensions, offset) and yields the [`Prepared`] start the
//! node runs from ([`crate::LearnerNode::run_prepared`]).
//!
//! A logged policy's parameters are not quite the optimiser's: the wire
//! carries the RBF network's weights `β = (K + σ_n² I)⁻¹ y`, not its pseudo
//! targets `y`. [`controller_from_policy`] rebuilds `y = (K + σ_n² I) β`,
//! exact up to rounding (the network's outputs agree to ~1e-12), which is
//! what a warm start needs; only [`Preload::resume_exact`] is bit for bit.

use crate::dataset::{Dataset, DatasetError};
use crate::experiment::{derive_seed, Experiment, ExperimentError, SeedUse};
use crate::improve::{
    improve, ImproveError, Improvement, LearnConfig, LearnedController, Progress,
};
use bus::{AnyMessage, KnownType};
use bus::{ControllerParams, EpisodeMode, EpisodeRequest, PolicyMsg, RolloutMsg, StatusMsg};
use faer::Mat;
use pilco::controller::rbf::NOISE_STD;
use pilco::controller::{LinearController, RbfController, Squashed};
use runlog::read::LogFile;
use runlog::{LogError as RecorderError, RecordedChannel, META_EXPERIMENT, META_RECORDING};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Key of the `pilco.recording` metadata naming the log a resumed run's log
/// continues (a file name in the same directory).
pub const RESUMED_FROM: &str = "resumed_from";
/// Key of the `pilco.recording` metadata holding the episodes a resumed
/// run's log starts after.
pub const RESUMED_AT_EPISODE: &str = "resumed_at_episode";

/// Longest chain of resumed logs [`read_run`] follows.
const MAX_SEGMENTS: usize = 64;

/// Why a log could not be used.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum OfflineError {
    /// The log could not be opened or read (empty, not MCAP, damaged, cut).
    #[error(transparent)]
    Log(#[from] RecorderError),
    /// The log holds no experiment configuration.
    #[error("{}: no experiment configuration in the log (metadata `pilco.experiment`); pass --experiment", path.display())]
    NoExperiment {
        /// The log.
        path: PathBuf,
    },
    /// The logged experiment configuration is not a valid experiment.
    #[error("{}: the logged experiment configuration: {source}", path.display())]
    Experiment {
        /// The log.
        path: PathBuf,
        /// Why it was refused.
        #[source]
        source: ExperimentError,
    },
    /// A resumed log's chain is broken.
    #[error("{}: {reason}", path.display())]
    Chain {
        /// The log.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A preload does not fit the experiment.
    #[error("preload: {0}")]
    Preload(String),
    /// A preloaded rollout does not fit the experiment's dimensions.
    #[error("preloaded rollout {index}: {source}")]
    Dataset {
        /// Position in [`Preload::rollouts`].
        index: usize,
        /// Why.
        #[source]
        source: DatasetError,
    },
    /// A logged policy cannot be turned into a controller.
    #[error("policy version {version}: {reason}")]
    Policy {
        /// Its version.
        version: u64,
        /// Why.
        reason: String,
    },
    /// A learning iteration failed.
    #[error("re-learning iteration {iteration}: {source}")]
    Improve {
        /// Learning iteration (0-based).
        iteration: u32,
        /// What failed.
        #[source]
        source: ImproveError,
    },
}

/// One episode of a log: a request and the rollout that answered it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedEpisode {
    /// Episode index (0-based, as the learner counted).
    pub index: u32,
    /// The request (its wire episode, policy version, horizon, mode, seed).
    pub request: EpisodeRequest,
    /// The rollout as the plant reported it.
    pub rollout: RolloutMsg,
    /// Receive time of the request, ns since the UNIX epoch.
    pub requested_at_ns: u64,
    /// Receive time of the rollout, ns since the UNIX epoch (it can be
    /// earlier than the request's: receive order is not causal across
    /// publishers; episodes are paired in publish order).
    pub rolled_out_at_ns: u64,
}

/// A protocol message of a log, with its receive time.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum LoggedEvent {
    /// An episode request.
    Request(EpisodeRequest),
    /// A rollout (accepted or not).
    Rollout(RolloutMsg),
    /// A published policy.
    Policy(PolicyMsg),
    /// A status message.
    Status(StatusMsg),
}

/// What a log says about a run.
#[derive(Debug, Clone)]
pub struct LoggedRun {
    /// The files read, oldest first (more than one for a resumed run).
    pub files: Vec<PathBuf>,
    /// The run namespace (`pilco.recording` metadata), if recorded.
    pub run: Option<String>,
    /// The experiment configuration as logged (TOML), if any.
    pub experiment_toml: Option<String>,
    /// The accepted episodes, in order (indices 0, 1, …).
    pub episodes: Vec<LoggedEpisode>,
    /// Every published policy, one per version (the first publication),
    /// by ascending version.
    pub policies: Vec<PolicyMsg>,
    /// The protocol messages in file order with their receive times (ns),
    /// for whoever rebuilds progress or summaries.
    pub events: Vec<(u64, LoggedEvent)>,
    /// Files read only up to a cut, and why.
    pub unfinished: Vec<(PathBuf, String)>,
    /// Channels that were skipped (topic, why).
    pub skipped: Vec<(String, String)>,
}

impl LoggedRun {
    /// The logged experiment, parsed and validated.
    pub fn experiment(&self) -> Result<Experiment, OfflineError> {
        let path = self.files.last().cloned().unwrap_or_default();
        let Some(text) = &self.experiment_toml else {
            return Err(OfflineError::NoExperiment { path });
        };
        let exp: Experiment = toml::from_str(text).map_err(|e| OfflineError::Experiment {
            path: path.clone(),
            source: ExperimentError::Parse {
                path: path.display().to_string(),
                message: e.to_string(),
            },
        })?;
        exp.validate()
            .map_err(|source| OfflineError::Experiment { path, source })?;
        Ok(exp)
    }

    /// The accepted rollouts, in episode order.
    pub fn rollouts(&self) -> Vec<RolloutMsg> {
        self.episodes.iter().map(|e| e.rollout.clone()).collect()
    }

    /// The policy of version `version`, if it was logged.
    pub fn policy(&self, version: u64) -> Option<&PolicyMsg> {
        self.policies.iter().find(|p| p.version == version)
    }

    /// The policy the last episode ran, if that was a policy episode (for a
    /// finished run: its final policy).
    pub fn last_episode_policy(&self) -> Option<&PolicyMsg> {
        let last = self.episodes.last()?;
        if last.request.mode != EpisodeMode::Policy {
            return None;
        }
        self.policy(last.request.policy_version)
    }
}

/// Reads a log (and, for a resumed run, the logs it continues); see the
/// module docs. `allow_truncated` reads unfinished files up to their cut.
pub fn read_run(path: &Path, allow_truncated: bool) -> Result<LoggedRun, OfflineError> {
    let mut chain = vec![path.to_owned()];
    let mut seen = BTreeSet::new();
    seen.insert(path.to_owned());
    let mut logs = vec![LogFile::open(path)?];
    loop {
        let current = logs.last().map(LogFile::path).unwrap_or(path).to_owned();
        let Some(meta) = logs
            .last()
            .map(|l| l.metadata_named(META_RECORDING))
            .transpose()?
            .flatten()
        else {
            break;
        };
        let Some(previous) = meta.get(RESUMED_FROM) else {
            break;
        };
        let name = Path::new(previous);
        if name.components().count() != 1 || name.file_name().is_none() {
            return Err(OfflineError::Chain {
                path: current,
                reason: format!("`{RESUMED_FROM}` = `{previous}` is not a file name"),
            });
        }
        let prev = current
            .parent()
            .map_or_else(|| name.to_owned(), |d| d.join(name));
        if !seen.insert(prev.clone()) || chain.len() >= MAX_SEGMENTS {
            return Err(OfflineError::Chain {
                path: current,
                reason: format!("the chain of resumed logs loops or is too long at {previous}"),
            });
        }
        let log = LogFile::open(&prev).map_err(|e| OfflineError::Chain {
            path: current.clone(),
            reason: format!("continues {}, which cannot be read: {e}", prev.display()),
        })?;
        chain.push(prev);
        logs.push(log);
    }
    logs.reverse();
    let mut reader = RunReader::default();
    let last = logs.len().saturating_sub(1);
    for (i, log) in logs.iter().enumerate() {
        // An earlier segment was resumed from its intact part: read that.
        reader.read(log, allow_truncated || i < last)?;
    }
    let mut run = reader.finish();
    chain.reverse();
    run.files = chain;
    Ok(run)
}

#[derive(Debug, Default)]
struct RunReader {
    run: Option<String>,
    experiment_toml: Option<String>,
    episodes: Vec<LoggedEpisode>,
    policies: BTreeMap<u64, PolicyMsg>,
    events: Vec<(u64, LoggedEvent)>,
    unfinished: Vec<(PathBuf, String)>,
    skipped: Vec<(String, String)>,
}

impl RunReader {
    fn read(&mut self, log: &LogFile, allow_truncated: bool) -> Result<(), OfflineError> {
        log.require_finished(allow_truncated)?;
        if let Some(why) = log.unfinished() {
            self.unfinished
                .push((log.path().to_owned(), why.to_owned()));
        }
        let mut run = None;
        for m in log.metadata()? {
            if m.name == META_RECORDING {
                run = m.metadata.get("run").cloned();
            } else if m.name == META_EXPERIMENT {
                if let Some(text) = m.metadata.get("content") {
                    self.experiment_toml = Some(text.clone());
                }
            }
        }
        if run.is_some() {
            self.run.clone_from(&run);
        }
        let prefix = run.as_ref().map(|r| format!("pilco/{r}/"));
        // Per channel: whether its messages are read.
        let mut wanted: BTreeMap<u16, bool> = BTreeMap::new();
        let mut decoded_all = Vec::new();
        for message in log.messages()? {
            let message = match message {
                Ok(m) => m,
                Err(e) if log.unfinished().is_some() => {
                    tracing::warn!(path = %log.path().display(), error = %e, "stopping at the cut");
                    break;
                }
                Err(e) => return Err(e.into()),
            };
            let read = *wanted.entry(message.channel.id).or_insert_with(|| {
                let ch = RecordedChannel::from_mcap(&message.channel);
                if prefix.as_ref().is_some_and(|p| !ch.topic.starts_with(p)) {
                    return false;
                }
                match ch.decodable() {
                    Some((t, _)) => matches!(
                        t,
                        KnownType::EpisodeRequest
                            | KnownType::RolloutMsg
                            | KnownType::PolicyMsg
                            | KnownType::StatusMsg
                    ),
                    None => {
                        let why = format!(
                            "message encoding `{}` is not a bus message encoding; skipped",
                            ch.message_encoding
                        );
                        if ch.topic.ends_with("/rollout")
                            || ch.topic.ends_with("/policy")
                            || ch.topic.ends_with("/episode")
                        {
                            tracing::warn!(topic = %ch.topic, "{why}");
                        }
                        self.skipped.push((ch.topic.clone(), why));
                        false
                    }
                }
            });
            if !read {
                continue;
            }
            match LogFile::decode(&message) {
                Some(Ok(m)) => decoded_all.push((message.publish_time, message.log_time, m)),
                Some(Err(e)) => bus::log_rejected(&e),
                None => {}
            }
        }
        // Receive order is not causal across publishers: the recorder can
        // get a plant's rollout before the learner's request that caused it
        // (they reach it by different routes). The Zenoh timestamps are
        // (hybrid logical clocks, updated on receipt), so the protocol is
        // read in publish order; the sort is stable, ties keep file order.
        decoded_all.sort_by_key(|(publish, _, _)| *publish);
        // The latest request and whether it has been answered.
        let mut latest: Option<(EpisodeRequest, u64, bool)> = None;
        // Rollouts that fit no request yet (a sample without a Zenoh
        // timestamp carries its receive time and may still come early).
        let mut early: Vec<(RolloutMsg, u64)> = Vec::new();
        let fits = |r: &RolloutMsg, request: &EpisodeRequest| {
            r.episode == request.episode
                && r.policy_version == request.policy_version
                && r.states.len() == request.horizon as usize + 1
        };
        for (_, at, decoded) in decoded_all {
            match decoded {
                AnyMessage::EpisodeRequest(r) => {
                    let answer = early.iter().position(|(e, _)| fits(e, &r));
                    let answered = answer.is_some();
                    self.events.push((at, LoggedEvent::Request(r.clone())));
                    if let Some(k) = answer {
                        let (rollout, rolled_out_at) = early.swap_remove(k);
                        self.push_episode(&r, at, rollout, rolled_out_at);
                    }
                    // Only the newest request can still be answered.
                    early.retain(|(e, _)| e.episode > r.episode);
                    latest = Some((r, at, answered));
                }
                AnyMessage::RolloutMsg(r) => {
                    match &mut latest {
                        Some((request, requested_at, answered)) if fits(&r, request) => {
                            if !*answered {
                                *answered = true;
                                let (request, requested_at) = (request.clone(), *requested_at);
                                self.push_episode(&request, requested_at, r.clone(), at);
                            }
                        }
                        Some((request, _, _)) if r.episode <= request.episode => {}
                        _ => early.push((r.clone(), at)),
                    }
                    self.events.push((at, LoggedEvent::Rollout(r)));
                }
                AnyMessage::PolicyMsg(p) => {
                    self.policies.entry(p.version).or_insert_with(|| p.clone());
                    self.events.push((at, LoggedEvent::Policy(p)));
                }
                AnyMessage::StatusMsg(s) => self.events.push((at, LoggedEvent::Status(s))),
                _ => {}
            }
        }
        Ok(())
    }

    fn push_episode(
        &mut self,
        request: &EpisodeRequest,
        requested_at_ns: u64,
        rollout: RolloutMsg,
        rolled_out_at_ns: u64,
    ) {
        self.episodes.push(LoggedEpisode {
            index: u32::try_from(self.episodes.len()).unwrap_or(u32::MAX),
            request: request.clone(),
            rollout,
            requested_at_ns,
            rolled_out_at_ns,
        });
    }

    fn finish(self) -> LoggedRun {
        LoggedRun {
            files: Vec::new(),
            run: self.run,
            experiment_toml: self.experiment_toml,
            episodes: self.episodes,
            policies: self.policies.into_values().collect(),
            events: self.events,
            unfinished: self.unfinished,
            skipped: self.skipped,
        }
    }
}

/// One re-learned iteration.
#[derive(Debug, Clone)]
pub struct Relearned {
    /// Learning iteration (0-based); the policy has version `iteration + 1`.
    pub iteration: u32,
    /// The re-learned policy.
    pub policy: PolicyMsg,
    /// The iteration's details (predicted `J`, nlml, timings).
    pub improvement: Improvement,
    /// The logged policy of the same version, if any.
    pub logged: Option<PolicyMsg>,
}

impl Relearned {
    /// `Some(true)` if the logged policy of this version has bit-identical
    /// parameters, `Some(false)` if it differs, `None` if none was logged.
    pub fn identical(&self) -> Option<bool> {
        self.logged.as_ref().map(|l| same_bits(l, &self.policy))
    }

    /// Largest absolute difference of a parameter from the logged policy's
    /// (infinite if the shapes differ), if one was logged.
    pub fn max_abs_diff(&self) -> Option<f64> {
        let logged = self.logged.as_ref()?;
        let (a, b) = (flat(&logged.controller), flat(&self.policy.controller));
        if a.len() != b.len() {
            return Some(f64::INFINITY);
        }
        Some(
            a.iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max),
        )
    }
}

/// Whether two policies have bit-identical parameters and bounds.
pub fn same_bits(a: &PolicyMsg, b: &PolicyMsg) -> bool {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    a.version == b.version
        && bits(&a.u_max) == bits(&b.u_max)
        && std::mem::discriminant(&a.controller) == std::mem::discriminant(&b.controller)
        && shape(&a.controller) == shape(&b.controller)
        && bits(&flat(&a.controller)) == bits(&flat(&b.controller))
}

fn shape(c: &ControllerParams) -> Vec<usize> {
    let rows = |m: &[Vec<f64>]| m.iter().map(Vec::len).collect::<Vec<_>>();
    match c {
        ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales,
        } => [rows(centres), rows(weights), rows(log_lengthscales)].concat(),
        ControllerParams::Linear { w, b } => [rows(w), vec![b.len()]].concat(),
        ControllerParams::Random { bounds } => vec![bounds.lower.len(), bounds.upper.len()],
    }
}

fn flat(c: &ControllerParams) -> Vec<f64> {
    let cat = |m: &[Vec<f64>]| m.iter().flatten().copied().collect::<Vec<_>>();
    match c {
        ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales,
        } => [cat(centres), cat(weights), cat(log_lengthscales)].concat(),
        ControllerParams::Linear { w, b } => [cat(w), b.clone()].concat(),
        ControllerParams::Random { bounds } => {
            [bounds.lower.clone(), bounds.upper.clone()].concat()
        }
    }
}

/// How many learning iterations the logged episodes allow: iteration `k`
/// needs episodes `0 .. random_episodes + k`.
pub fn relearnable_iterations(exp: &Experiment, episodes: usize) -> u32 {
    let r = exp.protocol.random_episodes as usize;
    if episodes < r.max(1) {
        return 0;
    }
    let possible = u32::try_from(episodes - r + 1).unwrap_or(u32::MAX);
    possible.min(exp.protocol.learn_episodes)
}

/// Re-learns iterations `0 .. iterations` (default: as many as the logged
/// episodes allow, [`relearnable_iterations`]) of `run` under `exp` (its
/// logged experiment, or another to compare), from scratch; see the module
/// docs. `progress` hears `(iteration, progress)`.
pub fn relearn(
    run: &LoggedRun,
    exp: &Experiment,
    iterations: Option<u32>,
    progress: &mut dyn FnMut(u32, Progress),
) -> Result<Vec<Relearned>, OfflineError> {
    let possible = relearnable_iterations(exp, run.episodes.len());
    let n = iterations.unwrap_or(possible);
    if n > possible {
        return Err(OfflineError::Preload(format!(
            "{n} learning iterations asked for, but the log's {} episodes allow {possible} (random_episodes = {}, learn_episodes = {})",
            run.episodes.len(),
            exp.protocol.random_episodes,
            exp.protocol.learn_episodes
        )));
    }
    let config = LearnConfig::from_experiment(exp).map_err(|source| OfflineError::Improve {
        iteration: 0,
        source,
    })?;
    let mut data = Dataset::new(exp.state_dim(), exp.action_dim());
    let r = exp.protocol.random_episodes as usize;
    for (index, e) in run.episodes.iter().take(r).enumerate() {
        data.add_rollout(&e.rollout)
            .map_err(|source| OfflineError::Dataset { index, source })?;
    }
    let mut out: Vec<Relearned> = Vec::new();
    let mut previous: Option<LearnedController> = None;
    for iteration in 0..n {
        let mut hear = |p: Progress| progress(iteration, p);
        let improvement = match improve(
            &config,
            &data,
            previous.as_ref(),
            derive_seed(exp.seed, SeedUse::Train, u64::from(iteration)),
            derive_seed(exp.seed, SeedUse::Policy, u64::from(iteration)),
            &mut hear,
        ) {
            Ok(improvement) => improvement,
            // As the live learner does: a failed iteration keeps the
            // previous policy.
            Err(source) => match &previous {
                Some(kept) => {
                    tracing::warn!(iteration, reason = %source, "learning iteration failed; the previous policy is kept");
                    Improvement::kept(kept.clone(), data.len(), &source)
                }
                None => return Err(OfflineError::Improve { iteration, source }),
            },
        };
        let version = u64::from(iteration) + 1;
        let policy = PolicyMsg {
            version,
            controller: improvement.controller.to_params(),
            u_max: exp.task.action_max.clone(),
        };
        previous = Some(improvement.controller.clone());
        let index = r + iteration as usize;
        if let Some(e) = run.episodes.get(index) {
            if iteration + 1 < n {
                data.add_rollout(&e.rollout)
                    .map_err(|source| OfflineError::Dataset { index, source })?;
            }
        }
        out.push(Relearned {
            iteration,
            logged: run.policy(version).cloned(),
            policy,
            improvement,
        });
    }
    Ok(out)
}

/// Rebuilds the squashed controller of a logged policy (see the module
/// docs on how exact that is), squashed to `u_max`. `None` for the random
/// policy, which has no parameters to start from.
pub fn controller_from_policy(
    policy: &PolicyMsg,
    u_max: &[f64],
) -> Result<Option<LearnedController>, OfflineError> {
    let bad = |reason: String| OfflineError::Policy {
        version: policy.version,
        reason,
    };
    let matrix = |name: &str, rows: &[Vec<f64>]| -> Result<Mat<f64>, OfflineError> {
        let cols = rows.first().map_or(0, Vec::len);
        if rows.is_empty() || cols == 0 || rows.iter().any(|r| r.len() != cols) {
            return Err(bad(format!("{name} is not a non-empty rectangular matrix")));
        }
        if rows.iter().flatten().any(|x| !x.is_finite()) {
            return Err(bad(format!("{name} holds a non-finite value")));
        }
        Ok(Mat::from_fn(rows.len(), cols, |i, j| rows[i][j]))
    };
    match &policy.controller {
        ControllerParams::Random { .. } => Ok(None),
        ControllerParams::Linear { w, b } => {
            let w = matrix("w", w)?;
            if w.nrows() != u_max.len() || b.len() != u_max.len() {
                return Err(bad(format!(
                    "{} actions, but the experiment has {}",
                    w.nrows(),
                    u_max.len()
                )));
            }
            let lin = LinearController::new(w, b.clone()).map_err(|e| bad(e.to_string()))?;
            let c = Squashed::new(lin, u_max.to_vec()).map_err(|e| bad(e.to_string()))?;
            Ok(Some(LearnedController::Linear(c)))
        }
        ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales,
        } => {
            let c = matrix("centres", centres)?;
            let w = matrix("weights", weights)?;
            let ls = matrix("log_lengthscales", log_lengthscales)?;
            let (nc, d, f) = (c.nrows(), c.ncols(), w.ncols());
            if w.nrows() != nc || ls.nrows() != f || ls.ncols() != d || f != u_max.len() {
                return Err(bad(format!(
                    "inconsistent shapes: centres {nc}x{d}, weights {}x{f}, log_lengthscales {}x{}, {} action bounds",
                    w.nrows(),
                    ls.nrows(),
                    ls.ncols(),
                    u_max.len()
                )));
            }
            // y_a = (K_a + σ_n² I) β_a, K_a the SE kernel (σ_f = 1) with
            // length scales exp(ls[a]) over the centres.
            let noise_var = NOISE_STD * NOISE_STD;
            let mut targets = Mat::<f64>::zeros(nc, f);
            for a in 0..f {
                let inv_lsq: Vec<f64> = (0..d).map(|j| 1.0 / (2.0 * ls[(a, j)]).exp()).collect();
                for i in 0..nc {
                    let mut y = noise_var * w[(i, a)];
                    for k in 0..nc {
                        let mut s = 0.0;
                        for j in 0..d {
                            let r = c[(i, j)] - c[(k, j)];
                            s += r * r * inv_lsq[j];
                        }
                        y += (-0.5 * s).exp() * w[(k, a)];
                    }
                    targets[(i, a)] = y;
                }
            }
            let rbf = RbfController::new(c, targets, ls).map_err(|e| bad(e.to_string()))?;
            let sq = Squashed::new(rbf, u_max.to_vec()).map_err(|e| bad(e.to_string()))?;
            Ok(Some(LearnedController::Rbf(sq)))
        }
    }
}

/// Earlier data to start the protocol from; see the module docs.
#[derive(Debug, Clone)]
pub struct Preload {
    /// Transitions to train on before the first episode, in order.
    pub rollouts: Vec<RolloutMsg>,
    /// Warm start of the first learning iteration; `None`: a random one.
    pub warm_start: Option<LearnedController>,
    /// Index of the first episode to run.
    pub episode_offset: u32,
}

/// A checked [`Preload`]: what [`crate::LearnerNode::run_prepared`] starts from.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The transitions so far.
    pub dataset: Dataset,
    /// Warm start of the first learning iteration.
    pub warm_start: Option<LearnedController>,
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

impl Preload {
    /// Another run's data for `exp` (`--from`): every episode of `run` as
    /// the starting dataset, its last episode's policy as the warm start,
    /// from episode 0 of `exp` (set `random_episodes = 0` in `exp` to start
    /// learning at once).
    pub fn from_run(run: &LoggedRun, exp: &Experiment) -> Result<Self, OfflineError> {
        Self::from_policy(run.rollouts(), run.last_episode_policy(), exp, 0)
    }

    /// Any rollouts, warm-started from a logged `policy` (rebuilt with
    /// [`controller_from_policy`], squashed to `exp`'s bounds), from episode
    /// `episode_offset` of `exp`: what `--from` needs.
    pub fn from_policy(
        rollouts: Vec<RolloutMsg>,
        policy: Option<&PolicyMsg>,
        exp: &Experiment,
        episode_offset: u32,
    ) -> Result<Self, OfflineError> {
        let warm_start = match policy {
            Some(p) => controller_from_policy(p, &exp.task.action_max)?,
            None => None,
        };
        Ok(Preload {
            rollouts,
            warm_start,
            episode_offset,
        })
    }

    /// Continues `run` (a log of `exp`): its completed episodes, warm-started
    /// from the policy of the last one, from the next episode.
    pub fn resume(run: &LoggedRun, exp: &Experiment) -> Result<Self, OfflineError> {
        let (n, version) = resume_point(run, exp)?;
        let policy = match version {
            Some(v) => Some(run.policy(v).ok_or_else(|| {
                OfflineError::Preload(format!(
                    "the log has episode {} of policy version {v} but not that policy",
                    n - 1
                ))
            })?),
            None => None,
        };
        Self::from_policy(run.rollouts(), policy, exp, n)
    }

    /// [`Preload::resume`] with the warm start re-learned from the log
    /// ([`relearn`]), so that the resumed run is bit-identical to one that
    /// was never interrupted; fails if a re-learned policy differs from the
    /// logged one.
    pub fn resume_exact(run: &LoggedRun, exp: &Experiment) -> Result<Self, OfflineError> {
        let (n, version) = resume_point(run, exp)?;
        let warm_start = match version {
            None | Some(0) => None,
            Some(v) => {
                let iterations = u32::try_from(v).unwrap_or(u32::MAX);
                let relearned = relearn(run, exp, Some(iterations), &mut |_, _| {})?;
                for r in &relearned {
                    if r.identical() == Some(false) {
                        return Err(OfflineError::Preload(format!(
                            "re-learned policy version {} differs from the logged one (max |Δ| = {:e}): the log was not written by this experiment and build",
                            r.policy.version,
                            r.max_abs_diff().unwrap_or(f64::NAN)
                        )));
                    }
                }
                relearned.last().map(|r| r.improvement.controller.clone())
            }
        };
        Ok(Preload {
            rollouts: run.rollouts(),
            warm_start,
            episode_offset: n,
        })
    }

    /// Checks the preload against `exp` and builds the dataset.
    pub fn prepare(self, exp: &Experiment) -> Result<Prepared, OfflineError> {
        let total = exp.total_episodes();
        if self.episode_offset >= total {
            return Err(OfflineError::Preload(format!(
                "starting at episode {} but the experiment has {total} episodes: nothing left to run",
                self.episode_offset
            )));
        }
        let mut dataset = Dataset::new(exp.state_dim(), exp.action_dim());
        for (index, r) in self.rollouts.iter().enumerate() {
            dataset
                .add_rollout(r)
                .map_err(|source| OfflineError::Dataset { index, source })?;
        }
        if self.episode_offset >= exp.protocol.random_episodes && dataset.len() < 2 {
            return Err(OfflineError::Preload(format!(
                "starting at learning episode {} with {} transitions: the model needs at least 2",
                self.episode_offset,
                dataset.len()
            )));
        }
        if let Some(w) = &self.warm_start {
            let f = match w {
                LearnedController::Rbf(c) => c.u_max().len(),
                LearnedController::Linear(c) => c.u_max().len(),
            };
            if f != exp.action_dim() {
                return Err(OfflineError::Preload(format!(
                    "the starting policy has {f} actions, the experiment {}",
                    exp.action_dim()
                )));
            }
        }
        Ok(Prepared {
            dataset,
            warm_start: self.warm_start,
            episode_offset: self.episode_offset,
        })
    }
}

/// (completed episodes, policy version of the last one if it was a policy
/// episode) of a run to resume, checked against `exp`.
fn resume_point(run: &LoggedRun, exp: &Experiment) -> Result<(u32, Option<u64>), OfflineError> {
    let n = u32::try_from(run.episodes.len()).unwrap_or(u32::MAX);
    let total = exp.total_episodes();
    if n >= total {
        return Err(OfflineError::Preload(format!(
            "the log already holds all {total} episodes: nothing to resume"
        )));
    }
    let r = exp.protocol.random_episodes;
    for e in &run.episodes {
        let expected_mode = if e.index < r {
            EpisodeMode::Random
        } else {
            EpisodeMode::Policy
        };
        let expected_version = u64::from(e.index.saturating_sub(r)) + u64::from(e.index >= r);
        let seed = derive_seed(exp.seed, SeedUse::Episode, u64::from(e.index));
        if e.request.mode != expected_mode
            || e.request.policy_version != expected_version
            || e.request.seed != seed
        {
            return Err(OfflineError::Preload(format!(
                "logged episode {} ({:?}, policy v{}, seed {}) is not episode {} of this experiment ({expected_mode:?}, policy v{expected_version}, seed {seed})",
                e.index, e.request.mode, e.request.policy_version, e.request.seed, e.index
            )));
        }
    }
    let version = run
        .episodes
        .last()
        .filter(|e| e.request.mode == EpisodeMode::Policy)
        .map(|e| e.request.policy_version);
    Ok((n, version))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rbf_policies_are_rebuilt_from_their_weights() {
        let centres = Mat::from_fn(4, 2, |i, j| (i as f64) * 0.7 - (j as f64) * 0.3);
        let targets = Mat::from_fn(4, 1, |i, _| (i as f64 * 1.3).sin());
        let ls = Mat::from_fn(1, 2, |_, j| 0.2 * j as f64);
        let rbf = RbfController::new(centres, targets.clone(), ls).unwrap();
        let original = LearnedController::Rbf(Squashed::new(rbf, vec![2.0]).unwrap());
        let msg = PolicyMsg {
            version: 3,
            controller: original.to_params(),
            u_max: vec![2.0],
        };
        let rebuilt = controller_from_policy(&msg, &[2.0]).unwrap().unwrap();
        let LearnedController::Rbf(r) = &rebuilt else {
            panic!("not rbf")
        };
        for i in 0..4 {
            let (a, b) = (r.inner().targets()[(i, 0)], targets[(i, 0)]);
            assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "{a} vs {b}");
        }
        for x in [[0.0, 0.0], [1.0, -0.5], [2.5, 0.3]] {
            let (a, b) = (original.action(&x).unwrap(), rebuilt.action(&x).unwrap());
            assert!((a[0] - b[0]).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn malformed_policies_are_refused() {
        let msg = PolicyMsg {
            version: 1,
            controller: ControllerParams::Rbf {
                centres: vec![vec![0.0, 1.0], vec![0.0]],
                weights: vec![vec![1.0], vec![1.0]],
                log_lengthscales: vec![vec![0.0, 0.0]],
            },
            u_max: vec![1.0],
        };
        let err = controller_from_policy(&msg, &[1.0]).unwrap_err();
        assert!(err.to_string().contains("centres"), "{err}");
    }
}
