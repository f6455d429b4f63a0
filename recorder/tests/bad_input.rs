//! Bad input: empty, non-MCAP, truncated files and foreign channels give a
//! clear error, or a warning and a skip; nothing panics.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use common::*;
use recorder::replay::{Pace, ReplayOptions};
use recorder::{export_csv, export_json_mcap, recover, LogFile, RecorderError, RecoverOptions};
use std::collections::BTreeMap;
use std::path::Path;

fn all_operations_fail(path: &Path, dir: &Path, check: impl Fn(&RecorderError)) {
    let e = LogFile::open(path).unwrap_err();
    check(&e);
    let e = recover(
        path,
        &dir.join("out-recover.mcap"),
        &RecoverOptions::default(),
    )
    .unwrap_err();
    check(&e);
}

#[test]
fn empty_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.mcap");
    std::fs::write(&path, b"").unwrap();
    all_operations_fail(&path, dir.path(), |e| {
        assert!(matches!(e, RecorderError::EmptyFile { .. }), "{e}");
        assert!(e.to_string().contains("is empty"), "{e}");
    });
}

#[test]
fn not_an_mcap_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notes.txt");
    std::fs::write(&path, b"episode,step\n1,2\n").unwrap();
    all_operations_fail(&path, dir.path(), |e| {
        assert!(matches!(e, RecorderError::NotMcap { .. }), "{e}");
        assert!(e.to_string().contains("is not an MCAP file"), "{e}");
    });
    let short = dir.path().join("short.mcap");
    std::fs::write(&short, &mcap::MAGIC[..5]).unwrap();
    let e = LogFile::open(&short).unwrap_err();
    assert!(matches!(e, RecorderError::Unfinished { .. }), "{e}");
    let missing = dir.path().join("missing.mcap");
    let e = LogFile::open(&missing).unwrap_err();
    assert!(e.to_string().contains("missing.mcap"), "{e}");
}

#[test]
fn garbage_after_the_magic_is_reported_not_panicked_on() {
    let dir = tempfile::tempdir().unwrap();
    for (i, body) in [
        vec![0xffu8; 64],
        vec![
            0x06, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 1, 2, 3,
        ],
        vec![0x05, 40, 0, 0, 0, 0, 0, 0, 0, 7, 0],
        (0u8..=255).collect(),
    ]
    .into_iter()
    .enumerate()
    {
        let path = dir.path().join(format!("garbage-{i}.mcap"));
        let mut bytes = mcap::MAGIC.to_vec();
        bytes.extend(&body);
        bytes.extend(mcap::MAGIC);
        std::fs::write(&path, &bytes).unwrap();
        let log = LogFile::open(&path).unwrap();
        assert!(log.unfinished().is_some(), "{i}");
        let e = export_csv(&log, &dir.path().join(format!("csv-{i}")), false, false).unwrap_err();
        assert!(matches!(e, RecorderError::Unfinished { .. }), "{e}");
        // With --allow-truncated: whatever is intact (nothing), no panic.
        let report = export_csv(&log, &dir.path().join(format!("csv-{i}")), true, false).unwrap();
        assert!(report.channels.is_empty());
        let report = recover(
            &path,
            &dir.path().join(format!("fixed-{i}.mcap")),
            &RecoverOptions::default(),
        )
        .unwrap();
        assert_eq!(report.kept, 0);
        assert!(LogFile::open(&dir.path().join(format!("fixed-{i}.mcap")))
            .unwrap()
            .unfinished()
            .is_none());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_truncated_file_is_refused_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    let run = unique_run("trunc");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let samples = mixed_traffic(&keys, 100);
    record_traffic(&keys, &full, &samples, |o| o.chunk_size_bytes = 2048).await;
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let log = LogFile::open(&cut).unwrap();

    let e = export_csv(&log, &dir.path().join("csv"), false, false).unwrap_err();
    assert!(matches!(e, RecorderError::Unfinished { .. }), "{e}");
    assert!(e.to_string().contains("recorder recover"), "{e}");
    let e = export_json_mcap(&log, &dir.path().join("j.mcap"), false, false).unwrap_err();
    assert!(matches!(e, RecorderError::Unfinished { .. }), "{e}");
    let session = open_peer(&run, None, None).await;
    let e = recorder::replay(&session, &log, &ReplayOptions::default(), &mut |_| {})
        .await
        .unwrap_err();
    assert!(matches!(e, RecorderError::Unfinished { .. }), "{e}");

    // Allowed: every message up to the cut, and where it stopped.
    let report = export_csv(&log, &dir.path().join("csv"), true, false).unwrap();
    assert!(report.stopped_at_cut.is_some());
    let exported: u64 = report.channels.iter().map(|c| c.messages).sum();
    let recovered = recover(
        &cut,
        &dir.path().join("fixed.mcap"),
        &RecoverOptions::default(),
    )
    .unwrap();
    assert!(
        exported >= recovered.kept - 3,
        "{exported} vs {}",
        recovered.kept
    );
    let options = ReplayOptions {
        pace: Pace::Fast,
        allow_truncated: true,
        ..ReplayOptions::default()
    };
    let report = recorder::replay(&session, &log, &options, &mut |_| {})
        .await
        .unwrap();
    assert!(report.stopped_at_cut.is_some());
    assert!(report.published > 0);
    session.close().await.unwrap();
}

/// A file as another tool might write it: a ROS 2 channel, a channel whose
/// topic is not a key expression, and one pilco channel.
fn foreign_file(path: &Path, with_pilco: bool) {
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(path).unwrap(),
    ))
    .unwrap();
    let schema = w
        .add_schema("sensor_msgs/msg/Image", "ros2msg", b"uint8[] data")
        .unwrap();
    let ros = w
        .add_channel(schema, "camera/image", "cdr", &BTreeMap::new())
        .unwrap();
    let slash = w.add_channel(0, "/odom", "json", &BTreeMap::new()).unwrap();
    for i in 0..5u32 {
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence: i,
            log_time: u64::from(i) * 1000,
            publish_time: u64::from(i) * 1000,
        };
        w.write_to_known_channel(&header(ros), &[0, 1, 0, 0, 42])
            .unwrap();
        w.write_to_known_channel(&header(slash), b"{\"x\": 1}")
            .unwrap();
    }
    if with_pilco {
        let t = recorder::KnownType::StateMsg;
        let schema = w
            .add_schema(
                &t.schema_name(),
                "jsonschema",
                &serde_json::to_vec(t.json_schema().unwrap()).unwrap(),
            )
            .unwrap();
        let state = w
            .add_channel(schema, "pilco/foreign/state", "bincode", &BTreeMap::new())
            .unwrap();
        for s in 0..4u32 {
            let payload = bus::encode_payload(&state_msg(s), bus::WireFormat::Bincode).unwrap();
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: state,
                    sequence: s,
                    log_time: 10_000 + u64::from(s),
                    publish_time: 0,
                },
                &payload,
            )
            .unwrap();
        }
    }
    w.finish().unwrap();
}

