//! A study spread over machines: `lab study … --workers` coordinates,
//! `lab worker --connect tcp/HOST:PORT` on any host computes runs.
//!
//! Zenoh is the engine; the study has its own namespace
//! `pilco/study-<id>/` ([`bus::StudyKeys`], `<id>` the study folder's name).
//!
//! * **Handing out runs.** The coordinator declares one queryable,
//!   `pilco/study-<id>/work`. A worker with a free slot sends it a query
//!   ([`ToCoordinator::Claim`]); the coordinator answers every query itself,
//!   one at a time, from its own queue, so a run is given to exactly one
//!   worker at a time: the answer is an [`Offer`] (or `wait`: nothing free
//!   now, or the worker's liveliness token is not seen yet). Each attempt of
//!   a run has its own run namespace, `<id>-<mean>-seed<k>-a<attempt>`, so a
//!   late message of an abandoned attempt never mixes with the next one.
//!   When its `lab run` ends the worker reports it ([`ToCoordinator::Report`])
//!   and waits for the acknowledgement.
//! * **Recording and results on the coordinator.** Before answering a
//!   claim, the coordinator starts a recorder on the attempt's namespace
//!   (`lab run`'s own [`crate::run::start_recorder`]) writing the run's
//!   `log.mcap` into the study's run folder, and waits for it to record. The
//!   worker's `lab run` is told `--no-spawn recorder` and waits for that
//!   recorder before it starts anything. On the report the coordinator
//!   stops the recorder (its file finished) and writes the run's results
//!   from that log alone ([`crate::run::rebuild_from_log`], the same
//!   pairing of requests and rollouts as live), so every log and result
//!   lands on the coordinator's disk whichever host computed it, and
//!   `lab report` works there. A run's numbers depend only on its
//!   experiment, mean and seed (lockstep, `bus::seed`), never on the worker.
//! * **Liveliness.** Each worker declares `pilco/study-<id>/alive/<worker>`;
//!   the coordinator hands runs only to workers whose token it sees, and
//!   when a token goes away (the process died, its host or link is gone)
//!   every run of that worker goes back to the front of the queue. Its
//!   partial attempt is **discarded**, not resumed: its folder is set aside
//!   (`<run>.attempt-<k>`, as `lab study --resume` does) and the run starts
//!   again from its seed. Resuming would have to ship the log to the next
//!   worker and save at most one run's time; starting again gives the very
//!   same numbers (lockstep runs are reproducible from their seeds) with
//!   nothing new to trust. The worker's own `lab run` follows it
//!   (`PILCO_PARENT_PID`): a worker that is SIGKILLed takes its run down.
//! * **Trust** (docs/security.md). A worker runs only what it was given by
//!   the coordinator it asked: the answer to its own query, on the study's
//!   `work` key, for the study it joined (study id, project version and its
//!   own name checked), with a run namespace of that study, a mean and seed
//!   that the experiment it carries agrees with, an experiment that parses
//!   and validates, and a plant named by a bare program name (found in the
//!   worker's own binary directory, never a path the coordinator chose).
//!   Without secure mode anyone who reaches the Zenoh network could answer
//!   a worker's query first; secure mode would add mutual TLS (only holders
//!   of the study CA's certificates join) and the router's access control
//!   letting only the coordinator's certificate declare the `work`
//!   queryable, which this first version does not set up (`--secure` is
//!   refused with `--workers`).

use super::runner::{
    file_err, finished, plan, progress, set_aside, shutdown_signal, RunKey, Study, StudyError,
    StudyFile, StudyRun, RUNS_DIR,
};
use crate::children::{describe, ChildSpec, Children};
use crate::plant::PlantBinaries;
use crate::resolve::{resolve, Overrides, Resolved};
use crate::results;
use crate::run::{
    rebuild_from_log, start_recorder, RecorderStart, LAB, LOG_FILE, PLANT_FILE, RECORDER,
};
use bus::zenoh::key_expr::KeyExpr;
use bus::zenoh::query::{Query, QueryTarget};
use bus::{
    declare_alive, open_node_session, BusError, LivelinessWatch, NodeName, RunKeys, RunName,
    StudyKeys, ZenohArgs, ZenohMode,
};
use learner::{Experiment, MeanChoice};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use thiserror::Error;

/// The project version: coordinator and workers must run the same one (a
/// run's numbers must not depend on where it ran).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
/// Largest message accepted on the `work` key.
pub const MAX_MESSAGE_BYTES: usize = 1 << 20;
/// How long a query to the coordinator waits for its answer.
const QUERY_TIMEOUT: Duration = Duration::from_secs(30);
/// How long an idle worker waits before asking again after `wait`.
const CLAIM_AGAIN: Duration = Duration::from_millis(500);
/// How long a finished coordinator stays to tell the workers.
const LINGER: Duration = Duration::from_secs(5);

/// What a worker asks the coordinator (JSON on `pilco/study-<id>/work`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ToCoordinator {
    /// Which study is this? (a worker joining)
    Hello {
        /// The worker's name.
        worker: String,
        /// Its project version.
        version: String,
    },
    /// A free slot: give me a run.
    Claim {
        /// The worker's name.
        worker: String,
        /// Its project version.
        version: String,
    },
    /// A run given to me ended.
    Report {
        /// The worker's name.
        worker: String,
        /// The run namespace of the attempt.
        run: String,
        /// Whether its `lab run` exited 0.
        ok: bool,
        /// Its exit and last lines, if not.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        error: Option<String>,
    },
}

