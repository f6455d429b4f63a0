//! An independent reader: Python's `mcap` package reads our files.
//!
//! Needs a Python with `mcap` and `jsonschema`: `PILCO_PYTHON` (as `.ci/run`
//! provides), else a virtualenv bootstrapped under the target directory
//! (see the `test-python` crate). Without either it fails, saying what is
//! missing and how to install it; it never passes without running.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use common::*;
use recorder::{export_json_mcap, LogFile};
use serde_json::json;
use std::collections::BTreeMap;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_mcap_reader_agrees() {
    let python = test_python::python();
    let dir = tempfile::tempdir().unwrap();
    let recorded = dir.path().join("log.mcap");
    let run = unique_run("python");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    // Without `custom/log`, whose put and delete channels share a topic, so
    // that every topic is one channel.
    let samples: Vec<Sent> = mixed_traffic(&keys, 30)
        .into_iter()
        .filter(|s| !s.key.ends_with("/custom/log"))
        .collect();
    record_traffic(&keys, &recorded, &samples, |o| o.chunk_size_bytes = 4096).await;
    let exported = dir.path().join("log.json.mcap");
    export_json_mcap(&LogFile::open(&recorded).unwrap(), &exported, false, false).unwrap();

    let mut channels: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    for m in read_all(&recorded) {
        let entry = channels.entry(m.topic.clone()).or_insert_with(|| {
            json!({
                "count": 0,
                "message_encoding": m.message_encoding,
                "schema": m.schema.as_ref().map(|(n, _)| n.clone()),
            })
        });
        entry["count"] = json!(entry["count"].as_u64().unwrap() + 1);
    }
    let states: Vec<serde_json::Value> = samples
        .iter()
        .filter(|s| s.key.ends_with("/state"))
        .map(|s| {
            let m: bus::StateMsg =
                bus::decode_parts(&s.key, &s.encoding, &s.payload, &bus::Dims::ANY).unwrap();
            json!([m.episode, m.step, m.t_secs, m.x])
        })
        .collect();
    let expected = dir.path().join("expected.json");
    std::fs::write(
        &expected,
        serde_json::to_vec(&json!({"run": run.as_str(), "channels": channels, "states": states}))
            .unwrap(),
    )
    .unwrap();

    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/check_mcap.py");
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(&recorded)
        .arg(&exported)
        .arg(&expected)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "python check failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.starts_with("ok:"), "{stdout}");
    eprintln!("{stdout}{stderr}");
}
