//! Fuzzing of the message decoders (bincode and JSON, every message type):
//! the committed corpus (`tests/fuzz-corpus/decode/`), then arbitrary bytes,
//! then structure-aware mutations of valid encodings (bit flips,
//! truncations, splices, huge length prefixes). See `fuzz-support` for the
//! case budget (`PILCO_FUZZ_CASES`) and the mutations.
//!
//! Every input is decoded as every message type in both formats, with and
//! without known dimensions. Asserted: no panic; no allocation above the
//! cap of [`ALLOC`] (a length prefix cannot make the decoder allocate
//! gigabytes); an error names the key and the expected type and says why;
//! whatever decodes has passed validation, re-encodes and decodes to the
//! same message.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::codec::MAX_PAYLOAD_BYTES;
use bus::{
    decode_parts, encode_payload, encoding_text, ActionBounds, ActionMsg, ControllerParams,
    DecodeErrorKind, Dims, EpisodeMode, EpisodeRequest, Message, Phase, PolicyMsg, RolloutMsg,
    StateMsg, StatusMsg, Timing, WireFormat,
};
use proptest::prelude::*;
use std::fmt::Debug;

/// Any single allocation above 256 MiB, or a live heap above 1 GiB, aborts
/// the test binary: the decoder's bound is [`MAX_PAYLOAD_BYTES`] (64 MiB).
#[global_allocator]
static ALLOC: fuzz_support::CappedAlloc = fuzz_support::CappedAlloc::new(1 << 28, 1 << 30);

const KEY: &str = "pilco/fuzz/x";
const FORMATS: [WireFormat; 2] = [WireFormat::Bincode, WireFormat::Json];
const DIMS: [Dims; 2] = [Dims::ANY, Dims::new(2, 1)];

fn check_type<M: Message + PartialEq + Debug>(input: &[u8]) {
    for format in FORMATS {
        let encoding = encoding_text::<M>(format);
        for dims in DIMS {
            match decode_parts::<M>(KEY, &encoding, input, &dims) {
                Ok(msg) => {
                    msg.validate(&dims).unwrap_or_else(|e| {
                        panic!("{} decoded but does not validate: {e}", M::TYPE_NAME)
                    });
                    let again = encode_payload(&msg, format).unwrap();
                    let back = decode_parts::<M>(KEY, &encoding, &again, &dims)
                        .unwrap_or_else(|e| panic!("re-encoded {}: {e}", M::TYPE_NAME));
                    assert_eq!(back, msg, "{format} re-encoding of {}", M::TYPE_NAME);
                }
                Err(e) => {
                    assert_eq!(e.key, KEY);
                    assert_eq!(e.expected_type, M::TYPE_NAME);
                    assert!(
                        matches!(
                            e.kind,
                            DecodeErrorKind::Malformed { .. } | DecodeErrorKind::Invalid(_)
                        ),
                        "a payload error must be Malformed or Invalid: {e}"
                    );
                    let text = e.to_string();
                    assert!(text.contains(KEY) && text.contains(M::TYPE_NAME), "{text}");
                    if let DecodeErrorKind::Malformed { detail, .. } = &e.kind {
                        assert!(!detail.is_empty(), "{text}");
                    }
                }
            }
        }
    }
}

fn check(input: &[u8]) {
    check_type::<EpisodeRequest>(input);
    check_type::<StateMsg>(input);
    check_type::<ActionMsg>(input);
    check_type::<RolloutMsg>(input);
    check_type::<PolicyMsg>(input);
    check_type::<StatusMsg>(input);
}

fn both<M: Message>(name: &str, msg: &M, out: &mut Vec<(String, Vec<u8>)>) {
    for (format, ext) in [(WireFormat::Bincode, "bin"), (WireFormat::Json, "json")] {
        out.push((
            format!("valid-{name}.{ext}"),
            encode_payload(msg, format).unwrap(),
        ));
    }
}

