//! The registry of wire types: every message type of the protocol, by name,
//! schema name and encoding, and decoding of any of them.
//!
//! [`KnownType`] names the seven message types at [`SCHEMA_VERSION`];
//! [`AnyMessage`] holds a decoded message of any of them. A log reader, a
//! recorder or a bridge that sees a payload with its encoding text finds
//! the type and decodes it here, without a transport. Names:
//!
//! | what | example |
//! |---|---|
//! | type name ([`Message::TYPE_NAME`]) | `StateMsg` |
//! | schema tag in an encoding | `pilco/StateMsg/v1` |
//! | encoding ([`KnownType::encoding_text`]) | `application/octet-stream;pilco/StateMsg/v1` |
//! | MCAP schema name ([`KnownType::schema_name`]) | `pilco.StateMsg.v1` |
//!
//! With the `transport` feature a type also gives its Zenoh encoding
//! (`KnownType::encoding`) and QoS (`KnownType::qos`); with the `schema`
//! feature its JSON Schema (`KnownType::json_schema`, see `bus::schema`).

use crate::codec::{
    decode_parts, encoding_text, parse_encoding, DecodeError, EncodingText, WireFormat,
};
use crate::messages::{
    ActionMsg, Delivery, Dims, EpisodeRequest, Message, PolicyMsg, PredictionMsg, RolloutMsg,
    StateMsg, StatusMsg, SCHEMA_VERSION,
};
use serde_json::Value;
use std::fmt;
use thiserror::Error;

/// A message type of the bus protocol (at [`SCHEMA_VERSION`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum KnownType {
    /// [`EpisodeRequest`].
    EpisodeRequest,
    /// [`StateMsg`].
    StateMsg,
    /// [`ActionMsg`].
    ActionMsg,
    /// [`RolloutMsg`].
    RolloutMsg,
    /// [`PolicyMsg`].
    PolicyMsg,
    /// [`StatusMsg`].
    StatusMsg,
    /// [`PredictionMsg`].
    PredictionMsg,
}

/// Runs `$body` with `$m` bound to the Rust type of `$kt`.
macro_rules! with_type {
    ($kt:expr, $m:ident => $body:expr) => {
        match $kt {
            KnownType::EpisodeRequest => {
                type $m = $crate::messages::EpisodeRequest;
                $body
            }
            KnownType::StateMsg => {
                type $m = $crate::messages::StateMsg;
                $body
            }
            KnownType::ActionMsg => {
                type $m = $crate::messages::ActionMsg;
                $body
            }
            KnownType::RolloutMsg => {
                type $m = $crate::messages::RolloutMsg;
                $body
            }
            KnownType::PolicyMsg => {
                type $m = $crate::messages::PolicyMsg;
                $body
            }
            KnownType::StatusMsg => {
                type $m = $crate::messages::StatusMsg;
                $body
            }
            KnownType::PredictionMsg => {
                type $m = $crate::messages::PredictionMsg;
                $body
            }
        }
    };
}

// For the transport's and the schema's per-type code.
#[cfg(any(feature = "transport", feature = "schema"))]
pub(crate) use with_type;

impl KnownType {
    /// Every known type.
    pub const ALL: [KnownType; 7] = [
        KnownType::EpisodeRequest,
        KnownType::StateMsg,
        KnownType::ActionMsg,
        KnownType::RolloutMsg,
        KnownType::PolicyMsg,
        KnownType::StatusMsg,
        KnownType::PredictionMsg,
    ];

