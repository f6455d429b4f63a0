//! The valve's side of `lab`'s plant contract ([`plant_spec::contract`]):
//! its settings in an experiment, checked against the experiment and
//! completed from it. `sim-valve resolve --experiment <file>` prints
//! [`resolve_output`]; in-process users call [`resolve`].
//!
//! Every key of `[plant]` but `binary` is a field of [`ValveConfig`]
//! (every field optional; the specification's values otherwise). The
//! quantities the experiment defines once are copied into it:
//! `horizon_steps` from `protocol.horizon`, the voltage bounds from
//! `task.action_max`, the start state from `task.start_mean`, the cost from
//! `[cost]` and, when `[task.success]` is the valve's kind of criterion
//! (the mean |α − target| over the last states below a tolerance), the
//! success criterion from it. Setting one of them in `[plant]` to another
//! value is an error, so there is a single source of truth. The resolved
//! table holds every field.

use crate::config::{CostConfig, SuccessConfig, ValveConfig};
use crate::valve::{ACTION_DIM, STATE_DIM};
use plant_spec::{CostWeights, FieldError, Measure, PlantView, ResolveOutput, SuccessSpec};

fn err(field: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(field, reason)
}

/// The valve's own criterion, if `spec` is one: state 0 (α) only, mean
/// absolute error, strict threshold, no wrapping.
pub fn valve_success(spec: &SuccessSpec) -> Option<SuccessConfig> {
    match (spec.states.as_slice(), spec.target.as_slice(), spec.below) {
        ([0], [target], Some(tolerance))
            if spec.measure == Measure::MeanAbs
                && spec.at_most.is_none()
                && spec.wrap_angles.is_empty() =>
        {
            Some(SuccessConfig {
                target_alpha_deg: *target,
                window_steps: spec.last,
                tolerance_deg: tolerance,
            })
        }
        _ => None,
    }
}

/// The valve's settings as its configuration, validated (a bad field is
/// named `plant.<field>`).
pub fn config_from_settings(settings: &toml::Table) -> Result<ValveConfig, FieldError> {
    let config: ValveConfig = toml::Value::Table(settings.clone())
        .try_into()
        .map_err(|e: toml::de::Error| err("plant", e.message().to_owned()))?;
    config
        .validate()
        .map_err(|e| err(format!("plant.{}", e.field()), e.to_string()))?;
    Ok(config)
}

/// Resolves the valve of `view` (an experiment already checked with
/// [`PlantView::validate`]); see the module docs.
pub fn resolve(view: &PlantView) -> Result<ValveConfig, FieldError> {
    let table = &view.plant.settings;
    let mut config: ValveConfig = view.settings_as()?;
    if view.state_dim() != STATE_DIM || view.action_dim() != ACTION_DIM {
        return Err(err(
            "task.start_mean",
            format!(
                "the valve has {STATE_DIM} states and {ACTION_DIM} action, the experiment {} and {}",
                view.state_dim(),
                view.action_dim()
            ),
        ));
    }
    config.horizon_steps = view.protocol.horizon as usize;
    config.u_max_volts = view.task.action_max[0];
    config.u_min_volts = -view.task.action_max[0];
    config.alpha0_deg = view.task.start_mean[0];
    config.omega0_deg_per_s = view.task.start_mean[1];
    let weights = match &view.cost.weights {
        CostWeights::One(w) => w,
        CostWeights::Sum(_) => {
            return Err(err(
                "cost.weights",
                "the valve's cost is a single saturating term (one list of weights)",
            ))
        }
    };
    if !view.cost.wrap_angles.is_empty() {
        return Err(err(
            "cost.wrap_angles",
            "the valve has no wrapping angle (its opening angle lives in 0..90°)",
        ));
    }
    if view
        .protocol
        .random_horizon
        .is_some_and(|h| h != view.protocol.horizon)
    {
        return Err(err(
            "protocol.random_horizon",
            "the valve's episodes all have the same length (protocol.horizon); leave it unset",
        ));
    }
    config.cost = CostConfig {
        goal_alpha_deg: view.cost.target[0],
        goal_omega_deg_per_s: view.cost.target[1],
        w_alpha_per_deg2: weights[0],
        w_omega_secs2_per_deg2: weights[1],
    };
    let mut derived = vec![
        ("horizon_steps", "protocol.horizon"),
        ("u_min_volts", "task.action_max"),
        ("u_max_volts", "task.action_max"),
        ("alpha0_deg", "task.start_mean"),
        ("omega0_deg_per_s", "task.start_mean"),
        ("cost", "[cost]"),
    ];
    if let Some(success) = view.task.success.as_ref().and_then(valve_success) {
        config.success = success;
        derived.push(("success", "[task.success]"));
    }
    let resolved = toml::Table::try_from(&config).map_err(|e| err("plant", e.to_string()))?;
    for (key, source) in derived {
        if let Some(given) = table.get(key) {
            if resolved.get(key) != Some(given) {
                return Err(err(
                    format!("plant.{key}"),
                    format!("conflicts with {source}; set it there only"),
                ));
            }
        }
    }
    config
        .validate()
        .map_err(|e| err(format!("plant.{}", e.field()), e.to_string()))?;
    Ok(config)
}