/// What the coordinator answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum FromCoordinator {
    /// The answer to `hello`.
    Study {
        /// The study id.
        study: String,
        /// The coordinator's project version.
        version: String,
    },
    /// A run to compute.
    Offer(Offer),
    /// Nothing to give now; ask again.
    Wait,
    /// Every run of the study is done: leave.
    Finished,
    /// The report is taken.
    Ack,
    /// The request is refused, and why.
    Refused {
        /// Why.
        reason: String,
    },
}

/// One attempt of one run, given to one worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Offer {
    /// The study id.
    pub study: String,
    /// The coordinator's project version.
    pub version: String,
    /// The worker it is given to.
    pub worker: String,
    /// The attempt's run namespace.
    pub run: String,
    /// The attempt (1 for the first).
    pub attempt: u32,
    /// The prior mean.
    pub mean: MeanChoice,
    /// The seed.
    pub seed: u64,
    /// The resolved experiment (TOML), mean and seed applied.
    pub experiment: String,
}

/// Why a message from the bus is refused, or a worker stopped.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum WorkerError {
    /// Zenoh failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// A message on the `work` key is not what it must be.
    #[error("{key}: {reason}")]
    Message {
        /// The key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// No study, or several, on the network.
    #[error("{0}")]
    Study(String),
    /// An offer is refused (the worker runs nothing it cannot trust).
    #[error("offer refused: {0}")]
    Offer(String),
    /// The coordinator refused a request.
    #[error("the coordinator refused: {0}")]
    Refused(String),
    /// The coordinator went away while runs were running.
    #[error("the coordinator went away with {0} run(s) running here; they were stopped")]
    CoordinatorGone(usize),
    /// A file or a process failed.
    #[error("{0}")]
    Local(String),
    /// Stopped by Ctrl-C or SIGTERM.
    #[error("interrupted")]
    Interrupted,
}

fn message_err(key: &str, reason: impl std::fmt::Display) -> WorkerError {
    WorkerError::Message {
        key: key.to_owned(),
        reason: reason.to_string(),
    }
}

/// Decodes a JSON message of at most [`MAX_MESSAGE_BYTES`].
fn decode<T: serde::de::DeserializeOwned>(key: &str, bytes: &[u8]) -> Result<T, WorkerError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(message_err(
            key,
            format!(
                "{} bytes, more than the {MAX_MESSAGE_BYTES} accepted",
                bytes.len()
            ),
        ));
    }
    serde_json::from_slice(bytes).map_err(|e| message_err(key, format!("not a study message: {e}")))
}

fn encode<T: Serialize>(message: &T) -> Vec<u8> {
    // Plain data of strings and numbers: serialising cannot fail.
    serde_json::to_vec(message).unwrap_or_default()
}

/// An offer a worker may run: every check of the module docs passed.
#[derive(Debug, Clone)]
pub struct ValidOffer {
    /// The run.
    pub key: RunKey,
    /// Its attempt's namespace.
    pub run: RunName,
    /// The attempt.
    pub attempt: u32,
    /// The experiment text, as received.
    pub experiment_toml: String,
}

/// Checks an offer received by worker `me` of `study` (see the module docs).
pub fn validate_offer(
    offer: Offer,
    study: &StudyKeys,
    me: &str,
) -> Result<ValidOffer, WorkerError> {
    let bad = |reason: String| Err(WorkerError::Offer(reason));
    if offer.study != study.id() {
        return bad(format!(
            "it is for study {:?}, this worker joined {:?}",
            offer.study,
            study.id()
        ));
    }
    if offer.version != VERSION {
        return bad(format!(
            "the coordinator runs version {}, this worker {VERSION}",
            offer.version
        ));
    }
    if offer.worker != me {
        return bad(format!(
            "it is addressed to worker {:?}, not {me:?}",
            offer.worker
        ));
    }
    if offer.attempt == 0 {
        return bad("attempt 0 (attempts count from 1)".into());
    }
    let run = RunName::new(&offer.run).map_err(|e| WorkerError::Offer(format!("run: {e}")))?;
    let key = RunKey {
        then: false,
        mean: offer.mean,
        seed: offer.seed,
    };
    let expected = attempt_run_name(study.id(), &key, offer.attempt);
    if offer.run != expected {
        return bad(format!(
            "run namespace {:?} is not the study's for this run ({expected:?})",
            offer.run
        ));
    }
    let exp = Experiment::from_toml_str(&offer.experiment, "the offered experiment")
        .map_err(|e| WorkerError::Offer(e.to_string()))?;
    if exp.seed != offer.seed || exp.model.mean != offer.mean {
        return bad(format!(
            "its experiment has seed {} and mean {}, the offer says seed {} and mean {}",
            exp.seed, exp.model.mean, offer.seed, offer.mean
        ));
    }
    let binary = &exp.plant.binary;
    if binary.is_empty() || binary.contains(['/', '\\']) || binary.starts_with('.') {
        return bad(format!(
            "plant.binary {binary:?} is not a bare program name (a worker runs only plants of its own binary directory)"
        ));
    }
    Ok(ValidOffer {
        key,
        run,
        attempt: offer.attempt,
        experiment_toml: offer.experiment,
    })
}

/// The run namespace of `attempt` of `key` in study `id`.
pub fn attempt_run_name(id: &str, key: &RunKey, attempt: u32) -> String {
    format!("{id}-{}-a{attempt}", key.dir_name())
}

/// An endpoint to reach a listening endpoint from this host: `0.0.0.0`
/// and `[::]` (every interface) become loopback.
fn local_endpoint(listen: &str) -> String {
    listen
        .replace("/0.0.0.0:", "/127.0.0.1:")
        .replace("/[::]:", "/[::1]:")
}

