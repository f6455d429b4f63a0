//! Codec contract: round trips in both formats for every message, and every
//! rejection reason named in the error text together with the key.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::zenoh::bytes::Encoding;
use bus::zenoh::key_expr::KeyExpr;
use bus::zenoh::sample::{Sample, SampleBuilder};
use bus::{
    decode, encode, encode_payload, encoding_for, schema_tag, ActionBounds, ActionMsg,
    ControllerParams, DecodeError, DecodeErrorKind, Dims, EpisodeMode, EpisodeRequest, Message,
    Phase, PolicyMsg, RolloutMsg, StateMsg, StatusMsg, Timing, ValidationError, WireFormat,
    SCHEMA_VERSION,
};

const KEY: &str = "pilco/codec-test/x";
const DIMS: Dims = Dims::new(2, 1);

fn sample(encoding: Encoding, payload: Vec<u8>) -> Sample {
    let key = KeyExpr::try_from(KEY.to_owned()).unwrap();
    SampleBuilder::put(key, payload).encoding(encoding).into()
}

fn try_decode<M: Message>(encoding: Encoding, payload: Vec<u8>) -> Result<M, DecodeError> {
    decode::<M>(&sample(encoding, payload), &DIMS)
}

fn round_trip<M: Message + PartialEq>(msg: &M) {
    for (format, mime) in [
        (WireFormat::Bincode, "application/octet-stream"),
        (WireFormat::Json, "application/json"),
    ] {
        let (payload, encoding) = encode(msg, format).unwrap();
        assert_eq!(
            encoding.to_string(),
            format!("{mime};pilco/{}/v{SCHEMA_VERSION}", M::TYPE_NAME)
        );
        let sample: Sample = SampleBuilder::put(KeyExpr::try_from(KEY).unwrap(), payload)
            .encoding(encoding)
            .into();
        let back: M = decode(&sample, &DIMS).unwrap_or_else(|e| panic!("{format}: {e}"));
        assert_eq!(&back, msg, "{format} round trip of {}", M::TYPE_NAME);
    }
}

// Awkward floats: JSON must round-trip them bit for bit (float_roundtrip).
const AWKWARD: [f64; 4] = [0.1, 1.0 / 3.0, -2.5e-300, 1.797e308];

fn episode() -> EpisodeRequest {
    EpisodeRequest {
        episode: u64::MAX,
        policy_version: 2,
        horizon: 30,
        mode: EpisodeMode::Policy,
        seed: 0xdead_beef,
    }
}

fn state() -> StateMsg {
    StateMsg {
        episode: 3,
        step: 29,
        t_secs: 14.5,
        x: vec![AWKWARD[0], AWKWARD[1]],
    }
}

fn action() -> ActionMsg {
    ActionMsg {
        episode: 3,
        step: 29,
        policy_version: 7,
        u: vec![AWKWARD[2]],
    }
}

fn rollout() -> RolloutMsg {
    RolloutMsg {
        episode: 3,
        policy_version: 7,
        states: vec![
            vec![0.0, 1.0],
            AWKWARD[..2].to_vec(),
            vec![AWKWARD[3], -0.0],
        ],
        actions_applied: vec![vec![0.5], vec![-1.0]],
        late_steps: 1,
        step_costs: vec![0.9, 0.5, AWKWARD[1]],
        cost: 0.9 + 0.5 + AWKWARD[1],
    }
}

fn policies() -> Vec<PolicyMsg> {
    vec![
        PolicyMsg {
            version: 4,
            controller: ControllerParams::Rbf {
                centres: vec![vec![0.0, 0.1], vec![AWKWARD[1], 2.0]],
                weights: vec![vec![0.3], vec![-0.7]],
                log_lengthscales: vec![vec![-0.5, AWKWARD[0]]],
            },
            u_max: vec![20.0],
        },
        PolicyMsg {
            version: 5,
            controller: ControllerParams::Linear {
                w: vec![vec![0.1, -0.2]],
                b: vec![AWKWARD[2]],
            },
            u_max: vec![0.3],
        },
        PolicyMsg {
            version: 0,
            controller: ControllerParams::Random {
                bounds: ActionBounds::symmetric(&[20.0]),
            },
            u_max: vec![20.0],
        },
    ]
}

