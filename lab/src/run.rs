//! `lab run`: one experiment, start to finish.
//!
//! 1. Resolve the experiment ([`crate::resolve`]) and create
//!    `<out>/<name>-<UTC timestamp>/` with `config.toml` (the resolved
//!    experiment), `plant.toml` and `logs/`.
//! 2. Open the bus: an embedded Zenoh router listening on loopback (a free
//!    port, or `--listen`), or a client of an existing network (`--connect`).
//! 3. Subscribe to the run's episode requests, rollouts, policies and
//!    statuses, declare `alive/lab`, start the recorder (unless
//!    `--no-record`: `log.mcap`, every sample of the run, see
//!    `run/recording.rs`) and wait for it, then spawn the plant, the runner and
//!    the learner (binaries next to `lab`'s own) as clients of that network,
//!    each in its own process group with stderr to `logs/<node>.log`. With
//!    `--resume` the learner continues from the run's own log; with `--from`
//!    it starts from another run's log (its data and last policy, no random
//!    phase).
//! 4. Wait for their liveliness tokens; then follow the run, showing
//!    progress, until the learner exits 0. A plant, runner or learner that
//!    dies is restarted, at most `--restarts` times each, and the run goes
//!    on (`run/supervise.rs`; a learner resumes from the run's log); past
//!    that, it fails the run with its exit status and last log lines. The
//!    recorder's death fails the run (a run never goes on unrecorded); so
//!    does Ctrl-C. A node that owes the
//!    run its next message (a state, an action, a rollout, a request) for
//!    longer than `--silent-notice-ms` is named on the progress output, and
//!    its return too; one silent for `--silent-limit-secs` fails the run,
//!    named (`run/stall.rs`).
//! 5. Stop the children (runner, plant, learner, the recorder last so its
//!    file is finished), close the session, and write `summary.json`,
//!    `rollouts.json`, `policies.json` and the learning curve. A plant
//!    that plots (its resolution says so, e.g. the Robotino's path plots)
//!    draws every episode into `paths/` as it arrives ([`crate::plant`]).

use crate::children::{describe, Children, SpawnError};
use crate::plant::PlantBinaries;
use crate::resolve::{find_experiment, resolve, resolve_with, Overrides, ResolveError, Resolved};
use crate::results::{self, EpisodeSummary, ResultsError, Summary};
use bus::{
    declare_alive, open_node_session, ActionMsg, BusError, Dims, EpisodeRequest, LivelinessWatch,
    NodeName, PolicyMsg, PredictionMsg, RolloutMsg, RunKeys, StateMsg, StatusMsg, TypedSubscriber,
    ZenohArgs, ZenohMode,
};
use indicatif::{ProgressBar, ProgressStyle};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use thiserror::Error;

mod launch;
mod monitor;
mod recording;
mod stall;
mod supervise;
use monitor::episode_line;
pub use monitor::{Monitor, RunFacts};
pub use recording::{
    rebuild_from_log, resume_config, start_recorder, Rebuilt, RecorderStart, Resume, LOG_FILE,
    RECORDER,
};
pub use stall::StallLimits;
pub use supervise::DEFAULT_RESTARTS;

/// Node names of the processes `lab` starts.
pub const RUNNER: &str = "policy-runner";
/// The learner's node name.
pub const LEARNER: &str = "learner";
/// `lab`'s own node name.
pub const LAB: &str = "lab";
/// The plant's resolved settings in the run directory (its `--config`).
pub const PLANT_FILE: &str = "plant.toml";