fn work_key(keys: &StudyKeys) -> Result<KeyExpr<'static>, BusError> {
    let key = keys.work_str();
    KeyExpr::try_from(key.clone()).map_err(|source| BusError::Zenoh {
        context: format!("the key expression `{key}`"),
        source,
    })
}

fn zenoh_err(context: String) -> impl FnOnce(bus::zenoh::Error) -> BusError {
    move |source| BusError::Zenoh { context, source }
}

// ---------------------------------------------------------------------------
// The coordinator.

/// How the coordinator joins the network and starts recorders.
#[derive(Debug, Clone)]
pub struct CoordinatorOptions {
    /// Endpoints its embedded router listens on (when `connect` is empty).
    pub listen: Vec<String>,
    /// An existing network to join instead (client mode).
    pub connect: Vec<String>,
    /// Where the recorder and plant binaries are.
    pub bin_dir: PathBuf,
    /// How long to wait for a run's recorder to record.
    pub alive_timeout: Duration,
}

/// One attempt handed out.
struct Assignment {
    key: RunKey,
    worker: String,
    attempt: u32,
    resolved: Resolved,
    recorder: Children,
}

struct Coordinator<'a> {
    study: &'a Study,
    opts: &'a CoordinatorOptions,
    keys: StudyKeys,
    session: bus::zenoh::Session,
    /// Where this host's processes (the recorders) connect.
    connect: Vec<String>,
    todo: VecDeque<RunKey>,
    /// By attempt namespace.
    assigned: BTreeMap<String, Assignment>,
    attempts: BTreeMap<String, u32>,
    workers: BTreeSet<String>,
    results: Vec<StudyRun>,
    failed: usize,
    bar: indicatif::ProgressBar,
}

fn study_err(context: &str, reason: impl std::fmt::Display) -> StudyError {
    StudyError::Flag {
        flag: "--workers",
        reason: format!("{context}: {reason}"),
    }
}

/// Runs every missing run of `study` on the workers that join it; returns
/// `study.json` as written.
pub async fn run_distributed(
    study: &Study,
    opts: &CoordinatorOptions,
) -> Result<StudyFile, StudyError> {
    if study.request.then.is_some() {
        return Err(study_err(
            "--then",
            "a --then study cannot be spread over workers yet (its runs start from logs on the coordinator's disk); run it without --workers",
        ));
    }
    let id = study
        .dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let keys = StudyKeys::new(&id).map_err(|e| study_err("the study folder's name", e))?;
    let (results, todo) = plan(study)?;
    let mut zargs = ZenohArgs::new(keys.run_keys().run().clone());
    let connect = if opts.connect.is_empty() {
        zargs.mode = ZenohMode::Router;
        zargs.listen = opts.listen.clone();
        opts.listen.iter().map(|l| local_endpoint(l)).collect()
    } else {
        zargs.mode = ZenohMode::Client;
        zargs.connect = opts.connect.clone();
        opts.connect.clone()
    };
    let lab = NodeName::new(LAB).map_err(BusError::from)?;
    let session = open_node_session(&zargs, &lab).await?;
    let queryable = session
        .declare_queryable(work_key(&keys)?)
        .await
        .map_err(zenoh_err(format!(
            "declaring the queryable {}",
            keys.work_str()
        )))?;
    let token = declare_alive(&session, keys.run_keys(), &lab).await?;
    let mut watch = LivelinessWatch::declare(&session, keys.run_keys()).await?;
    let total = study.keys().len();
    let bar = progress(total);
    bar.set_position(results.len() as u64);
    let say = |line: String| {
        if bar.is_hidden() {
            println!("{line}");
        } else {
            bar.println(line);
        }
    };
    say(format!(
        "study {id}: waiting for workers (`lab worker --connect <this host's endpoint>`; here: {})",
        connect.join(", ")
    ));
    let mut c = Coordinator {
        study,
        opts,
        keys,
        session,
        connect,
        todo: todo.into(),
        assigned: BTreeMap::new(),
        attempts: BTreeMap::new(),
        workers: BTreeSet::new(),
        results,
        failed: 0,
        bar,
    };
    let t0 = Instant::now();
    let outcome = loop {
        if c.todo.is_empty() && c.assigned.is_empty() {
            break Ok(());
        }
        c.bar.set_message(c.status());
        tokio::select! {
            query = queryable.recv_async() => match query {
                Ok(query) => c.on_query(query).await?,
                Err(e) => break Err(study_err("the work queryable", e)),
            },
            event = watch.recv() => match event {
                Some(e) if e.node.as_str() == LAB => {}
                Some(e) if e.alive => {
                    c.say(format!("worker {} joined", e.node));
                    c.workers.insert(e.node.to_string());
                }
                Some(e) => c.worker_gone(e.node.as_str()).await?,
                None => break Err(study_err("the Zenoh session", "closed")),
            },
            () = shutdown_signal() => {
                c.bar.abandon_with_message("interrupted: stopping the recorders");
                break Err(StudyError::Interrupted(study.dir.display().to_string()));
            }
        }
    };
    if outcome.is_ok() {
        c.linger(&queryable, &mut watch).await;
    }
    for (_, mut a) in std::mem::take(&mut c.assigned) {
        a.recorder
            .shutdown(&[RECORDER], Duration::from_secs(10))
            .await;
    }
    study.write(&c.results)?;
    drop(token);
    drop(queryable);
    if let Err(e) = c.session.close().await {
        tracing::warn!(reason = %e, "closing the Zenoh session");
    }
    outcome?;
    c.bar.finish_and_clear();
    tracing::info!(
        secs = t0.elapsed().as_secs_f64(),
        runs = c.results.len(),
        failed = c.failed,
        "study done"
    );
    study.file(&c.results)
}

