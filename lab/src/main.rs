//! `lab`: the user's entry point.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use lab::study::distributed::{
    default_worker_name, run_distributed, run_worker, CoordinatorOptions, WorkerError,
    WorkerOptions,
};
use lab::study::runner::{
    default_jobs, parse_means, parse_seeds, run_study, write_report, Launcher, Study, StudyError,
    StudyRequest,
};
use lab::{LabError, Overrides, RunOptions};
use learner::MeanChoice;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// PILCO Lab: learn a controller from little data, with the pipeline's
/// processes talking over Zenoh.
#[derive(Debug, Parser)]
#[command(name = "lab", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run an experiment: start a Zenoh router and the experiment's
    /// processes (plant, policy-runner, learner), show progress, and write
    /// the results to <out>/<name>-<timestamp>/ (config.toml, summary.json,
    /// rollouts.json, policies.json, predictions.json, learning-curve,
    /// predicted-vs-real and predicted-trajectory as .svg/.png, logs/). A
    /// recorded run's results are rebuilt from its log.mcap when it ends
    /// (every duration is the log's), as `lab report` rebuilds them.
    ///
    /// The run is recorded to <run dir>/log.mcap (see `recorder record
    /// --help` for what is in it) unless --no-record. An interrupted run
    /// continues with --resume <run dir>: from its log, the completed
    /// episodes are kept and the experiment goes on from the next one.
    /// A recorder that dies mid-run stops the run with an error (its
    /// results then hold what the log holds, and --resume goes on from
    /// there); --resume never runs again an episode that the run's
    /// summary.json holds. A plant, runner or learner that dies mid-run is
    /// restarted (--restarts, default 3 each) and the run goes on by
    /// itself. Whatever kills lab (SIGKILL included), its processes stop
    /// within moments, the recorder finishing its file.
    ///
    /// Example: lab run valve --seed 3 --mean zero
    ///
    /// Example: lab run --resume runs/valve-20261213-155516
    ///
    /// Example: lab run robotino-can --from runs/robotino-mug-20261213-171049
    Run(RunArgs),
    /// Run an experiment once per prior mean and seed (each a full `lab
    /// run`, its own processes and run folder), J at a time, and write
    /// studies/<name>-<time>/ with study.json, report.md and the figures
    /// (box plots of the real cost per episode, success rate, predicted J
    /// against real cost, and one median run per mean's real rollout
    /// against the learner's predicted mean ± 2σ); `lab report` rebuilds
    /// them from the runs' logs.
    ///
    /// A failed run is recorded and the study goes on; Ctrl-C stops every
    /// run cleanly, and --resume <study dir> runs only what is missing.
    ///
    /// Example: lab study valve --seeds 1-20 --means linear,identity,zero
    ///
    /// Example: lab study robotino-mug --seeds 1-4 --means linear,identity --then robotino-can
    ///
    /// With --workers the runs are computed by `lab worker` processes on
    /// any hosts that reach this one over Zenoh (--listen, default
    /// tcp/0.0.0.0:7447, or --connect to an existing router): each run is
    /// handed to one worker at a time, recorded here into its run folder,
    /// and its results are built here from that log; a run whose worker
    /// disappears (its liveliness token goes away) is discarded and handed
    /// to another. The numbers are those of the same study on one machine.
    ///
    /// Example: lab study valve --seeds 1-20 --means linear,identity,zero --workers --listen tcp/0.0.0.0:7447
    Study(StudyArgs),
    /// Compute runs of a study started elsewhere with `lab study --workers`:
    /// joins its Zenoh network, asks the coordinator for a run whenever a
    /// slot is free (--jobs), runs it as `lab run` does (plant, runner and
    /// learner here, connected to the study's network; the coordinator
    /// records it), and reports it. Runs only what the coordinator of the
    /// study it joined hands it (study id, version, its own name, run
    /// namespace, mean and seed checked; the plant must be a program of the
    /// worker's own binary directory). Ends when the study is finished, or
    /// when its coordinator leaves.
    ///
    /// Example: lab worker --connect tcp/study-host:7447 --jobs 2
    Worker(WorkerArgs),
    /// Make a development CA and one TLS certificate per node for secure
    /// mode (`lab run --secure DIR`): DIR/ca.pem, DIR/ca-key.pem and, per
    /// node, DIR/<node>.pem (common name = the node name, SAN localhost and
    /// 127.0.0.1) and DIR/<node>-key.pem. Private keys are mode 0600.
    ///
    /// Default nodes: learner, policy-runner, recorder, lab and the plant
    /// of every experiment in experiments/; --node adds more (a bridge's
    /// --plant-node, say). Refuses to overwrite unless --force (which makes
    /// a fresh CA: every key of DIR is replaced). For development: the CA
    /// key is in DIR too; see docs/security.md for production keys.
    ///
    /// Example: lab keys keys --node robot-7
    Keys(KeysArgs),
    /// Rebuild every summary, figure and report of a run or a study folder
    /// from its log.mcap files alone (nothing is rerun).
    ///
    /// A run folder (it has a log.mcap): summary.json, rollouts.json,
    /// policies.json, predictions.json, the learning curve,
    /// predicted-vs-real (predicted J against real cost) and
    /// predicted-trajectory (the real rollout against the learner's
    /// predicted mean ± 2σ), exactly as `lab run` wrote them: every
    /// duration comes from the log's receive times. A study folder (it has
    /// a study.toml): each run folder's results, then study.json (byte for
    /// byte what `lab study` wrote, given the same lab version and
    /// experiment files), figures/ and report.md.
    ///
    /// Example: lab report studies/valve-20261221-020000
    ///
    /// Example: lab report runs/valve-20261221-020000
    Report(ReportArgs),
}