fn statuses() -> Vec<StatusMsg> {
    vec![
        StatusMsg {
            node: "learner".into(),
            phase: Phase::Optimising,
            episode: Some(4),
            iteration: Some(2),
            predicted_j: Some(AWKWARD[1]),
            nlml: Some(-123.25),
            elapsed_secs: 61.5,
            timings: vec![Timing {
                label: "train".into(),
                secs: 3.25,
            }],
            message: "line search ✓".into(),
        },
        StatusMsg {
            node: "sim-valve".into(),
            phase: Phase::Idle,
            episode: None,
            iteration: None,
            predicted_j: None,
            nlml: None,
            elapsed_secs: 0.0,
            timings: vec![],
            message: String::new(),
        },
    ]
}

#[test]
fn round_trip_every_message_in_both_formats() {
    round_trip(&episode());
    round_trip(&EpisodeRequest {
        mode: EpisodeMode::Random,
        ..episode()
    });
    round_trip(&state());
    round_trip(&action());
    round_trip(&rollout());
    for p in policies() {
        round_trip(&p);
    }
    for s in statuses() {
        round_trip(&s);
    }
}

#[test]
fn schema_tags_name_type_and_version() {
    assert_eq!(schema_tag::<EpisodeRequest>(), "pilco/EpisodeRequest/v1");
    assert_eq!(schema_tag::<StateMsg>(), "pilco/StateMsg/v1");
    assert_eq!(schema_tag::<ActionMsg>(), "pilco/ActionMsg/v1");
    assert_eq!(schema_tag::<RolloutMsg>(), "pilco/RolloutMsg/v1");
    assert_eq!(schema_tag::<PolicyMsg>(), "pilco/PolicyMsg/v1");
    assert_eq!(schema_tag::<StatusMsg>(), "pilco/StatusMsg/v1");
    assert_eq!(
        encoding_for::<StateMsg>(WireFormat::Bincode),
        Encoding::APPLICATION_OCTET_STREAM.with_schema("pilco/StateMsg/v1")
    );
    assert_eq!(
        encoding_for::<StateMsg>(WireFormat::Json),
        Encoding::from("application/json;pilco/StateMsg/v1")
    );
}

/// The byte layout the crate docs promise to bridges.
#[test]
fn bincode_layout_is_the_documented_one() {
    let msg = ActionMsg {
        episode: 3,
        step: 5,
        policy_version: 2,
        u: vec![1.5, -0.25],
    };
    let mut expected = Vec::new();
    expected.extend_from_slice(&3u64.to_le_bytes());
    expected.extend_from_slice(&5u32.to_le_bytes());
    expected.extend_from_slice(&2u64.to_le_bytes());
    expected.extend_from_slice(&2u64.to_le_bytes());
    expected.extend_from_slice(&1.5f64.to_le_bytes());
    expected.extend_from_slice(&(-0.25f64).to_le_bytes());
    assert_eq!(encode_payload(&msg, WireFormat::Bincode).unwrap(), expected);
    // Identical to plain `bincode::serialize`.
    assert_eq!(bincode::serialize(&msg).unwrap(), expected);

    let state = StateMsg {
        episode: 1,
        step: 0,
        t_secs: 0.5,
        x: vec![10.0],
    };
    let mut expected = Vec::new();
    expected.extend_from_slice(&1u64.to_le_bytes());
    expected.extend_from_slice(&0u32.to_le_bytes());
    expected.extend_from_slice(&0.5f64.to_le_bytes());
    expected.extend_from_slice(&1u64.to_le_bytes());
    expected.extend_from_slice(&10.0f64.to_le_bytes());
    assert_eq!(
        encode_payload(&state, WireFormat::Bincode).unwrap(),
        expected
    );
}

