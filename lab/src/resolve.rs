//! Turning an experiment file into what the processes of a run need: the
//! validated experiment (with command-line overrides applied) and the
//! plant's settings, resolved by the plant itself.
//!
//! `lab` knows no plant. `[plant]` names the plant's program (`binary`);
//! every other key of `[plant]` is the plant's own, opaque here. The plant
//! checks them against the experiment and completes them
//! ([`PlantResolver`]: normally its `resolve` subcommand, see
//! [`plant_spec::contract`] and [`crate::plant::PlantBinaries`]); the
//! resolved table (every field) replaces them in the `config.toml` a run
//! writes and becomes its `plant.toml`. Success is the experiment's
//! declared `[task.success]` ([`plant_spec::SuccessSpec`]), evaluated here
//! for every plant alike.

use learner::{Experiment, ExperimentError, MeanChoice};
use plant_spec::{FieldError, ResolveOutput, SuccessSpec};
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
    /// The plant's program is not there.
    #[error("experiment field `plant.binary`: no program `{binary}`: looked for {}", tried.join(", "))]
    NoProgram {
        /// `plant.binary`.
        binary: String,
        /// Where it was looked for.
        tried: Vec<String>,
    },
    /// The plant refused its settings or the experiment (its message names
    /// the field).
    #[error("plant `{binary}` refused the experiment ({status}): {message}")]
    Refused {
        /// `plant.binary`.
        binary: String,
        /// How it exited.
        status: String,
        /// What it said on stderr.
        message: String,
    },
    /// The plant's program could not be asked, or answered nonsense.
    #[error("plant `{binary}`: {reason}")]
    Plant {
        /// `plant.binary`.
        binary: String,
        /// What went wrong.
        reason: String,
    },
    /// A field is invalid (an in-process plant's answer, or `plant.binary`).
    #[error(transparent)]
    Field(#[from] FieldError),
}

/// Command-line overrides of an experiment.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// Master seed.
    pub seed: Option<u64>,
    /// GP prior mean.
    pub mean: Option<MeanChoice>,
}

/// A plant's answer to its resolution, and the program that runs it (if
/// there is one here).
pub type PlantResolution = (ResolveOutput, Option<PathBuf>);

/// How a plant's settings are resolved.
pub trait PlantResolver {
    /// The plant's answer for `experiment` (validated, overrides applied)
    /// and the program that runs the plant, if there is one here.
    fn resolve_plant(&self, experiment: &Experiment) -> Result<PlantResolution, ResolveError>;
}

/// Takes the plant's settings as they are, unchecked, with no program:
/// for tests of what does not involve the plant, and for a plant run
/// elsewhere whose program is not here.
#[derive(Debug, Clone, Copy, Default)]
pub struct PassThrough;

impl PlantResolver for PassThrough {
    fn resolve_plant(&self, experiment: &Experiment) -> Result<PlantResolution, ResolveError> {
        Ok((ResolveOutput::new(experiment.plant.settings.clone()), None))
    }
}

/// Any function of the experiment is a resolver (e.g. one that calls a
/// plant crate's own resolution in-process, as the `offline_run` example).
impl<F> PlantResolver for F
where
    F: Fn(&Experiment) -> Result<PlantResolution, ResolveError>,
{
    fn resolve_plant(&self, experiment: &Experiment) -> Result<PlantResolution, ResolveError> {
        self(experiment)
    }
}

/// The plant of a resolved experiment: its program, resolved settings and
/// the experiment's success criterion.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedPlant {
    binary: String,
    node: String,
    program: Option<PathBuf>,
    settings: toml::Table,
    plots: bool,
    success: Option<SuccessSpec>,
    score_unit: String,
}

impl ResolvedPlant {
    /// `plant.binary`, as the experiment names it.
    pub fn binary(&self) -> &str {
        &self.binary
    }

    /// The program that runs the plant, if the resolver found one.
    pub fn program(&self) -> Option<&Path> {
        self.program.as_deref()
    }

    /// The plant's node name: its program's file name.
    pub fn node(&self) -> &str {
        &self.node
    }

    /// The resolved settings (every field).
    pub fn settings(&self) -> &toml::Table {
        &self.settings
    }

    /// The plant has the `plot` subcommand.
    pub fn plots(&self) -> bool {
        self.plots
    }

    /// The plant's configuration file contents (`plant.toml`, what its
    /// program reads with `--config`).
    pub fn to_toml_string(&self) -> Result<String, ResolveError> {
        toml::to_string_pretty(&self.settings).map_err(|e| ResolveError::Plant {
            binary: self.binary.clone(),
            reason: format!("writing its settings: {e}"),
        })
    }

    /// What follows [`ResolvedPlant::success`]'s score when printed
    /// (`[task.success].unit`, e.g. `°` or ` cm`).
    pub fn score_unit(&self) -> &str {
        &self.score_unit
    }

    /// The unit of the score as declared (`[task.success].unit`).
    pub fn declared_unit(&self) -> Option<&str> {
        self.success.as_ref().map(|s| s.unit.as_str())
    }

