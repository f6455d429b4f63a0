//! `sim-robotino`: the Robotino XT simulator as a plant node on the bus.

use anyhow::{Context, Result};
use bus::PlantArgs;
use clap::{Parser, Subcommand};
use sim_robotino::{RobotinoConfig, RobotinoPlant, TargetId};
use std::path::PathBuf;
use std::process::ExitCode;

/// Festo Robotino XT (omni base and two-segment pneumatic continuum arm,
/// PILCO paper §III-B) served over Zenoh.
///
/// State (9): base x_b, y_b, θ_b, then the TCP x, y, z, roll, pitch, yaw in
/// the world (m, rad). Action (9): base v_x, v_y (±0.1 m/s), ω_z
/// (±0.3 rad/s), then six bellow pressure changes Δp (±0.3 bar). Period
/// 0.5 s.
///
/// Waits for episode requests on `pilco/<run>/episode`, publishes states on
/// `pilco/<run>/state`, applies the actions received on `pilco/<run>/action`
/// and publishes each finished rollout on `pilco/<run>/rollout`, with the
/// task cost c_wide + c_peak on the TCP pose error per state. Declares the
/// liveliness token `pilco/<run>/alive/<node>` once ready. Stops on Ctrl-C or
/// SIGTERM.
///
/// Example: sim-robotino --run mug-1 --mode client --connect tcp/127.0.0.1:7447 --target mug
///
/// Example: sim-robotino resolve --experiment experiments/robotino-mug.toml
///
/// Example: sim-robotino plot --config runs/r/plant.toml --rollouts runs/r/rollouts.json --out runs/r/paths
#[derive(Debug, Parser)]
#[command(name = "sim-robotino", version, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    plant: PlantArgs,
    /// Robotino configuration (TOML, fields of sim_robotino::RobotinoConfig;
    /// missing fields take the specification's values, unknown fields are
    /// errors).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The grasp target the cost aims at; overrides `cost.target` of the
    /// configuration (default: the configuration's, the mug).
    #[arg(long, value_enum)]
    target: Option<TargetArg>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check the Robotino's settings in an experiment file (every key of
    /// [plant] but `binary`: fields of sim_robotino::RobotinoConfig)
    /// against its task and cost (action bounds, start state, cost, the
    /// success target), and print the resolved settings, every field, as
    /// TOML (`plots = true` and a [settings] table); exit non-zero, naming
    /// the field, if they do not agree. What `lab` asks the plant before a
    /// run (plant_spec::contract).
    Resolve {
        /// The experiment (TOML).
        #[arg(long, value_name = "FILE")]
        experiment: PathBuf,
    },
    /// Draw the TCP and base paths of rollouts (top and side view, start
    /// and goal marked): rollout i as <out>/episode-<first-index + i>.svg
    /// and .png.
    Plot {
        /// Robotino configuration (as for serving; the goal is its target).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// JSON array of rollouts (objects with `states`, as in a run's
        /// rollouts.json); `-` reads it from stdin.
        #[arg(long, value_name = "FILE")]
        rollouts: PathBuf,
        /// Directory the plots go to (created if needed).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Episode number of the first rollout.
        #[arg(long, value_name = "N", default_value_t = 0)]
        first_index: u32,
    },
}

fn plot(
    config: Option<&PathBuf>,
    rollouts: &std::path::Path,
    out: &std::path::Path,
    first: u32,
) -> Result<()> {
    let config = load_config(config, None)?;
    let text = if rollouts.as_os_str() == "-" {
        std::io::read_to_string(std::io::stdin()).context("reading the rollouts from stdin")?
    } else {
        std::fs::read_to_string(rollouts)
            .with_context(|| format!("reading the rollouts {}", rollouts.display()))?
    };
    let rollouts: Vec<plant_spec::PlotRollout> = serde_json::from_str(&text)
        .with_context(|| format!("parsing the rollouts {}", rollouts.display()))?;
    for (i, p) in sim_robotino::plot_rollouts(&config, &rollouts, out, first)
        .context("plotting the paths")?
        .into_iter()
        .enumerate()
    {
        tracing::debug!(episode = u64::from(first) + i as u64, svg = %p.svg.display(), "path plot written");
    }
    Ok(())
}

