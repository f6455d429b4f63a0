//! How Zenoh samples map to MCAP channels, and back.
//!
//! One MCAP channel per key expression (per distinct encoding and sample
//! kind on that key: normally exactly one). The channel's topic is the key
//! expression; its metadata keeps what Zenoh said, so replay restores it:
//!
//! | metadata key | value |
//! |---|---|
//! | `zenoh.encoding` | the sample's encoding string, verbatim, e.g. `application/octet-stream;pilco/StateMsg/v1` |
//! | `zenoh.kind` | `put` or `delete` |
//!
//! The channel's `message_encoding` is chosen from the Zenoh encoding:
//!
//! | Zenoh encoding | `message_encoding` | schema |
//! |---|---|---|
//! | `application/octet-stream;pilco/<Type>/v<N>` | `bincode` | `pilco.<Type>.v<N>` if the type is known at the current version |
//! | `application/json` or `text/json`, any or no schema tag | `json` | as above |
//! | anything else (`zenoh/bytes`, `text/plain`, octet-stream without a pilco tag, ...) | the Zenoh encoding string verbatim | none: raw bytes |
//!
//! A delete sample has an empty payload. `log_time` is the receive time and
//! `publish_time` the Zenoh timestamp of the sample if it had one (else the
//! receive time), both in nanoseconds since the UNIX epoch; `sequence`
//! counts the channel's messages from 0.
//!
//! This module is the writing side ([`channel_spec`]); the names and the
//! reading side ([`RecordedChannel`]) are `runlog`'s, re-exported here.

use bus::{KnownType, WireFormat};
use std::collections::BTreeMap;
use zenoh::bytes::Encoding;
use zenoh::sample::SampleKind;

pub use runlog::channel::RecordedChannel;
pub use runlog::layout::{BINCODE, JSON, META_ZENOH_ENCODING, META_ZENOH_KIND};

/// The MCAP channel a sample belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelSpec {
    /// The key expression.
    pub topic: String,
    /// `bincode`, `json` or the raw Zenoh encoding string.
    pub message_encoding: String,
    /// The known message type, which gets a schema record.
    pub known: Option<KnownType>,
    /// The channel metadata (see the module documentation).
    pub metadata: BTreeMap<String, String>,
}

fn mime_of(encoding: &str) -> &str {
    encoding.split_once(';').map_or(encoding, |(mime, _)| mime)
}

fn kind_str(kind: SampleKind) -> &'static str {
    match kind {
        SampleKind::Put => "put",
        SampleKind::Delete => "delete",
    }
}

/// The channel of a sample on `key` with `encoding` and `kind`.
pub fn channel_spec(key: &str, encoding: &Encoding, kind: SampleKind) -> ChannelSpec {
    let text = encoding.to_string();
    let known = KnownType::from_encoding(encoding);
    let message_encoding = match (known, mime_of(&text)) {
        (Some((_, WireFormat::Bincode)), _) => BINCODE.to_owned(),
        (Some((_, WireFormat::Json)), _) | (None, "application/json" | "text/json") => {
            JSON.to_owned()
        }
        (None, "application/octet-stream") if is_pilco_tagged(&text) => BINCODE.to_owned(),
        (None, _) => text.clone(),
    };
    let mut metadata = BTreeMap::new();
    metadata.insert(META_ZENOH_ENCODING.to_owned(), text);
    metadata.insert(META_ZENOH_KIND.to_owned(), kind_str(kind).to_owned());
    ChannelSpec {
        topic: key.to_owned(),
        message_encoding,
        known: known.map(|(t, _)| t),
        metadata,
    }
}

/// A `pilco/<Type>/v<N>` tag of another version or an unknown type is still
/// bincode by the bus contract.
fn is_pilco_tagged(encoding: &str) -> bool {
    encoding
        .split_once(';')
        .is_some_and(|(_, tag)| tag.starts_with(bus::codec::SCHEMA_PREFIX))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mapping_of_encodings() {
        let state = KnownType::StateMsg;
        let s = channel_spec(
            "pilco/r/state",
            &state.encoding(WireFormat::Bincode),
            SampleKind::Put,
        );
        assert_eq!(s.message_encoding, "bincode");
        assert_eq!(s.known, Some(state));
        assert_eq!(
            s.metadata[META_ZENOH_ENCODING],
            "application/octet-stream;pilco/StateMsg/v1"
        );
        assert_eq!(s.metadata[META_ZENOH_KIND], "put");
        let j = channel_spec(
            "pilco/r/state",
            &state.encoding(WireFormat::Json),
            SampleKind::Put,
        );
        assert_eq!(j.message_encoding, "json");
        assert_eq!(j.known, Some(state));
        let plain = channel_spec("x/y", &Encoding::TEXT_PLAIN, SampleKind::Put);
        assert_eq!(plain.message_encoding, "text/plain");
        assert_eq!(plain.known, None);
        let json_untagged = channel_spec("x/y", &Encoding::APPLICATION_JSON, SampleKind::Put);
        assert_eq!(json_untagged.message_encoding, "json");
        let v2 = Encoding::from("application/octet-stream;pilco/StateMsg/v2");
        let future = channel_spec("pilco/r/state", &v2, SampleKind::Delete);
        assert_eq!(future.message_encoding, "bincode");
        assert_eq!(future.known, None);
        assert_eq!(future.metadata[META_ZENOH_KIND], "delete");
        let bytes = channel_spec("x", &Encoding::APPLICATION_OCTET_STREAM, SampleKind::Put);
        assert_eq!(bytes.message_encoding, "application/octet-stream");
    }
}
