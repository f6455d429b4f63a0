//! `learner`: runs an experiment's learning protocol over the bus.

use anyhow::Result;
use bus::cli::FormatArg;
use bus::{NodeName, ZenohArgs};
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
/// Waits for the plant's (--plant-node) and the runner's (--runner-node)
/// liveliness tokens first. With the run secret (PILCO_RUN_SECRET or
/// --run-secret-file) it signs what it publishes and accepts rollouts only
/// from --plant-node; others are logged at warning level. Progress
/// goes to `pilco/<run>/status/<node>`. Exits 0 once every episode is done.
///
/// With --resume LOG it continues an interrupted run of that experiment:
/// the completed episodes' rollouts in the log are the starting dataset, the
/// last one's policy the warm start, and the protocol goes on from the next
/// episode. With --from LOG it starts from another run's data: that log's
/// rollouts are the starting dataset and its final policy the first warm
/// start. With --from-mcap LOG it learns offline, without the bus: it
/// rebuilds the dataset from the logged rollouts and re-learns every policy
/// (lockstep runs reproduce the logged parameters bit for bit).
///
/// Example: learner --run valve-1 --mode client --connect tcp/127.0.0.1:7447 --experiment experiments/valve.toml
///
/// Example: learner --from-mcap runs/valve-20261213-155516/log.mcap --check
#[derive(Debug, Parser)]
#[command(name = "learner", version)]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Experiment file (TOML), e.g. experiments/valve.toml (with
    /// --from-mcap: instead of the logged configuration).
    #[arg(long, value_name = "FILE", required_unless_present = "from_mcap")]
    experiment: Option<PathBuf>,
    /// Continue the interrupted run recorded in this MCAP log (a run of
    /// --experiment) from its next episode.
    #[arg(long, value_name = "LOG", conflicts_with = "from_mcap")]
    resume: Option<PathBuf>,
    /// Start from another run's MCAP log: all its rollouts are the starting
    /// dataset and the policy of its last episode the first warm start; the
    /// protocol starts at episode 0 (random_episodes = 0 starts learning at
    /// once). The dimensions must match --experiment's.
    #[arg(long, value_name = "LOG", conflicts_with_all = ["resume", "from_mcap"])]
    from: Option<PathBuf>,
    /// With --resume: re-learn the warm start from the log (bit-identical to
    /// an uninterrupted run, costs the learning time so far) instead of
    /// rebuilding it from the logged policy parameters.
    #[arg(long, requires = "resume")]
    resume_exact: bool,
    /// The first wire episode number to request under (default: the episode
    /// offset, 0 for a fresh run). `lab` gives a learner it restarts in the
    /// middle of a run (--resume on the run's live log) one past every
    /// number already requested, so that no request of the new learner
    /// reuses the number of an earlier one (a plant ignores a repeated
    /// number, and a log would pair the old number's rollout with it).
    #[arg(long, value_name = "N", default_value_t = 0)]
    first_wire: u64,
    /// Learn offline from this MCAP log (no bus): rebuild the dataset from
    /// the recorded rollouts, re-learn every policy, compare with the logged ones.
    #[arg(long, value_name = "LOG")]
    from_mcap: Option<PathBuf>,
    /// With --from-mcap: fail unless every re-learned policy has the logged
    /// parameters bit for bit.
    #[arg(long, requires = "from_mcap")]
    check: bool,
    /// With --from-mcap: write the re-learned policies (JSON) to this file.
    #[arg(long, value_name = "FILE", requires = "from_mcap")]
    out: Option<PathBuf>,
    /// Read an unfinished (cut) log up to the cut (--from-mcap, --from;
    /// --resume always does).
    #[arg(long)]
    allow_truncated: bool,
    /// Override the experiment's master seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Override the GP prior mean.
    #[arg(long, value_enum)]
    mean: Option<MeanChoice>,
    /// Another node to wait for before the first episode (repeatable).
    #[arg(long, value_name = "NODE")]
    wait_for: Vec<NodeName>,
    /// How long to wait for the nodes, seconds.
    #[arg(long, value_name = "SECS", default_value_t = 30)]
    alive_timeout_secs: u64,
    /// How long one episode may take, seconds.
    #[arg(long, value_name = "SECS", default_value_t = 600)]
    episode_timeout_secs: u64,
    // Wire format of the published messages (`--format`).
    #[command(flatten)]
    format: FormatArg,
    /// Node name (status and liveliness keys).
    #[arg(long, default_value = "learner")]
    node: NodeName,
}