/// `--target` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TargetArg {
    /// The mug on the floor (learning task).
    Mug,
    /// The watering-can handle (generalisation task).
    WateringCan,
}

impl From<TargetArg> for TargetId {
    fn from(t: TargetArg) -> Self {
        match t {
            TargetArg::Mug => TargetId::Mug,
            TargetArg::WateringCan => TargetId::WateringCan,
        }
    }
}

fn load_config(path: Option<&PathBuf>, target: Option<TargetArg>) -> Result<RobotinoConfig> {
    let mut config = match path {
        None => RobotinoConfig::default(),
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| {
                format!("reading the Robotino configuration {}", path.display())
            })?;
            toml::from_str(&text)
                .with_context(|| format!("parsing the Robotino configuration {}", path.display()))?
        }
    };
    if let Some(target) = target {
        config.cost.target = target.into();
    }
    config
        .validate()
        .context("invalid Robotino configuration")?;
    Ok(config)
}

async fn run(cli: Cli) -> Result<()> {
    let config = load_config(cli.config.as_ref(), cli.target)?;
    tracing::info!(target = ?config.cost.target, "robotino");
    let plant = RobotinoPlant::new(config, cli.plant.seed).context("building the Robotino")?;
    let cost = plant.cost_fn();
    bus::serve_plant(plant, cost, &cli.plant, "sim-robotino").await?;
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    bus::cli::init_tracing();
    let result = match &cli.command {
        Some(Command::Resolve { experiment }) => plant_spec::resolve_file(
            experiment,
            bus::messages::MAX_HORIZON,
            sim_robotino::resolve_output,
        )
        .map(|text| print!("{text}"))
        .map_err(anyhow::Error::from),
        Some(Command::Plot {
            config,
            rollouts,
            out,
            first_index,
        }) => plot(config.as_ref(), rollouts, out, *first_index),
        None => run(cli).await,
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            bus::cli::print_stderr(format_args!("sim-robotino: error: {err:#}"));
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // test code: panics are the assertions
    use super::*;

    #[test]
    fn cli_parses_the_documented_flags() {
        let cli = Cli::try_parse_from([
            "sim-robotino",
            "--run",
            "r1",
            "--connect",
            "tcp/127.0.0.1:7447",
            "--realtime",
            "--target",
            "watering-can",
        ])
        .unwrap();
        assert!(cli.plant.realtime);
        assert_eq!(cli.target, Some(TargetArg::WateringCan));
        assert_eq!(
            cli.plant.zenoh.connect,
            vec!["tcp/127.0.0.1:7447".to_owned()]
        );
        assert_eq!(cli.plant.node, None);
        let config = load_config(None, cli.target).unwrap();
        assert_eq!(config.cost.target, TargetId::WateringCan);
        assert_eq!(load_config(None, None).unwrap(), RobotinoConfig::default());
        assert!(Cli::try_parse_from(["sim-robotino", "--run", "r", "--fallback", "zero"]).is_err());
        let cli =
            Cli::try_parse_from(["sim-robotino", "resolve", "--experiment", "e.toml"]).unwrap();
        assert!(matches!(cli.command, Some(Command::Resolve { .. })));
        let cli = Cli::try_parse_from([
            "sim-robotino",
            "plot",
            "--rollouts",
            "-",
            "--out",
            "d",
            "--first-index",
            "3",
        ])
        .unwrap();
        assert!(matches!(
            cli.command,
            Some(Command::Plot { first_index: 3, .. })
        ));
        assert!(Cli::try_parse_from([
            "sim-robotino",
            "--run",
            "r",
            "resolve",
            "--experiment",
            "e"
        ])
        .is_err());
    }
}
