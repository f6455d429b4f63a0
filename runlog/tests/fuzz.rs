//! Fuzzing of the MCAP reader ([`runlog::read::LogFile`]): the committed
//! corpus (`tests/fuzz-corpus/mcap/`: real recordings written by the
//! recorder, see `recorder/tests/fuzz.rs`, and damaged ones), then
//! arbitrary bytes, then structure-aware mutations of the real
//! recordings (bit flips, truncations, splices, huge record and chunk
//! lengths). See `fuzz-support` for the case budget (`PILCO_FUZZ_CASES`).
//!
//! Every input is opened and read the way the tools do (summary, channels,
//! metadata, every event, typed reading, decoding). Asserted: no panic; no
//! allocation above the cap of [`ALLOC`]; every error is a typed
//! [`LogError`] whose message names the file; every message the typed
//! reader returns has passed validation.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::{Dims, EpisodeRequest, Message, PolicyMsg, RolloutMsg, StateMsg};
use proptest::prelude::*;
use runlog::read::{LogEvent, LogFile};
use runlog::LogError;
use std::path::Path;

/// Any single allocation above 256 MiB, or a live heap above 1 GiB, aborts
/// the test binary (the inputs are at most a few hundred KiB).
#[global_allocator]
static ALLOC: fuzz_support::CappedAlloc = fuzz_support::CappedAlloc::new(1 << 28, 1 << 30);

fn assert_names_file(e: &LogError, path: &Path) {
    let text = e.to_string();
    assert!(
        text.contains(&path.display().to_string()),
        "error does not name the file: {text}"
    );
}

fn typed<M: Message>(log: &LogFile, path: &Path) {
    match log.read_typed::<M>("") {
        Ok(all) => {
            for (_, m) in all {
                m.validate(&Dims::ANY).unwrap();
            }
        }
        Err(e) => assert_names_file(&e, path),
    }
}

/// Reads `bytes` as a log file every way the tools do.
fn check(bytes: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fuzz.mcap");
    std::fs::write(&path, bytes).unwrap();
    let log = match LogFile::open(&path) {
        Ok(log) => log,
        Err(e) => return assert_names_file(&e, &path),
    };
    let _ = log.summary();
    let _ = log.message_count();
    if let Err(e) = log.require_finished(false) {
        assert!(log.unfinished().is_some(), "{e}");
        assert_names_file(&e, &path);
    }
    if let Err(e) = log.channels() {
        assert_names_file(&e, &path);
    }
    if let Err(e) = log.metadata() {
        assert_names_file(&e, &path);
    }
    match log.events() {
        Ok(events) => {
            for event in events {
                match event {
                    Ok(LogEvent::Message(m)) => {
                        if let Some(Ok(any)) = LogFile::decode(&m) {
                            assert!(!any.known_type().type_name().is_empty());
                        }
                    }
                    Ok(_) => {}
                    Err(e) => assert_names_file(&e, &path),
                }
            }
        }
        Err(e) => assert_names_file(&e, &path),
    }
    typed::<EpisodeRequest>(&log, &path);
    typed::<StateMsg>(&log, &path);
    typed::<RolloutMsg>(&log, &path);
    typed::<PolicyMsg>(&log, &path);
}

fn corpus() -> Vec<(String, Vec<u8>)> {
    fuzz_support::corpus(env!("CARGO_MANIFEST_DIR"), "mcap")
}

/// The real recordings of the corpus (`recorded-*.mcap`), the mutation seeds.
fn recordings() -> Vec<Vec<u8>> {
    let seeds: Vec<Vec<u8>> = corpus()
        .into_iter()
        .filter(|(name, _)| name.starts_with("recorded-"))
        .map(|(_, b)| b)
        .collect();
    assert!(!seeds.is_empty(), "no recorded-*.mcap in the corpus");
    seeds
}

#[test]
fn corpus_replays() {
    for (name, bytes) in corpus() {
        eprintln!("replaying {name} ({} bytes)", bytes.len());
        check(&bytes);
    }
}

/// The real recordings are finished logs whose messages all read back.
#[test]
fn recordings_read_back_completely() {
    for (name, bytes) in corpus() {
        if !name.starts_with("recorded-") {
            continue;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(&name);
        std::fs::write(&path, &bytes).unwrap();
        let log = LogFile::open(&path).unwrap();
        log.require_finished(false).unwrap();
        let mut n = 0u64;
        for m in log.messages().unwrap() {
            m.unwrap();
            n += 1;
        }
        assert!(n > 0, "{name} holds no message");
        assert_eq!(log.message_count(), Some(n), "{name}");
        assert!(
            !log.read_typed::<RolloutMsg>("/rollout").unwrap().is_empty(),
            "{name}"
        );
    }
}

proptest! {
    #![proptest_config(fuzz_support::config())]

    #[test]
    fn arbitrary_bytes(mut input in prop::collection::vec(any::<u8>(), 0..1024), magic in any::<bool>()) {
        // Half the inputs start with the MCAP magic, to get past it.
        if magic {
            input.splice(0..0, mcap::MAGIC.iter().copied());
        }
        check(&input);
    }

    #[test]
    fn mutated_recordings(input in fuzz_support::mutated(recordings(), 4)) {
        check(&input);
    }
}
