//! Wire codec: bincode by default, JSON accepted everywhere, chosen by the
//! Zenoh sample's encoding.
//!
//! The codec needs no transport: an encoding is its text
//! (`<mime>;<schema tag>`, see [`EncodingText`]) and a payload its bytes.
//! With the `transport` feature, `encoding_for`, `encode` and `decode`
//! speak Zenoh's `Encoding`, `ZBytes` and `Sample` (in `zenoh_codec.rs`).
//!
//! | format | encoding string on the sample |
//! |---|---|
//! | bincode 1.3 | `application/octet-stream;pilco/<Type>/v<N>` |
//! | JSON | `application/json;pilco/<Type>/v<N>` (`text/json;…` is accepted too) |
//!
//! `<Type>` is [`Message::TYPE_NAME`] (`EpisodeRequest`, `StateMsg`,
//! `ActionMsg`, `RolloutMsg`, `PolicyMsg`, `StatusMsg`) and `<N>` is
//! [`SCHEMA_VERSION`]. [`decode`] rejects, in this order: delete samples,
//! encodings other than the two above, a missing or malformed schema tag, the
//! wrong message type, the wrong schema version, a payload that does not
//! parse (bincode payloads with trailing bytes included), and finally a
//! message that fails [`Message::validate`].
//!
//! Bincode is bincode 1.3's default layout (`bincode::serialize`): little
//! endian, fixed-width integers, `u64` length prefixes for vectors and
//! strings, `u32` variant indices for enums, `u8` 0/1 for `Option`, fields in
//! declaration order.

use crate::messages::{Dims, Message, ValidationError, SCHEMA_VERSION};
use bincode::Options;
use std::borrow::Cow;
use std::fmt;
use thiserror::Error;

#[cfg(feature = "transport")]
pub use crate::zenoh_codec::{decode, encode, encoding_for};

/// Largest payload the decoder accepts (and the encoder produces), bytes.
pub const MAX_PAYLOAD_BYTES: u64 = 64 * 1024 * 1024;

/// Prefix of every schema tag.
pub const SCHEMA_PREFIX: &str = "pilco/";

/// MIME type of bincode payloads.
pub const BINCODE_MIME: &str = "application/octet-stream";

/// MIME type of JSON payloads (`text/json` is accepted too).
pub const JSON_MIME: &str = "application/json";

/// Serialisation of a payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "transport", derive(clap::ValueEnum))]
pub enum WireFormat {
    /// bincode 1.3, `application/octet-stream` (the default).
    #[default]
    Bincode,
    /// JSON, `application/json`.
    Json,
}

impl WireFormat {
    /// The MIME type of the format: [`BINCODE_MIME`] or [`JSON_MIME`].
    pub const fn mime(self) -> &'static str {
        match self {
            WireFormat::Bincode => BINCODE_MIME,
            WireFormat::Json => JSON_MIME,
        }
    }
}

/// A sample's encoding as text, `<mime>[;<schema tag>]`, e.g.
/// `application/octet-stream;pilco/StateMsg/v1`: a `str` or `String` (as
/// an MCAP log keeps it), or a Zenoh `Encoding` (with the `transport`
/// feature).
pub trait EncodingText {
    /// The encoding's text.
    fn encoding_text(&self) -> Cow<'_, str>;
}

impl EncodingText for str {
    fn encoding_text(&self) -> Cow<'_, str> {
        Cow::Borrowed(self)
    }
}

impl EncodingText for String {
    fn encoding_text(&self) -> Cow<'_, str> {
        Cow::Borrowed(self)
    }
}

impl fmt::Display for WireFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            WireFormat::Bincode => "bincode",
            WireFormat::Json => "JSON",
        })
    }
}

/// A message could not be serialised.
#[derive(Debug, Error)]
#[error("cannot encode {type_name} as {format}: {detail}")]
#[non_exhaustive]
pub struct EncodeError {
    /// Message type.
    pub type_name: &'static str,
    /// Requested format.
    pub format: WireFormat,
    /// The serialiser's message.
    pub detail: String,
}

