//! The codec on Zenoh (the `transport` feature): encodings as Zenoh
//! `Encoding`s, payloads as `ZBytes`, decoding of `Sample`s. Re-exported by
//! [`crate::codec`].

use crate::codec::{
    decode_parts, encode_payload, schema_tag, DecodeError, DecodeErrorKind, EncodeError,
    EncodingText, WireFormat,
};
use crate::messages::{Dims, Message};
use crate::registry::{with_type, KnownType};
use std::borrow::Cow;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::sample::{Sample, SampleKind};

impl EncodingText for Encoding {
    fn encoding_text(&self) -> Cow<'_, str> {
        Cow::Owned(self.to_string())
    }
}

/// The Zenoh encoding of message type `M` in `format`, schema tag included
/// (the same text as [`crate::codec::encoding_text`]).
pub fn encoding_for<M: Message>(format: WireFormat) -> Encoding {
    let base = match format {
        WireFormat::Bincode => Encoding::APPLICATION_OCTET_STREAM,
        WireFormat::Json => Encoding::APPLICATION_JSON,
    };
    base.with_schema(schema_tag::<M>())
}

impl KnownType {
    /// The Zenoh encoding of this type in `format`.
    pub fn encoding(self, format: WireFormat) -> Encoding {
        with_type!(self, M => encoding_for::<M>(format))
    }
}

/// Serialises `msg` in `format` and returns the payload with its encoding,
/// ready for `session.put(key, payload).encoding(encoding)` or a query reply.
pub fn encode<M: Message>(msg: &M, format: WireFormat) -> Result<(ZBytes, Encoding), EncodeError> {
    Ok((
        ZBytes::from(encode_payload(msg, format)?),
        encoding_for::<M>(format),
    ))
}

/// Decodes and validates the message of a Zenoh sample.
pub fn decode<M: Message>(sample: &Sample, dims: &Dims) -> Result<M, DecodeError> {
    let key = sample.key_expr().as_str();
    if sample.kind() == SampleKind::Delete {
        return Err(DecodeError {
            key: key.to_owned(),
            expected_type: M::TYPE_NAME,
            kind: DecodeErrorKind::DeleteSample,
        });
    }
    let payload = sample.payload().to_bytes();
    decode_parts(key, sample.encoding(), &payload, dims)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::encoding_text;
    use crate::messages::{ActionMsg, EpisodeRequest, PolicyMsg, RolloutMsg, StateMsg, StatusMsg};

    fn same_on_the_wire<M: Message>() {
        for f in [WireFormat::Bincode, WireFormat::Json] {
            let text = encoding_text::<M>(f);
            let zenoh = encoding_for::<M>(f);
            assert_eq!(zenoh.to_string(), text);
            // What a log keeps as text is what was sent.
            assert_eq!(Encoding::from(text.as_str()), zenoh);
        }
    }

    #[test]
    fn text_and_zenoh_encodings_agree() {
        same_on_the_wire::<EpisodeRequest>();
        same_on_the_wire::<StateMsg>();
        same_on_the_wire::<ActionMsg>();
        same_on_the_wire::<RolloutMsg>();
        same_on_the_wire::<PolicyMsg>();
        same_on_the_wire::<StatusMsg>();
    }
}
