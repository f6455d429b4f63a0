//! Replay contract: record(A), replay(A) recorded into B, A == B.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use common::*;
use recorder::replay::{Pace, ReplayOptions};
use recorder::LogFile;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// Replays `log` from one session into a recorder of `target` on another,
/// and returns B's stats.
async fn replay_into(
    log: &Path,
    target: &bus::RunKeys,
    out: &Path,
    options: ReplayOptions,
    expected: u64,
) -> (recorder::RecordStats, recorder::ReplayReport) {
    let (rec_session, replay_session, _) = session_pair(target.run()).await;
    let handle = start_recorder(&rec_session, target, out, |_| {}).await;
    wait_alive(&replay_session, target, "recorder").await;
    let log = LogFile::open(log).unwrap();
    let mut calls = 0u64;
    let report = recorder::replay(&replay_session, &log, &options, &mut |_| calls += 1)
        .await
        .unwrap();
    assert!(calls > 0);
    handle.wait_written(expected, TIMEOUT).await.unwrap();
    let stats = handle.stop("replayed").await.unwrap();
    replay_session.close().await.unwrap();
    rec_session.close().await.unwrap();
    (stats, report)
}

fn remapped(
    channels: BTreeMap<(String, String, String), Vec<Vec<u8>>>,
    from: &bus::RunName,
    to: &bus::RunName,
) -> BTreeMap<(String, String, String), Vec<Vec<u8>>> {
    channels
        .into_iter()
        .map(|((topic, enc, kind), v)| {
            let topic = topic.replacen(&format!("pilco/{from}/"), &format!("pilco/{to}/"), 1);
            ((topic, enc, kind), v)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn contract_record_a_equals_replay_a() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    let run_a = unique_run("contract-a");
    let keys_a = bus::RunKeys::new(run_a.clone()).unwrap();
    let samples = mixed_traffic(&keys_a, 60);
    let (stats_a, _) = record_traffic(&keys_a, &a, &samples, |_| {}).await;
    assert_eq!(stats_a.written, samples.len() as u64);

    // Replay into another run namespace, as fast as possible.
    let run_b = unique_run("contract-b");
    let keys_b = bus::RunKeys::new(run_b.clone()).unwrap();
    let options = ReplayOptions {
        pace: Pace::Fast,
        run: Some(run_b.clone()),
        ..ReplayOptions::default()
    };
    let (stats_b, report) = replay_into(&a, &keys_b, &b, options, samples.len() as u64).await;
    assert_eq!(report.published, samples.len() as u64);
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_eq!(stats_b.written, samples.len() as u64);
    assert_eq!(stats_b.dropped, 0);

    // A == B, channel by channel: same payloads, same encodings, same kinds,
    // the run renamed.
    let read_a = read_all(&a);
    let read_b = read_all(&b);
    assert_eq!(
        remapped(by_channel(&read_a), &run_a, &run_b),
        by_channel(&read_b)
    );
    // And the same channel layout (message encodings and schemas).
    let layout = |r: &[Read], run: &bus::RunName| {
        r.iter()
            .map(|m| {
                (
                    m.topic.replacen(&format!("pilco/{run}/"), "pilco/RUN/", 1),
                    m.message_encoding.clone(),
                    m.schema.clone(),
                )
            })
            .collect::<std::collections::BTreeSet<_>>()
    };
    assert_eq!(layout(&read_a, &run_a), layout(&read_b, &run_b));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_keeps_the_original_timing_and_filters_topics() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.mcap");
    let run = unique_run("timing");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    // Six states 80 ms apart (the spacing is what is recorded, not awaited).
    let (rec_session, pub_session, _) = session_pair(&run).await;
    let handle = start_recorder(&rec_session, &keys, &a, |_| {}).await;
    wait_alive(&pub_session, &keys, "recorder").await;
    let all = mixed_traffic(&keys, 6);
    let states: Vec<Sent> = all
        .iter()
        .filter(|s| s.key.ends_with("/state"))
        .cloned()
        .collect();
    let actions: Vec<Sent> = all
        .iter()
        .filter(|s| s.key.ends_with("/action"))
        .cloned()
        .collect();
    for (s, a) in states.iter().zip(&actions) {
        publish(&pub_session, &[s.clone(), a.clone()]).await;
        tokio::time::sleep(Duration::from_millis(80)).await;
    }
    handle.wait_written(12, TIMEOUT).await.unwrap();
    handle.stop("done").await.unwrap();
    pub_session.close().await.unwrap();
    rec_session.close().await.unwrap();
    let gaps = |path: &Path| -> Vec<u64> {
        let times: Vec<u64> = read_all(path)
            .iter()
            .filter(|m| m.topic.ends_with("/state"))
            .map(|m| m.log_time)
            .collect();
        times.windows(2).map(|w| w[1] - w[0]).collect()
    };
    let gaps_a = gaps(&a);
    assert_eq!(gaps_a.len(), 5);

    // Real time, states only: every gap at least the original one (replay
    // waits for each message's time), and only states are published.
    let b = dir.path().join("b.mcap");
    let run_b = unique_run("timing-b");
    let keys_b = bus::RunKeys::new(run_b.clone()).unwrap();
    let options = ReplayOptions {
        pace: Pace::Speed(1.0),
        run: Some(run_b.clone()),
        topics: Some(zenoh::key_expr::KeyExpr::try_from("pilco/*/state".to_owned()).unwrap()),
        ..ReplayOptions::default()
    };
    let (stats_b, report) = replay_into(&a, &keys_b, &b, options, 6).await;
    assert_eq!(report.published, 6);
    assert_eq!(report.filtered_out, 6);
    assert_eq!(stats_b.written, 6);
    let gaps_b = gaps(&b);
    let total_a: u64 = gaps_a.iter().sum();
    let total_b: u64 = gaps_b.iter().sum();
    // Each replayed message is published no earlier than its due time, so
    // the cumulative offsets of B are never more than 10 ms (receive jitter)
    // ahead of A's.
    let mut ahead = 0i128;
    for (ga, gb) in gaps_a.iter().zip(&gaps_b) {
        ahead += i128::from(*ga) - i128::from(*gb);
        assert!(
            ahead < 10_000_000,
            "replay ran ahead of the recording: {gaps_a:?} vs {gaps_b:?}"
        );
    }
    assert!(total_b >= total_a - 10_000_000);

    // Four times faster: well under the original duration.
    let c = dir.path().join("c.mcap");
    let run_c = unique_run("timing-c");
    let keys_c = bus::RunKeys::new(run_c.clone()).unwrap();
    let options = ReplayOptions {
        pace: Pace::Speed(4.0),
        run: Some(run_c.clone()),
        ..ReplayOptions::default()
    };
    let (_, report) = replay_into(&a, &keys_c, &c, options, 12).await;
    assert_eq!(report.published, 12);
    let total_c: u64 = gaps(&c).iter().sum();
    assert!(
        total_c >= total_a / 4 - 10_000_000 && total_c < total_a * 3 / 4,
        "4x replay took {total_c} ns for {total_a} ns recorded"
    );
}