    /// Success of a rollout by the experiment's `[task.success]`:
    /// `(success, score)`, `None` without a criterion or when it cannot be
    /// evaluated on these states.
    pub fn success(&self, states: &[Vec<f64>]) -> Option<(bool, f64)> {
        let outcome = self.success.as_ref()?.evaluate(states)?;
        Some((outcome.success, outcome.score))
    }
}

/// An experiment ready to run.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The experiment, overrides applied, plant settings resolved.
    pub experiment: Experiment,
    /// The plant.
    pub plant: ResolvedPlant,
    /// Where the experiment was read from.
    pub source: PathBuf,
}

/// Where experiments are looked for by name, in order: `experiments/` under
/// the current directory, then under the workspace `lab` was built in.
pub fn experiment_dirs() -> [PathBuf; 2] {
    [
        PathBuf::from("experiments"),
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("experiments"),
    ]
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
    for c in experiment_dirs().map(|d| d.join(&file)) {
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

/// The node name of a plant program: its file name, a valid node name.
pub fn plant_node(binary: &str) -> Result<String, FieldError> {
    let name = Path::new(binary)
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| FieldError::new("plant.binary", format!("{binary:?} names no program")))?;
    bus::NodeName::new(name).map_err(|e| {
        FieldError::new(
            "plant.binary",
            format!("the program's name {name:?} is not a node name: {e}"),
        )
    })?;
    Ok(name.to_owned())
}

/// Reads `path`, applies `overrides`, validates, and has `plants` resolve
/// the plant. The experiment must be able to run on its own (a random
/// phase); see [`resolve_with`].
pub fn resolve(
    path: &Path,
    overrides: &Overrides,
    plants: &dyn PlantResolver,
) -> Result<Resolved, ResolveError> {
    resolve_with(path, overrides, true, plants)
}

/// [`resolve`]; `standalone = false` for a run that starts from another
/// run's data, which may have no random episodes.
pub fn resolve_with(
    path: &Path,
    overrides: &Overrides,
    standalone: bool,
    plants: &dyn PlantResolver,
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
    resolve_validated(experiment, plants, path)
}

/// A run's experiment as its log recorded it (`config.toml`, the plant's
/// settings already resolved), ready for rebuilding the run's results:
/// the plant is not asked again and has no program here.
pub fn resolve_logged(experiment: Experiment, source: &Path) -> Result<Resolved, ResolveError> {
    experiment.validate()?;
    resolve_validated(experiment, &PassThrough, source)
}

fn resolve_validated(
    mut experiment: Experiment,
    plants: &dyn PlantResolver,
    path: &Path,
) -> Result<Resolved, ResolveError> {
    let node = plant_node(&experiment.plant.binary)?;
    let (answer, program) = plants.resolve_plant(&experiment)?;
    experiment.plant.settings = answer.settings.clone();
    let success = experiment.task.success.clone();
    let score_unit = success
        .as_ref()
        .map(SuccessSpec::unit_suffix)
        .unwrap_or_default();
    let plant = ResolvedPlant {
        binary: experiment.plant.binary.clone(),
        node,
        program,
        settings: answer.settings,
        plots: answer.plots,
        success,
        score_unit,
    };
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
binary = "sim-valve"
kd = 3.5
[protocol]
random_episodes = 1
learn_episodes = 4
horizon = 15
[task]
action_max = [20.0]
start_mean = [10.0, 0.0]
start_std = [0.2, 1.0]
[task.success]
states = [0]
target = [90.0]
last = 5
measure = "mean_abs"
below = 3.0
unit = "°"
[cost]
target = [90.0, 0.0]
weights = [0.01, 0.0]
"#;

    pub(crate) fn write(text: &str) -> tempfile::NamedTempFile {
        let mut f = tempfile::Builder::new()
            .prefix("lab-resolve-")
            .suffix(".toml")
            .tempfile()
            .unwrap();
        f.write_all(text.as_bytes()).unwrap();
        f
    }

    /// A plant resolved in-process: adds a field, checks `kd`.
    fn fake(exp: &Experiment) -> Result<PlantResolution, ResolveError> {
        if exp.plant.binary != "sim-valve" {
            return Err(ResolveError::NoProgram {
                binary: exp.plant.binary.clone(),
                tried: vec!["the test's table".into()],
            });
        }
        let view = exp.plant_view();
        let mut settings = view.plant.settings.clone();
        if settings.get("kd").and_then(toml::Value::as_float) == Some(-1.0) {
            return Err(FieldError::new("plant.kd", "must be non-negative").into());
        }
        settings.insert(
            "horizon_steps".into(),
            toml::Value::Integer(i64::from(view.protocol.horizon)),
        );
        let out = ResolveOutput {
            plots: true,
            settings,
        };
        Ok((out, None))
    }

    const PLANTS: fn(&Experiment) -> Result<PlantResolution, ResolveError> = fake;

    #[test]
    fn overrides_apply_and_the_plants_answer_replaces_its_settings() {
        let f = write(EXP);
        let r = resolve(
            f.path(),
            &Overrides {
                seed: Some(7),
                mean: Some(MeanChoice::Zero),
            },
            &PLANTS,
        )
        .unwrap();
        assert_eq!(r.experiment.seed, 7);
        assert_eq!(r.experiment.model.mean, MeanChoice::Zero);
        assert_eq!(
            (r.plant.binary(), r.plant.node()),
            ("sim-valve", "sim-valve")
        );
        assert!(r.plant.plots());
        assert_eq!(r.plant.settings()["kd"].as_float(), Some(3.5));
        assert_eq!(r.plant.settings()["horizon_steps"].as_integer(), Some(15));
        // config.toml holds the resolved settings and resolves to the same.
        let text = r.experiment.to_toml_string().unwrap();
        assert!(text.contains("horizon_steps = 15"), "{text}");
        let again = write(&text);
        let r2 = resolve(again.path(), &Overrides::default(), &PLANTS).unwrap();
        assert_eq!(r2.plant, r.plant);
        assert_eq!(r2.experiment.plant, r.experiment.plant);
        assert!(r.plant.to_toml_string().unwrap().contains("kd = 3.5"));
    }

    #[test]
    fn the_declared_criterion_scores_rollouts() {
        let f = write(EXP);
        let r = resolve(f.path(), &Overrides::default(), &PassThrough).unwrap();
        assert_eq!(r.plant.score_unit(), "°");
        let held: Vec<Vec<f64>> = (0..16).map(|_| vec![89.0, 0.0]).collect();
        assert_eq!(r.plant.success(&held), Some((true, 1.0)));
        let f = write(&EXP.replace("below = 3.0", "below = 0.5"));
        let r = resolve(f.path(), &Overrides::default(), &PassThrough).unwrap();
        assert_eq!(r.plant.success(&held), Some((false, 1.0)));
        // No criterion: episodes are not scored.
        let start = EXP.find("[task.success]").unwrap();
        let end = EXP.find("[cost]").unwrap();
        let f = write(&format!("{}{}", &EXP[..start], &EXP[end..]));
        let r = resolve(f.path(), &Overrides::default(), &PassThrough).unwrap();
        assert_eq!((r.plant.success(&held), r.plant.score_unit()), (None, ""));
    }

    #[test]
    fn bad_values_name_the_field() {
        let f = write(&EXP.replace("kd = 3.5", "kd = -1.0"));
        let err = resolve(f.path(), &Overrides::default(), &PLANTS)
            .unwrap_err()
            .to_string();
        assert!(err.contains("plant.kd"), "{err}");
        let f = write(&EXP.replace("binary = \"sim-valve\"", "binary = \"boat\""));
        let err = resolve(f.path(), &Overrides::default(), &PLANTS)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("plant.binary") && err.contains("boat"),
            "{err}"
        );
        let f = write(&EXP.replace("binary = \"sim-valve\"", "kind = \"valve\""));
        let err = resolve(f.path(), &Overrides::default(), &PLANTS)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("plant.kind") && err.contains("plant.binary"),
            "{err}"
        );
        let f = write(&EXP.replace("\"sim-valve\"", "\"bin/a b\""));
        let err = resolve(f.path(), &Overrides::default(), &PassThrough)
            .unwrap_err()
            .to_string();
        assert!(err.contains("plant.binary"), "{err}");
        let f = write(&EXP.replace("last = 5", "last = 50"));
        let err = resolve(f.path(), &Overrides::default(), &PassThrough)
            .unwrap_err()
            .to_string();
        assert!(err.contains("task.success.last"), "{err}");
        // No random phase: fine when starting from another run only.
        let f = write(&EXP.replace("random_episodes = 1", "random_episodes = 0"));
        let err = resolve(f.path(), &Overrides::default(), &PassThrough)
            .unwrap_err()
            .to_string();
        assert!(err.contains("protocol.random_episodes"), "{err}");
        resolve_with(f.path(), &Overrides::default(), false, &PassThrough).unwrap();
    }

    #[test]
    fn the_repository_experiments_name_their_plants_and_criteria() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments");
        for (name, binary, unit) in [
            ("valve", "sim-valve", "°"),
            ("robotino-mug", "sim-robotino", " cm"),
            ("robotino-can", "sim-robotino", " cm"),
        ] {
            let path = dir.join(format!("{name}.toml"));
            let r = resolve(&path, &Overrides::default(), &PassThrough).unwrap();
            assert_eq!(r.plant.node(), binary, "{name}");
            assert_eq!(r.plant.score_unit(), unit, "{name}");
        }
        // Every experiment in the repository resolves and declares its
        // success criterion (a file left in an old form fails here).
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let r = resolve(&path, &Overrides::default(), &PassThrough)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert!(r.plant.declared_unit().is_some(), "{}", path.display());
            }
        }
    }
}
