//! Bad logs given to the binaries: an empty, a truncated and a non-MCAP
//! file, and a log whose channels have an unknown encoding. `recorder
//! replay`, `recorder export` and `learner --from-mcap` fail with a clear
//! message naming the file (or warn and skip the channel), exit 1, and
//! never panic.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

mod recorder_support;

use e2e_tests::{
    assert_success, finish, free_port, lab_run, run_dir, temp_dir, unique_run, Finished, RUN_WAIT,
};
use recorder_support::*;
use std::collections::BTreeMap;
use std::ffi::{OsStr, OsString};
use std::path::Path;

/// Copies `from` into `to` with every channel's message encoding replaced
/// by `cbor` (and no schema), as a foreign tool might write it.
fn with_unknown_encoding(from: &Path, to: &Path) {
    let log = runlog::LogFile::open(from).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(to).unwrap())).unwrap();
    let mut ids = BTreeMap::new();
    for m in log.messages().unwrap() {
        let m = m.unwrap();
        let id = *ids.entry(m.channel.id).or_insert_with(|| {
            w.add_channel(0, &m.channel.topic, "cbor", &BTreeMap::new())
                .unwrap()
        });
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &m.data,
        )
        .unwrap();
    }
    for meta in log.metadata().unwrap() {
        w.write_metadata(&meta).unwrap();
    }
    w.finish().unwrap();
}

fn assert_clean_failure(f: &Finished, what: &str, needle: &str) {
    assert_eq!(
        f.status.code(),
        Some(1),
        "{what}: exit {:?}\n{}\n{}",
        f.status,
        f.stdout,
        f.stderr
    );
    assert!(
        !f.stderr.contains("panicked"),
        "{what} panicked:\n{}",
        f.stderr
    );
    assert!(
        f.stderr.contains(needle),
        "{what}: no `{needle}` in\n{}",
        f.stderr
    );
}

/// Runs `bin args...`.
async fn run_args(bin: &str, args: &[OsString]) -> Finished {
    let refs: Vec<&OsStr> = args.iter().map(OsString::as_os_str).collect();
    run_bin(bin, &refs).await
}

async fn every_reader(file: &Path, dir: &Path, needle: &str) {
    let f = file.as_os_str().to_owned();
    let replay = run_args(
        "recorder",
        &[
            "replay".into(),
            f.clone(),
            "--fast".into(),
            "--no-progress".into(),
            "--listen".into(),
            format!("tcp/127.0.0.1:{}", free_port()).into(),
        ],
    )
    .await;
    assert_clean_failure(&replay, "recorder replay", needle);
    for format in ["csv", "json-mcap"] {
        let out = dir.join(format!("export-{format}"));
        let export = run_args(
            "recorder",
            &[
                "export".into(),
                f.clone(),
                "--format".into(),
                format.into(),
                "--out".into(),
                out.into(),
            ],
        )
        .await;
        assert_clean_failure(
            &export,
            &format!("recorder export --format {format}"),
            needle,
        );
    }
    let learner = run_args("learner", &["--from-mcap".into(), f]).await;
    assert_clean_failure(&learner, "learner --from-mcap", needle);
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_logs_give_clear_errors_and_nothing_panics() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "bad-input", 1);
    let out = temp_dir();
    let child = lab_run(
        &experiment,
        out.path(),
        &unique_run("bad-input"),
        free_port(),
    )
    .spawn()
    .expect("spawn lab");
    let done = finish(child, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run");
    let good = run_dir(out.path()).join("log.mcap");
    let bytes = std::fs::read(&good).unwrap();

    let empty = tmp.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    every_reader(&empty, tmp.path(), "empty.mcap` is empty: not an MCAP file").await;

    let text = tmp.path().join("notes.mcap");
    std::fs::write(&text, b"episode,cost\n0,16.0\n").unwrap();
    every_reader(&text, tmp.path(), "notes.mcap` is not an MCAP file").await;

    let truncated = tmp.path().join("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    every_reader(
        &truncated,
        tmp.path(),
        "truncated.mcap` is not a finished MCAP file",
    )
    .await;
    // ... and with --allow-truncated the learner uses its intact part.
    let partial = run_bin(
        "learner",
        &[
            OsStr::new("--from-mcap"),
            truncated.as_os_str(),
            OsStr::new("--allow-truncated"),
        ],
    )
    .await;
    assert!(!partial.stderr.contains("panicked"), "{}", partial.stderr);
    assert!(
        partial.status.success() || partial.stderr.contains("no episodes"),
        "{}",
        partial.stderr
    );

    // Every channel of an unknown encoding: each is skipped with a
    // warning naming it, and then there is nothing to work with.
    let foreign = tmp.path().join("foreign.mcap");
    with_unknown_encoding(&good, &foreign);
    let learner = run_bin("learner", &[OsStr::new("--from-mcap"), foreign.as_os_str()]).await;
    assert_clean_failure(&learner, "learner --from-mcap", "no episodes");
    assert!(
        learner.stderr.contains("/rollout: message encoding `cbor`"),
        "{}",
        learner.stderr
    );
    let csv = tmp.path().join("foreign-csv");
    let export = run_bin(
        "recorder",
        &[
            OsStr::new("export"),
            foreign.as_os_str(),
            OsStr::new("--format"),
            OsStr::new("csv"),
            OsStr::new("--out"),
            csv.as_os_str(),
        ],
    )
    .await;
    assert!(!export.stderr.contains("panicked"), "{}", export.stderr);
    assert!(export.stderr.contains("cbor"), "{}", export.stderr);

    // A log without an experiment configuration needs --experiment.
    let bare = tmp.path().join("bare.mcap");
    {
        let log = runlog::LogFile::open(&good).unwrap();
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&bare).unwrap(),
        ))
        .unwrap();
        let mut ids = BTreeMap::new();
        for m in log.messages().unwrap() {
            let m = m.unwrap();
            let id = *ids.entry(m.channel.id).or_insert_with(|| {
                let schema = m
                    .channel
                    .schema
                    .as_ref()
                    .map_or(0, |s| w.add_schema(&s.name, &s.encoding, &s.data).unwrap());
                w.add_channel(
                    schema,
                    &m.channel.topic,
                    &m.channel.message_encoding,
                    &m.channel.metadata,
                )
                .unwrap()
            });
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: m.sequence,
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                },
                &m.data,
            )
            .unwrap();
        }
        w.finish().unwrap();
    }
    let learner = run_bin("learner", &[OsStr::new("--from-mcap"), bare.as_os_str()]).await;
    assert_clean_failure(
        &learner,
        "learner --from-mcap",
        "no experiment configuration in the log",
    );
    let with_config = run_bin(
        "learner",
        &[
            OsStr::new("--from-mcap"),
            bare.as_os_str(),
            OsStr::new("--experiment"),
            experiment.as_os_str(),
            OsStr::new("--check"),
        ],
    )
    .await;
    assert_success(&with_config, "learner --from-mcap --experiment");
}
