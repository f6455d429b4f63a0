//! Recording from a test publisher, read back with the `mcap` crate's reader.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use common::*;
use recorder::record::{META_EXPERIMENT, META_RECORDING, META_RECORDING_END};
use recorder::{ExperimentConfig, LogFile, StopReason};
use std::collections::BTreeMap;
use std::time::Instant;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn records_every_sample_with_schemas_sequences_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("log.mcap");
    let run = unique_run("rec");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let samples = mixed_traffic(&keys, 40);
    let config = ExperimentConfig {
        path: "experiments/valve.toml".into(),
        content: "[plant]\nname = \"valve\"\n".into(),
    };
    let (stats, stamps) = record_traffic(&keys, &out, &samples, |o| {
        o.experiment = Some(config.clone());
    })
    .await;
    assert_eq!(stats.dropped, 0);
    assert_eq!(stats.written, samples.len() as u64);
    assert_eq!(stats.received, samples.len() as u64);

    let read = read_all(&out);
    // Per-channel payload sequences equal what was published.
    assert_eq!(by_channel(&read), sent_by_channel(&samples));

    // Message encodings and schemas.
    for m in &read {
        let tail = m.topic.rsplit('/').next().unwrap();
        let expected = match (tail, m.kind.as_deref()) {
            ("state" | "episode" | "rollout" | "policy" | "future", _) => "bincode",
            ("action" | "learner" | "sim-valve", _) => "json",
            ("log", Some("put")) => "text/plain",
            ("log", Some("delete")) => "zenoh/bytes",
            other => panic!("unexpected channel {other:?}"),
        };
        assert_eq!(m.message_encoding, expected, "{}", m.topic);
        let schema = match tail {
            "state" => Some("pilco.StateMsg.v1"),
            "action" => Some("pilco.ActionMsg.v1"),
            "episode" => Some("pilco.EpisodeRequest.v1"),
            "rollout" => Some("pilco.RolloutMsg.v1"),
            "policy" => Some("pilco.PolicyMsg.v1"),
            "learner" | "sim-valve" => Some("pilco.StatusMsg.v1"),
            _ => None,
        };
        assert_eq!(
            m.schema.as_ref().map(|(n, e)| (n.as_str(), e.as_str())),
            schema.map(|n| (n, "jsonschema")),
            "{}",
            m.topic
        );
    }
    let bytes = std::fs::read(&out).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(summary.schemas.len(), 6, "one schema per known type");
    for schema in summary.schemas.values() {
        let value: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
        assert_eq!(value["title"], schema.name.as_str());
    }
    let stats_record = summary.stats.as_ref().unwrap();
    assert_eq!(stats_record.message_count, samples.len() as u64);

    // Sequence numbers count each channel from 0; log times do not go back.
    let mut next: BTreeMap<(String, Option<String>), u32> = BTreeMap::new();
    let mut last_log = 0;
    for m in &read {
        let seq = next.entry((m.topic.clone(), m.kind.clone())).or_default();
        assert_eq!(m.sequence, *seq, "{}", m.topic);
        *seq += 1;
        assert!(m.log_time >= last_log);
        last_log = m.log_time;
    }

    // publish_time is the Zenoh timestamp where there was one.
    let mut stamped_by_channel: BTreeMap<String, Vec<Option<u64>>> = BTreeMap::new();
    for (i, s) in samples.iter().enumerate() {
        if s.kind == zenoh::sample::SampleKind::Put {
            stamped_by_channel
                .entry(s.key.clone())
                .or_default()
                .push(stamps.get(&i).copied());
        }
    }
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut checked = 0;
    for m in read.iter().filter(|m| m.kind.as_deref() == Some("put")) {
        let i = seen.entry(m.topic.clone()).or_default();
        match stamped_by_channel[&m.topic][*i] {
            Some(ts) => {
                assert_eq!(m.publish_time, ts, "{}", m.topic);
                checked += 1;
            }
            None => assert_eq!(m.publish_time, m.log_time, "{}", m.topic),
        }
        *i += 1;
    }
    assert_eq!(checked, stamps.len());

    // Metadata.
    let log = LogFile::open(&out).unwrap();
    assert!(log.unfinished().is_none());
    let rec = log.metadata_named(META_RECORDING).unwrap().unwrap();
    assert_eq!(rec["run"], run.as_str());
    assert_eq!(rec["keyexpr"], format!("pilco/{run}/**"));
    assert_eq!(rec["recorder_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(rec["mcap_version"], mcap::VERSION);
    assert!(
        rec["zenoh_version"].starts_with("v1."),
        "{}",
        rec["zenoh_version"]
    );
    assert_eq!(rec["bus_schema_version"], "1");
    let exp = log.metadata_named(META_EXPERIMENT).unwrap().unwrap();
    assert_eq!(exp["path"], config.path);
    assert_eq!(exp["content"], config.content);
    let end = log.metadata_named(META_RECORDING_END).unwrap().unwrap();
    assert_eq!(end["written"], samples.len().to_string());
    assert_eq!(end["dropped"], "0");
    assert_eq!(end["stop_reason"], "stopped: test done");

    // Typed reading, as the learner's offline mode does.
    let states = log.read_typed::<bus::StateMsg>("/state").unwrap();
    assert_eq!(states.len(), 40);
    assert_eq!(states[7].1, state(0, 7));
    let rollouts = log.read_typed::<bus::RolloutMsg>("/rollout").unwrap();
    assert_eq!(rollouts.len(), 1);
    assert_eq!(rollouts[0].0, format!("pilco/{run}/rollout"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunk_is_closed_on_the_timer_not_only_when_full() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("live.mcap");
    let run = unique_run("timer");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let (rec_session, pub_session, _) = session_pair(&run).await;
    // 1 MiB chunks: ten small messages never fill one.
    let handle = start_recorder(&rec_session, &keys, &out, |_| {}).await;
    wait_alive(&pub_session, &keys, "recorder").await;
    let samples: Vec<Sent> = mixed_traffic(&keys, 10)
        .into_iter()
        .filter(|s| s.key.ends_with("/state"))
        .collect();
    publish(&pub_session, &samples).await;
    handle.wait_written(10, TIMEOUT).await.unwrap();
    // While still recording, the file on disk already holds all ten.
    let started = Instant::now();
    let visible = loop {
        let log = LogFile::open(&out).unwrap();
        assert!(
            log.unfinished().is_some(),
            "the file is still being written"
        );
        let n = log.messages().unwrap().take_while(Result::is_ok).count();
        if n == 10 || started.elapsed() > TIMEOUT {
            break n;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    };
    assert_eq!(
        visible, 10,
        "messages never reached the disk while recording"
    );
    let stats = handle.stop("done").await.unwrap();
    assert_eq!(stats.written, 10);
    assert_eq!(read_all(&out).len(), 10);
    pub_session.close().await.unwrap();
    rec_session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closing_the_session_finishes_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("closed.mcap");
    let run = unique_run("close");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let (rec_session, pub_session, _) = session_pair(&run).await;
    let handle = start_recorder(&rec_session, &keys, &out, |_| {}).await;
    wait_alive(&pub_session, &keys, "recorder").await;
    let samples = mixed_traffic(&keys, 5);
    publish(&pub_session, &samples).await;
    handle
        .wait_written(samples.len() as u64, TIMEOUT)
        .await
        .unwrap();
    rec_session.close().await.unwrap();
    tokio::time::timeout(TIMEOUT, handle.finished())
        .await
        .expect("the writer did not stop when the session closed");
    let stats = handle.stop("after close").await.unwrap();
    assert_eq!(stats.stop_reason, StopReason::SessionClosed);
    assert_eq!(by_channel(&read_all(&out)), sent_by_channel(&samples));
    pub_session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_custom_key_expression_and_lz4() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("states.mcap");
    let run = unique_run("kexpr");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let samples = mixed_traffic(&keys, 8);
    let states: Vec<Sent> = samples
        .iter()
        .filter(|s| s.key.ends_with("/state"))
        .cloned()
        .collect();
    let (rec_session, pub_session, _) = session_pair(&run).await;
    let handle = start_recorder(&rec_session, &keys, &out, |o| {
        o.keyexpr = Some(zenoh::key_expr::KeyExpr::try_from(format!("pilco/{run}/state")).unwrap());
        o.compression = recorder::Compression::Lz4;
    })
    .await;
    wait_alive(&pub_session, &keys, "recorder").await;
    publish(&pub_session, &samples).await;
    handle
        .wait_written(states.len() as u64, TIMEOUT)
        .await
        .unwrap();
    let stats = handle.stop("done").await.unwrap();
    assert_eq!(stats.written, 8, "only the states are recorded");
    let bytes = std::fs::read(&out).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(summary.chunk_indexes.iter().all(|c| c.compression == "lz4"));
    assert_eq!(by_channel(&read_all(&out)), sent_by_channel(&states));
    pub_session.close().await.unwrap();
    rec_session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refuses_to_overwrite_unless_asked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exists.mcap");
    std::fs::write(&out, b"precious").unwrap();
    let run = unique_run("exists");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let session = open_peer(&run, None, None).await;
    let err = recorder::record::start(&session, &out, recorder::RecordOptions::new(keys.clone()))
        .await
        .unwrap_err();
    assert!(
        matches!(err, recorder::RecorderError::OutputExists { .. }),
        "{err}"
    );
    assert_eq!(std::fs::read(&out).unwrap(), b"precious");
    let mut options = recorder::RecordOptions::new(keys);
    options.overwrite = true;
    let handle = recorder::record::start(&session, &out, options)
        .await
        .unwrap();
    handle.stop("done").await.unwrap();
    assert!(LogFile::open(&out).unwrap().unfinished().is_none());
    session.close().await.unwrap();
}
