//! The contract every PILCO Lab process speaks: message types, key
//! expressions, codec, the seed contract, Zenoh session setup and the
//! plant-node loop.
//!
//! This crate depends on nothing of `pilco`: controller parameters travel
//! as plain numbers ([`ControllerParams`]). This page summarises the
//! protocol; the full reference for anyone bridging a robot, or writing a
//! node, in another language is `docs/protocol.md` (every message's fields,
//! units and bincode layout, generated from these types), with the JSON
//! Schemas in `docs/schemas/` (both checked by `tests/docs.rs`).
//!
//! # Features
//!
//! | feature | default | adds | depends on |
//! |---|---|---|---|
//! | (none) | | [`messages`], [`codec`], [`keys`], [`seed`], [`registry`], [`BusError`]: plain data and functions, no transport | serde, bincode, serde_json, thiserror, tracing |
//! | `transport` | yes | Zenoh key expressions, encodings and samples; [`Qos`]; `session`, `liveliness`, `plant`, `clock`, `cli` | Zenoh, tokio, clap, tracing-subscriber |
//! | `schema` | yes | `schema`: JSON Schemas of the messages, derived from their serde shape (for the recorder's schema records and for bridge authors) | serde-reflection |
//!
//! A crate that only reads messages (a log reader, an offline tool) takes
//! `bus` with `default-features = false` and pulls in no Zenoh or tokio.
//!
//! # Keys
//!
//! Everything of one run lives under `pilco/<run>/`; the run name is one key
//! chunk (no `/ * $ ? #`, whitespace or control characters, not starting
//! with `@`, at most 128 bytes, see [`RunName`]). Build keys with [`RunKeys`].
//!
//! | key | from → to | message | QoS ([`Delivery`]) |
//! |---|---|---|---|
//! | `pilco/<run>/episode` | learner → plant, runner | [`EpisodeRequest`] | reliable, block |
//! | `pilco/<run>/state` | plant → runner | [`StateMsg`] | reliable, block, express |
//! | `pilco/<run>/action` | runner → plant | [`ActionMsg`] | reliable, block, express |
//! | `pilco/<run>/rollout` | plant → learner | [`RolloutMsg`] | reliable, block |
//! | `pilco/<run>/policy` | learner → runner; also a queryable | [`PolicyMsg`] | reliable, block |
//! | `pilco/<run>/prediction` | learner → lab, recorder | [`PredictionMsg`] | reliable, block |
//! | `pilco/<run>/status/<node>` | any → lab | [`StatusMsg`] | may drop |
//! | `pilco/<run>/alive/<node>` | liveliness token | none | |
//!
//! # Encodings and schema tags
//!
//! Every sample's Zenoh encoding names the format, the message type and the
//! schema version ([`SCHEMA_VERSION`], currently 1):
//!
//! | format | encoding string |
//! |---|---|
//! | bincode (default) | `application/octet-stream;pilco/<Type>/v1` |
//! | JSON | `application/json;pilco/<Type>/v1` |
//!
//! with `<Type>` one of `EpisodeRequest`, `StateMsg`, `ActionMsg`,
//! `RolloutMsg`, `PolicyMsg`, `StatusMsg`, `PredictionMsg`. Every receiver accepts both
//! formats, chosen per sample by the encoding, and rejects (logging the key
//! and the reason at error level, then carrying on) an unknown encoding, a
//! missing or foreign schema tag, another schema version, a payload that
//! does not parse, and a message that fails validation: an empty vector,
//! rows of unequal length, NaN or ±∞ anywhere, or a vector whose length is
//! not the plant's state or action dimension ([`Message::validate`]).
//!
//! JSON uses the Rust field names; enums are externally tagged in
//! `snake_case`. NaN cannot be written in JSON, so a bridge must not send it.
//!
//! ```json
//! {"episode": 3, "policy_version": 2, "horizon": 30, "mode": "policy", "seed": 7}
//! {"episode": 3, "step": 0, "t_secs": 0.0, "x": [10.0, 0.0]}
//! {"episode": 3, "step": 0, "policy_version": 2, "u": [4.5]}
//! {"version": 2, "controller": {"linear": {"w": [[0.1, 0.0]], "b": [0.0]}}, "u_max": [20.0]}
//! ```
//!
//! Bincode is bincode 1.3's default layout: little endian, fixed-width
//! integers, vectors as a `u64` length then the elements, enums as a `u32`
//! variant index then the fields, `Option` as a `u8` 0/1 then the value,
//! fields in declaration order. For the two messages a bridge handles on
//! every step:
//!
//! ```text
//! StateMsg:  episode u64 | step u32 | t_secs f64 | len(x) u64 | x: len × f64
//! ActionMsg: episode u64 | step u32 | policy_version u64 | len(u) u64 | u: len × f64
//! ```
//!
//! (Python: `struct.unpack_from("<QIQQ", b)` then `len` doubles for an action.)
//!
//! # Episode protocol
//!
//! 1. The learner publishes an [`EpisodeRequest`] `{episode, policy_version,
//!    horizon H, mode, seed}`.
//! 2. The plant resets with `seed` and publishes [`StateMsg`] step 0.
//! 3. The runner answers every state with an [`ActionMsg`] carrying the same
//!    `episode` and `step` and the request's `policy_version`. Other actions
//!    are ignored by the plant.
//! 4. The plant steps and publishes the next state, up to step `H - 1`; then
//!    it publishes a [`RolloutMsg`] with the `H + 1` states, the `H` actions it
//!    actually applied (clipped, or the fallback), the late-step count and
//!    the per-state costs. No state message is sent for step `H`.
//!
//! In lockstep mode the plant waits for each action; in real-time mode it
//! steps on its own clock every `dt` and replaces a late action by the
//! fallback (see [`plant`]). A new request with another episode number
//! preempts a running episode.
//!
//! Nodes declare a liveliness token `pilco/<run>/alive/<node>`
//! ([`declare_alive`]) once they are ready; [`wait_for_alive`] waits for a
//! set of them and a [`LivelinessWatch`] reports them coming and going
//! (one shared Zenoh subscriber per session, see [`liveliness`] for the
//! Zenoh 1.10 quirk this avoids). Seeing a peer's token is also how a
//! process knows that its link to that peer is up.
//!
//! # A bridge in Python (`eclipse-zenoh`)
//!
//! ```python
//! import json, struct, zenoh
//! conf = zenoh.Config()
//! conf.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
//! conf.insert_json5("scouting/multicast/enabled", "false")
//! s = zenoh.open(conf)
//! run = "valve-1"
//!
//! # Publish a state (JSON).
//! s.put(f"pilco/{run}/state",
//!       json.dumps({"episode": 0, "step": 0, "t_secs": 0.0, "x": [10.0, 0.0]}),
//!       encoding=zenoh.Encoding("application/json;pilco/StateMsg/v1"))
//!
//! # Receive actions in either format.
//! def on_action(sample):
//!     mime, _, schema = str(sample.encoding).partition(";")
//!     if schema != "pilco/ActionMsg/v1":
//!         return  # reject: wrong type or version
//!     b = sample.payload.to_bytes()
//!     if mime == "application/json":
//!         a = json.loads(b)
//!         episode, step, u = a["episode"], a["step"], a["u"]
//!     else:  # application/octet-stream: bincode
//!         episode, step, version, n = struct.unpack_from("<QIQQ", b)
//!         u = struct.unpack_from(f"<{n}d", b, 28)
//! sub = s.declare_subscriber(f"pilco/{run}/action", on_action)
//! ```
//!
//! A Rust runner answers in its configured format; start it with JSON if
//! the bridge prefers not to parse bincode.
//!
//! # Rust
//!
//! Binaries flatten `ZenohArgs` into their CLI, call `open_session`,
//! and use `TypedPublisher` / `TypedSubscriber`, which apply each
//! message type's QoS, encoding and validation. Simulators and bridges
//! implement `Plant` and run a `PlantNode`. Zenoh needs a multi-threaded
//! tokio runtime. (All of these come with the `transport` feature.)