#[derive(Debug, Args)]
struct ReportArgs {
    /// The run folder (with log.mcap) or study folder (with study.toml).
    folder: PathBuf,
}

#[derive(Debug, Args)]
struct KeysArgs {
    /// Directory to write the keys to (created if missing).
    dir: PathBuf,
    /// Another node to make a certificate for; repeatable.
    #[arg(long = "node", value_name = "NAME")]
    nodes: Vec<bus::NodeName>,
    /// Replace existing files.
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Args)]
struct StudyArgs {
    /// Experiment name (experiments/<name>.toml) or path to a TOML file.
    #[arg(required_unless_present = "resume")]
    experiment: Option<String>,
    /// Seeds: comma-separated seeds and inclusive ranges (e.g. 1-20 or 1,3,5-7).
    #[arg(long, default_value = "1-20", conflicts_with = "resume")]
    seeds: String,
    /// Prior means, comma-separated (linear, identity, zero).
    #[arg(
        long,
        default_value = "linear,identity,zero",
        conflicts_with = "resume"
    )]
    means: String,
    /// Runs at a time (default: the cores over the experiment's [policy] threads).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=64))]
    jobs: Option<u32>,
    /// A second experiment run --from each finished run (e.g. robotino-can).
    #[arg(long, value_name = "EXPERIMENT", conflicts_with = "resume")]
    then: Option<String>,
    /// Directory the study directory is created in.
    #[arg(long, value_name = "DIR", default_value = "studies")]
    out: PathBuf,
    /// Run what is missing of the study in this directory.
    #[arg(long, value_name = "STUDY_DIR", conflicts_with = "experiment")]
    resume: Option<PathBuf>,
    /// Where the binaries are (default: next to lab); passed to every run.
    #[arg(long, value_name = "DIR")]
    bin_dir: Option<PathBuf>,
    /// Secure mode for every run, with the keys in DIR (`lab run --secure`).
    #[arg(long, value_name = "DIR", conflicts_with = "workers")]
    secure: Option<PathBuf>,
    /// Hand the runs to `lab worker` processes over Zenoh instead of
    /// running them here (--jobs is then unused: each worker has its own).
    #[arg(long)]
    workers: bool,
    /// With --workers: where the embedded router listens (default
    /// tcp/0.0.0.0:7447); repeatable.
    #[arg(long, value_name = "ENDPOINT", requires = "workers")]
    listen: Vec<String>,
    /// With --workers: join this existing Zenoh router instead of
    /// embedding one; repeatable.
    #[arg(
        long,
        value_name = "ENDPOINT",
        requires = "workers",
        conflicts_with = "listen"
    )]
    connect: Vec<String>,
    /// Every run without sender checks (`lab run --no-sender-checks`: only
    /// for a plant whose program cannot sign).
    #[arg(long)]
    no_sender_checks: bool,
}

