//! Reading logs: checks, summary, metadata and a streaming message iterator.
//!
//! The reader lives in `runlog` (a run's MCAP log without the transport);
//! this module re-exports it. See [`runlog::read`].

pub use runlog::read::{Events, LogEvent, LogFile, LoggedMessage};
