//! Fuzzing of the experiment TOML loader ([`Experiment::from_toml_str`]):
//! the committed corpus (`tests/fuzz-corpus/experiment/`), then arbitrary
//! text, then mutations of every `experiments/*.toml` (numbers replaced by
//! huge, negative, non-finite or malformed ones, lines dropped or
//! duplicated, byte-level mutations; see `fuzz-support`, and
//! `PILCO_FUZZ_CASES` for the case budget).
//!
//! Asserted: no panic; an error is a typed [`ExperimentError`] whose
//! message names the origin; an experiment that loads has passed
//! validation, writes back to TOML that loads and writes back the same, and
//! gives a learning configuration or a typed error.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use learner::experiment::{Experiment, ExperimentError};
use learner::improve::LearnConfig;
use proptest::prelude::*;

#[global_allocator]
static ALLOC: fuzz_support::CappedAlloc = fuzz_support::CappedAlloc::new(1 << 28, 1 << 30);

const ORIGIN: &str = "fuzz.toml";

fn check(bytes: &[u8]) {
    // The loader reads files with `read_to_string`: text that is not
    // UTF-8 is an I/O error before parsing.
    let Ok(text) = std::str::from_utf8(bytes) else {
        return;
    };
    match Experiment::from_toml_str(text, ORIGIN) {
        Ok(exp) => {
            exp.validate().unwrap();
            let again = exp.to_toml_string().unwrap();
            let back = Experiment::from_toml_str(&again, "written back")
                .unwrap_or_else(|e| panic!("written back: {e}\n{again}"));
            // Compared as text: the [plant] settings are the plant's opaque
            // table (checked by the plant's own `resolve`), where a NaN is
            // legal TOML and unequal to itself.
            assert_eq!(back.to_toml_string().unwrap(), again, "TOML round trip");
            let _ = exp.total_episodes();
            let _ = (exp.state_dim(), exp.action_dim());
            if let Err(e) = LearnConfig::from_experiment(&exp) {
                assert!(!e.to_string().is_empty());
            }
        }
        Err(e) => {
            let text = e.to_string();
            assert!(!text.is_empty());
            if matches!(e, ExperimentError::Parse { .. }) {
                assert!(text.contains(ORIGIN), "{text}");
            }
        }
    }
}

/// The experiment files of the workspace, the mutation seeds.
fn experiments() -> Vec<Vec<u8>> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../experiments");
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 3, "experiments/ holds {} files", files.len());
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

#[test]
fn experiments_load_and_corpus_replays() {
    for seed in experiments() {
        let text = String::from_utf8(seed.clone()).unwrap();
        Experiment::from_toml_str(&text, "experiment").unwrap();
        check(&seed);
    }
    for (name, bytes) in fuzz_support::corpus(env!("CARGO_MANIFEST_DIR"), "experiment") {
        eprintln!("replaying {name}");
        check(&bytes);
    }
}

proptest! {
    #![proptest_config(fuzz_support::config())]

    #[test]
    fn arbitrary_text(text in "\\PC{0,300}") {
        check(text.as_bytes());
    }

    #[test]
    fn mutated_experiments(input in fuzz_support::mutated_text(experiments(), 4)) {
        check(&input);
    }
}
