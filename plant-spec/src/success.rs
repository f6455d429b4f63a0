//! `[task.success]`: when an episode counts as a success, declared in the
//! experiment file and evaluated by one function ([`SuccessSpec::evaluate`])
//! for every plant.
//!
//! Over the last `last` states of a rollout, the errors
//! `e = x[states[i]] − target[i]` (wrapped to (−π, π] for the entries in
//! `wrap_angles`) are reduced to one number by `measure`:
//!
//! | `measure` | value |
//! |---|---|
//! | `mean_abs` | the mean of \|e\| over every entry of every state in the window |
//! | `max_abs` | the largest \|e\| in the window |
//! | `distance` | the Euclidean norm of each state's error vector; the largest in the window |
//!
//! The episode succeeds when that value is `< below` (or `<= at_most`; give
//! exactly one), both in the state's own units. The score shown on the
//! progress lines and in `summary.json` is `scale × value`, followed by
//! `unit`.
//!
//! ```toml
//! # The valve: mean |α − 90°| over the last 5 states below 3°.
//! [task.success]
//! states = [0]
//! target = [90.0]
//! last = 5
//! measure = "mean_abs"
//! below = 3.0
//! unit = "°"
//!
//! # The Robotino: final TCP position within 5 cm of the grasp position,
//! # scored in cm.
//! [task.success]
//! states = [3, 4, 5]
//! target = [0.640, 0.408, 0.071]
//! measure = "distance"
//! at_most = 0.05
//! scale = 100.0
//! unit = "cm"
//!
//! # A pendulum: |θ| < 0.2 rad over the last 10 steps, θ wrapped at ±π.
//! [task.success]
//! states = [1]
//! target = [0.0]
//! wrap_angles = [1]
//! last = 10
//! measure = "max_abs"
//! below = 0.2
//! unit = "rad"
//! ```

use crate::error::FieldError;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// How the window's errors become one number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Measure {
    /// Mean of |e| over every entry of every state in the window.
    MeanAbs,
    /// Largest |e| in the window.
    MaxAbs,
    /// Largest Euclidean norm of a state's error vector in the window.
    Distance,
}

fn one() -> usize {
    1
}

fn unit_scale() -> f64 {
    1.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

/// `[task.success]`; see the module docs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuccessSpec {
    /// The state entries compared (0-based, distinct).
    pub states: Vec<usize>,
    /// Their targets, one per entry of `states`.
    pub target: Vec<f64>,
    /// How many final states are evaluated (default 1: the last one).
    #[serde(default = "one")]
    pub last: usize,
    /// How the errors are reduced.
    pub measure: Measure,
    /// Success when the measure is strictly below this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub below: Option<f64>,
    /// Success when the measure is at most this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub at_most: Option<f64>,
    /// Entries of `states` that are angles in radians: their error wraps
    /// to (−π, π].
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub wrap_angles: Vec<usize>,
    /// The score's unit, as shown after it (e.g. `°`, `cm`, `rad`).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub unit: String,
    /// The score is `scale ×` the measure (e.g. 100 to show metres in cm).
    /// Default 1.
    #[serde(default = "unit_scale", skip_serializing_if = "is_one")]
    pub scale: f64,
}

/// The result of [`SuccessSpec::evaluate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuccessOutcome {
    /// The criterion holds.
    pub success: bool,
    /// `scale ×` the measure, in `unit`.
    pub score: f64,
}

/// `e` wrapped to (−π, π].
fn wrap(e: f64) -> f64 {
    let r = e.rem_euclid(TAU);
    if r > PI {
        r - TAU
    } else {
        r
    }
}