/// Why a run failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum LabError {
    /// The experiment could not be resolved.
    #[error(transparent)]
    Resolve(#[from] ResolveError),
    /// A file or directory could not be written.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Zenoh failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// A child could not be started.
    #[error(transparent)]
    Spawn(#[from] SpawnError),
    /// A child ended before the run was done.
    #[error("{name} exited early ({status}); its last log lines:\n{tail}")]
    ChildFailed {
        /// Node name.
        name: String,
        /// Exit status.
        status: String,
        /// Last stderr lines.
        tail: String,
    },
    /// The recorder ended mid-run; the run was stopped.
    #[error(
        "the recorder ended mid-run ({status}); the run was stopped so that nothing goes \
         unrecorded. {log} holds {held} whole episodes up to its cut ({seen} were seen on \
         the bus); the results hold those {held}, and `lab run --resume {dir}` continues \
         from there. The recorder's last log lines:\n{tail}"
    )]
    RecorderDied {
        /// Exit status.
        status: String,
        /// The log file.
        log: String,
        /// Episodes the log holds.
        held: usize,
        /// Episodes `lab` saw on the bus.
        seen: usize,
        /// The run directory.
        dir: String,
        /// Last stderr lines.
        tail: String,
    },
    /// A child ended mid-run and was not started again: its restarts
    /// (`--restarts`) are used up, or it cannot be restarted.
    #[error(
        "{name} exited early ({status}) and was not restarted: {why}; its last log lines:\n{tail}"
    )]
    NotRestarted {
        /// Node name.
        name: String,
        /// Exit status.
        status: String,
        /// Why it was not restarted.
        why: String,
        /// Last stderr lines.
        tail: String,
    },
    /// The nodes did not all come alive.
    #[error("nodes not alive after {waited:?}: {missing}; see the logs in {logs}")]
    NotAlive {
        /// The missing nodes.
        missing: String,
        /// How long was waited.
        waited: Duration,
        /// The log directory.
        logs: String,
    },
    /// Some rollouts never arrived.
    #[error("the learner finished but only {got} of {expected} rollouts arrived")]
    Incomplete {
        /// Rollouts received.
        got: usize,
        /// Rollouts expected.
        expected: usize,
    },
    /// A node owed the run its next message for too long.
    #[error(
        "{node} silent for {waited:.1?} (the limit, --silent-limit-secs), waiting for {owes}; \
         see the logs in {logs}"
    )]
    Silent {
        /// The silent node.
        node: String,
        /// What the run waited for from it.
        owes: String,
        /// How long it was silent.
        waited: Duration,
        /// The log directory.
        logs: String,
    },
    /// Stopped by Ctrl-C or SIGTERM.
    #[error("interrupted; partial results in {0}")]
    Interrupted(String),
    /// The results could not be written.
    #[error(transparent)]
    Results(#[from] ResultsError),
    /// The run to start from (`--from`) cannot be used.
    #[error("cannot start from {dir}: {reason}")]
    From {
        /// The run directory given.
        dir: String,
        /// What is wrong.
        reason: String,
    },
    /// A run cannot be resumed.
    #[error("cannot resume {dir}: {reason}")]
    Resume {
        /// The run directory.
        dir: String,
        /// Why.
        reason: String,
    },
    /// A run's results cannot be rebuilt from its log.
    #[error("cannot rebuild the results of {dir} from its log: {reason}")]
    Rebuild {
        /// The run directory.
        dir: String,
        /// Why.
        reason: String,
    },
}

fn io(context: impl Into<String>) -> impl FnOnce(std::io::Error) -> LabError {
    let context = context.into();
    move |source| LabError::Io { context, source }
}

