//! Fuzzing of `recorder recover` ([`recorder::recover`]) on damaged logs,
//! and the writer of the MCAP fuzz corpus.
//!
//! The corpus is `runlog/tests/fuzz-corpus/mcap/` (shared with the
//! reader's fuzz test, `runlog/tests/fuzz.rs`): its `recorded-*.mcap` are
//! real recordings of mixed traffic by this crate's recorder, rewritten by
//! `PILCO_FUZZ_WRITE_CORPUS=1 cargo test -p recorder --test fuzz`. The
//! inputs are the corpus, then arbitrary bytes after the magic, then
//! structure-aware mutations of the recordings (see `fuzz-support`).
//! Asserted: no panic; no allocation above the cap of [`ALLOC`]; an error
//! is a typed `RecorderError` with a message; whatever recovery writes is
//! a finished log whose every message reads back, as many as it reports
//! kept.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

mod common;

use common::*;
use proptest::prelude::*;
use recorder::{recover, Compression, LogFile, RecoverOptions};
use std::path::PathBuf;

#[global_allocator]
static ALLOC: fuzz_support::CappedAlloc = fuzz_support::CappedAlloc::new(1 << 28, 1 << 30);

fn corpus_dir() -> PathBuf {
    fuzz_support::corpus_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../runlog"), "mcap")
}

fn corpus() -> Vec<(String, Vec<u8>)> {
    fuzz_support::corpus(concat!(env!("CARGO_MANIFEST_DIR"), "/../runlog"), "mcap")
}

fn recordings() -> Vec<Vec<u8>> {
    corpus()
        .into_iter()
        .filter(|(name, _)| name.starts_with("recorded-"))
        .map(|(_, b)| b)
        .collect()
}

fn check(bytes: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let output = dir.path().join("out.mcap");
    std::fs::write(&input, bytes).unwrap();
    for salvage in [false, true] {
        let options = RecoverOptions {
            salvage_cut_chunk: salvage,
            overwrite: true,
            compression: Compression::None,
        };
        match recover(&input, &output, &options) {
            Ok(report) => {
                let log = LogFile::open(&output).unwrap();
                log.require_finished(false).unwrap();
                let mut n = 0u64;
                for m in log.messages().unwrap() {
                    m.unwrap_or_else(|e| panic!("recovered file: {e}"));
                    n += 1;
                }
                assert_eq!(n, report.kept, "{report}");
            }
            Err(e) => assert!(!e.to_string().is_empty()),
        }
    }
}

/// Writes the real recordings of the corpus (only with
/// `PILCO_FUZZ_WRITE_CORPUS=1`), then checks they are there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corpus_holds_real_recordings() {
    if std::env::var_os("PILCO_FUZZ_WRITE_CORPUS").is_some() {
        std::fs::create_dir_all(corpus_dir()).unwrap();
        for (name, compression, chunk) in [
            ("recorded-zstd.mcap", Compression::Zstd, 1024),
            ("recorded-lz4.mcap", Compression::Lz4, 4096),
            ("recorded-plain.mcap", Compression::None, 1024),
        ] {
            let keys = bus::RunKeys::new(unique_run("fuzz-corpus")).unwrap();
            let samples = mixed_traffic(&keys, 3);
            record_traffic(&keys, &corpus_dir().join(name), &samples, |o| {
                o.chunk_size_bytes = chunk;
                o.compression = compression;
            })
            .await;
        }
    }
    assert!(recordings().len() >= 3, "the corpus lacks its recordings");
}

#[test]
fn corpus_replays() {
    for (name, bytes) in corpus() {
        eprintln!("recovering {name} ({} bytes)", bytes.len());
        check(&bytes);
    }
}

proptest! {
    #![proptest_config(fuzz_support::config())]

    #[test]
    fn arbitrary_bytes_after_the_magic(tail in prop::collection::vec(any::<u8>(), 0..1024)) {
        let mut input = mcap::MAGIC.to_vec();
        input.extend_from_slice(&tail);
        check(&input);
    }

    #[test]
    fn mutated_recordings(input in fuzz_support::mutated(recordings(), 4)) {
        check(&input);
    }
}