/// `--from-mcap`: re-learn offline and report against the log.
fn from_mcap(cli: &Cli, log: &std::path::Path) -> Result<()> {
    let logged = learner::offline::read_run(log, cli.allow_truncated)?;
    let mut counts: std::collections::BTreeMap<(&str, &str), usize> = Default::default();
    for (topic, why) in &logged.skipped {
        *counts.entry((topic.as_str(), why.as_str())).or_default() += 1;
    }
    for ((topic, why), n) in counts {
        eprintln!("warning: skipped {n} on {topic}: {why}");
    }
    if logged.episodes.is_empty() {
        let skipped: Vec<&str> = logged.skipped.iter().map(|(t, _)| t.as_str()).collect();
        anyhow::bail!(
            "{}: no episodes (episode requests answered by rollouts) in the log{}",
            log.display(),
            if skipped.is_empty() {
                String::new()
            } else {
                format!("; skipped channels: {}", skipped.join(", "))
            }
        );
    }
    let mut exp = match &cli.experiment {
        Some(path) => Experiment::load(path)?,
        None => logged.experiment()?,
    };
    if let Some(seed) = cli.seed {
        exp.seed = seed;
    }
    if let Some(mean) = cli.mean {
        exp.model.mean = mean;
    }
    exp.validate()?;
    eprintln!(
        "{}: {} episodes, {} policies logged (run {}); re-learning {} iterations",
        log.display(),
        logged.episodes.len(),
        logged.policies.len(),
        logged.run.as_deref().unwrap_or("?"),
        learner::offline::relearnable_iterations(&exp, logged.episodes.len())
    );
    let relearned = learner::offline::relearn(&logged, &exp, None, &mut |_, _| {})?;
    let mut differing = Vec::new();
    for r in &relearned {
        let verdict = match (r.identical(), r.max_abs_diff()) {
            (Some(true), _) => "identical to the log".to_owned(),
            (Some(false), d) => {
                differing.push(r.policy.version);
                format!(
                    "DIFFERS from the log (max |Δ| = {:e})",
                    d.unwrap_or(f64::NAN)
                )
            }
            (None, _) => "not in the log".to_owned(),
        };
        println!(
            "policy v{}: predicted J {:.6}, nlml {:.3}, {} on {} transitions, {:.1} s: {verdict}",
            r.policy.version,
            r.improvement.predicted_j,
            r.improvement.nlml,
            r.improvement.model_description(),
            r.improvement.transitions,
            r.improvement.train_secs + r.improvement.optimise_secs
        );
    }
    if let Some(out) = &cli.out {
        let policies: Vec<&bus::PolicyMsg> = relearned.iter().map(|r| &r.policy).collect();
        let text = serde_json::to_string_pretty(&policies)?;
        std::fs::write(out, text + "\n")
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", out.display()))?;
    }
    if cli.check && !differing.is_empty() {
        anyhow::bail!(
            "re-learned policies {differing:?} differ from the logged ones (same experiment and build?)"
        );
    }
    Ok(())
}

async fn run(cli: Cli) -> Result<()> {
    if let Some(log) = &cli.from_mcap {
        return from_mcap(&cli, log);
    }
    let Some(path) = &cli.experiment else {
        anyhow::bail!("--experiment is required");
    };
    let mut exp = Experiment::load(path)?;
    if let Some(seed) = cli.seed {
        exp.seed = seed;
    }
    if let Some(mean) = cli.mean {
        exp.model.mean = mean;
    }
    if cli.resume.is_none() && cli.from.is_none() {
        // A fresh run trains its first model on its own random episodes.
        exp.validate_standalone()?;
    } else {
        exp.validate()?;
    }
    let start = match &cli.resume {
        Some(log) => {
            let logged = learner::offline::read_run(log, true)?;
            let preload = if cli.resume_exact {
                learner::offline::Preload::resume_exact(&logged, &exp)?
            } else {
                learner::offline::Preload::resume(&logged, &exp)?
            };
            tracing::info!(
                log = %log.display(),
                episodes_done = preload.episode_offset,
                warm_start = preload.warm_start.is_some(),
                exact = cli.resume_exact,
                "resuming"
            );
            preload.prepare(&exp)?
        }
        None => match &cli.from {
            Some(log) => {
                let logged = learner::offline::read_run(log, cli.allow_truncated)?;
                let preload = learner::offline::Preload::from_run(&logged, &exp)?;
                tracing::info!(
                    log = %log.display(),
                    rollouts = preload.rollouts.len(),
                    warm_start = preload.warm_start.is_some(),
                    "starting from another run"
                );
                preload.prepare(&exp)?
            }
            None => learner::offline::Prepared::fresh(&exp),
        },
    };
    let keys = cli.zenoh.keys()?;
    let senders = &cli.zenoh.senders;
    let mut config = NodeConfig::new(
        cli.node.clone(),
        senders.plant_node.clone(),
        senders.runner_node.clone(),
    );
    config.auth = Some(cli.zenoh.auth(&cli.node)?);
    config.wait_for = cli.wait_for;
    config.alive_timeout = Duration::from_secs(cli.alive_timeout_secs);
    config.episode_timeout = Duration::from_secs(cli.episode_timeout_secs);
    config.format = cli.format.format;
    config.first_wire = cli.first_wire;
    let session = bus::open_node_session(&cli.zenoh, &config.node).await?;
    let mut node = LearnerNode::start(session.clone(), keys, config, exp).await?;
    let end = tokio::select! {
        r = node.run_prepared(start) => Some(r),
        r = bus::cli::shutdown_signal() => {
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
    bus::cli::init_tracing();
    let code = match run(cli).await {
        Ok(()) => 0,
        Err(err) => {
            bus::cli::print_stderr(format_args!("learner: error: {err:#}"));
            1
        }
    };
    // Exit now: an optimisation still running on a blocking thread (after
    // Ctrl-C or SIGTERM) must not hold the process up.
    std::process::exit(code)
}