/// Options of `lab run`.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Experiment name (`experiments/<name>.toml`) or path.
    pub experiment: String,
    /// Seed and mean overrides.
    pub overrides: Overrides,
    /// Parent directory of the run directory.
    pub out: PathBuf,
    /// The run directory's name under `out` (default
    /// `<experiment>-<UTC time>`; `-2`, `-3`, ... is appended if taken).
    pub dir_name: Option<String>,
    /// Run namespace (default: the run directory's name and `lab`'s pid).
    pub run: Option<String>,
    /// Join an existing Zenoh network instead of embedding a router.
    pub connect: Vec<String>,
    /// Where the embedded router listens (default tcp/127.0.0.1:<free port>,
    /// tls/127.0.0.1:<free port> in secure mode).
    pub listen: Option<String>,
    /// Secure mode: the key directory (`lab keys`); the embedded router
    /// takes mutual TLS only and enforces the run's key ownership, and every
    /// child connects with its own certificate (docs/security.md).
    pub secure: Option<PathBuf>,
    /// Nodes not to start (they are started elsewhere with the same `--run`).
    pub no_spawn: Vec<String>,
    /// Where the binaries are (default: next to `lab`).
    pub bin_dir: Option<PathBuf>,
    /// How long to wait for every node's liveliness token (`lab` and the
    /// learner, which is given it as `--alive-timeout-secs`).
    pub alive_timeout: Duration,
    /// How long the learner waits for one episode's rollout
    /// (`--episode-timeout-secs`); `None`: the learner's default.
    pub episode_timeout: Option<Duration>,
    /// How long a node may owe the run its next message before `lab` says
    /// so, and before it stops the run (see `run/stall.rs`).
    pub stall: StallLimits,
    /// Wire format the plant, the runner and the learner publish in
    /// (`--format`); every receiver accepts both.
    pub encoding: bus::WireFormat,
    /// The plant's node name (`--node`, and what the learner and `lab`
    /// wait for); default its program's file name.
    pub plant_node: Option<NodeName>,
    /// Run the plant in real-time mode.
    pub realtime: bool,
    /// Further nodes (e.g. a recorder) that must be alive before the first
    /// episode; `lab` and the learner wait for them.
    pub wait_for: Vec<String>,
    /// Record the run to `<run dir>/log.mcap` (the recorder starts first
    /// and stops last).
    pub record: bool,
    /// Continue the interrupted run in this directory from its log (the
    /// experiment is then its `config.toml`).
    pub resume: Option<PathBuf>,
    /// The learner re-learns its warm start from the log whenever it
    /// resumes (`resume`, and a learner restarted mid-run), so the run is
    /// bit-identical to an uninterrupted one.
    pub resume_exact: bool,
    /// How often `lab` restarts a plant, runner or learner that dies
    /// mid-run, per node (0: the first death stops the run); see
    /// `run/supervise.rs`.
    pub restarts: u32,
    /// Start from this finished run directory: its log's transitions are the
    /// starting dataset and its last policy the first warm start; this
    /// experiment's random phase is skipped.
    pub from: Option<PathBuf>,
    /// Sender checks (`lab run`'s default; off with `--no-sender-checks`):
    /// a run secret for every child (`PILCO_RUN_SECRET`) and in
    /// `<run dir>/run-secret` (kept by `--resume`); lab's own subscribers
    /// verify too.
    pub sender_checks: bool,
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The run directory.
    pub dir: PathBuf,
    /// What `summary.json` holds.
    pub summary: Summary,
}

fn free_loopback_port() -> Result<u16, LabError> {
    let listener = TcpListener::bind("127.0.0.1:0").map_err(io("finding a free loopback port"))?;
    let port = listener
        .local_addr()
        .map_err(io("finding a free loopback port"))?
        .port();
    Ok(port)
}

fn create_run_dir(out: &Path, base: &str) -> Result<PathBuf, LabError> {
    std::fs::create_dir_all(out).map_err(io(format!("creating {}", out.display())))?;
    for n in 1.. {
        let name = if n == 1 {
            base.to_owned()
        } else {
            format!("{base}-{n}")
        };
        let dir = out.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io(format!("creating {}", dir.display()))(e)),
        }
    }
    unreachable!("the loop only ends by returning")
}

fn bin_dir(opts: &RunOptions) -> Result<PathBuf, LabError> {
    if let Some(dir) = &opts.bin_dir {
        return Ok(dir.clone());
    }
    let exe = std::env::current_exe().map_err(io("locating the lab binary"))?;
    Ok(exe
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf))
}

struct Bus {
    episodes: TypedSubscriber<EpisodeRequest>,
    rollouts: TypedSubscriber<RolloutMsg>,
    policies: TypedSubscriber<PolicyMsg>,
    predictions: TypedSubscriber<PredictionMsg>,
    statuses: TypedSubscriber<StatusMsg>,
    states: TypedSubscriber<StateMsg>,
    actions: TypedSubscriber<ActionMsg>,
}

/// The plant's plots of the episode just received (if it plots, e.g. the
/// Robotino's paths), drawn beside the loop; a plot that cannot be drawn is
/// logged, never fatal.
fn plot_paths(dir: &Path, resolved: &Resolved, monitor: &Monitor, e: &EpisodeSummary) {
    let Some(r) = monitor
        .episodes
        .iter()
        .position(|x| x.index == e.index)
        .and_then(|at| monitor.rollouts.get(at))
    else {
        return;
    };
    let plant_toml = dir.join(PLANT_FILE);
    crate::plant::plot_episode_in_background(dir, &resolved.plant, &plant_toml, e.index, &r.states);
}