    /// The bus type name, e.g. `StateMsg` ([`Message::TYPE_NAME`]).
    pub fn type_name(self) -> &'static str {
        with_type!(self, M => M::TYPE_NAME)
    }

    /// The type with bus name `name`.
    pub fn from_type_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.type_name() == name)
    }

    /// The MCAP schema name, e.g. `pilco.StateMsg.v1`.
    pub fn schema_name(self) -> String {
        format!("pilco.{}.v{SCHEMA_VERSION}", self.type_name())
    }

    /// The type whose MCAP schema name is `name`.
    pub fn from_schema_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.schema_name() == name)
    }

    /// The type and format named by an encoding
    /// (`application/octet-stream;pilco/<Type>/v1` or `application/json;...`,
    /// as text or a Zenoh `Encoding`), if it is a known type at the current
    /// schema version.
    pub fn from_encoding(encoding: &(impl EncodingText + ?Sized)) -> Option<(Self, WireFormat)> {
        let (format, type_name, version) = parse_encoding(encoding).ok()?;
        if version != SCHEMA_VERSION {
            return None;
        }
        Some((Self::from_type_name(&type_name)?, format))
    }

    /// The encoding of this type in `format`, as text
    /// ([`crate::codec::encoding_text`]).
    pub fn encoding_text(self, format: WireFormat) -> String {
        with_type!(self, M => encoding_text::<M>(format))
    }

    /// The delivery the bus publishes this type with ([`Message::DELIVERY`]).
    pub fn delivery(self) -> Delivery {
        with_type!(self, M => M::DELIVERY)
    }

    /// Decodes and validates (with unknown dimensions) a recorded payload;
    /// `key` only labels errors.
    pub fn decode(
        self,
        key: &str,
        encoding: &(impl EncodingText + ?Sized),
        payload: &[u8],
    ) -> Result<AnyMessage, DecodeError> {
        self.decode_checked(key, encoding, payload, &Dims::ANY)
    }

    /// [`KnownType::decode`], validating against `dims` as a live
    /// subscriber does ([`crate::Message::validate`]).
    pub fn decode_checked(
        self,
        key: &str,
        encoding: &(impl EncodingText + ?Sized),
        payload: &[u8],
        dims: &Dims,
    ) -> Result<AnyMessage, DecodeError> {
        with_type!(self, M => decode_parts::<M>(key, encoding, payload, dims).map(AnyMessage::from))
    }
}

impl fmt::Display for KnownType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.type_name())
    }
}

/// A JSON Schema could not be derived from a message type (see `bus::schema`).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("cannot derive the JSON schema of {type_name}: {reason}")]
#[non_exhaustive]
pub struct SchemaError {
    /// The message type.
    pub type_name: &'static str,
    /// What went wrong.
    pub reason: String,
}

impl SchemaError {
    /// The error for `type_name`.
    pub fn new(type_name: &'static str, reason: impl Into<String>) -> Self {
        SchemaError {
            type_name,
            reason: reason.into(),
        }
    }
}

/// A decoded message of any known type.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum AnyMessage {
    /// `episode`.
    EpisodeRequest(EpisodeRequest),
    /// `state`.
    StateMsg(StateMsg),
    /// `action`.
    ActionMsg(ActionMsg),
    /// `rollout`.
    RolloutMsg(RolloutMsg),
    /// `policy`.
    PolicyMsg(PolicyMsg),
    /// `status/<node>`.
    StatusMsg(StatusMsg),
    /// `prediction`.
    PredictionMsg(PredictionMsg),
}

