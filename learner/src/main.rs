//! `learner`: runs an experiment's learning protocol over the bus.

use anyhow::{Context, Result};
use bus::{NodeName, WireFormat, ZenohArgs};
use clap::Parser;
use learner::{Experiment, LearnerNode, MeanChoice, NodeConfig};
use std::path::PathBuf;
use std::time::Duration;

/// Collects rollouts, trains the GP dynamics model, optimises the policy on
/// it and publishes the parameters.
///
/// Runs the protocol of an experiment file: `random_episodes` random
/// episodes, then `learn_episodes` times {train the GP with the configured
/// prior mean, optimise the RBF policy on the model, publish it on
/// `pilco/<run>/policy` (also answered as a queryable), run one episode}.
/// Waits for the plant's and the runner's liveliness tokens first. Progress
/// goes to `pilco/<run>/status/<node>`. Exits 0 once every episode is done.
///
/// Example: learner --run valve-1 --mode client --connect tcp/127.0.0.1:7447 --experiment experiments/valve.toml
#[derive(Debug, Parser)]
#[command(name = "learner", version)]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Experiment file (TOML), e.g. experiments/valve.toml.
    #[arg(long, value_name = "FILE")]
    experiment: PathBuf,
    /// Override the experiment's master seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Override the GP prior mean.
    #[arg(long, value_enum)]
    mean: Option<MeanChoice>,
    /// The plant's node name.
    #[arg(long, default_value = "sim-valve")]
    plant_node: NodeName,
    /// The runner's node name.
    #[arg(long, default_value = "policy-runner")]
    runner_node: NodeName,
    /// Another node to wait for before the first episode (repeatable).
    #[arg(long, value_name = "NODE")]
    wait_for: Vec<NodeName>,
    /// How long to wait for the nodes, seconds.
    #[arg(long, value_name = "SECS", default_value_t = 30)]
    alive_timeout_secs: u64,
    /// How long one episode may take, seconds.
    #[arg(long, value_name = "SECS", default_value_t = 600)]
    episode_timeout_secs: u64,
    /// Wire format of the published messages.
    #[arg(long, value_enum, default_value_t = WireFormat::Bincode)]
    format: WireFormat,
    /// Node name (status and liveliness keys).
    #[arg(long, default_value = "learner")]
    node: NodeName,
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

async fn shutdown_signal() -> Result<()> {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("installing the SIGTERM handler")?;
    tokio::select! {
        r = tokio::signal::ctrl_c() => r.context("waiting for Ctrl-C")?,
        _ = term.recv() => {}
    }
    Ok(())
}

async fn run(cli: Cli) -> Result<()> {
    let mut exp = Experiment::load(&cli.experiment)?;
    if let Some(seed) = cli.seed {
        exp.seed = seed;
    }
    if let Some(mean) = cli.mean {
        exp.model.mean = mean;
    }
    exp.validate()?;
    let keys = cli.zenoh.keys()?;
    let mut config = NodeConfig::new(cli.node, cli.plant_node, cli.runner_node);
    config.wait_for = cli.wait_for;
    config.alive_timeout = Duration::from_secs(cli.alive_timeout_secs);
    config.episode_timeout = Duration::from_secs(cli.episode_timeout_secs);
    config.format = cli.format;
    let session = bus::open_session(&cli.zenoh).await?;
    let mut node = LearnerNode::start(session.clone(), keys, config, exp).await?;
    let end = tokio::select! {
        r = node.run() => Some(r),
        r = shutdown_signal() => {
            r?;
            None
        }
    };
    let result = match end {
        Some(Ok(outcome)) => {
            let costs: Vec<String> = outcome
                .episodes
                .iter()
                .map(|e| format!("{:.3}", e.rollout.cost))
                .collect();
            tracing::info!(costs = %costs.join(" "), "experiment done");
            Ok(())
        }
        Some(Err(err)) => {
            node.report_failure(&err).await;
            Err(anyhow::Error::from(err))
        }
        None => Err(anyhow::anyhow!("interrupted")),
    };
    drop(node);
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))?;
    result
}

#[tokio::main]
async fn main() {
    let cli = Cli::parse();
    init_tracing();
    let code = match run(cli).await {
        Ok(()) => 0,
        Err(err) => {
            eprintln!("learner: error: {err:#}");
            1
        }
    };
    // Exit now: an optimisation still running on a blocking thread (after
    // Ctrl-C or SIGTERM) must not hold the process up.
    std::process::exit(code)
}
