//! Recovery of truncated and damaged files.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use common::*;
use recorder::{damaged_chunks, recover, Compression, LogFile, Missing, RecoverOptions};
use std::path::Path;

/// (topic, sequence, log_time, payload) of a message.
type Key = (String, u32, u64, Vec<u8>);

fn keys_of(messages: &[Read]) -> Vec<Key> {
    messages
        .iter()
        .map(|m| (m.topic.clone(), m.sequence, m.log_time, m.data.clone()))
        .collect()
}

/// The chunks of a finished file: (start, end, messages in it).
fn chunks(path: &Path) -> Vec<(u64, u64, Vec<Key>)> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut out: Vec<_> = summary
        .chunk_indexes
        .iter()
        .map(|index| {
            let messages = summary
                .stream_chunk(&bytes, index)
                .unwrap()
                .map(|m| {
                    let m = m.unwrap();
                    (
                        m.channel.topic.clone(),
                        m.sequence,
                        m.log_time,
                        m.data.into_owned(),
                    )
                })
                .collect();
            (
                index.chunk_start_offset,
                index.chunk_start_offset + index.chunk_length,
                messages,
            )
        })
        .collect();
    out.sort_by_key(|c| c.0);
    out
}

async fn recorded(dir: &Path, name: &str, compression: Compression) -> (std::path::PathBuf, usize) {
    let out = dir.join(name);
    let run = unique_run("recover");
    let keys = bus::RunKeys::new(run).unwrap();
    let samples = mixed_traffic(&keys, 150);
    record_traffic(&keys, &out, &samples, |o| {
        o.chunk_size_bytes = 2048;
        o.compression = compression;
    })
    .await;
    (out, samples.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recover_keeps_every_message_of_complete_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let (original, total) = recorded(dir.path(), "full.mcap", Compression::Zstd).await;
    let bytes = std::fs::read(&original).unwrap();
    let chunks = chunks(&original);
    assert!(
        chunks.len() >= 5,
        "want several chunks, got {}",
        chunks.len()
    );
    assert_eq!(chunks.iter().map(|c| c.2.len()).sum::<usize>(), total);

    // The whole file: everything kept, nothing lost.
    let fixed = dir.path().join("fixed-full.mcap");
    let report = recover(&original, &fixed, &RecoverOptions::default()).unwrap();
    assert_eq!(report.kept, total as u64);
    assert_eq!(report.lost, 0);
    assert!(report.reached_data_end);
    assert_eq!(keys_of(&read_all(&fixed)), keys_of(&read_all(&original)));

    // Cuts: inside the first records, at and around every chunk boundary,
    // in the middle of chunks, inside the summary and the end magic.
    let mut cuts = vec![9, 20, 60];
    for (start, end, _) in &chunks {
        let (start, end) = (*start, *end);
        cuts.extend([
            start,
            start + 1,
            start + 9,
            start + (end - start) / 2,
            end - 1,
            end,
            end + 5,
        ]);
    }
    cuts.extend([bytes.len() as u64 - 30, bytes.len() as u64 - 1]);
    cuts.retain(|c| *c > 8 && *c < bytes.len() as u64);
    cuts.sort_unstable();
    cuts.dedup();
    for cut in cuts {
        let cut_path = dir.path().join(format!("cut-{cut}.mcap"));
        std::fs::write(&cut_path, &bytes[..cut as usize]).unwrap();
        assert!(LogFile::open(&cut_path).unwrap().unfinished().is_some());
        let out = dir.path().join(format!("fixed-{cut}.mcap"));
        let report = recover(&cut_path, &out, &RecoverOptions::default())
            .unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        let expected: Vec<Key> = chunks
            .iter()
            .filter(|(_, end, _)| *end <= cut)
            .flat_map(|(_, _, m)| m.clone())
            .collect();
        let got = keys_of(&read_all(&out));
        assert_eq!(got.len(), expected.len(), "cut at {cut}: {report}");
        assert_eq!(got, expected, "cut at {cut}");
        assert_eq!(report.kept, expected.len() as u64);
        assert!(
            report.kept + report.lost <= total as u64,
            "cut at {cut}: {report}"
        );
        // The recovered file is finished and keeps the recording metadata.
        let log = LogFile::open(&out).unwrap();
        assert!(log.unfinished().is_none(), "cut at {cut}");
        // The start metadata precedes the first chunk.
        assert_eq!(
            log.metadata_named(recorder::record::META_RECORDING)
                .unwrap()
                .is_some(),
            cut >= chunks[0].0,
            "cut at {cut}"
        );
        assert!(log
            .metadata_named(recorder::recover::META_RECOVER)
            .unwrap()
            .is_some());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recover_skips_a_damaged_chunk_and_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let (original, total) = recorded(dir.path(), "plain.mcap", Compression::None).await;
    let mut bytes = std::fs::read(&original).unwrap();
    let chunks = chunks(&original);
    let (start, end, victims) = chunks[2].clone();
    // Flip a byte in the middle of the chunk's (uncompressed) records.
    let at = (start + (end - start) / 2) as usize;
    bytes[at] ^= 0x55;
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();
    let out = dir.path().join("fixed.mcap");
    // Its footer and summary are intact, but it is not called intact.
    let found = damaged_chunks(&LogFile::open(&damaged).unwrap()).unwrap();
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!(found[0].offset, start);
    assert!(damaged_chunks(&LogFile::open(&original).unwrap())
        .unwrap()
        .is_empty());
    let report = recover(&damaged, &out, &RecoverOptions::default()).unwrap();
    assert_eq!(report.damaged_chunks, 1, "{report}");
    assert!(report.reached_data_end);
    assert_eq!(report.kept, (total - victims.len()) as u64, "{report}");
    let expected: Vec<Key> = chunks
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 2)
        .flat_map(|(_, c)| c.2.clone())
        .collect();
    assert_eq!(keys_of(&read_all(&out)), expected);
    // The report names what is missing: per topic, the damaged chunk's
    // sequence numbers (those followed by a kept message of the topic).
    let mut gaps = std::collections::BTreeMap::<String, (u32, u32)>::new();
    for (topic, seq, _, _) in &victims {
        let g = gaps.entry(topic.clone()).or_insert((*seq, *seq));
        g.0 = g.0.min(*seq);
        g.1 = g.1.max(*seq);
    }
    let mut want: Vec<Missing> = gaps
        .into_iter()
        .filter(|(topic, (_, last))| expected.iter().any(|k| &k.0 == topic && k.1 > *last))
        .map(|(topic, (first, last))| Missing { topic, first, last })
        .collect();
    let mut got = report.missing.clone();
    want.sort_by(|a, b| a.topic.cmp(&b.topic));
    got.sort_by(|a, b| a.topic.cmp(&b.topic));
    assert!(!want.is_empty());
    assert_eq!(got, want, "{report}");
    assert!(report.to_string().contains("missing from the sequence"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn salvage_keeps_the_decodable_prefix_of_the_cut_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let (original, _) = recorded(dir.path(), "plain.mcap", Compression::None).await;
    let bytes = std::fs::read(&original).unwrap();
    let chunks = chunks(&original);
    let (start, end, in_cut) = chunks[3].clone();
    let cut = (start + (end - start) * 3 / 4) as usize;
    let cut_path = dir.path().join("cut.mcap");
    std::fs::write(&cut_path, &bytes[..cut]).unwrap();
    let before: Vec<Key> = chunks[..3].iter().flat_map(|c| c.2.clone()).collect();

    let plain = dir.path().join("plain-fixed.mcap");
    let report = recover(&cut_path, &plain, &RecoverOptions::default()).unwrap();
    assert_eq!(keys_of(&read_all(&plain)), before);
    assert!(
        report.lost > 0 && report.lost < in_cut.len() as u64,
        "{report}"
    );
    // What is lost is said as a time range: after the last kept message.
    assert_eq!(report.last_kept_ns, before.last().map(|k| k.2), "{report}");
    assert!(report.input_written_ns.is_some());
    assert!(
        report
            .to_string()
            .contains("lost: whatever was recorded after the last kept message"),
        "{report}"
    );

    let salvaged = dir.path().join("salvaged.mcap");
    let options = RecoverOptions {
        salvage_cut_chunk: true,
        ..RecoverOptions::default()
    };
    let report = recover(&cut_path, &salvaged, &options).unwrap();
    let got = keys_of(&read_all(&salvaged));
    assert!(got.len() > before.len() && got.len() < before.len() + in_cut.len());
    assert_eq!(&got[..before.len()], &before[..]);
    assert_eq!(&got[before.len()..], &in_cut[..got.len() - before.len()]);
    assert_eq!(report.kept, got.len() as u64);
}