#[derive(Debug, Args)]
struct WorkerArgs {
    /// The study's Zenoh endpoint (the coordinator's --listen, or the
    /// router it connects to), e.g. tcp/HOST:7447; repeatable.
    #[arg(long, value_name = "ENDPOINT", required = true)]
    connect: Vec<String>,
    /// The study to join (its folder's name); default: the only one on
    /// the network.
    #[arg(long, value_name = "ID")]
    study: Option<String>,
    /// This worker's name (its liveliness token; default <host>-<pid>).
    #[arg(long, value_name = "NAME")]
    name: Option<bus::NodeName>,
    /// Runs at a time.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    jobs: u32,
    /// Where this worker's run folders and logs go (the results go to
    /// the coordinator).
    #[arg(long, value_name = "DIR", default_value = "worker-runs")]
    work_dir: PathBuf,
    /// Where the binaries are (default: next to lab); passed to every run.
    #[arg(long, value_name = "DIR")]
    bin_dir: Option<PathBuf>,
    /// Seconds to look for the study (and its coordinator) before giving up.
    #[arg(long, value_name = "SECS", default_value_t = 60)]
    find_timeout_secs: u64,
}

#[derive(Debug, Args)]
struct RunArgs {
    /// Experiment name (experiments/<name>.toml) or path to a TOML file.
    #[arg(required_unless_present = "resume")]
    experiment: Option<String>,
    /// Override the experiment's master seed.
    #[arg(long, conflicts_with = "resume")]
    seed: Option<u64>,
    /// Override the GP prior mean.
    #[arg(long, value_enum, conflicts_with = "resume")]
    mean: Option<MeanChoice>,
    /// Continue the interrupted run in this run directory from its
    /// log.mcap (its config.toml is the experiment; the results are
    /// rewritten there and cover every episode).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "experiment")]
    resume: Option<PathBuf>,
    /// Whenever the learner resumes from the log (--resume, and a learner
    /// restarted mid-run, see --restarts) it re-learns the last policy from
    /// the log (the run is then bit-identical to an uninterrupted one in
    /// lockstep, at the cost of the learning time so far) instead of
    /// starting from the logged parameters.
    #[arg(long)]
    resume_exact: bool,
    /// How often a plant, policy-runner or learner that dies mid-run is
    /// started again, per node; 0 stops the run at the first death. Each
    /// death is said on the progress output, logged with the node's last
    /// lines and listed in summary.json (restarts). The plant and the
    /// runner restart with the same arguments (the learner re-issues an
    /// interrupted episode); the learner resumes from the run's log.mcap as
    /// --resume would, once the episode in flight has ended and the log
    /// holds every episode. Not the recorder: its death stops the run.
    #[arg(long, value_name = "N", default_value_t = lab::run::DEFAULT_RESTARTS)]
    restarts: u32,
    /// Start from this finished run (its log.mcap): its transitions are the
    /// starting dataset (the GP is retrained on them) and its last policy the
    /// first warm start; this experiment's random episodes are skipped and
    /// its learned episodes run with its own cost and plant settings.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "resume")]
    from: Option<PathBuf>,
    /// Do not record the run (no log.mcap, no recorder process).
    #[arg(long, conflicts_with = "resume")]
    no_record: bool,
    /// Directory the run directory is created in.
    #[arg(long, value_name = "DIR", default_value = "runs")]
    out: PathBuf,
    /// Name of the run directory under --out (default
    /// <experiment>-<UTC time>; -2, -3, ... is appended if it exists).
    #[arg(long, value_name = "NAME", conflicts_with = "resume", value_parser = dir_name)]
    dir_name: Option<String>,
    /// Join an existing Zenoh network (e.g. tcp/HOST:7447) instead of
    /// embedding a router; repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Where the embedded router listens (default tcp/127.0.0.1:<free port>,
    /// tls/127.0.0.1:<free port> with --secure).
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "connect")]
    listen: Option<String>,
    /// Secure mode, with the keys in DIR (make them with `lab keys DIR`):
    /// the embedded router accepts only mutual TLS with certificates of
    /// DIR/ca.pem and lets each node write only its own keys (the learner
    /// episodes and policies, the plant states and rollouts, the runner
    /// actions; the recorder and lab only read); every process connects
    /// with DIR/<node>.pem. Without it, anyone who reaches the loopback
    /// router can read and write the run (docs/security.md).
    #[arg(long, value_name = "DIR")]
    secure: Option<PathBuf>,
    /// Run namespace (default: the run directory's name and lab's pid).
    #[arg(long)]
    run: Option<String>,
    /// Do not start this node (sim-valve, policy-runner, learner,
    /// recorder): it is started elsewhere with the same --run; repeatable.
    #[arg(long, value_name = "NODE")]
    no_spawn: Vec<String>,
    /// Directory of the plant, policy-runner and learner binaries
    /// (default: next to lab). A bare `plant.binary` is looked for here,
    /// then on PATH.
    #[arg(long, value_name = "DIR")]
    bin_dir: Option<PathBuf>,
    /// Seconds to wait for every node's liveliness token (lab and the
    /// learner both wait this long).
    #[arg(long, value_name = "SECS", default_value_t = 60)]
    alive_timeout_secs: u64,
    /// Seconds the learner waits for one episode's rollout (default: the
    /// learner's, 600).
    #[arg(long, value_name = "SECS")]
    episode_timeout_secs: Option<u64>,
    /// Milliseconds a node may owe the run its next message (the plant a
    /// state or rollout, the runner an action, the idle learner a request)
    /// before lab names it on the progress output.
    #[arg(long, value_name = "MS", default_value_t = 1500,
          value_parser = clap::value_parser!(u64).range(1..))]
    silent_notice_ms: u64,
    /// Seconds a node may stay silent (e.g. an unplugged plant) before lab
    /// stops the run with an error naming it; the run waits this long for
    /// the node to come back.
    #[arg(long, value_name = "SECS", default_value_t = 120,
          value_parser = clap::value_parser!(u64).range(1..))]
    silent_limit_secs: u64,
    // `--format`: the wire format the plant, the runner and the learner
    // publish in; each is given `--format json` for json.
    #[command(flatten)]
    format: bus::cli::FormatArg,
    /// The plant's node name, given to it as --node and waited for
    /// (default: its program's file name, e.g. sim-valve); with --no-spawn
    /// NAME, the name of a plant started elsewhere.
    #[arg(long, value_name = "NAME")]
    plant_node: Option<bus::NodeName>,
    /// Run the plant on the wall clock (late actions replaced by a fallback).
    #[arg(long)]
    realtime: bool,
    /// Another node (e.g. a recorder) that must be alive before the first
    /// episode; repeatable.
    #[arg(long, value_name = "NODE")]
    wait_for: Vec<String>,
    /// Turn the sender checks off. By default lab draws a run secret, gives
    /// it to every child (PILCO_RUN_SECRET) and writes it to
    /// <run dir>/run-secret (mode 0600; --resume reuses it; a node started
    /// by hand takes --run-secret-file <run dir>/run-secret); every node then
    /// signs what it publishes and accepts a key's messages only from its
    /// owner (docs/protocol.md §6.1). Only for a plant whose program cannot
    /// sign: any session that reaches the router can then write the run's
    /// keys (a warning says so).
    #[arg(long)]
    no_sender_checks: bool,
}

