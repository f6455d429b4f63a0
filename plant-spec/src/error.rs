//! Errors that name the experiment field to fix.

use thiserror::Error;

/// A value of the experiment that is out of range, inconsistent with
/// another, or refused by the plant: `field` is the dotted path in the
/// experiment file (`task.action_max[1]`, `plant.kd`, `cost.weights[1][5]`).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("experiment field `{field}`: {reason}")]
pub struct FieldError {
    /// Dotted field path.
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

impl FieldError {
    /// An error about `field`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Why an experiment could not be read as a plant sees it.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum SpecError {
    /// The TOML does not parse or does not fit the schema (the message
    /// names the line and the field).
    #[error("parsing experiment {origin}: {message}")]
    Parse {
        /// The file (or `<string>`).
        origin: String,
        /// The parser's message.
        message: String,
    },
    /// A field is invalid.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// The experiment file could not be read.
    #[error("reading experiment {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        message: String,
    },
    /// The resolved settings could not be written as TOML.
    #[error("writing the resolved plant settings: {0}")]
    Serialize(String),
}