// Transport-free: the contract as plain data.
pub mod auth;
pub mod codec;
pub mod error;
pub mod keys;
pub mod messages;
pub mod ownership;
pub mod registry;
pub mod seed;

#[cfg(feature = "schema")]
pub mod schema;

// The transport (Zenoh, tokio).
#[cfg(feature = "transport")]
pub mod cli;
#[cfg(feature = "transport")]
pub mod clock;
#[cfg(feature = "transport")]
pub mod liveliness;
#[cfg(feature = "transport")]
pub mod plant;
#[cfg(feature = "transport")]
pub mod secure;
#[cfg(feature = "transport")]
pub mod session;
#[cfg(feature = "transport")]
mod zenoh_codec;
#[cfg(feature = "transport")]
mod zenoh_keys;

pub use codec::{
    decode_parts, encode_payload, encoding_text, log_rejected, schema_tag, DecodeError,
    DecodeErrorKind, EncodeError, EncodingText, WireFormat,
};
pub use error::BusError;
pub use keys::{Channel, NameError, NodeName, RunKeys, RunName, StudyKeys};
pub use messages::{
    ActionBounds, ActionMsg, ControllerParams, Delivery, Dims, EpisodeMode, EpisodeRequest,
    Message, ModelKind, Phase, PolicyMsg, PredictionMsg, RolloutMsg, StateMsg, StatusMsg, Timing,
    ValidationError, MAX_PREDICTION_STATE_DIM, SCHEMA_VERSION,
};
pub use ownership::{Role, RunNodes, Write, Writer};
pub use registry::{AnyMessage, KnownType, SchemaError};

#[cfg(feature = "transport")]
pub use clock::{Clock, ManualClock, SimClock, WallClock};
#[cfg(feature = "transport")]
pub use codec::{decode, encode, encoding_for};
#[cfg(feature = "transport")]
pub use liveliness::{AliveEvent, LivelinessWatch};
#[cfg(feature = "transport")]
pub use plant::{
    serve_plant, CostFn, Fallback, Plant, PlantArgs, PlantError, PlantNode, PlantNodeBuilder,
    PlantStats, PlantStatsSnapshot, StepOutcome, StepTiming,
};
#[cfg(feature = "transport")]
pub use session::{
    declare_alive, fetch_latest, open_node_session, open_session, wait_for_alive, Auth, Qos,
    SenderArgs, TypedPublisher, TypedSubscriber, ZenohArgs, ZenohMode,
};
#[cfg(feature = "transport")]
pub use zenoh;