/// Why a sample was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum DecodeErrorKind {
    /// The sample is a delete, which carries no message.
    #[error("the sample is a delete, not a put")]
    DeleteSample,
    /// The encoding is neither bincode (`application/octet-stream`) nor JSON.
    #[error("unknown encoding `{encoding}` (expected application/octet-stream for bincode or application/json, with a schema tag pilco/<Type>/v<N>)")]
    UnknownEncoding {
        /// The sample's encoding string.
        encoding: String,
    },
    /// The encoding has no schema tag.
    #[error("encoding `{encoding}` has no schema tag (expected `{expected}`)")]
    MissingSchema {
        /// The sample's encoding string.
        encoding: String,
        /// The tag that was expected.
        expected: String,
    },
    /// The schema tag is not of the form `pilco/<Type>/v<N>`.
    #[error("schema tag `{schema}` is not of the form pilco/<Type>/v<N>")]
    BadSchema {
        /// The sample's schema tag.
        schema: String,
    },
    /// The schema tag names another message type.
    #[error("wrong message type: expected {expected}, found {found}")]
    WrongMessageType {
        /// Type the receiver wants.
        expected: &'static str,
        /// Type named by the sample.
        found: String,
    },
    /// The schema tag names another schema version.
    #[error("wrong schema version: expected v{expected}, found v{found}")]
    WrongSchemaVersion {
        /// [`SCHEMA_VERSION`].
        expected: u32,
        /// Version named by the sample.
        found: u32,
    },
    /// The payload does not parse as the message type.
    #[error("malformed {format} payload: {detail}")]
    Malformed {
        /// The payload's format.
        format: WireFormat,
        /// The parser's message.
        detail: String,
    },
    /// The payload parsed but the message is invalid.
    #[error("invalid message: {0}")]
    Invalid(#[from] ValidationError),
}

/// A rejected sample: which key, which message type was expected, and why.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("rejected {expected_type} on `{key}`: {kind}")]
#[non_exhaustive]
pub struct DecodeError {
    /// Key expression of the sample.
    pub key: String,
    /// Message type the receiver expected.
    pub expected_type: &'static str,
    /// The reason.
    pub kind: DecodeErrorKind,
}

/// The schema tag of message type `M`, e.g. `pilco/StateMsg/v1`.
pub fn schema_tag<M: Message>() -> String {
    format!("{SCHEMA_PREFIX}{}/v{SCHEMA_VERSION}", M::TYPE_NAME)
}

/// The encoding of message type `M` in `format` as text, schema tag
/// included, e.g. `application/octet-stream;pilco/StateMsg/v1`.
pub fn encoding_text<M: Message>(format: WireFormat) -> String {
    format!("{};{}", format.mime(), schema_tag::<M>())
}

fn bincode_options() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_little_endian()
        .with_limit(MAX_PAYLOAD_BYTES)
        .reject_trailing_bytes()
}

/// Serialises `msg` in `format` (without validating it).
pub fn encode_payload<M: Message>(msg: &M, format: WireFormat) -> Result<Vec<u8>, EncodeError> {
    let result = match format {
        WireFormat::Bincode => bincode_options().serialize(msg).map_err(|e| e.to_string()),
        WireFormat::Json => serde_json::to_vec(msg).map_err(|e| e.to_string()),
    };
    result.map_err(|detail| EncodeError {
        type_name: M::TYPE_NAME,
        format,
        detail,
    })
}

/// Reads the format and the schema tag's type name and version from an encoding.
pub fn parse_encoding(
    encoding: &(impl EncodingText + ?Sized),
) -> Result<(WireFormat, String, u32), DecodeErrorKind> {
    let text = encoding.encoding_text();
    let (mime, schema) = match text.split_once(';') {
        Some((mime, schema)) => (mime, Some(schema)),
        None => (&*text, None),
    };
    let format = match mime {
        BINCODE_MIME => WireFormat::Bincode,
        JSON_MIME | "text/json" => WireFormat::Json,
        _ => {
            return Err(DecodeErrorKind::UnknownEncoding {
                encoding: text.to_string(),
            })
        }
    };
    let schema = match schema {
        Some(s) if !s.is_empty() => s,
        _ => {
            return Err(DecodeErrorKind::MissingSchema {
                encoding: text.to_string(),
                expected: format!("{SCHEMA_PREFIX}<Type>/v{SCHEMA_VERSION}"),
            })
        }
    };
    let bad = || DecodeErrorKind::BadSchema {
        schema: schema.to_owned(),
    };
    let rest = schema.strip_prefix(SCHEMA_PREFIX).ok_or_else(bad)?;
    let (type_name, version) = rest.split_once('/').ok_or_else(bad)?;
    let version: u32 = version
        .strip_prefix('v')
        .and_then(|v| v.parse().ok())
        .ok_or_else(bad)?;
    if type_name.is_empty() {
        return Err(bad());
    }
    Ok((format, type_name.to_owned(), version))
}

