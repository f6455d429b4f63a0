//! `sim-valve`: the throttle valve as a plant node on the bus.

use anyhow::{Context, Result};
use bus::PlantArgs;
use clap::{Parser, Subcommand};
use sim_valve::{ValveConfig, ValvePlant};
use std::path::PathBuf;
use std::process::ExitCode;

/// Throttle-valve plant (PILCO paper Eq. 17) served over Zenoh.
///
/// Waits for episode requests on `pilco/<run>/episode`, publishes states on
/// `pilco/<run>/state`, applies the actions received on `pilco/<run>/action`
/// and publishes each finished rollout on `pilco/<run>/rollout`, with the
/// specification's saturating cost per state. Declares the liveliness token
/// `pilco/<run>/alive/<node>` once ready. Stops on Ctrl-C or SIGTERM.
///
/// Example: sim-valve --run valve-1 --mode client --connect tcp/127.0.0.1:7447
///
/// Example: sim-valve resolve --experiment experiments/valve.toml
#[derive(Debug, Parser)]
#[command(name = "sim-valve", version, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    plant: PlantArgs,
    /// Valve configuration (TOML, fields of sim_valve::ValveConfig; missing
    /// fields take the specification's values, unknown fields are errors).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check the valve's settings in an experiment file (every key of
    /// [plant] but `binary`: fields of sim_valve::ValveConfig) against its
    /// protocol, task and cost, and print the resolved settings, every
    /// field, as TOML (`plots = false` and a [settings] table); exit
    /// non-zero, naming the field, if they do not fit. What `lab` asks the
    /// plant before a run (plant_spec::contract).
    Resolve {
        /// The experiment (TOML).
        #[arg(long, value_name = "FILE")]
        experiment: PathBuf,
    },
}

fn load_config(path: Option<&PathBuf>) -> Result<ValveConfig> {
    let config = match path {
        None => ValveConfig::default(),
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading the valve configuration {}", path.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("parsing the valve configuration {}", path.display()))?
        }
    };
    config.validate().context("invalid valve configuration")?;
    Ok(config)
}

async fn run(cli: Cli) -> Result<()> {
    let config = load_config(cli.config.as_ref())?;
    let plant = ValvePlant::new(config, cli.plant.seed).context("building the valve")?;
    let cost = plant.cost_fn();
    bus::serve_plant(plant, cost, &cli.plant, "sim-valve").await?;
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
            sim_valve::resolve_output,
        )
        .map(|text| print!("{text}"))
        .map_err(anyhow::Error::from),
        None => run(cli).await,
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            bus::cli::print_stderr(format_args!("sim-valve: error: {err:#}"));
            ExitCode::FAILURE
        }
    }
}