/// The JSON shapes the crate docs show, as a bridge in another language writes them.
#[test]
fn hand_written_json_is_accepted() {
    let enc = |t: &str| Encoding::from(format!("application/json;pilco/{t}/v1"));
    let req: EpisodeRequest = try_decode(
        enc("EpisodeRequest"),
        br#"{"episode": 3, "policy_version": 2, "horizon": 30, "mode": "policy", "seed": 7}"#
            .to_vec(),
    )
    .unwrap();
    assert_eq!(req.mode, EpisodeMode::Policy);
    let state: StateMsg = try_decode(
        enc("StateMsg"),
        br#"{"episode": 3, "step": 0, "t_secs": 0.0, "x": [10.0, 0.0]}"#.to_vec(),
    )
    .unwrap();
    assert_eq!(state.x, vec![10.0, 0.0]);
    let action: ActionMsg = try_decode(
        enc("ActionMsg"),
        br#"{"episode": 3, "step": 0, "policy_version": 2, "u": [4.5]}"#.to_vec(),
    )
    .unwrap();
    assert_eq!(action.u, vec![4.5]);
    let policy: PolicyMsg = try_decode(
        enc("PolicyMsg"),
        br#"{"version": 2, "controller": {"linear": {"w": [[0.1, 0.0]], "b": [0.0]}}, "u_max": [20.0]}"#
            .to_vec(),
    )
    .unwrap();
    assert!(matches!(policy.controller, ControllerParams::Linear { .. }));
    // Optional status fields may be left out.
    let status: StatusMsg = try_decode(
        enc("StatusMsg"),
        br#"{"node": "bridge", "phase": "rollout", "elapsed_secs": 1.0}"#.to_vec(),
    )
    .unwrap();
    assert_eq!(status.episode, None);
    // text/json is accepted as JSON too.
    let _: ActionMsg = try_decode(
        Encoding::from("text/json;pilco/ActionMsg/v1"),
        br#"{"episode": 3, "step": 0, "policy_version": 2, "u": [4.5]}"#.to_vec(),
    )
    .unwrap();
}

#[test]
fn json_field_names_are_stable() {
    let json = String::from_utf8(encode_payload(&episode(), WireFormat::Json).unwrap()).unwrap();
    assert_eq!(
        json,
        r#"{"episode":18446744073709551615,"policy_version":2,"horizon":30,"mode":"policy","seed":3735928559}"#
    );
    let json =
        String::from_utf8(encode_payload(&policies()[1], WireFormat::Json).unwrap()).unwrap();
    assert_eq!(
        json,
        r#"{"version":5,"controller":{"linear":{"w":[[0.1,-0.2]],"b":[-2.5e-300]}},"u_max":[0.3]}"#
    );
}

fn bincode_enc<M: Message>() -> Encoding {
    encoding_for::<M>(WireFormat::Bincode)
}

fn assert_rejected<M: Message>(
    result: Result<M, DecodeError>,
    kind: impl Fn(&DecodeErrorKind) -> bool,
    text: &str,
) {
    let err = result.expect_err("the sample should be rejected");
    assert!(kind(&err.kind), "unexpected kind: {err:?}");
    let shown = err.to_string();
    assert!(
        shown.starts_with(&format!("rejected {} on `{KEY}`: ", M::TYPE_NAME)),
        "{shown}"
    );
    assert!(shown.contains(text), "`{shown}` should contain `{text}`");
}