/// Ctrl-C, SIGTERM, or (started by a supervisor that set
/// [`bus::cli::PARENT_PID_ENV`], e.g. `lab worker`) the supervisor's death:
/// a `lab run` whose worker is SIGKILLed stops its processes too.
async fn shutdown_signal() {
    if let Err(e) = bus::cli::shutdown_signal().await {
        tracing::warn!(reason = %e, "no signal handler; falling back to Ctrl-C only");
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Runs an experiment; see the module docs.
pub async fn run(opts: RunOptions) -> Result<RunReport, LabError> {
    let path = find_experiment(&opts.experiment)?;
    let plants = PlantBinaries::new(bin_dir(&opts)?, opts.no_spawn.clone());
    let resolved = match &opts.from {
        None => resolve(&path, &opts.overrides, &plants)?,
        Some(from) => {
            let log = from.join(LOG_FILE);
            if !log.is_file() {
                return Err(LabError::From {
                    dir: from.display().to_string(),
                    reason: format!("it has no {LOG_FILE} (a run recorded by lab is needed)"),
                });
            }
            let mut r = resolve_with(&path, &opts.overrides, false, &plants)?;
            // The other run's data replaces the random phase.
            r.experiment.protocol.random_episodes = 0;
            if r.experiment.protocol.learn_episodes == 0 {
                return Err(LabError::From {
                    dir: from.display().to_string(),
                    reason: "the experiment has no learned episodes to add".into(),
                });
            }
            r
        }
    };
    let exp = resolved.experiment.clone();
    let started = chrono::Utc::now();
    let base = format!("{}-{}", exp.name, started.format("%Y%m%d-%H%M%S"));
    let dir = match &opts.resume {
        Some(dir) => dir.clone(),
        None => create_run_dir(&opts.out, opts.dir_name.as_deref().unwrap_or(&base))?,
    };
    let resume = match &opts.resume {
        Some(_) => Some(recording::prepare_resume(&dir, &resolved)?),
        None => None,
    };
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).map_err(io(format!("creating {}", logs.display())))?;
    let config_path = dir.join("config.toml");
    std::fs::write(
        &config_path,
        exp.to_toml_string().map_err(ResolveError::from)?,
    )
    .map_err(io(format!("writing {}", config_path.display())))?;
    let plant_path = dir.join(PLANT_FILE);
    std::fs::write(&plant_path, resolved.plant.to_toml_string()?)
        .map_err(io(format!("writing {}", plant_path.display())))?;
    let dir_name = dir
        .file_name()
        .map_or_else(|| base.clone(), |n| n.to_string_lossy().into_owned());
    let run_name = opts
        .run
        .clone()
        .unwrap_or_else(|| format!("{dir_name}-{}", std::process::id()));
    let keys = RunKeys::for_run(&run_name).map_err(BusError::from)?;
    // The run secret: every child gets it in its environment, processes
    // started by hand read the file (a resumed run keeps its own); sender
    // checks are on for the whole run unless opted out of.
    let secret = if opts.sender_checks {
        let secret = bus::auth::RunSecret::of_run_dir(&dir, opts.resume.is_some());
        Some(secret.map_err(BusError::from)?)
    } else {
        tracing::warn!(
            "--no-sender-checks: no run secret, nothing is signed or checked; \
             any session that reaches the router can write the run's keys"
        );
        None
    };

    // The bus: an embedded router, or a client of an existing network.
    let nodes = launch::run_nodes(&opts, &resolved)?;
    let mut zargs = ZenohArgs::new(keys.run().clone());
    zargs.secure = opts.secure.clone();
    let child_connect = if opts.connect.is_empty() {
        let link = if opts.secure.is_some() { "tls" } else { "tcp" };
        let listen = match &opts.listen {
            Some(l) => l.clone(),
            None => format!("{link}/127.0.0.1:{}", free_loopback_port()?),
        };
        // In secure mode the router enforces who writes what.
        zargs.enforce = Some(nodes.clone());
        zargs.mode = ZenohMode::Router;
        zargs.listen = vec![listen.clone()];
        vec![listen]
    } else {
        zargs.mode = ZenohMode::Client;
        zargs.connect = opts.connect.clone();
        opts.connect.clone()
    };
    let lab_node = nodes.lab.clone();
    let session = open_node_session(&zargs, &lab_node).await?;
    let dims = Dims::new(exp.state_dim(), exp.action_dim());
    let auth = bus::Auth::new(keys.clone(), lab_node.clone(), nodes, secret.clone());
    let bus = Bus {
        episodes: TypedSubscriber::declare(&session, keys.episode(), dims)
            .await?
            .verified(&auth),
        rollouts: TypedSubscriber::declare(&session, keys.rollout(), dims)
            .await?
            .verified(&auth),
        policies: TypedSubscriber::declare(&session, keys.policy(), dims)
            .await?
            .verified(&auth),
        predictions: TypedSubscriber::declare(&session, keys.prediction(), dims)
            .await?
            .verified(&auth),
        statuses: TypedSubscriber::declare(&session, keys.status_all(), dims)
            .await?
            .verified(&auth),
        states: TypedSubscriber::declare(&session, keys.state(), dims)
            .await?
            .verified(&auth),
        actions: TypedSubscriber::declare(&session, keys.action(), dims)
            .await?
            .verified(&auth),
    };
    let alive = declare_alive(&session, &keys, &lab_node).await?;

    let result = follow(Run {
        opts: &opts,
        resolved: &resolved,
        dir: &dir,
        keys: &keys,
        session: &session,
        bus: &bus,
        connect: &child_connect,
        config_path: &config_path,
        plant_path: &plant_path,
        started,
        resume: resume.as_ref(),
        secret: secret.as_ref(),
    })
    .await;
    drop(alive);
    drop(bus);
    if let Err(e) = session.close().await {
        tracing::warn!(reason = %e, "closing the Zenoh session");
    }
    result
}

/// What [`follow`] runs: the run's settings, directory, bus and files.
#[derive(Clone, Copy)]
struct Run<'a> {
    opts: &'a RunOptions,
    resolved: &'a Resolved,
    dir: &'a Path,
    keys: &'a RunKeys,
    session: &'a bus::zenoh::Session,
    bus: &'a Bus,
    /// Where the children connect.
    connect: &'a [String],
    config_path: &'a Path,
    plant_path: &'a Path,
    started: chrono::DateTime<chrono::Utc>,
    resume: Option<&'a recording::Resume>,
    /// The run secret (given to every child in its environment), unless
    /// `--no-sender-checks`.
    secret: Option<&'a bus::auth::RunSecret>,
}