macro_rules! any_from {
    ($($t:ident),*) => {
        $(impl From<$t> for AnyMessage {
            fn from(m: $t) -> Self {
                AnyMessage::$t(m)
            }
        })*

        impl AnyMessage {
            /// The message's type.
            pub fn known_type(&self) -> KnownType {
                match self {
                    $(AnyMessage::$t(_) => KnownType::$t,)*
                }
            }

            /// The message as JSON text, fields in declaration order.
            pub fn to_json_vec(&self) -> Result<Vec<u8>, serde_json::Error> {
                match self {
                    $(AnyMessage::$t(m) => serde_json::to_vec(m),)*
                }
            }

            /// The message as a JSON value (object keys sorted).
            pub fn to_json_value(&self) -> Result<Value, serde_json::Error> {
                match self {
                    $(AnyMessage::$t(m) => serde_json::to_value(m),)*
                }
            }
        }
    };
}
any_from!(
    EpisodeRequest,
    StateMsg,
    ActionMsg,
    RolloutMsg,
    PolicyMsg,
    StatusMsg,
    PredictionMsg
);

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::messages::{ActionBounds, ControllerParams, EpisodeMode, Phase, Timing};

    pub(crate) fn samples() -> Vec<AnyMessage> {
        vec![
            EpisodeRequest {
                episode: 3,
                policy_version: 2,
                horizon: 30,
                mode: EpisodeMode::Policy,
                seed: 7,
            }
            .into(),
            StateMsg {
                episode: 3,
                step: 0,
                t_secs: 0.0,
                x: vec![10.0, 0.0],
            }
            .into(),
            ActionMsg {
                episode: 3,
                step: 0,
                policy_version: 2,
                u: vec![4.5],
            }
            .into(),
            RolloutMsg {
                episode: 3,
                policy_version: 2,
                states: vec![vec![1.0, 2.0], vec![3.0, 4.0]],
                actions_applied: vec![vec![0.5]],
                late_steps: 0,
                step_costs: vec![0.9, 0.8],
                cost: 1.7,
            }
            .into(),
            PolicyMsg {
                version: 2,
                controller: ControllerParams::Rbf {
                    centres: vec![vec![0.0, 1.0]],
                    weights: vec![vec![0.3]],
                    log_lengthscales: vec![vec![0.0, 0.1]],
                },
                u_max: vec![20.0],
            }
            .into(),
            PolicyMsg {
                version: 0,
                controller: ControllerParams::Random {
                    bounds: ActionBounds::symmetric(&[1.0]),
                },
                u_max: vec![1.0],
            }
            .into(),
            StatusMsg {
                node: "learner".into(),
                phase: Phase::Training,
                episode: Some(3),
                iteration: None,
                predicted_j: Some(12.5),
                nlml: None,
                elapsed_secs: 4.0,
                timings: vec![Timing {
                    label: "train".into(),
                    secs: 1.5,
                }],
                message: "hello".into(),
            }
            .into(),
            crate::messages::PredictionMsg {
                policy_version: 2,
                episode: 3,
                model: crate::messages::ModelKind::Sparse,
                inducing: Some(40),
                transitions: 45,
                predicted_j: 3.25,
                nlml: -12.5,
                means: vec![vec![10.0, 0.0], vec![20.0, 1.5]],
                covariances: vec![vec![0.04, 0.0, 0.0, 1.0], vec![0.5, 0.1, 0.1, 2.0]],
            }
            .into(),
        ]
    }

    #[test]
    fn names_and_text_encodings_round_trip() {
        for t in KnownType::ALL {
            assert_eq!(KnownType::from_schema_name(&t.schema_name()), Some(t));
            assert_eq!(KnownType::from_type_name(t.type_name()), Some(t));
            for f in [WireFormat::Bincode, WireFormat::Json] {
                assert_eq!(KnownType::from_encoding(&t.encoding_text(f)), Some((t, f)));
            }
        }
        assert_eq!(KnownType::StateMsg.schema_name(), "pilco.StateMsg.v1");
        assert_eq!(
            KnownType::from_encoding("application/json;pilco/StateMsg/v2"),
            None
        );
        assert_eq!(KnownType::StateMsg.delivery(), Delivery::Interactive);
        assert_eq!(KnownType::StatusMsg.delivery(), Delivery::BestEffort);
        assert_eq!(KnownType::RolloutMsg.delivery(), Delivery::Reliable);
        assert_eq!(KnownType::PredictionMsg.delivery(), Delivery::Reliable);
    }

    #[cfg(feature = "transport")]
    #[test]
    fn names_and_encodings_round_trip() {
        for t in KnownType::ALL {
            assert_eq!(KnownType::from_schema_name(&t.schema_name()), Some(t));
            assert_eq!(KnownType::from_type_name(t.type_name()), Some(t));
            for f in [WireFormat::Bincode, WireFormat::Json] {
                assert_eq!(KnownType::from_encoding(&t.encoding(f)), Some((t, f)));
            }
        }
        assert_eq!(KnownType::StateMsg.schema_name(), "pilco.StateMsg.v1");
        assert_eq!(
            KnownType::from_encoding(&zenoh::bytes::Encoding::from(
                "application/json;pilco/StateMsg/v2"
            )),
            None
        );
    }

    #[test]
    fn decode_accepts_both_formats() {
        for m in samples() {
            let t = m.known_type();
            for f in [WireFormat::Bincode, WireFormat::Json] {
                let payload = with_type!(t, M => {
                    let typed: M = serde_json::from_value(m.to_json_value().unwrap()).unwrap();
                    crate::codec::encode_payload(&typed, f).unwrap()
                });
                let back = t.decode("k", &t.encoding_text(f), &payload).unwrap();
                assert_eq!(back, m);
            }
        }
    }
}
