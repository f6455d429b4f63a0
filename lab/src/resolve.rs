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

use learner::experiment::CostWeights;
use learner::{Experiment, ExperimentError, MeanChoice};
use sim_robotino::RobotinoConfig;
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
    #[error("experiment field `plant.kind`: unknown plant `{0}` (known: valve, robotino)")]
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
    /// The Robotino XT with its continuum arm (`sim-robotino`).
    Robotino(Box<RobotinoConfig>),
}

/// A Robotino episode succeeds when the final TCP position is this close to
/// the grasp position (the issue's 5 cm).
pub const ROBOTINO_SUCCESS_RADIUS_M: f64 = 0.05;

impl PlantConfig {
    /// The binary that runs this plant.
    pub fn binary(&self) -> &'static str {
        match self {
            PlantConfig::Valve(_) => "sim-valve",
            PlantConfig::Robotino(_) => "sim-robotino",
        }
    }

    /// The plant's node name (its binary's default).
    pub fn node(&self) -> &'static str {
        self.binary()
    }

    /// The plant's configuration file contents (TOML).
    pub fn to_toml_string(&self) -> Result<String, ResolveError> {
        let text = match self {
            PlantConfig::Valve(c) => toml::to_string_pretty(c),
            PlantConfig::Robotino(c) => toml::to_string_pretty(c),
        };
        text.map_err(|e| ResolveError::Plant {
            field: format!("plant.{}", self.table()),
            reason: e.to_string(),
        })
    }

    /// The unit of [`PlantConfig::success`]'s score, as printed after it.
    pub fn score_unit(&self) -> &'static str {
        match self {
            PlantConfig::Valve(_) => "°",
            PlantConfig::Robotino(_) => " cm",
        }
    }

    /// The name of the plant's table under `[plant]`.
    pub fn table(&self) -> &'static str {
        match self {
            PlantConfig::Valve(_) => "valve",
            PlantConfig::Robotino(_) => "robotino",
        }
    }

    /// The plant's resolved settings as a TOML value (for `config.toml`).
    fn to_toml_value(&self) -> Result<toml::Value, ResolveError> {
        let value = match self {
            PlantConfig::Valve(c) => toml::Value::try_from(c),
            PlantConfig::Robotino(c) => toml::Value::try_from(c),
        };
        value.map_err(|e| plant_err(format!("plant.{}", self.table()), e.to_string()))
    }

    /// Success of a rollout, by the plant's own criterion:
    /// `(success, score)`; for the valve the score is the mean |α − target|
    /// over the last states, in degrees; for the Robotino the distance of the
    /// final TCP position from the grasp position, in centimetres (success
    /// within [`ROBOTINO_SUCCESS_RADIUS_M`]).
    pub fn success(&self, states: &[Vec<f64>]) -> Option<(bool, f64)> {
        match self {
            PlantConfig::Robotino(c) => {
                let last = states.last()?;
                if last.len() != sim_robotino::STATE_DIM {
                    return None;
                }
                let goal = c.goal().tcp_pose;
                let d = (0..3)
                    .map(|k| (last[3 + k] - goal[k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                d.is_finite()
                    .then_some((d <= ROBOTINO_SUCCESS_RADIUS_M, 100.0 * d))
            }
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
    let weights = match &exp.cost.weights {
        CostWeights::One(w) => w,
        CostWeights::Sum(_) => {
            return Err(plant_err(
                "cost.weights",
                "the valve's cost is a single saturating term (one list of weights)",
            ))
        }
    };
    if !exp.cost.wrap_angles.is_empty() {
        return Err(plant_err(
            "cost.wrap_angles",
            "the valve has no wrapping angle (its opening angle lives in 0..90°)",
        ));
    }
    if exp
        .protocol
        .random_horizon
        .is_some_and(|h| h != exp.protocol.horizon)
    {
        return Err(plant_err(
            "protocol.random_horizon",
            "the valve's episodes all have the same length (plant.valve.horizon_steps); leave it unset",
        ));
    }
    config.cost = CostConfig {
        goal_alpha_deg: exp.cost.target[0],
        goal_omega_deg_per_s: exp.cost.target[1],
        w_alpha_per_deg2: weights[0],
        w_omega_secs2_per_deg2: weights[1],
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

/// Fields of `[plant.robotino]` the experiment defines elsewhere; the
/// experiment's values must agree with the plant's (checked, not copied:
/// the plant's settings are in its own units).
fn check_close(
    field: String,
    given: f64,
    plant: f64,
    tol: f64,
    what: &str,
) -> Result<(), ResolveError> {
    if (given - plant).abs() <= tol * plant.abs().max(1.0) {
        Ok(())
    } else {
        Err(plant_err(
            field,
            format!("is {given}, but the plant's {what} is {plant}; they must agree"),
        ))
    }
}

fn resolve_robotino(exp: &Experiment) -> Result<RobotinoConfig, ResolveError> {
    use sim_robotino::{Robotino, TaskCost, ACTION_DIM, STATE_DIM};
    let table = match exp.plant.settings.get("robotino") {
        None => toml::Table::new(),
        Some(toml::Value::Table(t)) => t.clone(),
        Some(_) => return Err(plant_err("plant.robotino", "must be a table")),
    };
    for key in exp.plant.settings.keys() {
        if key != "robotino" {
            return Err(plant_err(
                format!("plant.{key}"),
                "unknown field (the Robotino's settings go in [plant.robotino])",
            ));
        }
    }
    let config: RobotinoConfig = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| plant_err("plant.robotino", e.message().to_owned()))?;
    config
        .validate()
        .map_err(|e| plant_err("plant.robotino", e.to_string()))?;
    if exp.state_dim() != STATE_DIM || exp.action_dim() != ACTION_DIM {
        return Err(plant_err(
            "task.start_mean",
            format!(
                "the Robotino has {STATE_DIM} states and {ACTION_DIM} actions, the experiment {} and {}",
                exp.state_dim(),
                exp.action_dim()
            ),
        ));
    }
    // Action bounds: base speeds, then the six pressure changes.
    let b = &config.base;
    let bounds: Vec<f64> = [b.max_vx_mps, b.max_vy_mps, b.max_omega_rad_per_s]
        .into_iter()
        .chain(std::iter::repeat_n(config.pneumatics.max_delta_bar, 6))
        .collect();
    for (i, (&given, &plant)) in exp.task.action_max.iter().zip(&bounds).enumerate() {
        check_close(
            format!("task.action_max[{i}]"),
            given,
            plant,
            1e-12,
            "action bound",
        )?;
    }
    // Start state: the noise-free observation at reset, to 1 mm / 1 mrad.
    let robot =
        Robotino::new(config.clone(), 0).map_err(|e| plant_err("plant.robotino", e.to_string()))?;
    let s0 = robot
        .true_observation()
        .map_err(|e| plant_err("plant.robotino", e.to_string()))?;
    for (i, (&given, &plant)) in exp.task.start_mean.iter().zip(&s0).enumerate() {
        if (given - plant).abs() > 1e-3 {
            return Err(plant_err(
                format!("task.start_mean[{i}]"),
                format!("is {given}, but the plant starts at {plant:.4} (s₀ to 1 mm / 1 mrad)"),
            ));
        }
    }
    // The cost: the plant's wide + peaked terms on the TCP pose, angle
    // errors wrapped. The learner must optimise the same cost.
    let task = TaskCost::new(&config);
    let goal = task.goal_state();
    for i in 3..STATE_DIM {
        check_close(
            format!("cost.target[{i}]"),
            exp.cost.target[i],
            goal[i],
            1e-9,
            "goal",
        )?;
    }
    let terms = exp.cost.weights.terms();
    let expected = [task.wide_weights(), task.peak_weights()];
    if terms.len() != expected.len() {
        return Err(plant_err(
            "cost.weights",
            format!(
                "has {} term(s); the Robotino's cost is a wide and a peaked term: \
                 weights = [[wide...], [peak...]]",
                terms.len()
            ),
        ));
    }
    for (k, (w, e)) in terms.iter().zip(&expected).enumerate() {
        for i in 0..STATE_DIM {
            check_close(
                format!("cost.weights[{k}][{i}]"),
                w[i],
                e[i],
                1e-9,
                "weight (1/width²)",
            )?;
        }
    }
    let angles = [6, 7, 8];
    if !angles.iter().all(|a| exp.cost.wrap_angles.contains(a)) {
        return Err(plant_err(
            "cost.wrap_angles",
            "must include 6, 7 and 8: the plant wraps the roll, pitch and yaw errors",
        ));
    }
    Ok(config)
}

/// Reads `path`, applies `overrides`, validates, and resolves the plant.
/// The experiment must be able to run on its own (a random phase); see
/// [`resolve_with`].
pub fn resolve(path: &Path, overrides: &Overrides) -> Result<Resolved, ResolveError> {
    resolve_with(path, overrides, true)
}

/// [`resolve`]; `standalone = false` for a run that starts from another
/// run's data, which may have no random episodes.
pub fn resolve_with(
    path: &Path,
    overrides: &Overrides,
    standalone: bool,
) -> Result<Resolved, ResolveError> {
    let mut experiment = Experiment::load(path)?;
    if let Some(seed) = overrides.seed {
        experiment.seed = seed;
    }
    if let Some(mean) = overrides.mean {
        experiment.model.mean = mean;
    }
    if standalone {
        experiment.validate_standalone()?;
    } else {
        experiment.validate()?;
    }
    let plant = match experiment.plant.kind.as_str() {
        "valve" => PlantConfig::Valve(resolve_valve(&experiment)?),
        "robotino" => PlantConfig::Robotino(Box::new(resolve_robotino(&experiment)?)),
        other => return Err(ResolveError::UnknownPlant(other.to_owned())),
    };
    let table = plant.to_toml_value()?;
    experiment
        .plant
        .settings
        .insert(plant.table().into(), table);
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
        let PlantConfig::Valve(v) = &r.plant else {
            panic!("not the valve: {:?}", r.plant)
        };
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

    fn repo_experiment(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../experiments")
            .join(format!("{name}.toml"))
    }

    #[test]
    fn robotino_experiments_resolve_and_agree_with_the_plant() {
        for (name, goal_x) in [("robotino-mug", 0.640), ("robotino-can", 0.830)] {
            let r = resolve(&repo_experiment(name), &Overrides::default()).unwrap();
            let PlantConfig::Robotino(c) = &r.plant else {
                panic!("{name}: not the Robotino")
            };
            assert_eq!(c.goal().tcp_pose[0], goal_x, "{name}");
            assert_eq!(r.plant.binary(), "sim-robotino");
            assert_eq!(r.experiment.protocol.random_horizon(), 30);
            assert_eq!(r.experiment.protocol.horizon, 20);
            // The goal itself succeeds with score 0; s₀ misses by ~0.4 m.
            let mut at_goal = vec![0.0; 9];
            at_goal[3..].copy_from_slice(&c.goal().tcp_pose);
            assert_eq!(r.plant.success(&[at_goal]), Some((true, 0.0)));
            let s0 = r.experiment.task.start_mean.clone();
            let (ok, cm) = r.plant.success(&[s0]).unwrap();
            assert!(!ok && cm > 30.0, "{name}: {cm} cm");
            // config.toml holds the whole Robotino table and resolves to the same.
            let again = write(&r.experiment.to_toml_string().unwrap());
            let r2 = resolve(&again.0, &Overrides::default()).unwrap();
            assert_eq!(r2.plant, r.plant);
        }
    }

    #[test]
    fn robotino_cost_and_bounds_must_match_the_plant() {
        let text = std::fs::read_to_string(repo_experiment("robotino-mug")).unwrap();
        let cases = [
            (
                "400.0, 400.0, 400.0",
                "400.0, 400.0, 401.0",
                "cost.weights[1][5]",
            ),
            (
                "wrap_angles = [6, 7, 8]",
                "wrap_angles = [6, 7]",
                "cost.wrap_angles",
            ),
            (
                "0.640, 0.408, 0.071, 0.0, 0.511",
                "0.640, 0.408, 0.072, 0.0, 0.511",
                "cost.target[5]",
            ),
            (
                "action_max = [0.1, 0.1, 0.3",
                "action_max = [0.1, 0.2, 0.3",
                "task.action_max[1]",
            ),
            (
                "0.421, 0.0, 0.149",
                "0.421, 0.0, 0.159",
                "task.start_mean[5]",
            ),
            ("peak_widths", "peak_widthz", "peak_widthz"),
        ];
        for (from, to, field) in cases {
            assert!(text.contains(from), "{from}");
            let f = write(&text.replace(from, to));
            let err = resolve(&f.0, &Overrides::default())
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{to}: {err}");
        }
        // A sum of one term is not the plant's cost.
        let one = text.replace(
            "    [0.0, 0.0, 0.0, 400.0, 400.0, 400.0, 25.0, 25.0, 25.0],\n",
            "",
        );
        let f = write(&one);
        let err = resolve(&f.0, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cost.weights") && err.contains("1 term"),
            "{err}"
        );
        // No random phase: fine when starting from another run only.
        let f = write(&text.replace("random_episodes = 4", "random_episodes = 0"));
        let err = resolve(&f.0, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("protocol.random_episodes"), "{err}");
        resolve_with(&f.0, &Overrides::default(), false).unwrap();
    }
}
