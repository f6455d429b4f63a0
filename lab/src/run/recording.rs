//! The run's recording and resuming a run from it.
//!
//! * **Recording** (the default; `--no-record` opts out): `lab` starts the
//!   `recorder` first, writing `<run dir>/log.mcap` with the resolved
//!   experiment (`config.toml`) and the run's metadata, and waits for its
//!   liveliness token, which the recorder declares only once its subscriber
//!   is in place, before it starts anything else: so every message of the
//!   run is in the log. It is stopped last, after the learner, the runner
//!   and the plant, with SIGTERM, on which it finishes the file (summary,
//!   indexes). A recorder that dies mid-run stops the run with an error
//!   ([`recorder_died`]): nothing of the run goes unrecorded. The results
//!   then hold what the log holds (read up to its cut), and `lab run
//!   --resume` continues from there; an episode `lab` saw but the log lost
//!   is run again (with `--resume-exact`, identically in lockstep).
//! * **Resuming** (`lab run --resume <run dir>`): the run directory's
//!   `log.mcap` (read up to its cut if the recorder was killed) gives the
//!   completed episodes. It is renamed `log.<k>.mcap` (and `logs/` to
//!   `logs.<k>/`), the new recording goes to `log.mcap` with metadata
//!   `resumed_from = log.<k>.mcap`, so the chain reads as one run
//!   ([`learner::offline::read_run`]). The learner gets `--resume
//!   log.<k>.mcap` and goes on from the next episode; `lab`'s own progress
//!   and summary are seeded with the logged episodes, so `summary.json`,
//!   `rollouts.json` and `policies.json` cover the whole run.

use super::{LabError, Monitor, RunFacts, LAB};
use crate::children::{describe, ChildSpec, Children};
use crate::resolve::{resolve_logged, Resolved};
use crate::results::{RunResults, Summary};
use bus::{BusError, NodeName, RunKeys};
use learner::offline::{read_run, LoggedEvent, LoggedRun, RESUMED_AT_EPISODE, RESUMED_FROM};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The recorder's node name.
pub const RECORDER: &str = "recorder";
/// The log's file name in the run directory.
pub const LOG_FILE: &str = "log.mcap";
/// The `pilco.recording` metadata entry saying the plant stepped in real
/// time (`true`), written by `lab run`.
pub const META_REALTIME: &str = "realtime";
/// The `pilco.recording` metadata entry naming the run directory a `lab
/// run --from` run started from.
pub const META_FROM_RUN: &str = "from_run";
/// The recorder's `pilco.recording` entry of its start time, ns since the
/// UNIX epoch.
const META_STARTED_NS: &str = "started_unix_ns";

/// A run being resumed.
#[derive(Debug)]
pub struct Resume {
    /// The previous log, renamed (what the learner resumes from).
    pub previous_log: PathBuf,
    /// What it holds.
    pub logged: LoggedRun,
}

/// The experiment file of a run directory to resume (`config.toml`).
pub fn resume_config(dir: &Path) -> Result<PathBuf, LabError> {
    let config = dir.join("config.toml");
    if !dir.is_dir() {
        return Err(resume_err(dir, "is not a directory"));
    }
    if !config.is_file() {
        return Err(resume_err(dir, "has no config.toml: not a run directory"));
    }
    Ok(config)
}

fn resume_err(dir: &Path, reason: impl std::fmt::Display) -> LabError {
    LabError::Resume {
        dir: dir.display().to_string(),
        reason: reason.to_string(),
    }
}

fn free_name(dir: &Path, stem: &str, ext: &str) -> PathBuf {
    (1..)
        .map(|k| dir.join(format!("{stem}.{k}{ext}")))
        .find(|p| !p.exists())
        .unwrap_or_else(|| dir.join(format!("{stem}.old{ext}")))
}

