//! The crate's error type for everything that talks to Zenoh.
//!
//! Plain data (it names no Zenoh type), so that crates without the
//! transport can carry it too.

use crate::codec::{DecodeError, EncodeError};
use crate::keys::NameError;
use crate::messages::ValidationError;
use std::time::Duration;
use thiserror::Error;

/// A transport's error: what Zenoh's operations return (`zenoh::Error` is
/// this type).
pub type TransportError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Errors of session setup, publishing, subscribing and the plant loop.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum BusError {
    /// A Zenoh operation failed.
    #[error("{context}: {source}")]
    Zenoh {
        /// What was being done.
        context: String,
        /// Zenoh's error.
        #[source]
        source: TransportError,
    },
    /// A configuration value could not be built.
    #[error("Zenoh configuration `{key}`: {reason}")]
    Config {
        /// Configuration key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A run or node name was refused.
    #[error(transparent)]
    Name(#[from] NameError),
    /// The run secret could not be read.
    #[error(transparent)]
    Secret(#[from] crate::auth::SecretError),
    /// A message could not be serialised.
    #[error(transparent)]
    Encode(#[from] EncodeError),
    /// A received message was rejected.
    #[error(transparent)]
    Decode(#[from] DecodeError),
    /// Refused to publish an invalid message.
    #[error("refusing to publish an invalid message on `{key}`: {source}")]
    Invalid {
        /// Key that was to be published on.
        key: String,
        /// What is wrong with the message.
        #[source]
        source: ValidationError,
    },
    /// Some nodes did not show a liveliness token in time.
    #[error("nodes not alive after {waited:?}: {}", missing.join(", "))]
    NotAlive {
        /// Names of the nodes still missing.
        missing: Vec<String>,
        /// How long was waited.
        waited: Duration,
    },
    /// The plant's parameters are unusable (e.g. a non-positive `dt_secs`).
    #[error("plant configuration: {0}")]
    PlantConfig(String),
    /// A signal handler could not be installed ([`crate::cli::shutdown_signal`]).
    #[error("installing the {signal} handler: {source}")]
    Signal {
        /// Which signal.
        signal: &'static str,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The supervising parent (`PILCO_PARENT_PID`) cannot be followed.
    #[error("following the supervising parent: {reason}")]
    Parent {
        /// What is wrong.
        reason: String,
    },
}
