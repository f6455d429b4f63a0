//! Records all bus traffic to MCAP; replays, recovers and exports logs.
//!
//! This crate depends on `bus` (message types, keys, codec, session setup,
//! schemas), `runlog` (the log's layout and reader), Zenoh, tokio and the
//! `mcap` crate; nothing of `pilco`. The `recorder`
//! binary is thin wiring over it.
//!
//! | module | does |
//! |---|---|
//! | [`record`] | subscribe to `pilco/<run>/**` (or any key expression) and write every sample to MCAP, crash-safe |
//! | [`read`] | open and check a log, its summary and metadata, stream its messages, typed reading for offline learning (`runlog`'s reader, re-exported) |
//! | [`mod@recover`] | rewrite every intact message of a truncated or damaged log into a finished file |
//! | [`mod@replay`] | republish a log with its original timing and encodings, optionally into another run |
//! | [`export`] | CSV per channel, and JSON-encoded MCAP for Foxglove |
//! | [`channel`] | the mapping between Zenoh samples and MCAP channels |
//! | [`types`] | the bus message types: schema names, JSON Schemas, decoding (`bus::registry` and `bus::schema`, re-exported) |
//!
//! What a reader needs (the layout's names, [`LogFile`], [`RecordedChannel`],
//! [`RecorderError`]) lives in the `runlog` crate, which has no transport, so
//! that the learner reads logs without depending on this crate; the paths
//! here re-export it.
//!
//! # The file format
//!
//! (The reference is `runlog`'s documentation.) An MCAP file, profile `pilco`, chunked (zstd by default), with a chunk
//! closed at least every 100 ms. One channel per key expression; its
//! `message_encoding` is `bincode` or `json` for bus messages (from the
//! sample's Zenoh encoding, kept verbatim in the channel metadata
//! `zenoh.encoding`), or the Zenoh encoding string for anything else, which
//! is kept as raw bytes. Known message types have a schema record named
//! `pilco.<Type>.v1`, encoding `jsonschema`. `log_time` is the receive time,
//! `publish_time` the Zenoh timestamp if the sample had one (else the
//! receive time), in ns since the UNIX epoch; `sequence` counts each
//! channel's messages from 0. Metadata records: `pilco.recording` (run, key
//! expression, versions, start), `pilco.experiment` (the configuration, if
//! given) and `pilco.recording.end` (counts, why it stopped). See
//! [`channel`] for the full table.
//!
//! # In a run
//!
//! `lab run` starts `recorder record` before every other process (and waits
//! for its liveliness token), writing `runs/<name>-<time>/log.mcap` with the
//! resolved experiment as `pilco.experiment`, and stops it last so that the
//! file is finished; `lab run --no-record` opts out. The learner reads such
//! logs back (`learner::offline`: `learner --from-mcap`, `lab run
//! --resume`). Not recorded: liveliness tokens and queries with their
//! replies (see `recorder record --help` for why that loses nothing the
//! offline tools need).
//!
//! # Example
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use recorder::{record, read::LogFile};
//! let args = bus::ZenohArgs::new(bus::RunName::new("valve-1")?);
//! let session = bus::open_session(&args).await?;
//! let handle = record::start(&session, "log.mcap".as_ref(), record::RecordOptions::new(args.keys()?)).await?;
//! // ... the experiment runs ...
//! let stats = handle.stop("done").await?;
//! assert_eq!(stats.dropped, 0);
//! let log = LogFile::open("log.mcap".as_ref())?;
//! let rollouts = log.read_typed::<bus::RolloutMsg>("/rollout")?;
//! # Ok(()) }
//! ```

pub mod channel;
pub mod error;
pub mod export;
pub mod read;
pub mod record;
pub mod recover;
pub mod replay;
pub mod types;

pub use channel::RecordedChannel;
pub use error::{RecorderError, Result};
pub use export::{export_csv, export_json_mcap, ExportFormat, ExportReport};
pub use read::{LogEvent, LogFile, LoggedMessage};
pub use record::{
    start, Compression, ExperimentConfig, Progress, RecordOptions, RecordStats, RecordingHandle,
    StopReason,
};
pub use recover::{damaged_chunks, recover, DamagedChunk, Missing, RecoverOptions, RecoverReport};
pub use replay::{replay, Pace, ReplayOptions, ReplayReport, SkippedChannel};
pub use types::{AnyMessage, KnownType};
