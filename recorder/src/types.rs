//! The message types of the bus as the recorder knows them: names, JSON
//! Schemas derived from their serde shape, and decoding of recorded payloads.
//!
//! The registry of wire types is [`bus::registry`] ([`KnownType`],
//! [`AnyMessage`]); the JSON Schemas (and the traced serde shapes the CSV
//! export flattens by) are [`bus::schema`]; the schema records' encoding is
//! part of the log layout ([`runlog::layout`]). This module re-exports them
//! under their old paths.

pub use bus::registry::{AnyMessage, KnownType};
pub use bus::schema::{shape, Container, Shape, Ty, Variant};
pub use runlog::SCHEMA_ENCODING;