impl Coordinator<'_> {
    /// A line above the progress bar, or on stdout when there is none.
    fn say(&self, line: String) {
        if self.bar.is_hidden() {
            println!("{line}");
        } else {
            self.bar.println(line);
        }
    }

    fn status(&self) -> String {
        let running: Vec<String> = self
            .assigned
            .values()
            .map(|a| format!("{}@{}", a.key.dir_name(), a.worker))
            .collect();
        let workers: Vec<&str> = self.workers.iter().map(String::as_str).collect();
        format!(
            "{} running, {} failed, {} queued: {} | workers: {}",
            running.len(),
            self.failed,
            self.todo.len(),
            running.join(", "),
            if workers.is_empty() {
                "none yet".to_owned()
            } else {
                workers.join(", ")
            }
        )
    }

    async fn reply(&self, query: &Query, answer: &FromCoordinator) {
        let key = self.keys.work_str();
        if let Err(e) = query.reply(key.clone(), encode(answer)).await {
            tracing::warn!(%key, reason = %e, "a worker's query not answered");
        }
    }

    async fn on_query(&mut self, query: Query) -> Result<(), StudyError> {
        let key = self.keys.work_str();
        let bytes = query.payload().map(|p| p.to_bytes().into_owned());
        let request = match bytes {
            None => Err(message_err(&key, "a query without a payload")),
            Some(b) => decode::<ToCoordinator>(&key, &b),
        };
        let answer = match request {
            Err(e) => {
                tracing::warn!(reason = %e, "refused a query");
                FromCoordinator::Refused {
                    reason: e.to_string(),
                }
            }
            Ok(ToCoordinator::Hello { version, .. }) | Ok(ToCoordinator::Claim { version, .. })
                if version != VERSION =>
            {
                FromCoordinator::Refused {
                    reason: format!("the coordinator runs version {VERSION}, the worker {version}"),
                }
            }
            Ok(ToCoordinator::Hello { .. }) => FromCoordinator::Study {
                study: self.keys.id().to_owned(),
                version: VERSION.to_owned(),
            },
            Ok(ToCoordinator::Claim { worker, .. }) => self.claim(&worker).await?,
            Ok(ToCoordinator::Report {
                worker,
                run,
                ok,
                error,
            }) => {
                let known = self.assigned.get(&run).is_some_and(|a| a.worker == worker);
                if known {
                    self.reply(&query, &FromCoordinator::Ack).await;
                    self.finish(&run, ok, error).await?;
                    return Ok(());
                }
                FromCoordinator::Refused {
                    reason: format!("run {run:?} is not assigned to worker {worker:?}"),
                }
            }
        };
        self.reply(&query, &answer).await;
        Ok(())
    }

    /// The study is done: tells every worker that claims (each idle worker
    /// asks every [`CLAIM_AGAIN`]) that it is finished, until every worker
    /// alive has been told or [`LINGER`] has passed.
    async fn linger(
        &mut self,
        queryable: &bus::zenoh::query::Queryable<bus::zenoh::handlers::FifoChannelHandler<Query>>,
        watch: &mut LivelinessWatch,
    ) {
        let deadline = tokio::time::Instant::now() + LINGER;
        let mut told: BTreeSet<String> = BTreeSet::new();
        let key = self.keys.work_str();
        while !self.workers.is_subset(&told) {
            tokio::select! {
                query = queryable.recv_async() => {
                    let Ok(query) = query else { break };
                    let request = query
                        .payload()
                        .map(|p| decode::<ToCoordinator>(&key, &p.to_bytes()));
                    let answer = match request {
                        Some(Ok(ToCoordinator::Claim { worker, .. })) => {
                            told.insert(worker);
                            FromCoordinator::Finished
                        }
                        Some(Ok(ToCoordinator::Hello { .. })) => FromCoordinator::Study {
                            study: self.keys.id().to_owned(),
                            version: VERSION.to_owned(),
                        },
                        _ => FromCoordinator::Refused {
                            reason: "the study is finished".into(),
                        },
                    };
                    self.reply(&query, &answer).await;
                },
                event = watch.recv() => match event {
                    Some(e) if e.node.as_str() == LAB => {}
                    Some(e) if e.alive => { self.workers.insert(e.node.to_string()); }
                    Some(e) => { self.workers.remove(e.node.as_str()); }
                    None => break,
                },
                () = tokio::time::sleep_until(deadline) => break,
            }
        }
    }

    /// The next run for `worker`, its recorder recording; `wait` if none
    /// is free or the worker's liveliness is not seen yet.
    async fn claim(&mut self, worker: &str) -> Result<FromCoordinator, StudyError> {
        if !self.workers.contains(worker) {
            tracing::debug!(worker, "claim before its liveliness token: wait");
            return Ok(FromCoordinator::Wait);
        }
        let Some(key) = self.todo.pop_front() else {
            return Ok(FromCoordinator::Wait);
        };
        let attempt = {
            let n = self.attempts.entry(key.dir_name()).or_insert(0);
            *n += 1;
            *n
        };
        let run = attempt_run_name(self.keys.id(), &key, attempt);
        match self.start_attempt(&key, &run, worker, attempt).await {
            Ok(assignment) => {
                let experiment = assignment
                    .resolved
                    .experiment
                    .to_toml_string()
                    .map_err(StudyError::from)?;
                self.say(format!(
                    "run {} (attempt {attempt}) to worker {worker}",
                    key.dir_name()
                ));
                self.assigned.insert(run.clone(), assignment);
                Ok(FromCoordinator::Offer(Offer {
                    study: self.keys.id().to_owned(),
                    version: VERSION.to_owned(),
                    worker: worker.to_owned(),
                    run,
                    attempt,
                    mean: key.mean,
                    seed: key.seed,
                    experiment,
                }))
            }
            Err(e) => {
                // The coordinator's own part failed (resolving the
                // experiment, starting the recorder): the run fails here.
                self.failed += 1;
                self.bar
                    .println(format!("run {} failed: {e}", key.dir_name()));
                self.results.push(StudyRun::failed_kept(
                    &self.study.dir.join(RUNS_DIR),
                    key,
                    e.to_string(),
                ));
                self.bar.inc(1);
                self.study.write(&self.results)?;
                Ok(FromCoordinator::Wait)
            }
        }
    }

    /// The run folder with `config.toml`, `plant.toml` and `logs/`, and its
    /// recorder recording the attempt's namespace.
    async fn start_attempt(
        &self,
        key: &RunKey,
        run: &str,
        worker: &str,
        attempt: u32,
    ) -> Result<Assignment, StudyError> {
        let dir = self.study.run_dir(key);
        set_aside(self.study, key)?;
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).map_err(|e| file_err(&logs, e))?;
        let plants = PlantBinaries::new(self.opts.bin_dir.clone(), Vec::new());
        let overrides = Overrides {
            seed: Some(key.seed),
            mean: Some(key.mean),
        };
        let resolved = resolve(&self.study.request.experiment, &overrides, &plants)?;
        let config = dir.join("config.toml");
        let text = resolved.experiment.to_toml_string()?;
        std::fs::write(&config, text).map_err(|e| file_err(&config, e))?;
        let plant_path = dir.join(PLANT_FILE);
        let plant_text = resolved.plant.to_toml_string()?;
        std::fs::write(&plant_path, plant_text).map_err(|e| file_err(&plant_path, e))?;
        let run_keys = RunKeys::for_run(run).map_err(|e| study_err("the run namespace", e))?;
        let mut args: Vec<OsString> =
            vec!["--run".into(), run.into(), "--mode".into(), "client".into()];
        for c in &self.connect {
            args.extend(["--connect".into(), c.into()]);
        }
        args.extend([
            "--node".into(),
            RECORDER.into(),
            "--plant-node".into(),
            resolved.plant.node().into(),
            "--meta".into(),
            format!("worker={worker}").into(),
            "--meta".into(),
            format!("attempt={attempt}").into(),
        ]);
        let mut recorder = Children::new();
        start_recorder(
            &mut recorder,
            &self.session,
            &run_keys,
            RecorderStart {
                program: self.opts.bin_dir.join(RECORDER),
                args,
                env: vec![(
                    bus::cli::PARENT_PID_ENV.to_owned(),
                    std::process::id().to_string(),
                )],
                dir: &dir,
                config_path: &config,
                resume: None,
                timeout: self.opts.alive_timeout,
                spawn: true,
                // A study's runs step in lockstep, none `--from` another
                // (`--then` is refused with `--workers`).
                realtime: false,
                from_run: None,
            },
        )
        .await
        .map_err(|e| StudyError::Run {
            run: key.dir_name(),
            reason: e.to_string(),
        })?;
        Ok(Assignment {
            key: key.clone(),
            worker: worker.to_owned(),
            attempt,
            resolved,
            recorder,
        })
    }

    /// A worker reported attempt `run`: the recorder stops, the results
    /// are written from the log, the run is done if the log holds it all.
    async fn finish(
        &mut self,
        run: &str,
        ok: bool,
        error: Option<String>,
    ) -> Result<(), StudyError> {
        let Some(mut a) = self.assigned.remove(run) else {
            return Ok(());
        };
        for exit in a
            .recorder
            .shutdown(&[RECORDER], Duration::from_secs(10))
            .await
        {
            tracing::debug!(run, status = %describe(exit.status), "recorder stopped");
        }
        let dir = self.study.run_dir(&a.key);
        let written = rebuild_from_log(&dir).and_then(|rebuilt| {
            results::write_all(&dir, &rebuilt.results())?;
            Ok(rebuilt.summary)
        });
        let exp = self.study.experiment_of(&a.key);
        let entry = match (ok, written, finished(&dir, exp, false)) {
            (true, Ok(_), Some(summary)) => StudyRun::done(a.key, summary),
            (ok, written, _) => {
                let why = match (ok, written) {
                    (false, _) => error.unwrap_or_else(|| "lab run failed".into()),
                    (true, Err(e)) => format!("writing its results from {LOG_FILE}: {e}"),
                    (true, Ok(s)) => format!(
                        "its {LOG_FILE} holds {} of {} episodes",
                        s.episodes.len(),
                        exp.total_episodes()
                    ),
                };
                self.failed += 1;
                self.say(format!(
                    "run {} failed on worker {}: {}",
                    a.key.dir_name(),
                    a.worker,
                    why.lines().next().unwrap_or_default()
                ));
                StudyRun::failed_kept(
                    &self.study.dir.join(RUNS_DIR),
                    a.key,
                    format!("on worker {} (attempt {}): {why}", a.worker, a.attempt),
                )
            }
        };
        self.results.push(entry);
        self.bar.inc(1);
        self.study.write(&self.results).map(|_| ())
    }

    /// A worker's token went away: its runs go back to the front of the
    /// queue, their partial attempts set aside.
    async fn worker_gone(&mut self, worker: &str) -> Result<(), StudyError> {
        self.workers.remove(worker);
        let runs: Vec<String> = self
            .assigned
            .iter()
            .filter(|(_, a)| a.worker == worker)
            .map(|(run, _)| run.clone())
            .collect();
        if runs.is_empty() {
            self.say(format!("worker {worker} left"));
        }
        for run in runs {
            let Some(mut a) = self.assigned.remove(&run) else {
                continue;
            };
            a.recorder
                .shutdown(&[RECORDER], Duration::from_secs(10))
                .await;
            set_aside(self.study, &a.key)?;
            self.say(format!(
                "worker {worker} gone: run {} (attempt {}) discarded and queued again",
                a.key.dir_name(),
                a.attempt
            ));
            self.todo.push_front(a.key);
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// The worker.

/// How `lab worker` runs.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// Where the study's network is.
    pub connect: Vec<String>,
    /// The study to join (default: the only one found).
    pub study: Option<String>,
    /// The worker's name (its liveliness token).
    pub name: NodeName,
    /// Runs at a time.
    pub jobs: usize,
    /// Where the worker's own run folders go (its processes' logs).
    pub work_dir: PathBuf,
    /// The `lab` program run for each run.
    pub lab: PathBuf,
    /// `--bin-dir` for each `lab run`.
    pub bin_dir: Option<PathBuf>,
    /// How long to look for the study.
    pub find_timeout: Duration,
}

/// The default worker name: `<host name>-<pid>`.
pub fn default_worker_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| {
            h.trim().replace(
                |c: char| !c.is_ascii_alphanumeric() && c != '-' && c != '.',
                "_",
            )
        })
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "worker".into());
    format!("{host}-{}", std::process::id())
}