/// Starts the processes, follows the run to its end, stops them, and
/// writes the results.
async fn follow(run: Run<'_>) -> Result<RunReport, LabError> {
    let t0 = Instant::now();
    let mut started = launch::start(&run).await?;
    launch::wait_alive(&run, &mut started).await?;
    let mut children = started.children;
    let learner_spawned = children.is_running(LEARNER);
    let total = run.resolved.experiment.total_episodes() as u64;
    let bar = progress_bar(&run, total);
    let mut monitor = Monitor::new(run.resolved);
    if let Some(r) = run.resume {
        recording::seed_monitor(&mut monitor, &r.logged, run.resolved);
        bar.set_position(monitor.done() as u64);
    }
    let mut supervisor = supervise::Supervisor::new(run.opts.restarts);
    let outcome = watch(
        &run,
        &mut children,
        &mut monitor,
        &mut supervisor,
        &bar,
        learner_spawned,
    )
    .await;
    // The learner has what it needs once it exits; the last rollout may
    // still be on its way to us.
    if outcome.is_ok() {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
        while (monitor.rollouts.len() as u64) < total {
            match tokio::time::timeout_at(deadline, run.bus.rollouts.recv_valid()).await {
                Ok(Some(r)) => {
                    if let Some(e) = monitor.on_rollout(r, run.resolved).cloned() {
                        show(&run, &bar, &monitor, &e);
                    }
                }
                Ok(None) | Err(_) => break,
            }
        }
    }
    bar.finish_and_clear();
    crate::plant::wait_for_plots();
    let ended = children
        .shutdown(&launch::stop_order(&run), Duration::from_secs(5))
        .await;
    for exit in ended {
        tracing::debug!(name = %exit.name, status = %describe(exit.status), "stopped");
    }

    // A recorded run's results are what its log holds, rebuilt exactly as
    // `lab report` rebuilds them (durations from the log's receive times);
    // a run recorded elsewhere, or not at all, keeps what lab saw.
    let recorded_here = run.opts.record && !run.opts.no_spawn.iter().any(|n| n == RECORDER);
    let rebuilt = if recorded_here {
        match recording::rebuild_from_log(run.dir) {
            Ok(r) => Some(r),
            Err(e) => {
                tracing::warn!(reason = %e, "results from what lab saw instead");
                None
            }
        }
    } else {
        None
    };
    let (summary, monitor) = match rebuilt {
        Some(mut r) => {
            r.summary.restarts = supervisor.restarts.clone();
            if r.monitor.done() < monitor.done() {
                tracing::warn!(
                    logged = r.monitor.done(),
                    seen = monitor.done(),
                    "the log holds fewer episodes than lab saw; the results hold the log's"
                );
            }
            results::write_all(run.dir, &r.results())?;
            (r.summary, r.monitor)
        }
        None => {
            if matches!(outcome, Err(LabError::RecorderDied { .. })) {
                // The log is unreadable: it holds nothing to resume from.
                monitor = Monitor::new(run.resolved);
            }
            let summary = summarise(&run, &monitor, &supervisor.restarts, t0.elapsed());
            results::write_all(
                run.dir,
                &results::RunResults {
                    summary: &summary,
                    rollouts: &monitor.rollouts,
                    policies: &monitor.policies,
                    predictions: &monitor.predictions,
                    experiment: &run.resolved.experiment,
                },
            )?;
            (summary, monitor)
        }
    };
    outcome?;
    if (monitor.rollouts.len() as u64) < total {
        return Err(LabError::Incomplete {
            got: monitor.rollouts.len(),
            expected: total as usize,
        });
    }
    Ok(RunReport {
        dir: run.dir.to_owned(),
        summary,
    })
}

