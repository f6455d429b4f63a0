//! Typed errors of the Robotino simulator.

use thiserror::Error;

/// A [`crate::RobotinoConfig`] field that is non-finite or non-physical.
///
/// `field` is the serde path of the field, dotted for nested sections and
/// indexed for arrays (`"arm.segments[1].bellow_distance_m"`,
/// `"initial.pressures_bar[4]"`), so the message points at the line of the
/// experiment file to fix.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The value is NaN or infinite.
    #[error("robotino config `{field}` must be finite, got {value}")]
    NonFinite {
        /// Path of the offending field.
        field: String,
        /// The value found.
        value: f64,
    },
    /// The value is finite but outside its physical range.
    #[error("robotino config `{field}` = {value} is out of range: {requirement}")]
    OutOfRange {
        /// Path of the offending field.
        field: String,
        /// The value found.
        value: f64,
        /// What the field must satisfy, in words.
        requirement: &'static str,
    },
}

impl ConfigError {
    /// Path of the field the error is about.
    pub fn field(&self) -> &str {
        match self {
            Self::NonFinite { field, .. } | Self::OutOfRange { field, .. } => field,
        }
    }
}

/// Inputs the constant-curvature kinematics cannot represent.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum KinematicsError {
    /// A bellow length is non-finite or not positive.
    #[error("bellow length l[{index}] = {value} m must be finite and positive")]
    InvalidLength {
        /// Index of the bellow within its segment (0, 1, 2) or arm (0..6).
        index: usize,
        /// The value found, metres.
        value: f64,
    },
    /// Arc parameters that give no segment with positive bellow lengths.
    #[error(
        "arc (length {arc_length_m} m, curvature {curvature_per_m} 1/m, plane {bending_plane_rad} rad) \
         is invalid: {reason}"
    )]
    InvalidArc {
        /// Backbone arc length ℓ, metres.
        arc_length_m: f64,
        /// Curvature κ, 1/m.
        curvature_per_m: f64,
        /// Bending-plane angle φ, radians.
        bending_plane_rad: f64,
        /// What is wrong, in words.
        reason: &'static str,
    },
    /// A segment tip position no constant-curvature arc from the origin
    /// (tangent to +z) reaches.
    #[error("tip position ({x_m}, {y_m}, {z_m}) m is not reachable by a constant-curvature arc: {reason}")]
    UnreachableTip {
        /// Tip x in the segment base frame, metres.
        x_m: f64,
        /// Tip y in the segment base frame, metres.
        y_m: f64,
        /// Tip z in the segment base frame, metres.
        z_m: f64,
        /// Why, in words.
        reason: &'static str,
    },
    /// A pressure outside the configured range, or a length no pressure in
    /// that range produces at rest.
    #[error("{what} = {value} is outside the range [{min}, {max}]")]
    OutOfRange {
        /// What the value is (e.g. "rest length of segment 1, m").
        what: &'static str,
        /// The value found.
        value: f64,
        /// Lower end of the range.
        min: f64,
        /// Upper end of the range.
        max: f64,
    },
}

/// Errors of the simulator at run time.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum RobotinoError {
    /// The configuration failed [`crate::RobotinoConfig::validate`].
    #[error("invalid robotino configuration: {0}")]
    Config(#[from] ConfigError),
    /// An action of the wrong length; the simulator was not stepped.
    #[error("robotino action must have {expected} components, got {got}")]
    ActionDimension {
        /// Action dimension of the simulator (9).
        expected: usize,
        /// Length of the action passed.
        got: usize,
    },
    /// An action component is NaN or infinite; the simulator was not stepped.
    #[error("robotino action[{index}] must be finite, got {value}")]
    NonFiniteAction {
        /// Index of the offending component.
        index: usize,
        /// The value found.
        value: f64,
    },
    /// A state passed to [`crate::Robotino::reset_to`] was rejected.
    #[error("invalid robotino state: `{field}` = {value} ({reason})")]
    InvalidState {
        /// Name of the offending field of [`crate::RobotinoState`].
        field: String,
        /// The value found.
        value: f64,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// The kinematics failed (only reachable through a state set by
    /// [`crate::Robotino::reset_to`] or a hand-made configuration).
    #[error("robotino kinematics failed: {0}")]
    Kinematics(#[from] KinematicsError),
}