impl SuccessSpec {
    /// Checks the criterion for a state of `state_dim` entries and learned
    /// episodes of `horizon` steps (`horizon + 1` states); the error names
    /// the field under `task.success`.
    pub fn validate(&self, state_dim: usize, horizon: u32) -> Result<(), FieldError> {
        let f = |name: &str| format!("task.success.{name}");
        if self.states.is_empty() {
            return Err(FieldError::new(f("states"), "is empty"));
        }
        for (k, &s) in self.states.iter().enumerate() {
            if s >= state_dim {
                return Err(FieldError::new(
                    format!("task.success.states[{k}]"),
                    format!("{s} is not a state dimension (0..{state_dim})"),
                ));
            }
            if self.states[..k].contains(&s) {
                return Err(FieldError::new(
                    format!("task.success.states[{k}]"),
                    format!("{s} is listed twice"),
                ));
            }
        }
        if self.target.len() != self.states.len() {
            return Err(FieldError::new(
                f("target"),
                format!(
                    "has {} entries, expected {} (one per entry of task.success.states)",
                    self.target.len(),
                    self.states.len()
                ),
            ));
        }
        if let Some(i) = self.target.iter().position(|t| !t.is_finite()) {
            return Err(FieldError::new(
                format!("task.success.target[{i}]"),
                "is not finite",
            ));
        }
        let states = u64::from(horizon) + 1;
        if self.last == 0 || self.last as u64 > states {
            return Err(FieldError::new(
                f("last"),
                format!(
                    "{} is not in 1..={states} (a learned episode has protocol.horizon + 1 states)",
                    self.last
                ),
            ));
        }
        match (self.below, self.at_most) {
            (Some(_), Some(_)) => {
                return Err(FieldError::new(
                    f("at_most"),
                    "give either `below` (strict) or `at_most`, not both",
                ))
            }
            (None, None) => {
                return Err(FieldError::new(
                    f("below"),
                    "missing: the threshold (`below = x` for measure < x, or `at_most = x` for measure <= x)",
                ))
            }
            (Some(t), None) if !(t.is_finite() && t > 0.0) => {
                return Err(FieldError::new(
                    f("below"),
                    format!("{t} is not finite and positive"),
                ))
            }
            (None, Some(t)) if !(t.is_finite() && t >= 0.0) => {
                return Err(FieldError::new(
                    f("at_most"),
                    format!("{t} is not finite and non-negative"),
                ))
            }
            _ => {}
        }
        for (k, a) in self.wrap_angles.iter().enumerate() {
            if !self.states.contains(a) {
                return Err(FieldError::new(
                    format!("task.success.wrap_angles[{k}]"),
                    format!("{a} is not one of task.success.states"),
                ));
            }
            if self.wrap_angles[..k].contains(a) {
                return Err(FieldError::new(
                    format!("task.success.wrap_angles[{k}]"),
                    format!("{a} is listed twice"),
                ));
            }
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(FieldError::new(
                f("scale"),
                format!("{} is not finite and positive", self.scale),
            ));
        }
        if self.unit.chars().any(char::is_control) {
            return Err(FieldError::new(f("unit"), "holds a control character"));
        }
        Ok(())
    }

    /// The measure over the last `last` of `states` (the rollout's states,
    /// start first); `None` if there are fewer states than that, a state
    /// lacks a compared entry, or a value is not finite.
    pub fn measure_of(&self, states: &[Vec<f64>]) -> Option<f64> {
        let n = self.last;
        if n == 0 || states.len() < n {
            return None;
        }
        let window = &states[states.len() - n..];
        let mut errors = Vec::with_capacity(n);
        for x in window {
            let mut e = Vec::with_capacity(self.states.len());
            for (&s, &t) in self.states.iter().zip(&self.target) {
                let v = *x.get(s)?;
                if !v.is_finite() {
                    return None;
                }
                let d = v - t;
                e.push(if self.wrap_angles.contains(&s) {
                    wrap(d)
                } else {
                    d
                });
            }
            errors.push(e);
        }
        let m = match self.measure {
            Measure::MeanAbs => {
                let mut total = 0.0;
                for e in errors.iter().flatten() {
                    total += e.abs();
                }
                total / (n * self.states.len()) as f64
            }
            Measure::MaxAbs => errors
                .iter()
                .flatten()
                .fold(0.0, |m: f64, e| m.max(e.abs())),
            Measure::Distance => errors
                .iter()
                .map(|e| e.iter().map(|v| v.powi(2)).sum::<f64>().sqrt())
                .fold(0.0, f64::max),
        };
        m.is_finite().then_some(m)
    }

    /// Evaluates the criterion on a rollout's states; `None` when it cannot
    /// be evaluated ([`SuccessSpec::measure_of`]).
    pub fn evaluate(&self, states: &[Vec<f64>]) -> Option<SuccessOutcome> {
        let m = self.measure_of(states)?;
        let success = match (self.below, self.at_most) {
            (Some(t), _) => m < t,
            (None, Some(t)) => m <= t,
            (None, None) => return None,
        };
        Some(SuccessOutcome {
            success,
            score: self.scale * m,
        })
    }

