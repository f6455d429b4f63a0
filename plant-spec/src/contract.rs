//! The plant binary's contract with `lab`: besides serving the plant on
//! the bus (its default mode, `--config <plant.toml>` and the Zenoh flags),
//! a plant binary answers these subcommands. Any program that does is a
//! plant `lab` can run (a Rust simulator, a Python bridge to a real robot
//! or a Gymnasium environment); nothing in `lab` names a plant.
//!
//! # `<binary> resolve --experiment <FILE>`
//!
//! `FILE` is the whole experiment (TOML, command-line overrides applied,
//! already checked by `lab`); the plant reads `[plant]` (its own settings,
//! every key but `binary`), `[protocol]`, `[task]` and `[cost]`
//! ([`crate::PlantView`]) and checks its settings against them: horizon,
//! action bounds, start state, cost, whatever it must agree with.
//!
//! * Accepted: exit 0, and print [`ResolveOutput`] as TOML on stdout: the
//!   resolved settings, every field (what `lab` writes to the run's
//!   `plant.toml`, gives back to the plant as `--config plant.toml`, and
//!   puts into the run's `config.toml` under `[plant]`, so a run directory
//!   resolves to the same again), and whether it has the `plot` subcommand.
//! * Refused: exit non-zero, with the reason on stderr, naming the
//!   experiment field to fix (`experiment field `plant.kd`: ...`, as
//!   [`crate::FieldError`] prints). `lab` shows it and starts nothing.
//!
//! Resolving twice is resolving once: the printed settings, put back
//! under `[plant]`, resolve to themselves.
//!
//! # `<binary> plot --config <plant.toml> --rollouts <FILE|-> --out <DIR> [--first-index N]`
//!
//! Only if the resolution said `plots = true`. `--rollouts` is a JSON array
//! of rollouts (objects with at least `states`, see [`PlotRollout`]; `-`
//! reads it from stdin); the plant draws whatever helps people see its
//! episodes into `DIR`, rollout `i` as episode `N + i` (e.g. the
//! Robotino's `episode-<N+i>.svg` and `.png`). `lab` calls it after every
//! episode with that episode's rollout, `--out <run dir>/paths`. A failed
//! plot is logged by `lab`, never fatal.

use crate::error::{FieldError, SpecError};
use crate::sections::PlantView;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The subcommand that resolves a plant's settings.
pub const RESOLVE: &str = "resolve";
/// The optional subcommand that plots episodes.
pub const PLOT: &str = "plot";

/// What `<binary> resolve` prints on stdout (TOML).
///
/// ```toml
/// plots = true        # optional, default false
/// [settings]          # the resolved plant settings, every field
/// dt_secs = 0.5
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResolveOutput {
    /// The binary has the `plot` subcommand.
    #[serde(default)]
    pub plots: bool,
    /// The resolved settings.
    pub settings: toml::Table,
}

impl ResolveOutput {
    /// Settings without plots.
    pub fn new(settings: toml::Table) -> Self {
        Self {
            plots: false,
            settings,
        }
    }

    /// The plant's resolved configuration, serialised as its settings.
    pub fn from_config<T: Serialize>(config: &T, plots: bool) -> Result<Self, toml::ser::Error> {
        Ok(Self {
            plots,
            settings: toml::Table::try_from(config)?,
        })
    }

    /// The TOML text a `resolve` subcommand prints.
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string_pretty(self)
    }

    /// Parses what a `resolve` subcommand printed.
    pub fn from_toml_str(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }
}

/// A `resolve` subcommand for a plant written in Rust: reads the experiment
/// at `path`, checks it ([`PlantView::validate`] with `max_horizon`,
/// `bus::messages::MAX_HORIZON`), resolves it with `resolve` and returns
/// the text to print on stdout.
pub fn resolve_file(
    path: &Path,
    max_horizon: u32,
    resolve: impl FnOnce(&PlantView) -> Result<ResolveOutput, FieldError>,
) -> Result<String, SpecError> {
    let text = std::fs::read_to_string(path).map_err(|e| SpecError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let view = PlantView::from_toml_str(&text, &path.display().to_string())?;
    view.validate(max_horizon)?;
    resolve(&view)?
        .to_toml_string()
        .map_err(|e| SpecError::Serialize(e.to_string()))
}

/// One rollout as `<binary> plot` reads it: the states `x_0 … x_H` (other
/// fields of `lab`'s `rollouts.json` entries are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlotRollout {
    /// The observed states, start first.
    pub states: Vec<Vec<f64>>,
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn output_round_trips_and_rejects_unknown_keys() {
        let mut settings = toml::Table::new();
        settings.insert("kd".into(), toml::Value::Float(3.0));
        let mut nested = toml::Table::new();
        nested.insert("w".into(), toml::Value::Float(0.01));
        settings.insert("cost".into(), toml::Value::Table(nested));
        let out = ResolveOutput {
            plots: true,
            settings,
        };
        let text = out.to_toml_string().unwrap();
        assert_eq!(ResolveOutput::from_toml_str(&text).unwrap(), out);
        assert!(ResolveOutput::from_toml_str("plot = true\n[settings]\n").is_err());
        assert!(ResolveOutput::from_toml_str("plots = true\n").is_err());
        assert_eq!(
            ResolveOutput::from_toml_str("[settings]\n").unwrap(),
            ResolveOutput::new(toml::Table::new())
        );
    }
}
