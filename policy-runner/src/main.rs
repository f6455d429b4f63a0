//! `policy-runner`: answers every plant state with the current policy's action.

use anyhow::Result;
use bus::cli::FormatArg;
use bus::{Dims, NodeName, ZenohArgs};
use clap::Parser;
use policy_runner::{Runner, RunnerConfig};
use std::process::ExitCode;
use std::time::Duration;

/// Evaluates the current policy on each plant state and publishes actions.
///
/// Keeps the policies from `pilco/<run>/policy` by version (fetched from
/// the learner's queryable at start-up and when a requested version is
/// missing, so a restarted runner catches up), runs the version each episode
/// request on `pilco/<run>/episode` names, and answers
/// every state on `pilco/<run>/state` with an action on `pilco/<run>/action`
/// carrying the request's policy version. Random episodes draw uniform
/// actions seeded by the request's seed. With the run secret
/// (PILCO_RUN_SECRET or --run-secret-file) it signs its actions and accepts
/// requests and policies only from --learner-node, states only from
/// --plant-node. Stops on Ctrl-C or SIGTERM.
///
/// Example: policy-runner --run valve-1 --mode client --connect tcp/127.0.0.1:7447 --state-dim 2 --action-dim 1
#[derive(Debug, Parser)]
#[command(name = "policy-runner", version)]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Plant state dimension; states, policies and actions of another
    /// dimension are rejected (unchecked if not given).
    #[arg(long, value_name = "N")]
    state_dim: Option<usize>,
    /// Plant action dimension (unchecked if not given).
    #[arg(long, value_name = "N")]
    action_dim: Option<usize>,
    // Wire format of the published actions (`--format`).
    #[command(flatten)]
    format: FormatArg,
    /// Delay every answer by this many milliseconds (to test real-time mode).
    #[arg(long, value_name = "MS")]
    slow_ms: Option<u64>,
    /// How long a policy query waits for the learner, milliseconds.
    #[arg(long, value_name = "MS", default_value_t = 2000)]
    fetch_timeout_ms: u64,
    /// Node name (status and liveliness keys).
    #[arg(long, default_value = "policy-runner")]
    node: NodeName,
}

async fn run(cli: Cli) -> Result<()> {
    let keys = cli.zenoh.keys()?;
    let mut config = RunnerConfig::new(cli.node.clone());
    config.format = cli.format.format;
    config.dims = Dims {
        state_dim: cli.state_dim,
        action_dim: cli.action_dim,
    };
    config.answer_delay = cli.slow_ms.map(Duration::from_millis);
    config.fetch_timeout = Duration::from_millis(cli.fetch_timeout_ms);
    config.auth = Some(cli.zenoh.auth(&cli.node)?);
    let session = bus::open_node_session(&cli.zenoh, &cli.node).await?;
    let result = tokio::select! {
        r = async {
            let mut runner = Runner::start(session.clone(), keys, config).await?;
            tracing::info!(policy_version = ?runner.policy_version(), "runner ready");
            runner.run().await?;
            Ok::<_, anyhow::Error>(())
        } => r,
        r = bus::cli::shutdown_signal() => r.map_err(anyhow::Error::from),
    };
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))?;
    result
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    bus::cli::init_tracing();
    match run(cli).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            bus::cli::print_stderr(format_args!("policy-runner: error: {err:#}"));
            ExitCode::FAILURE
        }
    }
}