/// What `sim-valve resolve` prints: the resolved settings (no plots).
pub fn resolve_output(view: &PlantView) -> Result<ResolveOutput, FieldError> {
    let config = resolve(view)?;
    ResolveOutput::from_config(&config, false).map_err(|e| err("plant", e.to_string()))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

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
[cost]
target = [90.0, 0.0]
weights = [0.01, 0.0]
"#;

    fn view(text: &str) -> PlantView {
        let v = PlantView::from_toml_str(text, "test").unwrap();
        v.validate(bus::messages::MAX_HORIZON).unwrap();
        v
    }

    fn resolve_text(text: &str) -> Result<ValveConfig, FieldError> {
        resolve(&view(text))
    }

    #[test]
    fn valve_takes_the_experiment_values() {
        let v = resolve_text(EXP).unwrap();
        assert_eq!(v.kd, 3.5);
        assert_eq!(v.horizon_steps, 15);
        assert_eq!((v.u_min_volts, v.u_max_volts), (-20.0, 20.0));
        assert_eq!(v.cost, CostConfig::default());
        // The printed table holds every field and resolves to the same.
        let out = resolve_output(&view(EXP)).unwrap();
        assert!(!out.plots);
        assert!(out.settings.contains_key("obs_noise_alpha_deg"));
        let mut again = view(EXP);
        again.plant.settings = out.settings.clone();
        assert_eq!(resolve(&again).unwrap(), v);
        assert_eq!(resolve_output(&again).unwrap(), out);
        assert_eq!(config_from_settings(&out.settings).unwrap(), v);
    }

    #[test]
    fn conflicts_and_bad_values_name_the_field() {
        let e = resolve_text(&EXP.replace("kd = 3.5", "kd = 3.5\nhorizon_steps = 30")).unwrap_err();
        assert!(e.to_string().contains("plant.horizon_steps"), "{e}");
        let e = resolve_text(&EXP.replace("kd = 3.5", "kd = -1.0")).unwrap_err();
        assert!(e.to_string().contains("plant.kd"), "{e}");
        let e = resolve_text(&EXP.replace("kd = 3.5", "kdd = 1.0")).unwrap_err();
        assert!(e.to_string().contains("kdd"), "{e}");
        let e = resolve_text(&EXP.replace("weights = [0.01, 0.0]", "weights = [[0.01, 0.0]]"))
            .unwrap_err();
        assert_eq!(e.field, "cost.weights");
        let e = resolve_text(&EXP.replace("horizon = 15", "horizon = 15\nrandom_horizon = 20"))
            .unwrap_err();
        assert_eq!(e.field, "protocol.random_horizon");
        let e = resolve_text(
            &EXP.replace("[0.2, 1.0]", "[0.2, 1.0, 1.0]")
                .replace("start_mean = [10.0, 0.0]", "start_mean = [10.0, 0.0, 0.0]")
                .replace("target = [90.0, 0.0]", "target = [90.0, 0.0, 0.0]")
                .replace("weights = [0.01, 0.0]", "weights = [0.01, 0.0, 0.0]"),
        )
        .unwrap_err();
        assert_eq!(e.field, "task.start_mean");
        let e = resolve_text(&EXP.replace("[cost]", "[cost]\nwrap_angles = [1]")).unwrap_err();
        assert_eq!(e.field, "cost.wrap_angles");
    }

    const SUCCESS: &str = "[task.success]\nstates = [0]\ntarget = [90.0]\nlast = 5\nmeasure = \"mean_abs\"\nbelow = 3.0\n[cost]";

    #[test]
    fn the_valves_own_criterion_is_taken_from_task_success() {
        let v = resolve_text(&EXP.replace("[cost]", SUCCESS)).unwrap();
        assert_eq!(v.success, SuccessConfig::default());
        let v =
            resolve_text(&EXP.replace("[cost]", &SUCCESS.replace("last = 5", "last = 7"))).unwrap();
        assert_eq!(v.success.window_steps, 7);
        // Another kind of criterion leaves the valve's own as it is.
        let max = SUCCESS.replace("mean_abs", "max_abs");
        let v = resolve_text(
            &EXP.replace("[cost]", &max)
                .replace("kd = 3.5", "kd = 3.5\n[plant.success]\nwindow_steps = 2"),
        )
        .unwrap();
        assert_eq!(v.success.window_steps, 2);
        // A conflicting one in [plant] is an error.
        let text = EXP
            .replace("[cost]", SUCCESS)
            .replace("kd = 3.5", "kd = 3.5\n[plant.success]\nwindow_steps = 2");
        let e = resolve_text(&text).unwrap_err();
        assert!(e.to_string().contains("plant.success"), "{e}");
    }
}
