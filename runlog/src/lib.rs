//! A run's MCAP log: its layout, metadata names and reader.
//!
//! The `recorder` writes these files; the learner's offline mode, `lab run
//! --resume`, the recorder's own replay/export/recover and the end-to-end
//! tests read them through this crate. It depends on `bus`'s plain contract
//! (message types, codec, registry; no Zenoh, no tokio) and on `mcap`.
//!
//! | module | holds |
//! |---|---|
//! | [`layout`] | the names: profile, metadata records, channel metadata keys, encodings |
//! | [`read`] | [`LogFile`]: open and check a log, its summary and metadata, stream its messages, typed reading |
//! | [`record`] | parsing one record with every length prefix checked against the record first (no allocation bomb) |
//! | [`channel`] | [`RecordedChannel`]: a channel's topic, encodings, schema and known type |
//! | [`error`] | [`LogError`], the error of every operation on a log (`recorder::RecorderError`) |
//!
//! # The file format
//!
//! An MCAP file, profile `pilco` ([`PROFILE`]), chunked (zstd by default),
//! with a chunk closed at least every 100 ms. One channel per key
//! expression (per distinct encoding and sample kind on that key: normally
//! exactly one); its topic is the key expression. `log_time` is the receive
//! time, `publish_time` the Zenoh timestamp if the sample had one (else the
//! receive time), in ns since the UNIX epoch; `sequence` counts each
//! channel's messages from 0. A delete sample has an empty payload.
//!
//! Channel metadata keeps what Zenoh said, so replay restores it:
//!
//! | metadata key | value |
//! |---|---|
//! | `zenoh.encoding` ([`META_ZENOH_ENCODING`]) | the sample's encoding string, verbatim, e.g. `application/octet-stream;pilco/StateMsg/v1` |
//! | `zenoh.kind` ([`META_ZENOH_KIND`]) | `put` or `delete` |
//!
//! The channel's `message_encoding` is chosen from the Zenoh encoding:
//!
//! | Zenoh encoding | `message_encoding` | schema |
//! |---|---|---|
//! | `application/octet-stream;pilco/<Type>/v<N>` | `bincode` ([`BINCODE`]) | `pilco.<Type>.v<N>` if the type is known at the current version |
//! | `application/json` or `text/json`, any or no schema tag | `json` ([`JSON`]) | as above |
//! | anything else (`zenoh/bytes`, `text/plain`, octet-stream without a pilco tag, ...) | the Zenoh encoding string verbatim | none: raw bytes |
//!
//! Known message types ([`bus::KnownType`]) have a schema record named
//! `pilco.<Type>.v1`, encoding `jsonschema` ([`SCHEMA_ENCODING`]), holding
//! the type's JSON Schema (`bus::schema`). Metadata records:
//! `pilco.recording` ([`META_RECORDING`]: run, key expression, versions,
//! start), `pilco.experiment` ([`META_EXPERIMENT`]: the configuration, if
//! given), `pilco.recording.end` ([`META_RECORDING_END`]: counts, why it
//! stopped) and, in a recovered file, `pilco.recover` ([`META_RECOVER`]).
//!
//! # Example
//!
//! ```no_run
//! # fn run() -> Result<(), runlog::LogError> {
//! use runlog::LogFile;
//! let log = LogFile::open("log.mcap".as_ref())?;
//! log.require_finished(false)?;
//! let experiment = log.metadata_named(runlog::META_EXPERIMENT)?;
//! let rollouts = log.read_typed::<bus::RolloutMsg>("/rollout")?;
//! # Ok(()) }
//! ```

pub mod channel;
pub mod error;
pub mod layout;
pub mod read;
pub mod record;

pub use channel::RecordedChannel;
pub use error::{LogError, Result};
pub use layout::{
    BINCODE, JSON, META_EXPERIMENT, META_RECORDING, META_RECORDING_END, META_RECOVER,
    META_ZENOH_ENCODING, META_ZENOH_KIND, PROFILE, SCHEMA_ENCODING,
};
pub use read::{Events, LogEvent, LogFile, LoggedMessage};