/// A run directory name: one path component, not `.` or `..`.
fn dir_name(s: &str) -> Result<String, String> {
    let ok = !s.is_empty() && s != "." && s != ".." && !s.contains(['/', '\\', '\0']);
    if ok {
        Ok(s.to_owned())
    } else {
        Err(format!(
            "{s:?} is not a directory name (one path component)"
        ))
    }
}

async fn run(args: RunArgs) -> Result<(), LabError> {
    let experiment = match (&args.resume, args.experiment) {
        (Some(dir), _) => lab::run::resume_config(dir)?.display().to_string(),
        (None, Some(e)) => e,
        (None, None) => {
            return Err(LabError::Resume {
                dir: String::new(),
                reason: "give an experiment or --resume <run dir>".into(),
            })
        }
    };
    let opts = RunOptions {
        experiment,
        overrides: Overrides {
            seed: args.seed,
            mean: args.mean,
        },
        out: args.out,
        dir_name: args.dir_name,
        run: args.run,
        connect: args.connect,
        listen: args.listen,
        secure: args.secure,
        no_spawn: args.no_spawn,
        bin_dir: args.bin_dir,
        alive_timeout: Duration::from_secs(args.alive_timeout_secs),
        episode_timeout: args.episode_timeout_secs.map(Duration::from_secs),
        stall: lab::StallLimits {
            notice: Duration::from_millis(args.silent_notice_ms),
            limit: Duration::from_secs(args.silent_limit_secs),
        },
        encoding: args.format.format,
        plant_node: args.plant_node,
        realtime: args.realtime,
        wait_for: args.wait_for,
        record: !args.no_record,
        resume: args.resume,
        resume_exact: args.resume_exact,
        restarts: args.restarts,
        from: args.from,
        sender_checks: !args.no_sender_checks,
    };
    let report = lab::run(opts).await?;
    let s = &report.summary;
    let success = match s.final_success {
        Some(true) => "success",
        Some(false) => "no success",
        None => "success not scored",
    };
    println!(
        "done in {:.1} s: final cost {:.3} ({success}), {} transitions; results in {}",
        s.wall_secs,
        s.final_cost.unwrap_or(f64::NAN),
        s.total_transitions,
        report.dir.display()
    );
    Ok(())
}

