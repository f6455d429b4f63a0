//! Typed errors of the valve simulator.

use thiserror::Error;

/// A [`crate::ValveConfig`] field that is non-finite or non-physical.
///
/// `field` is the serde name of the field, dotted for nested sections
/// (`"cost.weights[0]"`, `"success.window_steps"`), so the message points at
/// the line of the experiment file to fix.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The value is NaN or infinite.
    #[error("valve config `{field}` must be finite, got {value}")]
    NonFinite {
        /// Name of the offending field.
        field: &'static str,
        /// The value found.
        value: f64,
    },
    /// The value is finite but outside its physical range.
    #[error("valve config `{field}` = {value} is out of range: {requirement}")]
    OutOfRange {
        /// Name of the offending field.
        field: &'static str,
        /// The value found (integers converted to `f64`).
        value: f64,
        /// What the field must satisfy, in words.
        requirement: &'static str,
    },
}

impl ConfigError {
    /// Name of the field the error is about.
    pub fn field(&self) -> &'static str {
        match self {
            Self::NonFinite { field, .. } | Self::OutOfRange { field, .. } => field,
        }
    }
}

/// Errors of the valve simulator at run time.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ValveError {
    /// The configuration failed [`crate::ValveConfig::validate`].
    #[error("invalid valve configuration: {0}")]
    Config(#[from] ConfigError),
    /// The action was NaN or infinite; the valve was not stepped.
    #[error("valve action must be a finite voltage, got {value} V")]
    NonFiniteAction {
        /// The rejected action in volts.
        value: f64,
    },
    /// An action slice of the wrong length was passed to
    /// [`crate::Valve::step_slice`].
    #[error("valve action must have {expected} component(s), got {got}")]
    ActionDimension {
        /// Action dimension of the valve (1).
        expected: usize,
        /// Length of the slice passed.
        got: usize,
    },
    /// A state passed to [`crate::Valve::reset_to`] was non-finite or outside
    /// the mechanical stops.
    #[error(
        "invalid valve state: alpha = {alpha_deg} deg, omega = {omega_deg_per_s} deg/s ({reason})"
    )]
    InvalidState {
        /// Requested angle in degrees.
        alpha_deg: f64,
        /// Requested angular velocity in degrees per second.
        omega_deg_per_s: f64,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// The success criterion needs more states than the trajectory holds.
    #[error("success criterion needs the last {needed} states, the trajectory has {got}")]
    TrajectoryTooShort {
        /// Window length of the criterion.
        needed: usize,
        /// Length of the trajectory passed.
        got: usize,
    },
    /// A trajectory passed to the success criterion holds a non-finite angle.
    #[error("trajectory angle at index {index} is not finite: {value}")]
    NonFiniteTrajectory {
        /// Index into the trajectory slice.
        index: usize,
        /// The value found.
        value: f64,
    },
}
