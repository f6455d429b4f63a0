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
//! [`relearn`] drives the learner's own protocol engine
//! ([`crate::protocol::Protocol`]) with the logged rollouts in place of the
//! plant: learning iteration `k` runs on the transitions of episodes
//! `0 .. random_episodes + k`, warm-started from its own iteration `k - 1`,
//! with the seeds derived from the master seed (a failed iteration keeps
//! the previous policy). It is the live learner's computation, so for a
//! lockstep run it reproduces the logged policies bit for bit
//! ([`Relearned::identical`]). Episodes are paired with their requests by
//! the live rule too ([`crate::protocol::Pairing`]).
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
//!     pub warm_start: Option<Controller>,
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
//! targets `y`. [`controller_from_policy`] keeps `β` and rebuilds
//! `y = (K + σ_n² I) β` by a product ([`policy_wire`]), exact up to rounding,
//! which is what a warm start needs; only [`Preload::resume_exact`] is bit
//! for bit.

use crate::dataset::{Dataset, DatasetError};
use crate::experiment::{Experiment, ExperimentError};
use crate::improve::{ImproveError, Improvement, Progress};
use crate::protocol::{Paired, Pairing, Protocol, ProtocolError, Schedule, Step};
use bus::{AnyMessage, Dims, KnownType};
use bus::{EpisodeMode, EpisodeRequest, PolicyMsg, PredictionMsg, RolloutMsg, StatusMsg};
use policy_wire::Controller;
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

pub use crate::protocol::Prepared;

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
    /// The learner's prediction for a policy it published.
    Prediction(PredictionMsg),
}