async fn study(args: StudyArgs) -> Result<(), StudyError> {
    let mut study = match &args.resume {
        Some(dir) => Study::open(dir)?,
        None => {
            let experiment = args.experiment.as_deref().unwrap_or_default();
            let experiment = lab::resolve::find_experiment(experiment)?;
            let then = args
                .then
                .as_deref()
                .map(lab::resolve::find_experiment)
                .transpose()?;
            if args.workers && then.is_some() {
                return Err(StudyError::Flag {
                    flag: "--workers",
                    reason:
                        "a --then study cannot be spread over workers yet; run it without --workers"
                            .into(),
                });
            }
            let exp = learner::Experiment::load(&experiment)?;
            let request = StudyRequest {
                experiment,
                then,
                seeds: parse_seeds(&args.seeds)?,
                means: parse_means(&args.means)?,
                jobs: args.jobs.map_or_else(|| default_jobs(&exp), |j| j as usize),
            };
            Study::create(&args.out, request)?
        }
    };
    if let (Some(_), Some(j)) = (&args.resume, args.jobs) {
        study.request.jobs = j as usize;
    }
    let lab = std::env::current_exe().map_err(|e| StudyError::File {
        path: "lab".into(),
        reason: format!("locating the lab binary: {e}"),
    })?;
    let mut extra = Vec::new();
    if let Some(dir) = &args.bin_dir {
        extra.extend(["--bin-dir".into(), dir.clone().into_os_string()]);
    }
    if let Some(dir) = &args.secure {
        extra.extend(["--secure".into(), dir.clone().into_os_string()]);
    }
    if args.no_sender_checks {
        extra.push("--no-sender-checks".into());
    }
    println!(
        "study {}: {} means x {} seeds{}, {} at a time",
        study.dir.display(),
        study.request.means.len(),
        study.request.seeds.len(),
        if study.request.then.is_some() {
            " (and --then)"
        } else {
            ""
        },
        study.request.jobs
    );
    let file = if args.workers {
        let bin_dir = match &args.bin_dir {
            Some(d) => d.clone(),
            None => lab
                .parent()
                .map_or_else(|| PathBuf::from("."), std::path::Path::to_path_buf),
        };
        let listen = if args.listen.is_empty() && args.connect.is_empty() {
            vec!["tcp/0.0.0.0:7447".to_owned()]
        } else {
            args.listen.clone()
        };
        let opts = CoordinatorOptions {
            listen,
            connect: args.connect.clone(),
            bin_dir,
            alive_timeout: Duration::from_secs(60),
        };
        run_distributed(&study, &opts).await?
    } else {
        run_study(&study, &Launcher { lab, extra }).await?
    };
    let written = write_report(&study.dir, &file)?;
    let failed = file
        .runs
        .iter()
        .filter(|r| r.status != lab::study::runner::RunStatus::Done)
        .count();
    println!(
        "{} runs ({failed} not done); report {} ({} files)",
        file.runs.len(),
        study.dir.join("report.md").display(),
        written.len()
    );
    Ok(())
}

