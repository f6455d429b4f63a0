//! The names of a run's log: profile, metadata records, channel metadata
//! keys, message and schema encodings (see the crate documentation for the
//! whole layout). Changing any of them breaks reading old logs.

/// MCAP header profile of our files.
pub const PROFILE: &str = "pilco";

/// Name of the metadata record written when recording starts (run, key
/// expression, versions, Zenoh id, start time).
pub const META_RECORDING: &str = "pilco.recording";
/// Name of the metadata record holding the experiment configuration.
pub const META_EXPERIMENT: &str = "pilco.experiment";
/// Name of the metadata record written when recording ends (counts, why it
/// stopped).
pub const META_RECORDING_END: &str = "pilco.recording.end";
/// Name of the metadata record `recorder recover` adds to its output.
pub const META_RECOVER: &str = "pilco.recover";

/// Channel metadata key holding the sample's Zenoh encoding.
pub const META_ZENOH_ENCODING: &str = "zenoh.encoding";
/// Channel metadata key holding the sample kind (`put` or `delete`).
pub const META_ZENOH_KIND: &str = "zenoh.kind";

/// `message_encoding` of bincode channels.
pub const BINCODE: &str = "bincode";
/// `message_encoding` of JSON channels.
pub const JSON: &str = "json";

/// Schema encoding of every schema record the recorder writes (a JSON
/// Schema, `bus::schema`).
pub const SCHEMA_ENCODING: &str = "jsonschema";