/// Sends `request` to `selector` and returns the answers (key, message).
async fn ask(
    session: &bus::zenoh::Session,
    selector: &str,
    request: &ToCoordinator,
    timeout: Duration,
) -> Result<Vec<(String, Result<FromCoordinator, WorkerError>)>, WorkerError> {
    let replies = session
        .get(selector)
        .payload(encode(request))
        .target(QueryTarget::All)
        .timeout(timeout)
        .await
        .map_err(zenoh_err(format!("querying {selector}")))?;
    let mut answers = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => {
                let key = sample.key_expr().as_str().to_owned();
                let bytes = sample.payload().to_bytes();
                let message = decode::<FromCoordinator>(&key, &bytes);
                answers.push((key, message));
            }
            Err(e) => tracing::warn!(selector, reason = ?e, "an error reply"),
        }
    }
    Ok(answers)
}

/// The study to join: `--study`, else the only one answering on the network.
async fn find_study(
    session: &bus::zenoh::Session,
    opts: &WorkerOptions,
) -> Result<StudyKeys, WorkerError> {
    let selector = match &opts.study {
        Some(id) => StudyKeys::new(id)
            .map_err(|e| WorkerError::Study(format!("--study: {e}")))?
            .work_str(),
        None => StudyKeys::any_work_str(),
    };
    let hello = ToCoordinator::Hello {
        worker: opts.name.to_string(),
        version: VERSION.to_owned(),
    };
    let deadline = Instant::now() + opts.find_timeout;
    loop {
        let mut found: BTreeSet<String> = BTreeSet::new();
        for (key, answer) in ask(session, &selector, &hello, Duration::from_secs(3)).await? {
            let study = StudyKeys::from_work_key(&key).ok_or_else(|| {
                message_err(&key, "an answer on a key that is no study's work key")
            })?;
            match answer? {
                FromCoordinator::Study { study: id, version } => {
                    if id != study.id() {
                        return Err(message_err(
                            &key,
                            format!("the answer names study {id:?}, its key another"),
                        ));
                    }
                    if version != VERSION {
                        return Err(WorkerError::Study(format!(
                            "study {id} runs version {version}, this worker {VERSION}: run the same version everywhere"
                        )));
                    }
                    found.insert(id);
                }
                FromCoordinator::Refused { reason } => return Err(WorkerError::Refused(reason)),
                other => return Err(message_err(&key, format!("unexpected answer {other:?}"))),
            }
        }
        let ids: Vec<String> = found.into_iter().collect();
        match ids.as_slice() {
            [one] => {
                return StudyKeys::new(one).map_err(|e| WorkerError::Study(e.to_string()));
            }
            [] if Instant::now() < deadline => tokio::time::sleep(Duration::from_secs(1)).await,
            [] => {
                return Err(WorkerError::Study(format!(
                "no study answered on {} within {:?} (is `lab study … --workers` running there?)",
                opts.connect.join(", "),
                opts.find_timeout
            )))
            }
            many => {
                return Err(WorkerError::Study(format!(
                    "several studies on this network ({}): pass --study ID",
                    many.join(", ")
                )))
            }
        }
    }
}

