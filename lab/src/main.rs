//! `lab`: the user's entry point.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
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
    /// rollouts.json, policies.json, learning-curve.svg/.png, logs/).
    ///
    /// The run is recorded to <run dir>/log.mcap (see `recorder record
    /// --help` for what is in it) unless --no-record. An interrupted run
    /// continues with --resume <run dir>: from its log, the completed
    /// episodes are kept and the experiment goes on from the next one.
    ///
    /// Example: lab run valve --seed 3 --mean zero
    ///
    /// Example: lab run --resume runs/valve-20261213-155516
    ///
    /// Example: lab run robotino-can --from runs/robotino-mug-20261213-171049
    Run(RunArgs),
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
    /// With --resume: the learner re-learns the last policy from the log
    /// (the resumed run is then bit-identical to an uninterrupted one, at
    /// the cost of the learning time so far) instead of starting from the
    /// logged parameters.
    #[arg(long, requires = "resume")]
    resume_exact: bool,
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
    /// Join an existing Zenoh network (e.g. tcp/HOST:7447) instead of
    /// embedding a router; repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Where the embedded router listens (default tcp/127.0.0.1:<free port>).
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "connect")]
    listen: Option<String>,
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
    /// Wire format the plant, the runner and the learner publish in (every
    /// receiver accepts both; json for a bridge that reads no bincode). The
    /// plant program is given `--format json`.
    #[arg(long, value_enum, default_value_t = bus::WireFormat::Bincode)]
    encoding: bus::WireFormat,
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
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .init();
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
        run: args.run,
        connect: args.connect,
        listen: args.listen,
        no_spawn: args.no_spawn,
        bin_dir: args.bin_dir,
        alive_timeout: Duration::from_secs(args.alive_timeout_secs),
        episode_timeout: args.episode_timeout_secs.map(Duration::from_secs),
        encoding: args.encoding,
        plant_node: args.plant_node,
        realtime: args.realtime,
        wait_for: args.wait_for,
        record: !args.no_record,
        resume: args.resume,
        resume_exact: args.resume_exact,
        from: args.from,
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

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    init_tracing();
    let result = match cli.command {
        Command::Run(args) => run(args).await,
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err @ LabError::Interrupted(_)) => {
            eprintln!("lab: {err}");
            ExitCode::from(130)
        }
        Err(err) => {
            eprintln!("lab: error: {err}");
            ExitCode::FAILURE
        }
    }
}
