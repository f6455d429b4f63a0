//! Turning an experiment file into what the processes of a run need: the
//! validated experiment (with command-line overrides applied) and the
//! plant's own configuration, made consistent with the experiment.
//!
//! For `kind = "valve"` the table `[plant.valve]` holds overrides of
//! [`sim_valve::ValveConfig`]. The quantities the experiment defines once
//! are copied into it: `horizon_steps` from `protocol.horizon`, the voltage
//! bounds from `task.action_max`, the start state from `task.start_mean`
//! and the cost from `[cost]`; setting one of them in `[plant.valve]` to
//! another value is an error, so there is a single source of truth. The resolved valve table
//! (every field) replaces `[plant.valve]` in the `config.toml` a run writes.

use learner::{Experiment, ExperimentError, MeanChoice};
use sim_valve::{CostConfig, ValveConfig};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why an experiment could not be resolved.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ResolveError {
    /// The experiment file itself is invalid.
    #[error(transparent)]
    Experiment(#[from] ExperimentError),
    /// No file for the experiment name.
    #[error("no experiment `{name}`: looked for {}", tried.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    NotFound {
        /// The name or path given.
        name: String,
        /// The paths tried.
        tried: Vec<PathBuf>,
    },
    /// The plant kind has no binary.
    #[error("experiment field `plant.kind`: unknown plant `{0}` (known: valve)")]
    UnknownPlant(String),
    /// A plant setting is invalid or conflicts with the experiment.
    #[error("experiment field `{field}`: {reason}")]
    Plant {
        /// Dotted field path.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

/// Command-line overrides of an experiment.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// Master seed.
    pub seed: Option<u64>,
    /// GP prior mean.
    pub mean: Option<MeanChoice>,
}

/// The plant of a resolved experiment.
#[derive(Debug, Clone, PartialEq)]
pub enum PlantConfig {
    /// The throttle valve (`sim-valve`).
    Valve(ValveConfig),
}

impl PlantConfig {
    /// The binary that runs this plant.
    pub fn binary(&self) -> &'static str {
        match self {
            PlantConfig::Valve(_) => "sim-valve",
        }
    }

    /// The plant's node name (its binary's default).
    pub fn node(&self) -> &'static str {
        self.binary()
    }

    /// The plant's configuration file contents (TOML).
    pub fn to_toml_string(&self) -> Result<String, ResolveError> {
        match self {
            PlantConfig::Valve(c) => toml::to_string_pretty(c).map_err(|e| ResolveError::Plant {
                field: "plant.valve".into(),
                reason: e.to_string(),
            }),
        }
    }

    /// Success of a rollout, by the plant's own criterion:
    /// `(success, score)`; for the valve the score is the mean |α − target|
    /// over the last states, in degrees.
    pub fn success(&self, states: &[Vec<f64>]) -> Option<(bool, f64)> {
        match self {
            PlantConfig::Valve(c) => {
                let alphas: Vec<f64> = states.iter().filter_map(|x| x.first().copied()).collect();
                sim_valve::success(&c.success, &alphas)
                    .ok()
                    .map(|r| (r.success, r.mean_abs_error_deg))
            }
        }
    }
}

/// An experiment ready to run.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The experiment, overrides applied, plant table resolved.
    pub experiment: Experiment,
    /// The plant's configuration.
    pub plant: PlantConfig,
    /// Where the experiment was read from.
    pub source: PathBuf,
}

/// Finds the file of `name`: an existing path as given, else
/// `experiments/<name>.toml` under the current directory, else under the
/// workspace the `lab` binary was built in.
pub fn find_experiment(name: &str) -> Result<PathBuf, ResolveError> {
    let direct = PathBuf::from(name);
    if direct.is_file() {
        return Ok(direct);
    }
    let file = format!("{name}.toml");
    let mut tried = vec![direct];
    let mut candidates = vec![PathBuf::from("experiments").join(&file)];
    candidates.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("experiments")
            .join(&file),
    );
    for c in candidates {
        if c.is_file() {
            return Ok(c);
        }
        tried.push(c);
    }
    Err(ResolveError::NotFound {
        name: name.to_owned(),
        tried,
    })
}

/// Fields of `[plant.valve]` the experiment defines elsewhere.
const VALVE_DERIVED: [(&str, &str); 6] = [
    ("horizon_steps", "protocol.horizon"),
    ("u_min_volts", "task.action_max"),
    ("u_max_volts", "task.action_max"),
    ("alpha0_deg", "task.start_mean"),
    ("omega0_deg_per_s", "task.start_mean"),
    ("cost", "[cost]"),
];

fn plant_err(field: impl Into<String>, reason: impl Into<String>) -> ResolveError {
    ResolveError::Plant {
        field: field.into(),
        reason: reason.into(),
    }
}