#[test]
fn rejects_malformed_payloads() {
    let good = encode_payload(&action(), WireFormat::Bincode).unwrap();
    let truncated = good[..good.len() - 3].to_vec();
    assert_rejected(
        try_decode::<ActionMsg>(bincode_enc::<ActionMsg>(), truncated),
        |k| {
            matches!(
                k,
                DecodeErrorKind::Malformed {
                    format: WireFormat::Bincode,
                    ..
                }
            )
        },
        "malformed bincode payload",
    );
    let mut trailing = good.clone();
    trailing.push(0);
    assert_rejected(
        try_decode::<ActionMsg>(bincode_enc::<ActionMsg>(), trailing),
        |k| matches!(k, DecodeErrorKind::Malformed { .. }),
        "malformed bincode payload",
    );
    // A huge length prefix must fail cleanly, not allocate.
    let mut huge = Vec::new();
    huge.extend_from_slice(&0u64.to_le_bytes());
    huge.extend_from_slice(&0u32.to_le_bytes());
    huge.extend_from_slice(&0u64.to_le_bytes());
    huge.extend_from_slice(&u64::MAX.to_le_bytes());
    assert_rejected(
        try_decode::<ActionMsg>(bincode_enc::<ActionMsg>(), huge),
        |k| matches!(k, DecodeErrorKind::Malformed { .. }),
        "malformed bincode payload",
    );
    let json = encoding_for::<ActionMsg>(WireFormat::Json);
    assert_rejected(
        try_decode::<ActionMsg>(json.clone(), br#"{"episode": 1"#.to_vec()),
        |k| {
            matches!(
                k,
                DecodeErrorKind::Malformed {
                    format: WireFormat::Json,
                    ..
                }
            )
        },
        "malformed JSON payload",
    );
    assert_rejected(
        try_decode::<ActionMsg>(
            json.clone(),
            br#"{"episode": 1, "step": 0, "u": [1.0]}"#.to_vec(),
        ),
        |k| matches!(k, DecodeErrorKind::Malformed { .. }),
        "missing field `policy_version`",
    );
    // JSON has no NaN: serde writes it as null, which does not parse as f64.
    let nan = ActionMsg {
        u: vec![f64::NAN],
        ..action()
    };
    let payload = encode_payload(&nan, WireFormat::Json).unwrap();
    assert_rejected(
        try_decode::<ActionMsg>(json.clone(), payload),
        |k| matches!(k, DecodeErrorKind::Malformed { .. }),
        "malformed JSON payload",
    );
    assert_rejected(
        try_decode::<ActionMsg>(
            json,
            br#"{"episode": 1, "step": 0, "policy_version": 0, "u": [1e999]}"#.to_vec(),
        ),
        |k| matches!(k, DecodeErrorKind::Malformed { .. }),
        "malformed JSON payload",
    );
}

#[test]
fn rejects_wrong_message_type() {
    // A state payload tagged as a state, read by an action subscriber.
    let payload = encode_payload(&state(), WireFormat::Bincode).unwrap();
    assert_rejected(
        try_decode::<ActionMsg>(bincode_enc::<StateMsg>(), payload),
        |k| {
            matches!(k, DecodeErrorKind::WrongMessageType { expected: "ActionMsg", found }
                if found == "StateMsg")
        },
        "wrong message type: expected ActionMsg, found StateMsg",
    );
}

#[test]
fn rejects_wrong_schema_version() {
    let payload = encode_payload(&action(), WireFormat::Bincode).unwrap();
    let v2 = Encoding::APPLICATION_OCTET_STREAM.with_schema("pilco/ActionMsg/v2");
    assert_rejected(
        try_decode::<ActionMsg>(v2, payload.clone()),
        |k| {
            matches!(
                k,
                DecodeErrorKind::WrongSchemaVersion {
                    expected: 1,
                    found: 2
                }
            )
        },
        "wrong schema version: expected v1, found v2",
    );
    let v0 = Encoding::from("application/json;pilco/ActionMsg/v0");
    assert_rejected(
        try_decode::<ActionMsg>(v0, payload),
        |k| matches!(k, DecodeErrorKind::WrongSchemaVersion { found: 0, .. }),
        "found v0",
    );
}

#[test]
fn rejects_unknown_encodings_and_bad_tags() {
    let payload = encode_payload(&action(), WireFormat::Bincode).unwrap();
    for encoding in [
        Encoding::TEXT_PLAIN.with_schema("pilco/ActionMsg/v1"),
        Encoding::ZENOH_BYTES,
        Encoding::APPLICATION_CBOR.with_schema("pilco/ActionMsg/v1"),
        Encoding::from("my/custom;pilco/ActionMsg/v1"),
    ] {
        assert_rejected(
            try_decode::<ActionMsg>(encoding, payload.clone()),
            |k| matches!(k, DecodeErrorKind::UnknownEncoding { .. }),
            "unknown encoding",
        );
    }
    assert_rejected(
        try_decode::<ActionMsg>(Encoding::APPLICATION_OCTET_STREAM, payload.clone()),
        |k| matches!(k, DecodeErrorKind::MissingSchema { .. }),
        "has no schema tag",
    );
    for schema in [
        "ActionMsg",
        "pilco/ActionMsg",
        "pilco/ActionMsg/1",
        "pilco//v1",
        "other/ActionMsg/v1",
    ] {
        assert_rejected(
            try_decode::<ActionMsg>(
                Encoding::APPLICATION_OCTET_STREAM.with_schema(schema),
                payload.clone(),
            ),
            |k| matches!(k, DecodeErrorKind::BadSchema { .. }),
            &format!("schema tag `{schema}` is not of the form"),
        );
    }
}

#[test]
fn rejects_delete_samples() {
    let key = KeyExpr::try_from(KEY).unwrap();
    let sample: Sample = SampleBuilder::delete(key).into();
    let err = decode::<ActionMsg>(&sample, &DIMS).unwrap_err();
    assert_eq!(err.kind, DecodeErrorKind::DeleteSample);
    assert!(err.to_string().contains("delete"));
}

#[test]
fn rejects_nan_and_wrong_dimension_after_parsing() {
    let nan = ActionMsg {
        u: vec![f64::NAN],
        ..action()
    };
    let payload = encode_payload(&nan, WireFormat::Bincode).unwrap();
    assert_rejected(
        try_decode::<ActionMsg>(bincode_enc::<ActionMsg>(), payload),
        |k| {
            matches!(k, DecodeErrorKind::Invalid(ValidationError::NotFinite { field, .. })
                if field == "u[0]")
        },
        "invalid message: field `u[0]` is not finite (NaN)",
    );
    let inf_state = StateMsg {
        x: vec![0.0, f64::NEG_INFINITY],
        ..state()
    };
    let payload = encode_payload(&inf_state, WireFormat::Bincode).unwrap();
    assert_rejected(
        try_decode::<StateMsg>(bincode_enc::<StateMsg>(), payload),
        |k| {
            matches!(
                k,
                DecodeErrorKind::Invalid(ValidationError::NotFinite { .. })
            )
        },
        "field `x[1]` is not finite (-inf)",
    );
    let wide = ActionMsg {
        u: vec![0.1, 0.2, 0.3],
        ..action()
    };
    for format in [WireFormat::Bincode, WireFormat::Json] {
        let payload = encode_payload(&wide, format).unwrap();
        assert_rejected(
            try_decode::<ActionMsg>(encoding_for::<ActionMsg>(format), payload),
            |k| {
                matches!(
                    k,
                    DecodeErrorKind::Invalid(ValidationError::WrongDimension {
                        expected: 1,
                        found: 3,
                        ..
                    })
                )
            },
            "field `u` has the wrong dimension: expected 1, found 3",
        );
    }
    let mut ragged = rollout();
    ragged.states[1] = vec![1.0, 2.0, 3.0];
    let payload = encode_payload(&ragged, WireFormat::Json).unwrap();
    assert_rejected(
        try_decode::<RolloutMsg>(encoding_for::<RolloutMsg>(WireFormat::Json), payload),
        |k| matches!(k, DecodeErrorKind::Invalid(_)),
        "field `states[1]` has the wrong dimension: expected 2, found 3",
    );
    let mut bad_policy = policies()[0].clone();
    bad_policy.u_max = vec![f64::INFINITY];
    let payload = encode_payload(&bad_policy, WireFormat::Bincode).unwrap();
    assert_rejected(
        try_decode::<PolicyMsg>(bincode_enc::<PolicyMsg>(), payload),
        |k| matches!(k, DecodeErrorKind::Invalid(_)),
        "field `u_max[0]` is not finite (inf)",
    );
    let zero_horizon = EpisodeRequest {
        horizon: 0,
        ..episode()
    };
    let payload = encode_payload(&zero_horizon, WireFormat::Json).unwrap();
    assert_rejected(
        try_decode::<EpisodeRequest>(encoding_for::<EpisodeRequest>(WireFormat::Json), payload),
        |k| {
            matches!(
                k,
                DecodeErrorKind::Invalid(ValidationError::OutOfRange { .. })
            )
        },
        "field `horizon` is out of range",
    );
}