/// Reads the run directory's log, checks that episodes are left, and moves
/// the log and the process logs aside for the resumed run.
pub fn prepare_resume(dir: &Path, resolved: &Resolved) -> Result<Resume, LabError> {
    let log = dir.join(LOG_FILE);
    if !log.is_file() {
        return Err(resume_err(
            dir,
            format!("has no {LOG_FILE} (recorded with --no-record?): nothing to resume from"),
        ));
    }
    let logged = read_run(&log, true).map_err(|e| resume_err(dir, e))?;
    for (file, why) in &logged.unfinished {
        tracing::warn!(file = %file.display(), "{why}; resuming from its intact part");
    }
    let total = resolved.experiment.total_episodes() as usize;
    refuse_held_episodes(dir, logged.episodes.len())?;
    if logged.episodes.len() >= total {
        return Err(resume_err(
            dir,
            format!("its log already holds all {total} episodes: the run is complete"),
        ));
    }
    // The learner checks the episodes against the experiment in detail; a
    // clear message here for the common mistake.
    learner::offline::Preload::resume(&logged, &resolved.experiment)
        .map_err(|e| resume_err(dir, e))?;
    let previous_log = free_name(dir, "log", ".mcap");
    std::fs::rename(&log, &previous_log).map_err(|source| LabError::Io {
        context: format!("renaming {} to {}", log.display(), previous_log.display()),
        source,
    })?;
    let logs = dir.join("logs");
    if logs.is_dir() {
        let old = free_name(dir, "logs", "");
        std::fs::rename(&logs, &old).map_err(|source| LabError::Io {
            context: format!("renaming {} to {}", logs.display(), old.display()),
            source,
        })?;
        std::fs::create_dir_all(&logs).map_err(|source| LabError::Io {
            context: format!("creating {}", logs.display()),
            source,
        })?;
    }
    tracing::info!(
        episodes_done = logged.episodes.len(),
        previous = %previous_log.display(),
        "resuming"
    );
    Ok(Resume {
        previous_log,
        logged,
    })
}

/// Fails if the run's results (`summary.json`) hold an episode past the
/// `logged` ones: resuming would run it again on the plant and overwrite it.
fn refuse_held_episodes(dir: &Path, logged: usize) -> Result<(), LabError> {
    let summary = crate::results::read_summary(dir).map_err(|e| resume_err(dir, e))?;
    let held: Vec<u32> = summary
        .iter()
        .flat_map(|s| &s.episodes)
        .map(|e| e.index)
        .filter(|&i| i as usize >= logged)
        .collect();
    match (held.first(), held.last()) {
        (Some(first), Some(last)) => Err(resume_err(
            dir,
            format!(
                "its {summary_file} holds episodes {first}..={last}, which its {LOG_FILE} \
                 lost (it holds {logged}: its recorder ended before writing them); resuming \
                 would run them again on the plant and overwrite their results. Keep the \
                 results as they are, or move {summary_file} and rollouts.json aside to \
                 re-run those episodes",
                summary_file = crate::results::SUMMARY_FILE,
            ),
        )),
        _ => Ok(()),
    }
}

/// The learner's extra arguments to resume from `log`: the log `lab run
/// --resume` set aside ([`Resume::previous_log`]), or the run's live log
/// for a learner restarted mid-run (`run/supervise.rs`). `exact`: re-learn
/// the warm start (`--resume-exact`).
pub fn learner_args(log: Option<&Path>, exact: bool) -> Vec<OsString> {
    match log {
        Some(log) => {
            let mut args: Vec<OsString> = vec!["--resume".into(), log.as_os_str().to_owned()];
            if exact {
                args.push("--resume-exact".into());
            }
            args
        }
        None => Vec::new(),
    }
}

/// How [`start_recorder`] starts the recorder.
#[derive(Debug)]
pub struct RecorderStart<'a> {
    /// The recorder binary.
    pub program: PathBuf,
    /// Its bus arguments (`record` and the file come first).
    pub args: Vec<OsString>,
    /// Its environment.
    pub env: Vec<(String, String)>,
    /// The run directory (the log is `dir/log.mcap`).
    pub dir: &'a Path,
    /// The resolved experiment, recorded as metadata.
    pub config_path: &'a Path,
    /// The run resumed, if any (its log is continued).
    pub resume: Option<&'a Resume>,
    /// How long to wait for the recorder's liveliness token.
    pub timeout: Duration,
    /// Whether to spawn it (false: one started elsewhere).
    pub spawn: bool,
    /// Whether the plant steps in real time (metadata [`META_REALTIME`]).
    pub realtime: bool,
    /// The run directory this run starts from (metadata [`META_FROM_RUN`]).
    pub from_run: Option<String>,
}