fn resolve_valve(exp: &Experiment) -> Result<ValveConfig, ResolveError> {
    let table = match exp.plant.settings.get("valve") {
        None => toml::Table::new(),
        Some(toml::Value::Table(t)) => t.clone(),
        Some(_) => return Err(plant_err("plant.valve", "must be a table")),
    };
    for key in exp.plant.settings.keys() {
        if key != "valve" {
            return Err(plant_err(
                format!("plant.{key}"),
                "unknown field (the valve's settings go in [plant.valve])",
            ));
        }
    }
    let mut config: ValveConfig = toml::Value::Table(table.clone())
        .try_into()
        .map_err(|e: toml::de::Error| plant_err("plant.valve", e.message().to_owned()))?;
    if exp.state_dim() != sim_valve::STATE_DIM || exp.action_dim() != sim_valve::ACTION_DIM {
        return Err(plant_err(
            "task.start_mean",
            format!(
                "the valve has {} states and {} action, the experiment {} and {}",
                sim_valve::STATE_DIM,
                sim_valve::ACTION_DIM,
                exp.state_dim(),
                exp.action_dim()
            ),
        ));
    }
    config.horizon_steps = exp.protocol.horizon as usize;
    config.u_max_volts = exp.task.action_max[0];
    config.u_min_volts = -exp.task.action_max[0];
    config.alpha0_deg = exp.task.start_mean[0];
    config.omega0_deg_per_s = exp.task.start_mean[1];
    config.cost = CostConfig {
        goal_alpha_deg: exp.cost.target[0],
        goal_omega_deg_per_s: exp.cost.target[1],
        w_alpha_per_deg2: exp.cost.weights[0],
        w_omega_secs2_per_deg2: exp.cost.weights[1],
    };
    let resolved =
        toml::Table::try_from(&config).map_err(|e| plant_err("plant.valve", e.to_string()))?;
    for (key, source) in VALVE_DERIVED {
        if let Some(given) = table.get(key) {
            if resolved.get(key) != Some(given) {
                return Err(plant_err(
                    format!("plant.valve.{key}"),
                    format!("conflicts with {source}; set it there only"),
                ));
            }
        }
    }
    config
        .validate()
        .map_err(|e| plant_err(format!("plant.valve.{}", e.field()), e.to_string()))?;
    Ok(config)
}

/// Reads `path`, applies `overrides`, validates, and resolves the plant.
pub fn resolve(path: &Path, overrides: &Overrides) -> Result<Resolved, ResolveError> {
    let mut experiment = Experiment::load(path)?;
    if let Some(seed) = overrides.seed {
        experiment.seed = seed;
    }
    if let Some(mean) = overrides.mean {
        experiment.model.mean = mean;
    }
    experiment.validate()?;
    let plant = match experiment.plant.kind.as_str() {
        "valve" => PlantConfig::Valve(resolve_valve(&experiment)?),
        other => return Err(ResolveError::UnknownPlant(other.to_owned())),
    };
    let PlantConfig::Valve(valve) = &plant;
    let table =
        toml::Value::try_from(valve).map_err(|e| plant_err("plant.valve", e.to_string()))?;
    experiment.plant.settings.insert("valve".into(), table);
    Ok(Resolved {
        experiment,
        plant,
        source: path.to_owned(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    const EXP: &str = r#"
name = "valve"
seed = 1
[plant]
kind = "valve"
[plant.valve]
kd = 3.5
[protocol]
random_episodes = 1
learn_episodes = 4
horizon = 15
[task]
action_max = [20.0]
start_mean = [10.0, 0.0]
start_std = [0.2, 1.0]
[cost]
target = [90.0, 0.0]
weights = [0.01, 0.0]
"#;

    fn write(text: &str) -> tempfile_path::Temp {
        tempfile_path::Temp::new(text)
    }

    mod tempfile_path {
        /// A file removed on drop (no tempfile dependency in lab).
        pub struct Temp(pub std::path::PathBuf);
        impl Temp {
            pub fn new(text: &str) -> Self {
                use std::sync::atomic::{AtomicU32, Ordering};
                static N: AtomicU32 = AtomicU32::new(0);
                let path = std::env::temp_dir().join(format!(
                    "lab-resolve-{}-{}.toml",
                    std::process::id(),
                    N.fetch_add(1, Ordering::Relaxed)
                ));
                let mut f = std::fs::File::create(&path).unwrap();
                super::Write::write_all(&mut f, text.as_bytes()).unwrap();
                Temp(path)
            }
        }
        impl Drop for Temp {
            fn drop(&mut self) {
                let _ = std::fs::remove_file(&self.0);
            }
        }
    }

    #[test]
    fn valve_takes_the_experiment_values() {
        let f = write(EXP);
        let r = resolve(
            &f.0,
            &Overrides {
                seed: Some(7),
                mean: Some(MeanChoice::Zero),
            },
        )
        .unwrap();
        assert_eq!(r.experiment.seed, 7);
        assert_eq!(r.experiment.model.mean, MeanChoice::Zero);
        let PlantConfig::Valve(v) = &r.plant;
        assert_eq!(v.kd, 3.5);
        assert_eq!(v.horizon_steps, 15);
        assert_eq!((v.u_min_volts, v.u_max_volts), (-20.0, 20.0));
        assert_eq!(v.cost, CostConfig::default());
        // config.toml holds the whole valve table and resolves to the same.
        let text = r.experiment.to_toml_string().unwrap();
        assert!(text.contains("obs_noise_alpha_deg"), "{text}");
        let again = write(&text);
        let r2 = resolve(&again.0, &Overrides::default()).unwrap();
        assert_eq!(r2.plant, r.plant);
        assert_eq!(r2.experiment, r.experiment);
    }

    #[test]
    fn conflicts_and_bad_values_name_the_field() {
        let f = write(&EXP.replace("kd = 3.5", "kd = 3.5\nhorizon_steps = 30"));
        let err = resolve(&f.0, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("plant.valve.horizon_steps"), "{err}");
        let f = write(&EXP.replace("kd = 3.5", "kd = -1.0"));
        let err = resolve(&f.0, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("plant.valve.kd"), "{err}");
        let f = write(&EXP.replace("kd = 3.5", "kdd = 1.0"));
        let err = resolve(&f.0, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("kdd"), "{err}");
        let f = write(&EXP.replace("kind = \"valve\"", "kind = \"boat\""));
        let err = resolve(&f.0, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("plant.kind") && err.contains("boat"), "{err}");
    }
}