/// One file of a run's log chain: its `pilco.recording` metadata and the
/// receive times of its first and last messages.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoggedSegment {
    /// The file.
    pub path: PathBuf,
    /// Its `pilco.recording` metadata (run, `started_unix_ns`, what `lab`
    /// added with `--meta`).
    pub recording: BTreeMap<String, String>,
    /// Receive time of its first message, ns since the UNIX epoch.
    pub first_ns: Option<u64>,
    /// Receive time of its last message (up to a cut), ns since the UNIX
    /// epoch.
    pub last_ns: Option<u64>,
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
    /// Every published policy, one per version (its latest publication:
    /// a learner restarted mid-run publishes the version it was learning
    /// again), by ascending version.
    pub policies: Vec<PolicyMsg>,
    /// The protocol messages in file order with their receive times (ns),
    /// for whoever rebuilds progress or summaries.
    pub events: Vec<(u64, LoggedEvent)>,
    /// The learner's predictions, one per policy version (its latest
    /// publication, as for the policies), by ascending version.
    pub predictions: Vec<PredictionMsg>,
    /// The files of the chain, oldest first, with their metadata and times.
    pub segments: Vec<LoggedSegment>,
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
        let parse_error = |message: String| OfflineError::Experiment {
            path: path.clone(),
            source: ExperimentError::Parse {
                path: path.display().to_string(),
                message,
            },
        };
        let mut doc: toml::Table = toml::from_str(text).map_err(|e| parse_error(e.to_string()))?;
        if let Some(binary) = plant_spec::upgrade_logged_plant(&mut doc) {
            tracing::info!(
                binary,
                "log from before plants registered themselves: [plant] kind read as binary"
            );
        }
        let exp: Experiment = doc
            .try_into()
            .map_err(|e: toml::de::Error| parse_error(e.to_string()))?;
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
    predictions: BTreeMap<u64, PredictionMsg>,
    segments: Vec<LoggedSegment>,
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
        let mut segment = LoggedSegment {
            path: log.path().to_owned(),
            ..LoggedSegment::default()
        };
        for m in log.metadata()? {
            if m.name == META_RECORDING {
                run = m.metadata.get("run").cloned();
                segment.recording.clone_from(&m.metadata);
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
        // Validate as the live nodes do: against the logged experiment's
        // dimensions (unchecked when the log holds no readable experiment).
        let dims = self
            .experiment_toml
            .as_deref()
            .and_then(|text| Experiment::from_toml_str(text, "the log's experiment").ok())
            .map_or(Dims::ANY, |exp| {
                Dims::new(exp.state_dim(), exp.action_dim())
            });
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
                if bus::keys::is_rejected_topic(&ch.topic) {
                    // Failed the sender check when recorded: forensics only.
                    self.skipped.push((
                        ch.topic.clone(),
                        "failed the sender check when recorded".into(),
                    ));
                    return false;
                }
                match ch.decodable() {
                    Some((t, _)) => matches!(
                        t,
                        KnownType::EpisodeRequest
                            | KnownType::RolloutMsg
                            | KnownType::PolicyMsg
                            | KnownType::StatusMsg
                            | KnownType::PredictionMsg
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
            segment.first_ns.get_or_insert(message.log_time);
            segment.last_ns = Some(
                segment
                    .last_ns
                    .map_or(message.log_time, |t| t.max(message.log_time)),
            );
            if !read {
                continue;
            }
            match LogFile::decode_checked(&message, &dims) {
                Some(Ok(m)) => decoded_all.push((message.publish_time, message.log_time, m)),
                Some(Err(e)) => {
                    bus::log_rejected(&e);
                    self.skipped
                        .push((message.channel.topic.clone(), e.kind.to_string()));
                }
                None => {}
            }
        }
        // Receive order is not causal across publishers: the recorder can
        // get a plant's rollout before the learner's request that caused it
        // (they reach it by different routes). The Zenoh timestamps are
        // (hybrid logical clocks, updated on receipt), so the protocol is
        // read in publish order; the sort is stable, ties keep file order.
        decoded_all.sort_by_key(|(publish, _, _)| *publish);
        // The live learner's rule (crate::protocol): a rollout counts when
        // it answers a pending request, once.
        let mut pairing = Pairing::default();
        // Receive times (ns) of the latest request and rollout of each wire
        // episode.
        let mut requested_at: BTreeMap<u64, u64> = BTreeMap::new();
        let mut rolled_out_at: BTreeMap<u64, u64> = BTreeMap::new();
        for (_, at, decoded) in decoded_all {
            match decoded {
                AnyMessage::EpisodeRequest(r) => {
                    self.events.push((at, LoggedEvent::Request(r.clone())));
                    requested_at.insert(r.episode, at);
                    if let Some((request, rollout)) = pairing.on_request(r) {
                        let rolled_out_at =
                            rolled_out_at.get(&rollout.episode).copied().unwrap_or(at);
                        self.push_episode(&request, at, rollout, rolled_out_at);
                    }
                }
                AnyMessage::RolloutMsg(r) => {
                    self.events.push((at, LoggedEvent::Rollout(r.clone())));
                    rolled_out_at.insert(r.episode, at);
                    if let Paired::Answered { request, rollout } = pairing.on_rollout(r) {
                        let requested_at =
                            requested_at.get(&request.episode).copied().unwrap_or(at);
                        self.push_episode(&request, requested_at, rollout, at);
                    }
                }
                AnyMessage::PolicyMsg(p) => {
                    // The latest publication of a version is the one in
                    // force (a learner restarted mid-run publishes the
                    // version it re-learned again; the runner replaces its
                    // copy likewise).
                    self.policies.insert(p.version, p.clone());
                    self.events.push((at, LoggedEvent::Policy(p)));
                }
                AnyMessage::StatusMsg(s) => self.events.push((at, LoggedEvent::Status(s))),
                AnyMessage::PredictionMsg(p) => {
                    // As for policies: the latest publication counts.
                    self.predictions.insert(p.policy_version, p.clone());
                    self.events.push((at, LoggedEvent::Prediction(p)));
                }
                _ => {}
            }
        }
        self.segments.push(segment);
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
            predictions: self.predictions.into_values().collect(),
            segments: self.segments,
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
        Some(policy_wire::max_abs_diff(
            &logged.controller,
            &self.policy.controller,
        ))
    }
}

pub use policy_wire::same_bits;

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

/// Names an episode missing from a log (e.g. after `recorder recover`
/// dropped a damaged chunk): a random one ([`missing_random_episode`],
/// against the schedule of the log's own experiment, if it holds one) or a
/// learned one ([`missing_learned_episode`]). Re-learning on the rest would
/// shift every later episode and fail for a reason that is not the
/// experiment's or the build's.
pub fn missing_episode(run: &LoggedRun) -> Result<(), String> {
    let logged = run
        .experiment_toml
        .as_deref()
        .and_then(|text| Experiment::from_toml_str(text, "the log's experiment").ok());
    if let Some(exp) = logged {
        missing_random_episode(&run.episodes, &Schedule::new(&exp))?;
    }
    missing_learned_episode(&run.episodes)
}

/// The end of the message naming a lost episode.
const LOST: &str = "it was lost (a damaged or cut part of the log: see `recorder recover`'s \
                    report), and re-learning needs every episode";

/// Names a random episode missing from a log of a run with `schedule`:
/// each logged random episode is, by its request (seed, horizon), episode
/// `k` of the schedule, and those must be 0, 1, 2, … in order; and a
/// learned episode must come after all of the schedule's random episodes.
/// (A random episode's request names no version to count by, unlike a
/// learned one's.)
pub fn missing_random_episode(
    episodes: &[LoggedEpisode],
    schedule: &Schedule,
) -> Result<(), String> {
    let lost = |from: u32, to: u32, why: String| {
        let what = if from == to {
            format!("random episode {from}")
        } else {
            format!("random episodes {from}..={to}")
        };
        Err(format!("the log lacks {what} of the run: {why}; {LOST}"))
    };
    let mut next = 0u32;
    for e in episodes
        .iter()
        .filter(|e| e.request.mode == EpisodeMode::Random)
    {
        // A request that is none of the schedule's is the schedule check's
        // to report (`--resume`), or another experiment's data (`--check`
        // against another experiment).
        let Some(plan) = schedule.find(&e.request) else {
            continue;
        };
        if plan.index > next {
            return lost(
                next,
                plan.index - 1,
                format!(
                    "logged episode {} is random episode {} of the run (by its seed {})",
                    e.index, plan.index, e.request.seed
                ),
            );
        }
        next = next.max(plan.index + 1);
    }
    let random = schedule.random_episodes();
    if let Some(first) = episodes
        .iter()
        .find(|e| e.request.mode == EpisodeMode::Policy)
    {
        if next < random {
            return lost(
                next,
                random - 1,
                format!(
                    "the run has {random} random episodes, but only {next} precede its first \
                     learned episode (logged episode {})",
                    first.index
                ),
            );
        }
    }
    Ok(())
}

/// Names a learned episode missing from a log: a jump in the policy
/// versions of consecutive learned episodes (each learning iteration
/// publishes the next version; a re-issued episode keeps its version).
pub fn missing_learned_episode(episodes: &[LoggedEpisode]) -> Result<(), String> {
    let learned = episodes
        .iter()
        .filter(|e| e.request.mode == EpisodeMode::Policy);
    for (a, b) in learned.clone().zip(learned.skip(1)) {
        let (va, vb) = (a.request.policy_version, b.request.policy_version);
        if vb > va + 1 {
            let lost = if vb == va + 2 {
                format!("the episode of policy version {}", va + 1)
            } else {
                format!("the episodes of policy versions {}..={}", va + 1, vb - 1)
            };
            return Err(format!(
                "the log lacks {lost}: logged episode {} has policy v{va}, the next one ({}) \
                 v{vb}; {LOST}",
                a.index, b.index
            ));
        }
    }
    Ok(())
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
    missing_episode(run).map_err(OfflineError::Preload)?;
    // The logged rollouts stand in for the plant, in order; their requests
    // are not checked against `exp`'s schedule: `exp` may be another
    // experiment, to compare its learning on the same data.
    let mut protocol = Protocol::new(exp, Prepared::fresh(exp)).map_err(protocol_err)?;
    let mut out: Vec<Relearned> = Vec::new();
    loop {
        match protocol.next_step() {
            Step::Done => break,
            Step::Episode(plan) => {
                let Some(e) = run.episodes.get(plan.index as usize) else {
                    break;
                };
                protocol
                    .record(&plan, e.rollout.clone())
                    .map_err(|err| match err {
                        ProtocolError::Dataset(source) => OfflineError::Dataset {
                            index: plan.index as usize,
                            source,
                        },
                        other => protocol_err(other),
                    })?;
            }
            Step::Learn(it) => {
                if it.iteration >= n {
                    break;
                }
                let iteration = it.iteration;
                let result = it.run(&mut |p| progress(iteration, p));
                let done = protocol.complete(&it, result).map_err(protocol_err)?;
                out.push(Relearned {
                    iteration,
                    logged: run.policy(done.policy.version).cloned(),
                    policy: done.policy.clone(),
                    improvement: done.improvement.clone(),
                });
            }
        }
    }
    Ok(out)
}

fn protocol_err(err: ProtocolError) -> OfflineError {
    match err {
        ProtocolError::Improve { iteration, source } => OfflineError::Improve { iteration, source },
        ProtocolError::Config(source) => OfflineError::Improve {
            iteration: 0,
            source,
        },
        other => OfflineError::Preload(other.to_string()),
    }
}

/// The squashed controller of a logged policy, squashed to `u_max`
/// ([`Controller::from_params`]: the RBF weights kept exactly, the pseudo
/// targets rebuilt by a product; see the module docs). `None` for the
/// random policy, which has no parameters to start from.
pub fn controller_from_policy(
    policy: &PolicyMsg,
    u_max: &[f64],
) -> Result<Option<Controller>, OfflineError> {
    Controller::from_params(&policy.controller, u_max).map_err(|e| OfflineError::Policy {
        version: policy.version,
        reason: e.to_string(),
    })
}

/// Earlier data to start the protocol from; see the module docs.
#[derive(Debug, Clone)]
pub struct Preload {
    /// Transitions to train on before the first episode, in order.
    pub rollouts: Vec<RolloutMsg>,
    /// Warm start of the first learning iteration; `None`: a random one.
    pub warm_start: Option<Controller>,
    /// Index of the first episode to run.
    pub episode_offset: u32,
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
            let f = w.u_max().len();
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
    missing_episode(run).map_err(OfflineError::Preload)?;
    let schedule = Schedule::new(exp);
    for e in &run.episodes {
        schedule
            .check(e.index, &e.request)
            .map_err(OfflineError::Preload)?;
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
    use bus::ControllerParams;
    use faer::Mat;
    use pilco::controller::{RbfController, Squashed};

    #[test]
    fn a_lost_learned_episode_is_named() {
        let episode = |index: u32, mode: EpisodeMode, v: u64| LoggedEpisode {
            index,
            request: EpisodeRequest {
                episode: u64::from(index),
                policy_version: v,
                horizon: 1,
                mode,
                seed: 0,
            },
            rollout: RolloutMsg {
                episode: u64::from(index),
                policy_version: v,
                states: vec![vec![0.0], vec![0.0]],
                actions_applied: vec![vec![0.0]],
                late_steps: 0,
                step_costs: vec![0.0],
                cost: 0.0,
            },
            requested_at_ns: 0,
            rolled_out_at_ns: 0,
        };
        let r = EpisodeMode::Random;
        let p = EpisodeMode::Policy;
        let whole = [episode(0, r, 0), episode(1, p, 1), episode(2, p, 2)];
        assert_eq!(missing_learned_episode(&whole), Ok(()));
        let gap = [
            episode(0, r, 0),
            episode(1, p, 1),
            episode(2, p, 2),
            episode(3, p, 4),
        ];
        let err = missing_learned_episode(&gap).unwrap_err();
        assert!(
            err.contains("the log lacks the episode of policy version 3"),
            "{err}"
        );
        let gap = [episode(0, r, 0), episode(1, p, 1), episode(2, p, 4)];
        let err = missing_learned_episode(&gap).unwrap_err();
        assert!(err.contains("policy versions 2..=3"), "{err}");
    }

    #[test]
    fn a_lost_random_episode_is_named() {
        let text = include_str!("../../experiments/valve.toml")
            .replace("random_episodes = 1", "random_episodes = 3");
        let exp = Experiment::from_toml_str(&text, "valve.toml").unwrap();
        let schedule = Schedule::new(&exp);
        // Logged episode `at` is the schedule's episode `index`.
        let logged = |at: u32, index: u32| {
            let request = schedule.plan(index).unwrap().request(u64::from(index));
            LoggedEpisode {
                index: at,
                rollout: RolloutMsg {
                    episode: request.episode,
                    policy_version: request.policy_version,
                    states: vec![vec![0.0, 0.0]; request.horizon as usize + 1],
                    actions_applied: vec![vec![0.0]; request.horizon as usize],
                    late_steps: 0,
                    step_costs: vec![0.0; request.horizon as usize + 1],
                    cost: 0.0,
                },
                request,
                requested_at_ns: 0,
                rolled_out_at_ns: 0,
            }
        };
        let whole: Vec<_> = (0..5).map(|i| logged(i, i)).collect();
        assert_eq!(missing_random_episode(&whole, &schedule), Ok(()));
        // Random episode 1 lost: the next one is read as episode 1.
        let gap = [logged(0, 0), logged(1, 2), logged(2, 3)];
        let err = missing_random_episode(&gap, &schedule).unwrap_err();
        assert!(
            err.contains("the log lacks random episode 1 of the run")
                && err.contains("logged episode 1 is random episode 2"),
            "{err}"
        );
        // The first two lost.
        let err = missing_random_episode(&[logged(0, 2)], &schedule).unwrap_err();
        assert!(err.contains("random episodes 0..=1"), "{err}");
        // The last random episode lost, before the first learned one.
        let gap = [logged(0, 0), logged(1, 1), logged(2, 3)];
        let err = missing_random_episode(&gap, &schedule).unwrap_err();
        assert!(
            err.contains("the log lacks random episode 2 of the run")
                && err.contains("only 2 precede its first learned episode (logged episode 2)"),
            "{err}"
        );
        // A log cut in the random phase lacks nothing yet.
        assert_eq!(
            missing_random_episode(&[logged(0, 0), logged(1, 1)], &schedule),
            Ok(())
        );
    }

    #[test]
    fn rbf_policies_are_rebuilt_from_their_weights() {
        let centres = Mat::from_fn(4, 2, |i, j| (i as f64) * 0.7 - (j as f64) * 0.3);
        let targets = Mat::from_fn(4, 1, |i, _| (i as f64 * 1.3).sin());
        let ls = Mat::from_fn(1, 2, |_, j| 0.2 * j as f64);
        let rbf = RbfController::new(centres, targets.clone(), ls).unwrap();
        let original = Controller::Rbf(Squashed::new(rbf, vec![2.0]).unwrap());
        let msg = PolicyMsg {
            version: 3,
            controller: original.to_params(),
            u_max: vec![2.0],
        };
        let rebuilt = controller_from_policy(&msg, &[2.0]).unwrap().unwrap();
        let Controller::Rbf(r) = &rebuilt else {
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
