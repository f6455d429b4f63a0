//! The Robotino's side of `lab`'s plant contract
//! ([`plant_spec::contract`]): its settings in an experiment, checked
//! against the experiment. `sim-robotino resolve --experiment <file>`
//! prints [`resolve_output`]; in-process users call [`resolve`].
//!
//! Every key of `[plant]` but `binary` is a field of [`RobotinoConfig`]
//! (every field optional; the specification's values otherwise). The
//! experiment's values must agree with the plant's (checked, not copied:
//! the plant's settings are in its own units): the action bounds
//! (`task.action_max`: base speeds, then the six pressure changes), the
//! start state (`task.start_mean`, the noise-free observation at reset to
//! 1 mm / 1 mrad), the cost (`[cost]`: the plant's wide and peaked terms on
//! the TCP pose, roll, pitch and yaw wrapped) and, for the TCP entries it
//! compares, the target of `[task.success]` (the plant's goal pose).

use crate::config::RobotinoConfig;
use crate::cost::TaskCost;
use crate::robotino::{Robotino, ACTION_DIM, STATE_DIM};
use plant_spec::{FieldError, PlantView, ResolveOutput};

fn err(field: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(field, reason)
}

fn check_close(
    field: String,
    given: f64,
    plant: f64,
    tol: f64,
    what: &str,
) -> Result<(), FieldError> {
    if (given - plant).abs() <= tol * plant.abs().max(1.0) {
        Ok(())
    } else {
        Err(err(
            field,
            format!("is {given}, but the plant's {what} is {plant}; they must agree"),
        ))
    }
}

/// The Robotino's settings as its configuration, validated.
pub fn config_from_settings(settings: &toml::Table) -> Result<RobotinoConfig, FieldError> {
    let config: RobotinoConfig = toml::Value::Table(settings.clone())
        .try_into()
        .map_err(|e: toml::de::Error| err("plant", e.message().to_owned()))?;
    config
        .validate()
        .map_err(|e| err(format!("plant.{}", e.field()), e.to_string()))?;
    Ok(config)
}

/// Resolves the Robotino of `view` (an experiment already checked with
/// [`PlantView::validate`]); see the module docs.
pub fn resolve(view: &PlantView) -> Result<RobotinoConfig, FieldError> {
    let config = config_from_settings(&view.plant.settings)?;
    if view.state_dim() != STATE_DIM || view.action_dim() != ACTION_DIM {
        return Err(err(
            "task.start_mean",
            format!(
                "the Robotino has {STATE_DIM} states and {ACTION_DIM} actions, the experiment {} and {}",
                view.state_dim(),
                view.action_dim()
            ),
        ));
    }
    // Action bounds: base speeds, then the six pressure changes.
    let b = &config.base;
    let bounds: Vec<f64> = [b.max_vx_mps, b.max_vy_mps, b.max_omega_rad_per_s]
        .into_iter()
        .chain(std::iter::repeat_n(config.pneumatics.max_delta_bar, 6))
        .collect();
    for (i, (&given, &plant)) in view.task.action_max.iter().zip(&bounds).enumerate() {
        check_close(
            format!("task.action_max[{i}]"),
            given,
            plant,
            1e-12,
            "action bound",
        )?;
    }
    // Start state: the noise-free observation at reset, to 1 mm / 1 mrad.
    let robot = Robotino::new(config.clone(), 0).map_err(|e| err("plant", e.to_string()))?;
    let s0 = robot
        .true_observation()
        .map_err(|e| err("plant", e.to_string()))?;
    for (i, (&given, &plant)) in view.task.start_mean.iter().zip(&s0).enumerate() {
        if (given - plant).abs() > 1e-3 {
            return Err(err(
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
            view.cost.target[i],
            goal[i],
            1e-9,
            "goal",
        )?;
    }
    let terms = view.cost.weights.terms();
    let expected = [task.wide_weights(), task.peak_weights()];
    if terms.len() != expected.len() {
        return Err(err(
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
    if !angles.iter().all(|a| view.cost.wrap_angles.contains(a)) {
        return Err(err(
            "cost.wrap_angles",
            "must include 6, 7 and 8: the plant wraps the roll, pitch and yaw errors",
        ));
    }
    // A success criterion on the TCP pose aims at the plant's goal.
    if let Some(success) = &view.task.success {
        for (k, (&s, &t)) in success.states.iter().zip(&success.target).enumerate() {
            if (3..STATE_DIM).contains(&s) {
                check_close(
                    format!("task.success.target[{k}]"),
                    t,
                    goal[s],
                    1e-9,
                    "goal",
                )?;
            }
        }
    }
    Ok(config)
}

/// What `sim-robotino resolve` prints: the resolved settings, and
/// `plots = true` (`sim-robotino plot` draws the TCP and base paths).
pub fn resolve_output(view: &PlantView) -> Result<ResolveOutput, FieldError> {
    let config = resolve(view)?;
    ResolveOutput::from_config(&config, true).map_err(|e| err("plant", e.to_string()))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use std::path::Path;

    fn repo_experiment(name: &str) -> String {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../experiments")
            .join(format!("{name}.toml"));
        std::fs::read_to_string(path).unwrap()
    }

    fn view(text: &str) -> PlantView {
        let v = PlantView::from_toml_str(text, "test").unwrap();
        v.validate(bus::messages::MAX_HORIZON).unwrap();
        v
    }

    fn resolve_text(text: &str) -> Result<RobotinoConfig, FieldError> {
        resolve(&PlantView::from_toml_str(text, "test").map_err(|e| err("?", e.to_string()))?)
    }

    #[test]
    fn robotino_experiments_resolve_and_agree_with_the_plant() {
        for (name, goal_x) in [("robotino-mug", 0.640), ("robotino-can", 0.830)] {
            let v = view(&repo_experiment(name));
            let c = resolve(&v).unwrap();
            assert_eq!(c.goal().tcp_pose[0], goal_x, "{name}");
            assert_eq!(v.plant.binary, "sim-robotino");
            assert_eq!(v.protocol.random_horizon(), 30);
            assert_eq!(v.protocol.horizon, 20);
            // The printed table holds the whole configuration and resolves
            // to the same.
            let out = resolve_output(&v).unwrap();
            assert!(out.plots);
            let mut again = v.clone();
            again.plant.settings = out.settings.clone();
            assert_eq!(resolve(&again).unwrap(), c);
            assert_eq!(resolve_output(&again).unwrap(), out);
        }
    }

    #[test]
    fn robotino_cost_and_bounds_must_match_the_plant() {
        let text = repo_experiment("robotino-mug");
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
            (
                "target = [0.640, 0.408, 0.071]",
                "target = [0.640, 0.409, 0.071]",
                "task.success.target[1]",
            ),
        ];
        for (from, to, field) in cases {
            assert!(text.contains(from), "{from}");
            let err = resolve_text(&text.replace(from, to))
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{to}: {err}");
        }
        // A sum of one term is not the plant's cost.
        let one = text.replace(
            "    [0.0, 0.0, 0.0, 400.0, 400.0, 400.0, 25.0, 25.0, 25.0],\n",
            "",
        );
        let err = resolve_text(&one).unwrap_err().to_string();
        assert!(
            err.contains("cost.weights") && err.contains("1 term"),
            "{err}"
        );
        // A bad value of the plant's own is named under `plant`.
        let bad = text.replace(
            "[plant.cost]",
            "[plant.base]\nmax_vx_mps = -1.0\n[plant.cost]",
        );
        let err = resolve_text(&bad).unwrap_err().to_string();
        assert!(err.contains("plant.base.max_vx_mps"), "{err}");
    }
}
