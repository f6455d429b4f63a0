//! The error of every operation on a run's log.
//!
//! One type serves this crate's reader and the `recorder` crate's recording,
//! recovery, replay and export (which re-exports it as `RecorderError`), so
//! that a caller matches one enum whichever operation on a log failed (the
//! recorder's tests check `LogFile::open` and `recover` against the same
//! variants). It names no transport type: a Zenoh error is carried as the
//! boxed error it is.

use bus::error::TransportError;
use std::path::PathBuf;
use std::time::Duration;
use thiserror::Error;

/// Everything that can go wrong while recording, reading, recovering,
/// replaying or exporting a log.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum LogError {
    /// A file could not be opened, read, written or created.
    #[error("{context} `{}`: {source}", path.display())]
    Io {
        /// What was being done, e.g. "creating the log".
        context: &'static str,
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The output file exists and overwriting was not asked for.
    #[error("`{}` already exists (pass --force to overwrite it)", path.display())]
    OutputExists {
        /// The file.
        path: PathBuf,
    },
    /// The file is empty.
    #[error("`{}` is empty: not an MCAP file", path.display())]
    EmptyFile {
        /// The file.
        path: PathBuf,
    },
    /// The file does not start with the MCAP magic bytes.
    #[error("`{}` is not an MCAP file (it starts with {found:02x?}, not the MCAP magic)", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// Its first bytes.
        found: Vec<u8>,
    },
    /// The file has no footer: the recorder was killed or the file was cut.
    #[error("`{}` is not a finished MCAP file ({detail}); run `recorder recover {} FIXED.mcap` first, or pass --allow-truncated to use every intact message", path.display(), path.display())]
    Unfinished {
        /// The file.
        path: PathBuf,
        /// What is missing.
        detail: String,
    },
    /// Reading stopped at a damaged or cut record.
    #[error("`{}` is damaged at byte {offset}: {source}", path.display())]
    Damaged {
        /// The file.
        path: PathBuf,
        /// Byte offset where reading stopped (approximate: the start of the
        /// read that failed).
        offset: u64,
        /// The MCAP reader's error.
        #[source]
        source: mcap::McapError,
    },
    /// The MCAP library refused an operation.
    #[error("{context}: {source}")]
    Mcap {
        /// What was being done.
        context: String,
        /// The MCAP library's error.
        #[source]
        source: mcap::McapError,
    },
    /// A Zenoh operation failed.
    #[error("{context}: {source}")]
    Zenoh {
        /// What was being done.
        context: String,
        /// Zenoh's error (`zenoh::Error`).
        #[source]
        source: TransportError,
    },
    /// Session setup, liveliness or a name was refused by the bus layer.
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    /// A key expression given on the command line or in a file is invalid.
    #[error("invalid key expression `{keyexpr}`: {reason}")]
    KeyExpr {
        /// The refused text.
        keyexpr: String,
        /// Zenoh's reason.
        reason: String,
    },
    /// A JSON schema could not be derived from a message type.
    #[error("cannot derive the JSON schema of {type_name}: {reason}")]
    Schema {
        /// The message type.
        type_name: &'static str,
        /// What went wrong.
        reason: String,
    },
    /// Nothing in the file can be used for the requested operation.
    #[error("nothing to {what} in `{}`: {reason}", path.display())]
    NothingToDo {
        /// The operation, e.g. "replay".
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why, e.g. "every channel was skipped".
        reason: String,
    },
    /// A wait ran out of time.
    #[error("timed out after {waited:?} waiting for {what}")]
    Timeout {
        /// What was awaited.
        what: String,
        /// How long.
        waited: Duration,
    },
    /// The writer thread stopped unexpectedly (it panicked).
    #[error("the recorder's writer thread died: {0}")]
    WriterDied(String),
}

impl LogError {
    /// For `map_err`: an I/O error while `context` (e.g. "opening") on `path`.
    pub fn io(
        context: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> LogError {
        let path = path.into();
        move |source| LogError::Io {
            context,
            path,
            source,
        }
    }

    /// For `map_err`: the MCAP library refused an operation while `context`.
    pub fn mcap(context: impl Into<String>) -> impl FnOnce(mcap::McapError) -> LogError {
        let context = context.into();
        move |source| LogError::Mcap { context, source }
    }
}

impl From<bus::SchemaError> for LogError {
    fn from(e: bus::SchemaError) -> Self {
        LogError::Schema {
            type_name: e.type_name,
            reason: e.reason,
        }
    }
}

/// Result with a [`LogError`].
pub type Result<T, E = LogError> = std::result::Result<T, E>;
