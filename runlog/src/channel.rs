//! A recorded channel as the reader sees it: topic, encodings, schema, and
//! whether it holds a known message type. (The mapping from Zenoh samples to
//! channels, the writing side, is the recorder's `channel` module; the
//! table of metadata keys and message encodings is in the crate
//! documentation.)

use crate::layout::{BINCODE, JSON, META_ZENOH_ENCODING, META_ZENOH_KIND, SCHEMA_ENCODING};
use bus::codec::JSON_MIME;
use bus::{KnownType, WireFormat};

/// A channel of a recorded file, with what the recorder needs to replay or
/// export it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedChannel {
    /// MCAP channel id.
    pub id: u16,
    /// Topic (the key expression for our files).
    pub topic: String,
    /// The channel's `message_encoding`.
    pub message_encoding: String,
    /// Schema name, if the channel has a schema.
    pub schema_name: Option<String>,
    /// Schema encoding, if the channel has a schema.
    pub schema_encoding: Option<String>,
    /// The known message type, from the schema name or the Zenoh encoding.
    pub known: Option<KnownType>,
    /// `zenoh.encoding` metadata, if present.
    pub zenoh_encoding: Option<String>,
    /// Whether the channel holds delete samples.
    pub is_delete: bool,
}

impl RecordedChannel {
    /// Reads the channel record.
    pub fn from_mcap(channel: &mcap::Channel<'_>) -> Self {
        let zenoh_encoding = channel.metadata.get(META_ZENOH_ENCODING).cloned();
        let schema_name = channel.schema.as_ref().map(|s| s.name.clone());
        let schema_encoding = channel.schema.as_ref().map(|s| s.encoding.clone());
        let known = schema_name
            .as_deref()
            .and_then(KnownType::from_schema_name)
            .or_else(|| {
                zenoh_encoding
                    .as_deref()
                    .and_then(|e| KnownType::from_encoding(e).map(|(t, _)| t))
            });
        RecordedChannel {
            id: channel.id,
            topic: channel.topic.clone(),
            message_encoding: channel.message_encoding.clone(),
            schema_name,
            schema_encoding,
            known,
            zenoh_encoding,
            is_delete: channel.metadata.get(META_ZENOH_KIND).map(String::as_str) == Some("delete"),
        }
    }

    /// The Zenoh encoding, as text, to publish this channel's payloads with:
    /// the recorded `zenoh.encoding`, else one rebuilt from
    /// `message_encoding` and the schema for `bincode` and `json` channels.
    /// Other channels (written by another tool, e.g. `cdr` or `protobuf`)
    /// have none; the error says why.
    pub fn encoding(&self) -> Result<String, String> {
        if let Some(e) = &self.zenoh_encoding {
            return Ok(e.clone());
        }
        let format = match self.message_encoding.as_str() {
            BINCODE => WireFormat::Bincode,
            JSON => WireFormat::Json,
            other => {
                return Err(format!(
                    "unknown message encoding `{other}` and no `{META_ZENOH_ENCODING}` metadata"
                ))
            }
        };
        match (self.known, format) {
            (Some(t), f) => Ok(t.encoding_text(f)),
            (None, WireFormat::Json) => Ok(JSON_MIME.to_owned()),
            (None, WireFormat::Bincode) => Err(
                "bincode channel without a known pilco schema and no `zenoh.encoding` metadata"
                    .into(),
            ),
        }
    }

    /// The payload's type and encoding (as text), if the channel holds a
    /// known message type in bincode or JSON.
    pub fn decodable(&self) -> Option<(KnownType, String)> {
        let t = self.known?;
        let encoding = self.encoding().ok()?;
        let (found, _) = KnownType::from_encoding(&encoding)?;
        (found == t).then_some((t, encoding))
    }

    /// Whether the channel's schema record is ours (`jsonschema`).
    pub fn has_json_schema(&self) -> bool {
        self.schema_encoding.as_deref() == Some(SCHEMA_ENCODING)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::sync::Arc;

    fn channel(
        message_encoding: &str,
        schema: Option<&str>,
        zenoh_encoding: Option<&str>,
    ) -> mcap::Channel<'static> {
        let mut metadata = BTreeMap::new();
        if let Some(e) = zenoh_encoding {
            metadata.insert(META_ZENOH_ENCODING.to_owned(), e.to_owned());
        }
        metadata.insert(META_ZENOH_KIND.to_owned(), "put".to_owned());
        mcap::Channel {
            id: 3,
            topic: "pilco/r/state".into(),
            schema: schema.map(|name| {
                Arc::new(mcap::Schema {
                    id: 1,
                    name: name.into(),
                    encoding: SCHEMA_ENCODING.into(),
                    data: Default::default(),
                })
            }),
            message_encoding: message_encoding.into(),
            metadata,
        }
    }

    #[test]
    fn known_channels_are_decodable_by_schema_or_encoding() {
        let recorded = RecordedChannel::from_mcap(&channel(
            BINCODE,
            Some("pilco.StateMsg.v1"),
            Some("application/octet-stream;pilco/StateMsg/v1"),
        ));
        assert_eq!(recorded.known, Some(KnownType::StateMsg));
        assert!(recorded.has_json_schema() && !recorded.is_delete);
        assert_eq!(
            recorded.decodable(),
            Some((
                KnownType::StateMsg,
                "application/octet-stream;pilco/StateMsg/v1".to_owned()
            ))
        );
        // Without the zenoh.encoding metadata: rebuilt from the schema.
        let rebuilt = RecordedChannel::from_mcap(&channel(JSON, Some("pilco.StateMsg.v1"), None));
        assert_eq!(
            rebuilt.encoding(),
            Ok("application/json;pilco/StateMsg/v1".to_owned())
        );
        // Without a schema record: the type from the encoding.
        let by_encoding = RecordedChannel::from_mcap(&channel(
            BINCODE,
            None,
            Some("application/octet-stream;pilco/StateMsg/v1"),
        ));
        assert_eq!(by_encoding.known, Some(KnownType::StateMsg));
        let untagged = RecordedChannel::from_mcap(&channel(JSON, None, None));
        assert_eq!(untagged.encoding(), Ok("application/json".to_owned()));
        assert_eq!(untagged.decodable(), None);
        let foreign = RecordedChannel::from_mcap(&channel("cdr", None, None));
        assert!(foreign.encoding().unwrap_err().contains("cdr"));
    }
}