/// A line above the progress bar (or on stdout when there is none).
fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        println!("{line}");
    } else {
        bar.println(line);
    }
}

/// The bar over the run's episodes, after the run's opening line.
fn progress_bar(run: &Run<'_>, total: u64) -> ProgressBar {
    let exp = &run.resolved.experiment;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] episode {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    say(
        &bar,
        format!(
            "run {} in {} ({} random + {} learned episodes, {} mean, seed {})",
            run.keys.run(),
            run.dir.display(),
            exp.protocol.random_episodes,
            exp.protocol.learn_episodes,
            exp.model.mean,
            exp.seed
        ),
    );
    bar
}

/// An episode just completed: progress, its line, the plant's plots.
fn show(run: &Run<'_>, bar: &ProgressBar, monitor: &Monitor, e: &EpisodeSummary) {
    bar.set_position(monitor.done() as u64);
    say(bar, episode_line(e, run.resolved.plant.score_unit()));
    plot_paths(run.dir, run.resolved, monitor, e);
}

/// What a stall verdict means for the run: a line on the progress output,
/// or the error that stops it.
fn report_stall(run: &Run<'_>, bar: &ProgressBar, verdict: stall::Verdict) -> Result<(), LabError> {
    match verdict {
        stall::Verdict::Quiet => {}
        stall::Verdict::Silent(s) => {
            let secs = s.since.elapsed().as_secs_f64();
            tracing::warn!(node = %s.node, owes = %s.owes, secs, "node silent");
            say(
                bar,
                format!("{} silent for {secs:.1} s, waiting for {}", s.node, s.owes),
            );
        }
        stall::Verdict::Back { node, after } => {
            tracing::info!(%node, secs = after.as_secs_f64(), "node back");
            say(
                bar,
                format!("{node} back after {:.1} s", after.as_secs_f64()),
            );
        }
        stall::Verdict::TooLong(s) => {
            return Err(LabError::Silent {
                node: s.node,
                owes: s.owes,
                waited: s.since.elapsed(),
                logs: run.dir.join("logs").display().to_string(),
            })
        }
    }
    Ok(())
}