/// Valid encodings of every message type (and every controller and mode),
/// named as in the corpus.
fn valid_encodings() -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let request = EpisodeRequest {
        episode: 2,
        policy_version: 1,
        horizon: 3,
        mode: EpisodeMode::Policy,
        seed: 7,
    };
    both("episode-policy", &request, &mut out);
    both(
        "episode-random",
        &EpisodeRequest {
            mode: EpisodeMode::Random,
            ..request
        },
        &mut out,
    );
    both(
        "state",
        &StateMsg {
            episode: 2,
            step: 1,
            t_secs: 0.05,
            x: vec![0.25, -1.5],
        },
        &mut out,
    );
    both(
        "action",
        &ActionMsg {
            episode: 2,
            step: 1,
            policy_version: 1,
            u: vec![0.5],
        },
        &mut out,
    );
    both(
        "rollout",
        &RolloutMsg {
            episode: 2,
            policy_version: 1,
            states: vec![vec![0.0, 1.0], vec![0.5, 0.25], vec![1.0, 0.0]],
            actions_applied: vec![vec![0.5], vec![-1.0]],
            late_steps: 0,
            step_costs: vec![0.75, 0.5, 0.25],
            cost: 1.5,
        },
        &mut out,
    );
    both(
        "policy-rbf",
        &PolicyMsg {
            version: 3,
            controller: ControllerParams::Rbf {
                centres: vec![vec![0.0, 0.1], vec![1.0, 2.0]],
                weights: vec![vec![0.3], vec![-0.7]],
                log_lengthscales: vec![vec![-0.5, 0.0]],
            },
            u_max: vec![2.0],
        },
        &mut out,
    );
    both(
        "policy-linear",
        &PolicyMsg {
            version: 4,
            controller: ControllerParams::Linear {
                w: vec![vec![0.1, -0.2]],
                b: vec![0.0],
            },
            u_max: vec![0.3],
        },
        &mut out,
    );
    both(
        "policy-random",
        &PolicyMsg {
            version: 0,
            controller: ControllerParams::Random {
                bounds: ActionBounds::symmetric(&[2.0]),
            },
            u_max: vec![2.0],
        },
        &mut out,
    );
    both(
        "status",
        &StatusMsg {
            node: "learner".into(),
            phase: Phase::Optimising,
            episode: Some(4),
            iteration: Some(2),
            predicted_j: Some(3.5),
            nlml: Some(-12.25),
            elapsed_secs: 61.5,
            timings: vec![Timing {
                label: "train".into(),
                secs: 3.25,
            }],
            message: "line search".into(),
        },
        &mut out,
    );
    out
}

fn seeds() -> Vec<Vec<u8>> {
    let mut seeds: Vec<Vec<u8>> = valid_encodings().into_iter().map(|(_, b)| b).collect();
    seeds.extend(
        fuzz_support::corpus(env!("CARGO_MANIFEST_DIR"), "decode")
            .into_iter()
            .map(|(_, b)| b),
    );
    seeds
}

/// The corpus holds the valid encodings (`PILCO_FUZZ_WRITE_CORPUS=1`
/// writes them after a change of the messages), and every corpus input is
/// replayed.
#[test]
fn corpus_replays_and_holds_the_valid_encodings() {
    let dir = fuzz_support::corpus_dir(env!("CARGO_MANIFEST_DIR"), "decode");
    if std::env::var_os("PILCO_FUZZ_WRITE_CORPUS").is_some() {
        std::fs::create_dir_all(&dir).unwrap();
        for (name, bytes) in valid_encodings() {
            std::fs::write(dir.join(name), bytes).unwrap();
        }
    }
    let corpus = fuzz_support::corpus(env!("CARGO_MANIFEST_DIR"), "decode");
    for (name, bytes) in valid_encodings() {
        let found = corpus.iter().find(|(n, _)| *n == name);
        assert_eq!(
            found.map(|(_, b)| b),
            Some(&bytes),
            "corpus file {name} is missing or stale (PILCO_FUZZ_WRITE_CORPUS=1 rewrites it)"
        );
    }
    for (name, bytes) in &corpus {
        eprintln!("replaying {name} ({} bytes)", bytes.len());
        check(bytes);
    }
}

/// A vector length prefix of 2^60 in an otherwise tiny payload is refused
/// before any allocation of that size, naming the problem.
#[test]
fn huge_length_prefix_is_refused_without_allocating() {
    let mut payload = Vec::new();
    payload.extend_from_slice(&1u64.to_le_bytes()); // episode
    payload.extend_from_slice(&0u32.to_le_bytes()); // step
    payload.extend_from_slice(&0.0f64.to_le_bytes()); // t_secs
    payload.extend_from_slice(&(1u64 << 60).to_le_bytes()); // x: length
    let err = decode_parts::<StateMsg>(
        KEY,
        &encoding_text::<StateMsg>(WireFormat::Bincode),
        &payload,
        &Dims::ANY,
    )
    .unwrap_err();
    assert!(
        matches!(err.kind, DecodeErrorKind::Malformed { .. }),
        "{err}"
    );
    // A payload above the bound is refused before parsing, with the bound.
    let big = vec![0u8; usize::try_from(MAX_PAYLOAD_BYTES).unwrap() + 1];
    let err = decode_parts::<StateMsg>(
        KEY,
        &encoding_text::<StateMsg>(WireFormat::Bincode),
        &big,
        &Dims::ANY,
    )
    .unwrap_err();
    assert!(
        err.to_string().contains(&MAX_PAYLOAD_BYTES.to_string()),
        "{err}"
    );
}

proptest! {
    #![proptest_config(fuzz_support::config())]

    #[test]
    fn arbitrary_bytes(input in prop::collection::vec(any::<u8>(), 0..512)) {
        check(&input);
    }

    #[test]
    fn mutated_valid_encodings(input in fuzz_support::mutated(seeds(), 4)) {
        check(&input);
    }
}