/// Starts the recorder on `dir/log.mcap` (unless `spawn` is false: one
/// started elsewhere with the same `--run`, `--no-spawn recorder`) and waits
/// until it records (its liveliness token), it fails, or `timeout` passes.
pub async fn start_recorder(
    children: &mut Children,
    session: &bus::zenoh::Session,
    keys: &RunKeys,
    start: RecorderStart<'_>,
) -> Result<(), LabError> {
    let RecorderStart {
        program,
        mut args,
        env,
        dir,
        config_path,
        resume,
        timeout,
        spawn,
        realtime,
        from_run,
    } = start;
    let log = dir.join(LOG_FILE);
    args.splice(
        0..0,
        ["record".into(), "--out".into(), log.as_os_str().to_owned()],
    );
    args.extend(["--config".into(), config_path.as_os_str().to_owned()]);
    args.extend([
        "--meta".into(),
        format!("started_by={LAB} {}", env!("CARGO_PKG_VERSION")).into(),
    ]);
    if let Some(name) = dir.file_name() {
        args.extend([
            "--meta".into(),
            format!("run_dir={}", name.to_string_lossy()).into(),
        ]);
    }
    // What the summary needs besides the bus traffic, so that it can be
    // rebuilt from the log alone.
    args.extend([
        "--meta".into(),
        format!("{META_REALTIME}={realtime}").into(),
    ]);
    if let Some(from) = from_run {
        args.extend(["--meta".into(), format!("{META_FROM_RUN}={from}").into()]);
    }
    if let Some(r) = resume {
        if let Some(name) = r.previous_log.file_name() {
            args.extend([
                "--meta".into(),
                format!("{RESUMED_FROM}={}", name.to_string_lossy()).into(),
                "--meta".into(),
                format!("{RESUMED_AT_EPISODE}={}", r.logged.episodes.len()).into(),
            ]);
        }
    }
    if spawn {
        children
            .spawn(ChildSpec {
                name: RECORDER.to_owned(),
                program,
                args,
                env,
                log: dir.join("logs").join(format!("{RECORDER}.log")),
            })
            .await?;
    } else {
        tracing::info!("waiting for an external recorder (--no-spawn recorder)");
    }
    let node = NodeName::new(RECORDER).map_err(BusError::from)?;
    let nodes = [node];
    tokio::select! {
        r = bus::wait_for_alive(session, keys, &nodes, timeout) => r.map_err(|e| match e {
            BusError::NotAlive { missing, waited } => LabError::NotAlive {
                missing: missing.join(", "),
                waited,
                logs: dir.join("logs").display().to_string(),
            },
            other => other.into(),
        }),
        exit = async {
            match children.next_exit().await {
                Some(exit) => exit,
                // Not spawned here: only the token can end the wait.
                None => std::future::pending().await,
            }
        } => Err(LabError::ChildFailed {
            name: exit.name.clone(),
            status: describe(exit.status),
            tail: children.tail(&exit.name).join("\n"),
        }),
    }
}

/// A recorder that ended mid-run: the run stops (what follows would go
/// unrecorded), and the error says how much of the run the log holds and
/// how to go on. `seen`: the episodes `lab` saw on the bus.
pub fn recorder_died(
    children: &Children,
    status: Option<std::process::ExitStatus>,
    dir: &Path,
    seen: usize,
) -> LabError {
    let log = dir.join(LOG_FILE);
    let held = match read_run(&log, true) {
        Ok(run) => run.episodes.len(),
        Err(e) => {
            tracing::warn!(log = %log.display(), reason = %e, "the recorder's log is unreadable");
            0
        }
    };
    LabError::RecorderDied {
        status: describe(status),
        log: log.display().to_string(),
        held,
        seen,
        dir: dir.display().to_string(),
        tail: children.tail(RECORDER).join("\n"),
    }
}

/// A run's results rebuilt from its log alone ([`rebuild_from_log`]).
#[derive(Debug)]
pub struct Rebuilt {
    /// The run's experiment as logged (plant settings resolved).
    pub resolved: Resolved,
    /// The episodes, rollouts, policies and predictions the log holds.
    pub monitor: Monitor,
    /// `summary.json`.
    pub summary: Summary,
    /// Files read only up to a cut (a recorder that died), and why.
    pub unfinished: Vec<(PathBuf, String)>,
}

