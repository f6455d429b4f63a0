//! `stub-robot`: the template of a robot bridge in Rust. Copy this crate,
//! replace [`StubRobot`] (it stands in for your robot's SDK) with the real
//! calls, and name the binary in an experiment (`[plant] binary =
//! "stub-robot"`). The bus side is `bus::serve_plant` with the flags of
//! `bus::PlantArgs`: it runs the episode protocol (docs/protocol.md) around
//! the six methods of [`bus::Plant`].
//!
//! ```sh
//! stub-robot resolve --experiment my-robot.toml    # what lab asks first
//! stub-robot --config plant.toml --run R --mode client --connect tcp/127.0.0.1:7447 --node stub-robot \
//!     --run-secret-file runs/<run dir>/run-secret   # by hand; lab gives its plants PILCO_RUN_SECRET
//! ```
//!
//! `bus::serve_plant` signs the states and rollouts with the run secret and
//! accepts only the learner's requests and the runner's actions
//! (docs/protocol.md §6.1); nothing in the template has to do it.
//!
//! The stub: a cart on a rail, state (position m, velocity m/s), action a
//! force in N, `dt` from the settings; it answers like a robot would
//! (homing on reset, commands, sensor reads).

use anyhow::{Context, Result};
use bus::{ActionBounds, Plant, PlantArgs, PlantError, StepOutcome};
use clap::{Parser, Subcommand};
use plant_spec::{CostSpec, FieldError, PlantView, ResolveOutput};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::process::ExitCode;

/// Stands in for a robot SDK: connect, home, command, read.
#[derive(Debug)]
struct StubRobot {
    position_m: f64,
    velocity_mps: f64,
    mass_kg: f64,
}

impl StubRobot {
    fn connect(_address: &str) -> Result<Self, String> {
        Ok(Self {
            position_m: 0.0,
            velocity_mps: 0.0,
            mass_kg: 2.0,
        })
    }
    fn home(&mut self, position_m: f64) -> Result<(), String> {
        self.position_m = position_m;
        self.velocity_mps = 0.0;
        Ok(())
    }
    fn command_force(&mut self, force_n: f64, dt_secs: f64) -> Result<(), String> {
        self.velocity_mps += dt_secs * force_n / self.mass_kg;
        self.position_m += dt_secs * self.velocity_mps;
        Ok(())
    }
    fn read_sensors(&self) -> Result<[f64; 2], String> {
        Ok([self.position_m, self.velocity_mps])
    }
}

/// The bridge's settings (`plant.toml`): what `resolve` printed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Settings {
    /// The robot's address.
    address: String,
    /// Control period, seconds.
    dt_secs: f64,
    /// Force bound, N (the experiment's `task.action_max`).
    force_max_n: f64,
    /// Where episodes start (the experiment's `task.start_mean`).
    home_m: f64,
    /// The experiment's `[cost]`.
    cost: CostSpec,
}

// ---------------------------------------------------------------------------
// What a bridge author writes: the plant ...

struct Bridge {
    robot: StubRobot,
    settings: Settings,
}

fn sdk_error(what: &str) -> impl Fn(String) -> PlantError + '_ {
    move |e| PlantError::new(format!("robot {what}: {e}"))
}

impl Plant for Bridge {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn action_bounds(&self) -> ActionBounds {
        ActionBounds::symmetric(&[self.settings.force_max_n])
    }
    fn dt_secs(&self) -> f64 {
        self.settings.dt_secs
    }
    fn reset(&mut self, _seed: u64) -> Result<Vec<f64>, PlantError> {
        self.robot
            .home(self.settings.home_m)
            .map_err(sdk_error("homing"))?;
        Ok(self
            .robot
            .read_sensors()
            .map_err(sdk_error("read"))?
            .to_vec())
    }
    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, PlantError> {
        self.robot
            .command_force(action[0], self.settings.dt_secs)
            .map_err(sdk_error("command"))?;
        Ok(StepOutcome {
            observation: self
                .robot
                .read_sensors()
                .map_err(sdk_error("read"))?
                .to_vec(),
            applied_action: action.to_vec(),
        })
    }
}

// ... and its side of lab's contract: the settings from the experiment.

fn resolve(view: &PlantView) -> Result<ResolveOutput, FieldError> {
    if view.state_dim() != 2 || view.action_dim() != 1 {
        return Err(FieldError::new(
            "task.start_mean",
            "the cart has 2 states (position, velocity) and 1 action (force)",
        ));
    }
    let table = &view.plant.settings;
    let text = |k: &str, default: &str| {
        table
            .get(k)
            .and_then(toml::Value::as_str)
            .unwrap_or(default)
            .to_owned()
    };
    let dt_secs = table
        .get("dt_secs")
        .and_then(toml::Value::as_float)
        .unwrap_or(0.1);
    if !(dt_secs.is_finite() && dt_secs > 0.0) {
        return Err(FieldError::new("plant.dt_secs", "must be positive"));
    }
    let settings = Settings {
        address: text("address", "stub://cart"),
        dt_secs,
        force_max_n: view.task.action_max[0],
        home_m: view.task.start_mean[0],
        cost: view.cost.clone(),
    };
    let out = ResolveOutput::from_config(&settings, false)
        .map_err(|e| FieldError::new("plant", e.to_string()))?;
    // The experiment is the one source of the bounds, the start and the
    // cost: a different value in [plant] is an error, the same one (a
    // resolved plant.toml resolved again) is fine; anything else is unknown.
    for (key, given) in table {
        match out.settings.get(key) {
            Some(v) if v == given => {}
            Some(_) if key != "address" && key != "dt_secs" => {
                return Err(FieldError::new(
                    format!("plant.{key}"),
                    "conflicts with the experiment's [task] or [cost]; set it there only",
                ))
            }
            Some(_) => {}
            None => {
                return Err(FieldError::new(
                    format!("plant.{key}"),
                    "unknown setting of the stub robot",
                ))
            }
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------
// Plumbing: the command line lab uses, the session and the node loop.

#[derive(Debug, Parser)]
#[command(name = "stub-robot", version, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// The bus, lockstep or real time, wire format, node name.
    #[command(flatten)]
    plant: PlantArgs,
    /// The resolved settings (plant.toml).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check an experiment and print the resolved settings (TOML).
    Resolve {
        /// The experiment.
        #[arg(long, value_name = "FILE")]
        experiment: PathBuf,
    },
}

async fn serve(cli: Cli) -> Result<()> {
    let path = cli.config.context("--config <plant.toml> is required")?;
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let settings: Settings =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let robot = StubRobot::connect(&settings.address)
        .map_err(|e| anyhow::anyhow!("connecting to {}: {e}", settings.address))?;
    let cost = settings.cost.clone();
    let bridge = Bridge { robot, settings };
    bus::serve_plant(
        bridge,
        move |x: &[f64]| cost.evaluate(x),
        &cli.plant,
        "stub-robot",
    )
    .await?;
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    bus::cli::init_tracing();
    let result = match &cli.command {
        Some(Command::Resolve { experiment }) => {
            plant_spec::resolve_file(experiment, bus::messages::MAX_HORIZON, resolve)
                .map(|text| print!("{text}"))
                .map_err(anyhow::Error::from)
        }
        None => serve(cli).await,
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("stub-robot: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