/// One answer from the coordinator to `request`.
async fn ask_coordinator(
    session: &bus::zenoh::Session,
    study: &StudyKeys,
    request: &ToCoordinator,
) -> Result<Option<FromCoordinator>, WorkerError> {
    let key = study.work_str();
    let answers = ask(session, &key, request, QUERY_TIMEOUT).await?;
    let mut mine = None;
    for (k, answer) in answers {
        if k != key {
            return Err(message_err(&k, format!("an answer to a query on {key}")));
        }
        if mine.is_some() {
            return Err(message_err(
                &k,
                "two answers to one query (two coordinators?)",
            ));
        }
        mine = Some(answer?);
    }
    Ok(mine)
}

/// A `lab run` this worker started.
struct Running {
    offer: ValidOffer,
}

/// Joins a study and computes runs until its coordinator leaves.
pub async fn run_worker(opts: &WorkerOptions) -> Result<usize, WorkerError> {
    let mut zargs = ZenohArgs::new(
        RunName::new(opts.name.as_str()).map_err(|e| WorkerError::Study(e.to_string()))?,
    );
    zargs.mode = ZenohMode::Client;
    zargs.connect = opts.connect.clone();
    let session = open_node_session(&zargs, &opts.name).await?;
    let result = work(&session, opts).await;
    if let Err(e) = session.close().await {
        tracing::warn!(reason = %e, "closing the Zenoh session");
    }
    result
}