impl Rebuilt {
    /// The results to write ([`crate::results::write_all`]).
    pub fn results(&self) -> RunResults<'_> {
        RunResults {
            summary: &self.summary,
            rollouts: &self.monitor.rollouts,
            policies: &self.monitor.policies,
            predictions: &self.monitor.predictions,
            experiment: &self.resolved.experiment,
        }
    }
}

/// Rebuilds a run's results from `<dir>/log.mcap` (and the logs it
/// continues, for a resumed run) alone, nothing rerun: the experiment from
/// the log's `pilco.experiment`, the episodes paired by the protocol's
/// rule, success by the logged `[task.success]`, learning timings from the
/// learner's status, the model from its predictions, every duration from
/// the log's receive times (a rollout: from its request to it; the
/// learning before an episode: from the previous rollout to its request;
/// the run: from each recording's start to its last message, summed over
/// the chain), the start time from the first recording's, realtime and
/// `--from` from `lab`'s metadata (absent in logs from before it: not real
/// time, no `--from`). `lab run` writes its recorded runs' results with
/// this, and `lab report` rewrites them with it, identically.
pub fn rebuild_from_log(dir: &Path) -> Result<Rebuilt, LabError> {
    let bad = |reason: String| LabError::Rebuild {
        dir: dir.display().to_string(),
        reason,
    };
    let log = dir.join(LOG_FILE);
    if !log.is_file() {
        return Err(bad(format!("it has no {LOG_FILE}")));
    }
    let logged = read_run(&log, true).map_err(|e| bad(e.to_string()))?;
    let experiment = logged.experiment().map_err(|e| bad(e.to_string()))?;
    let resolved = resolve_logged(experiment, &log).map_err(|e| bad(e.to_string()))?;
    let mut monitor = Monitor::new(&resolved);
    seed_monitor(&mut monitor, &logged, &resolved);
    let first = logged.segments.first();
    let last = logged.segments.last();
    let meta = |key: &str| last.and_then(|s| s.recording.get(key));
    let started_ns = |s: &learner::offline::LoggedSegment| {
        s.recording
            .get(META_STARTED_NS)
            .and_then(|v| v.parse::<u64>().ok())
            .or(s.first_ns)
    };
    let started = first
        .and_then(started_ns)
        .and_then(|ns| i64::try_from(ns).ok())
        .map(|ns| chrono::DateTime::from_timestamp_nanos(ns).to_rfc3339())
        .ok_or_else(|| bad("its recording has no start time".into()))?;
    let wall_secs = logged
        .segments
        .iter()
        .map(|s| match (started_ns(s), s.last_ns) {
            (Some(a), Some(b)) => b.saturating_sub(a) as f64 * 1e-9,
            _ => 0.0,
        })
        .sum();
    let run = logged
        .run
        .clone()
        .ok_or_else(|| bad("its recording names no run".into()))?;
    let facts = RunFacts {
        run,
        realtime: meta(META_REALTIME).is_some_and(|v| v == "true"),
        started,
        wall_secs,
        from_run: meta(META_FROM_RUN).cloned(),
    };
    let summary = monitor.run_summary(&resolved, facts);
    Ok(Rebuilt {
        resolved,
        monitor,
        summary,
        unfinished: logged.unfinished,
    })
}

/// Feeds the resumed run's logged episodes (paired by the protocol's rule
/// when the log was read) into `lab`'s monitor, so the progress and the
/// summary start where the run stopped. Durations come from the log's
/// receive times.
pub fn seed_monitor(monitor: &mut Monitor, logged: &LoggedRun, resolved: &Resolved) {
    let secs = |from: u64, to: u64| to.saturating_sub(from) as f64 * 1e-9;
    for (_, event) in &logged.events {
        match event {
            LoggedEvent::Policy(p) => monitor.on_policy(p.clone()),
            LoggedEvent::Status(s) => monitor.on_status(s.clone()),
            LoggedEvent::Prediction(p) => monitor.on_prediction(p.clone()),
            _ => {}
        }
    }
    let mut previous: Option<u64> = None;
    for e in &logged.episodes {
        let wall = previous.map(|p| secs(p, e.requested_at_ns));
        monitor.accept_logged(
            &e.request,
            &e.rollout,
            secs(e.requested_at_ns, e.rolled_out_at_ns),
            wall,
            resolved,
        );
        previous = Some(e.rolled_out_at_ns);
    }
    monitor.resume_from_here();
}