fn state_msg(s: u32) -> bus::StateMsg {
    state(0, s)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn channels_of_unknown_encoding_are_skipped_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("foreign.mcap");
    foreign_file(&path, true);
    let log = LogFile::open(&path).unwrap();

    // CSV: the ROS channel is skipped, the schemaless JSON and the pilco
    // channel (no zenoh.encoding metadata: rebuilt from the schema) export.
    let report = export_csv(&log, &dir.path().join("csv"), false, false).unwrap();
    let skipped: Vec<_> = report
        .skipped
        .iter()
        .map(|s| (s.topic.as_str(), s.reason.as_str()))
        .collect();
    assert_eq!(skipped.len(), 1, "{skipped:?}");
    assert_eq!(skipped[0].0, "camera/image");
    assert!(skipped[0].1.contains("`cdr`"), "{}", skipped[0].1);
    let exported: BTreeMap<_, _> = report
        .channels
        .iter()
        .map(|c| (c.topic.as_str(), c.messages))
        .collect();
    assert_eq!(exported["pilco/foreign/state"], 4);
    assert_eq!(exported["/odom"], 5);

    // Replay: the ROS channel has no Zenoh encoding, `/odom` is no key
    // expression; both skipped, the states published.
    let session = open_peer(&unique_run("foreign"), None, None).await;
    let options = ReplayOptions {
        pace: Pace::Fast,
        ..ReplayOptions::default()
    };
    let report = recorder::replay(&session, &log, &options, &mut |_| {})
        .await
        .unwrap();
    assert_eq!(report.published, 4);
    assert_eq!(report.skipped.len(), 2, "{:?}", report.skipped);
    assert!(report
        .skipped
        .iter()
        .any(|s| s.reason.contains("unknown message encoding `cdr`")));
    assert!(report
        .skipped
        .iter()
        .any(|s| s.reason.contains("not a Zenoh key expression")));

    // Nothing usable at all: a clear error.
    let only_foreign = dir.path().join("only-foreign.mcap");
    foreign_file(&only_foreign, false);
    let log = LogFile::open(&only_foreign).unwrap();
    let e = recorder::replay(&session, &log, &options, &mut |_| {})
        .await
        .unwrap_err();
    assert!(matches!(e, RecorderError::NothingToDo { .. }), "{e}");
    assert!(e.to_string().contains("camera/image"), "{e}");
    session.close().await.unwrap();
}