async fn work(session: &bus::zenoh::Session, opts: &WorkerOptions) -> Result<usize, WorkerError> {
    let study = find_study(session, opts).await?;
    let me = opts.name.to_string();
    let _token = declare_alive(session, study.run_keys(), &opts.name).await?;
    let mut watch = LivelinessWatch::declare(session, study.run_keys()).await?;
    let lab_node = NodeName::new(LAB).map_err(BusError::from)?;
    watch
        .wait_for(std::slice::from_ref(&lab_node), opts.find_timeout)
        .await?;
    println!("worker {me}: joined study {}", study.id());
    std::fs::create_dir_all(&opts.work_dir)
        .map_err(|e| WorkerError::Local(format!("{}: {e}", opts.work_dir.display())))?;
    let mut children = Children::new();
    let mut running: BTreeMap<String, Running> = BTreeMap::new();
    let mut done = 0usize;
    let claim = ToCoordinator::Claim {
        worker: me.clone(),
        version: VERSION.to_owned(),
    };
    let mut coordinator_gone = false;
    let mut finished = false;
    let mut last_answer = Instant::now();
    loop {
        let mut wait = false;
        while !coordinator_gone && !finished && running.len() < opts.jobs {
            let answer = ask_coordinator(session, &study, &claim).await?;
            if answer.is_some() {
                last_answer = Instant::now();
            } else if last_answer.elapsed() > opts.find_timeout {
                coordinator_gone = true;
                break;
            }
            match answer {
                Some(FromCoordinator::Finished) => finished = true,
                Some(FromCoordinator::Offer(offer)) => {
                    let offer = validate_offer(offer, &study, &me)?;
                    start_run(&mut children, opts, &offer).await?;
                    println!(
                        "worker {me}: running {} (attempt {}, run {})",
                        offer.key.dir_name(),
                        offer.attempt,
                        offer.run
                    );
                    running.insert(offer.run.to_string(), Running { offer });
                }
                Some(FromCoordinator::Wait) | None => {
                    wait = true;
                    break;
                }
                Some(FromCoordinator::Refused { reason }) => {
                    return Err(WorkerError::Refused(reason))
                }
                Some(other) => {
                    return Err(message_err(
                        &study.work_str(),
                        format!("unexpected answer to a claim: {other:?}"),
                    ))
                }
            }
        }
        if finished && running.is_empty() {
            println!("worker {me}: the study is finished; {done} run(s) ended here");
            return Ok(done);
        }
        if coordinator_gone && running.is_empty() {
            println!("worker {me}: the coordinator left; {done} run(s) ended here");
            return Ok(done);
        }
        tokio::select! {
            exit = children.next_exit(), if !running.is_empty() => {
                let Some(exit) = exit else { continue };
                let Some(r) = running.remove(&exit.name) else { continue };
                let ok = exit.status.is_some_and(|s| s.success());
                let error = (!ok).then(|| format!(
                    "lab run {}: {}",
                    describe(exit.status),
                    children.tail(&exit.name).join("\n")
                ));
                println!(
                    "worker {me}: {} {} (attempt {})",
                    if ok { "finished" } else { "failed" },
                    r.offer.key.dir_name(),
                    r.offer.attempt
                );
                done += 1;
                if !coordinator_gone {
                    report(session, &study, &me, &r.offer, ok, error).await?;
                }
            },
            event = watch.recv() => match event {
                Some(e) if e.node == lab_node && !e.alive => {
                    coordinator_gone = true;
                    if !running.is_empty() {
                        let names: Vec<&str> = running.keys().map(String::as_str).collect();
                        children.shutdown(&names, Duration::from_secs(20)).await;
                        return Err(WorkerError::CoordinatorGone(running.len()));
                    }
                }
                Some(_) => {}
                None => return Err(WorkerError::Local("the Zenoh session closed".into())),
            },
            () = tokio::time::sleep(CLAIM_AGAIN), if wait => {},
            () = shutdown_signal() => {
                let names: Vec<&str> = running.keys().map(String::as_str).collect();
                children.shutdown(&names, Duration::from_secs(20)).await;
                return Err(WorkerError::Interrupted);
            }
        }
    }
}