    /// What follows a score on a progress line: the unit, after a space
    /// unless it is a sign of plane angle (`°`, `′`, `″`) or empty.
    pub fn unit_suffix(&self) -> String {
        if self.unit.is_empty() || self.unit.starts_with(['°', '′', '″']) {
            self.unit.clone()
        } else {
            format!(" {}", self.unit)
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn spec(text: &str) -> SuccessSpec {
        toml::from_str(text).unwrap()
    }

    fn valve() -> SuccessSpec {
        spec("states = [0]\ntarget = [90.0]\nlast = 5\nmeasure = \"mean_abs\"\nbelow = 3.0\nunit = \"°\"")
    }

    #[test]
    fn mean_abs_is_the_mean_error_over_the_window() {
        let s = valve();
        s.validate(2, 15).unwrap();
        let states: Vec<Vec<f64>> = [0.0, 87.0, 93.0, 87.0, 93.0, 90.0 + 2.5]
            .iter()
            .map(|&a| vec![a, 0.0])
            .collect();
        let r = s.evaluate(&states).unwrap();
        assert!(r.success && (r.score - 2.9).abs() < 1e-12, "{r:?}");
        // Exactly at the threshold is no success (strict).
        let states: Vec<Vec<f64>> = [87.0, 93.0, 87.0, 93.0, 93.0]
            .iter()
            .map(|&a| vec![a, 0.0])
            .collect();
        let r = s.evaluate(&states).unwrap();
        assert!(!r.success && (r.score - 3.0).abs() < 1e-12, "{r:?}");
        assert_eq!(
            s.evaluate(&states[1..]),
            None,
            "window longer than the rollout"
        );
        let mut nan = states.clone();
        nan[4][0] = f64::NAN;
        assert_eq!(s.evaluate(&nan), None);
        assert_eq!(s.unit_suffix(), "°");
    }

    #[test]
    fn distance_is_euclidean_and_at_most_inclusive() {
        let s = spec(
            "states = [1, 2]\ntarget = [0.0, 0.0]\nmeasure = \"distance\"\nat_most = 5.0\nscale = 100.0\nunit = \"cm\"",
        );
        s.validate(3, 1).unwrap();
        let r = s
            .evaluate(&[vec![9.0, 9.0, 9.0], vec![0.0, 3.0, 4.0]])
            .unwrap();
        assert_eq!(
            r,
            SuccessOutcome {
                success: true,
                score: 500.0
            }
        );
        assert_eq!(s.unit_suffix(), " cm");
        assert_eq!(s.evaluate(&[vec![0.0, 3.0]]), None, "entry 2 missing");
    }

    #[test]
    fn wrapped_angles_and_max_abs_express_an_upright_pendulum() {
        let s = spec(
            "states = [1]\ntarget = [0.0]\nwrap_angles = [1]\nlast = 10\nmeasure = \"max_abs\"\nbelow = 0.2\nunit = \"rad\"",
        );
        s.validate(2, 20).unwrap();
        // Upright after a full turn: θ ≈ 2π reads as ≈ 0.
        let up: Vec<Vec<f64>> = (0..12)
            .map(|t| vec![0.0, TAU + 0.01 * f64::from(t % 3)])
            .collect();
        let r = s.evaluate(&up).unwrap();
        assert!(r.success && (r.score - 0.02).abs() < 1e-9, "{r:?}");
        // One state of the window 0.25 rad off: no success.
        let mut off = up.clone();
        off[5][1] = -0.25;
        let r = s.evaluate(&off).unwrap();
        assert!(!r.success && (r.score - 0.25).abs() < 1e-12, "{r:?}");
        // Outside the window it does not count.
        let mut early = up.clone();
        early[1][1] = 3.0;
        assert!(s.evaluate(&early).unwrap().success);
        assert_eq!(wrap(PI), PI);
        assert_eq!(wrap(-PI), PI);
        assert!((wrap(-PI + 1e-9) - (-PI + 1e-9)).abs() < 1e-12);
    }

    #[test]
    fn bad_criteria_name_their_field() {
        let base = "states = [0]\ntarget = [90.0]\nlast = 5\nmeasure = \"mean_abs\"\nbelow = 3.0";
        let cases = [
            ("states = [0]", "states = [2]", "task.success.states[0]"),
            ("states = [0]", "states = [0, 0]", "task.success.states[1]"),
            ("states = [0]", "states = []", "task.success.states"),
            (
                "target = [90.0]",
                "target = [90.0, 1.0]",
                "task.success.target",
            ),
            (
                "target = [90.0]",
                "target = [nan]",
                "task.success.target[0]",
            ),
            ("last = 5", "last = 0", "task.success.last"),
            ("last = 5", "last = 17", "task.success.last"),
            ("below = 3.0", "below = -1.0", "task.success.below"),
            (
                "below = 3.0",
                "below = 3.0\nat_most = 1.0",
                "task.success.at_most",
            ),
            ("below = 3.0", "scale = 2.0", "task.success.below"),
            (
                "below = 3.0",
                "below = 3.0\nscale = 0.0",
                "task.success.scale",
            ),
            (
                "below = 3.0",
                "below = 3.0\nwrap_angles = [1]",
                "task.success.wrap_angles[0]",
            ),
        ];
        for (from, to, field) in cases {
            let s = spec(&base.replace(from, to));
            assert_eq!(s.validate(2, 15).unwrap_err().field, field, "{to}");
        }
        assert!(toml::from_str::<SuccessSpec>(&base.replace("mean_abs", "median")).is_err());
        assert!(toml::from_str::<SuccessSpec>(&format!("{base}\nwindow = 3")).is_err());
        // Round trip through TOML.
        let s = spec(base);
        assert_eq!(spec(&toml::to_string(&s).unwrap()), s);
    }
}