async fn worker(args: WorkerArgs) -> Result<(), WorkerError> {
    let lab = std::env::current_exe()
        .map_err(|e| WorkerError::Local(format!("locating the lab binary: {e}")))?;
    let name = match args.name {
        Some(n) => n,
        None => bus::NodeName::new(&default_worker_name()).map_err(|e| {
            WorkerError::Local(format!("the default worker name: {e}; pass --name"))
        })?,
    };
    let work_dir = args.work_dir.join(name.as_str());
    let opts = WorkerOptions {
        connect: args.connect,
        study: args.study,
        name,
        jobs: args.jobs as usize,
        work_dir,
        lab,
        bin_dir: args.bin_dir,
        find_timeout: Duration::from_secs(args.find_timeout_secs),
    };
    run_worker(&opts).await.map(|_| ())
}

fn report(args: &ReportArgs) -> Result<(), StudyError> {
    match lab::study::rebuild::report(&args.folder)? {
        lab::study::rebuild::Rewritten::Run { dir, episodes } => println!(
            "rebuilt {} from its log: {episodes} episodes; summary.json and figures rewritten",
            dir.display()
        ),
        lab::study::rebuild::Rewritten::Study {
            dir,
            runs,
            missing,
            files,
        } => {
            if !missing.is_empty() {
                println!(
                    "not finished, left out (lab study --resume runs them): {}",
                    missing.join(", ")
                );
            }
            println!(
                "rebuilt {} from its logs: {runs} runs in study.json; report {} ({} files)",
                dir.display(),
                dir.join("report.md").display(),
                files.len()
            );
        }
    }
    Ok(())
}

fn keys(args: KeysArgs) -> Result<(), lab::keys::KeysError> {
    let mut nodes = lab::keys::default_nodes();
    nodes.extend(args.nodes);
    nodes.sort();
    nodes.dedup();
    let files = lab::keys::make_keys(&args.dir, &nodes, args.force)?;
    let names: Vec<&str> = nodes.iter().map(bus::NodeName::as_str).collect();
    println!(
        "wrote a development CA and certificates for {} in {} ({} files: ca.pem, ca-key.pem, <node>.pem, <node>-key.pem)",
        names.join(", "),
        args.dir.display(),
        files.len()
    );
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    bus::cli::init_tracing();
    let result: Result<(), (bool, String)> = match cli.command {
        Command::Run(args) => run(args)
            .await
            .map_err(|e| (matches!(e, LabError::Interrupted(_)), e.to_string())),
        Command::Study(args) => study(args)
            .await
            .map_err(|e| (matches!(e, StudyError::Interrupted(_)), e.to_string())),
        Command::Worker(args) => worker(args)
            .await
            .map_err(|e| (matches!(e, WorkerError::Interrupted), e.to_string())),
        Command::Keys(args) => keys(args).map_err(|e| (false, e.to_string())),
        Command::Report(args) => report(&args).map_err(|e| (false, e.to_string())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err((true, err)) => {
            eprintln!("lab: {err}");
            ExitCode::from(130)
        }
        Err((false, err)) => {
            eprintln!("lab: error: {err}");
            ExitCode::FAILURE
        }
    }
}