/// Starts `lab run` for a valid offer: connected to the study's network,
/// on the attempt's namespace, recorded by the coordinator's recorder.
async fn start_run(
    children: &mut Children,
    opts: &WorkerOptions,
    offer: &ValidOffer,
) -> Result<(), WorkerError> {
    let local = |e: std::io::Error, p: &Path| WorkerError::Local(format!("{}: {e}", p.display()));
    let out = opts.work_dir.join(offer.run.as_str());
    std::fs::create_dir_all(&out).map_err(|e| local(e, &out))?;
    let exp = out.join("experiment.toml");
    std::fs::write(&exp, &offer.experiment_toml).map_err(|e| local(e, &exp))?;
    let mut args: Vec<OsString> = vec![
        "run".into(),
        exp.into_os_string(),
        "--seed".into(),
        offer.key.seed.to_string().into(),
        "--mean".into(),
        offer.key.mean.to_string().into(),
        "--run".into(),
        offer.run.as_str().into(),
        "--no-spawn".into(),
        RECORDER.into(),
        "--out".into(),
        out.clone().into_os_string(),
        "--dir-name".into(),
        offer.key.dir_name().into(),
    ];
    for c in &opts.connect {
        args.extend(["--connect".into(), c.into()]);
    }
    if let Some(dir) = &opts.bin_dir {
        args.extend(["--bin-dir".into(), dir.clone().into_os_string()]);
    }
    children
        .spawn(ChildSpec {
            name: offer.run.to_string(),
            program: opts.lab.clone(),
            args,
            env: vec![(
                bus::cli::PARENT_PID_ENV.to_owned(),
                std::process::id().to_string(),
            )],
            log: opts.work_dir.join(format!("{}.log", offer.run)),
        })
        .await
        .map_err(|e| WorkerError::Local(e.to_string()))
}

/// Reports a finished attempt until the coordinator takes it.
async fn report(
    session: &bus::zenoh::Session,
    study: &StudyKeys,
    me: &str,
    offer: &ValidOffer,
    ok: bool,
    error: Option<String>,
) -> Result<(), WorkerError> {
    let request = ToCoordinator::Report {
        worker: me.to_owned(),
        run: offer.run.to_string(),
        ok,
        error,
    };
    for _ in 0..3 {
        match ask_coordinator(session, study, &request).await? {
            Some(FromCoordinator::Ack) => return Ok(()),
            Some(FromCoordinator::Refused { reason }) => {
                tracing::warn!(run = %offer.run, reason, "report refused");
                return Ok(());
            }
            Some(other) => {
                return Err(message_err(
                    &study.work_str(),
                    format!("unexpected answer to a report: {other:?}"),
                ))
            }
            None => tracing::warn!(run = %offer.run, "report not answered; again"),
        }
    }
    Err(WorkerError::Local(format!(
        "the coordinator did not take the report of {}",
        offer.run
    )))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn offer(study: &StudyKeys) -> Offer {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/valve.toml"),
        )
        .unwrap();
        let mut exp = Experiment::from_toml_str(&text, "valve").unwrap();
        exp.seed = 3;
        exp.model.mean = MeanChoice::Zero;
        let key = RunKey {
            then: false,
            mean: MeanChoice::Zero,
            seed: 3,
        };
        Offer {
            study: study.id().into(),
            version: VERSION.into(),
            worker: "w1".into(),
            run: attempt_run_name(study.id(), &key, 2),
            attempt: 2,
            mean: MeanChoice::Zero,
            seed: 3,
            experiment: exp.to_toml_string().unwrap(),
        }
    }

    #[test]
    fn a_good_offer_passes_and_every_bad_one_is_named() {
        let study = StudyKeys::new("valve-1").unwrap();
        let good = validate_offer(offer(&study), &study, "w1").unwrap();
        assert_eq!(good.key.dir_name(), "zero-seed3");
        assert_eq!(good.run.as_str(), "valve-1-zero-seed3-a2");
        type Spoil = fn(&mut Offer);
        let cases: [(Spoil, &str); 8] = [
            (|o| o.study = "other".into(), "for study \"other\""),
            (|o| o.version = "0.0.0-x".into(), "version 0.0.0-x"),
            (|o| o.worker = "w2".into(), "worker \"w2\""),
            (|o| o.attempt = 0, "attempt 0"),
            (
                |o| o.run = "other-run".into(),
                "run namespace \"other-run\"",
            ),
            (
                |o| o.seed = 4,
                "seed 3 and mean zero, the offer says seed 4",
            ),
            (
                |o| o.experiment = "name = 1".into(),
                "the offered experiment",
            ),
            (
                |o| {
                    o.experiment = o
                        .experiment
                        .replace("binary = \"sim-valve\"", "binary = \"/bin/sh\"")
                },
                "not a bare program name",
            ),
        ];
        for (spoil, says) in cases {
            let mut o = offer(&study);
            spoil(&mut o);
            if o.seed == 4 {
                o.run = attempt_run_name(
                    study.id(),
                    &RunKey {
                        then: false,
                        mean: o.mean,
                        seed: 4,
                    },
                    2,
                );
            }
            let e = validate_offer(o, &study, "w1").unwrap_err().to_string();
            assert!(e.contains(says), "{says}: {e}");
        }
    }

    #[test]
    fn messages_round_trip_and_bad_ones_are_refused() {
        let m = ToCoordinator::Report {
            worker: "w".into(),
            run: "r".into(),
            ok: false,
            error: Some("exit 1".into()),
        };
        let back: ToCoordinator = decode("k", &encode(&m)).unwrap();
        assert_eq!(back, m);
        let e = decode::<ToCoordinator>("k", b"{\"kind\":\"steal\"}")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("k: not a study message"), "{e}");
        let big = vec![b' '; MAX_MESSAGE_BYTES + 1];
        let e = decode::<FromCoordinator>("k", &big)
            .unwrap_err()
            .to_string();
        assert!(e.contains("more than"), "{e}");
        assert_eq!(local_endpoint("tcp/0.0.0.0:7447"), "tcp/127.0.0.1:7447");
        assert_eq!(local_endpoint("tcp/10.0.0.2:7447"), "tcp/10.0.0.2:7447");
    }
}
