//! The crate's error type: the error of every operation on a run's log,
//! defined in `runlog` (as [`runlog::LogError`]) so that the reader and the
//! recorder share it.

pub use runlog::error::{LogError as RecorderError, Result};