fn decode_kind<M: Message>(
    encoding: &(impl EncodingText + ?Sized),
    payload: &[u8],
    dims: &Dims,
) -> Result<M, DecodeErrorKind> {
    let (format, type_name, version) = parse_encoding(encoding)?;
    if type_name != M::TYPE_NAME {
        return Err(DecodeErrorKind::WrongMessageType {
            expected: M::TYPE_NAME,
            found: type_name,
        });
    }
    if version != SCHEMA_VERSION {
        return Err(DecodeErrorKind::WrongSchemaVersion {
            expected: SCHEMA_VERSION,
            found: version,
        });
    }
    if payload.len() as u64 > MAX_PAYLOAD_BYTES {
        return Err(DecodeErrorKind::Malformed {
            format,
            detail: format!(
                "payload of {} bytes exceeds {MAX_PAYLOAD_BYTES}",
                payload.len()
            ),
        });
    }
    let msg: M = match format {
        WireFormat::Bincode => bincode_options()
            .deserialize(payload)
            .map_err(|e| e.to_string()),
        WireFormat::Json => serde_json::from_slice(payload).map_err(|e| e.to_string()),
    }
    .map_err(|detail| DecodeErrorKind::Malformed { format, detail })?;
    msg.validate(dims)?;
    Ok(msg)
}

/// Decodes and validates a message from its parts (the encoding as text or,
/// with the transport, a Zenoh `Encoding`); `key` only labels errors.
pub fn decode_parts<M: Message>(
    key: &str,
    encoding: &(impl EncodingText + ?Sized),
    payload: &[u8],
    dims: &Dims,
) -> Result<M, DecodeError> {
    decode_kind(encoding, payload, dims).map_err(|kind| DecodeError {
        key: key.to_owned(),
        expected_type: M::TYPE_NAME,
        kind,
    })
}

/// Logs a rejected sample at error level, with its key and reason as fields.
pub fn log_rejected(err: &DecodeError) {
    tracing::error!(
        key = %err.key,
        message_type = err.expected_type,
        reason = %err.kind,
        "rejected message: {err}"
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::StateMsg;

    #[test]
    fn encodings_as_text() {
        assert_eq!(
            encoding_text::<StateMsg>(WireFormat::Bincode),
            "application/octet-stream;pilco/StateMsg/v1"
        );
        assert_eq!(
            encoding_text::<StateMsg>(WireFormat::Json),
            "application/json;pilco/StateMsg/v1"
        );
        for f in [WireFormat::Bincode, WireFormat::Json] {
            assert_eq!(
                parse_encoding(&encoding_text::<StateMsg>(f)),
                Ok((f, "StateMsg".to_owned(), SCHEMA_VERSION))
            );
        }
        assert_eq!(
            parse_encoding("text/json;pilco/ActionMsg/v2"),
            Ok((WireFormat::Json, "ActionMsg".to_owned(), 2))
        );
        assert!(matches!(
            parse_encoding("text/plain;pilco/StateMsg/v1"),
            Err(DecodeErrorKind::UnknownEncoding { .. })
        ));
        assert!(matches!(
            parse_encoding("application/json"),
            Err(DecodeErrorKind::MissingSchema { .. })
        ));
    }

    #[test]
    fn decoding_from_text_parts() {
        let msg = StateMsg {
            episode: 1,
            step: 2,
            t_secs: 0.5,
            x: vec![1.0, -1.0],
        };
        for f in [WireFormat::Bincode, WireFormat::Json] {
            let payload = encode_payload(&msg, f).unwrap();
            let encoding = encoding_text::<StateMsg>(f);
            let back: StateMsg = decode_parts("k", &encoding, &payload, &Dims::ANY).unwrap();
            assert_eq!(back, msg);
            let back: StateMsg =
                decode_parts("k", encoding.as_str(), &payload, &Dims::ANY).unwrap();
            assert_eq!(back, msg);
        }
        let err = decode_parts::<StateMsg>(
            "k",
            "application/octet-stream;pilco/ActionMsg/v1",
            &[],
            &Dims::ANY,
        )
        .unwrap_err();
        assert!(matches!(
            err.kind,
            DecodeErrorKind::WrongMessageType {
                expected: "StateMsg",
                ..
            }
        ));
    }
}