/// Follows the bus until the learner exits 0 (or, with an external
/// learner, every rollout is in), a child fails, a node stays silent past
/// the limit (`run/stall.rs`), or Ctrl-C.
async fn watch(
    run: &Run<'_>,
    children: &mut Children,
    monitor: &mut Monitor,
    supervisor: &mut supervise::Supervisor,
    bar: &ProgressBar,
    learner_spawned: bool,
) -> Result<(), LabError> {
    let (bus, resolved) = (run.bus, run.resolved);
    let total = resolved.experiment.total_episodes() as u64;
    let roles = stall::Roles {
        plant: launch::plant_node(run).to_owned(),
        runner: RUNNER.to_owned(),
        learner: LEARNER.to_owned(),
    };
    let mut stalls = stall::StallWatch::new(roles, Instant::now());
    let mut reporter = stall::Reporter::new(run.opts.stall);
    let mut alive = LivelinessWatch::declare(run.session, run.keys).await?;
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let done_without_learner =
            !learner_spawned && monitor.learner_done && monitor.rollouts.len() as u64 >= total;
        if done_without_learner {
            return Ok(());
        }
        tokio::select! {
            // Requests before rollouts when both wait (fewer early rollouts).
            biased;
            exit = children.next_exit() => match exit {
                Some(exit) if exit.name == LEARNER && exit.status.is_some_and(|s| s.success()) => return Ok(()),
                Some(exit) if exit.name == RECORDER => return Err(recording::recorder_died(children, exit.status, run.dir, monitor.done())),
                Some(exit) => {
                    let verdict = supervisor.on_exit(run, children, monitor, bar, exit).await?;
                    if verdict == supervise::Verdict::Finished {
                        return Ok(());
                    }
                }
                None => {
                    // Nothing of ours is running; only an external learner can finish.
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            request = bus.episodes.recv_valid() => if let Some(r) = request {
                stalls.on_request(&r, Instant::now());
                if let Some(e) = monitor.on_request(r, resolved).cloned() {
                    stalls.on_answered(e.wire_episode, Instant::now());
                    show(run, bar, monitor, &e);
                }
            },
            rollout = bus.rollouts.recv_valid() => if let Some(r) = rollout {
                if let Some(e) = monitor.on_rollout(r, resolved).cloned() {
                    stalls.on_answered(e.wire_episode, Instant::now());
                    show(run, bar, monitor, &e);
                }
            },
            policy = bus.policies.recv_valid() => if let Some(p) = policy {
                monitor.on_policy(p);
            },
            prediction = bus.predictions.recv_valid() => if let Some(p) = prediction {
                monitor.on_prediction(p);
            },
            status = bus.statuses.recv_valid() => if let Some(s) = status {
                stalls.on_status(&s, Instant::now());
                monitor.on_status(s);
                bar.set_message(monitor.progress_message());
            },
            state = bus.states.recv_valid() => if let Some(s) = state {
                stalls.on_state(&s, Instant::now());
            },
            action = bus.actions.recv_valid() => if let Some(a) = action {
                stalls.on_action(&a, Instant::now());
            },
            event = alive.recv() => if let Some(event) = event {
                stalls.on_alive(&event, Instant::now());
            },
            _ = tick.tick() => {
                if supervisor.poll(run, children, monitor, bar).await? == supervise::Verdict::Finished {
                    return Ok(());
                }
                if !monitor.learner_done {
                    report_stall(run, bar, reporter.judge(stalls.silence(), Instant::now()))?;
                }
            },
            () = shutdown_signal() => return Err(LabError::Interrupted(run.dir.display().to_string())),
        }
    }
}

/// The run's `summary.json` as `lab` saw it (a run without its own
/// recording; a recorded run's comes from its log,
/// [`recording::rebuild_from_log`]).
fn summarise(
    run: &Run<'_>,
    monitor: &Monitor,
    restarts: &[results::Restart],
    wall: Duration,
) -> Summary {
    let mut summary = monitor.run_summary(
        run.resolved,
        monitor::RunFacts {
            run: run.keys.run().to_string(),
            realtime: run.opts.realtime,
            started: run.started.to_rfc3339(),
            wall_secs: wall.as_secs_f64(),
            from_run: from_run(run.opts),
        },
    );
    summary.restarts = restarts.to_vec();
    summary
}

/// The `from_run` of the summary (and the log's metadata).
fn from_run(opts: &RunOptions) -> Option<String> {
    opts.from.as_ref().map(|d| d.display().to_string())
}
