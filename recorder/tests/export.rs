//! Export round trips: CSV and JSON MCAP.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use bus::{ActionMsg, StateMsg, StatusMsg};
use common::*;
use recorder::{export_csv, export_json_mcap, KnownType, LogFile};
use std::collections::BTreeMap;

/// A minimal RFC 4180 reader (quoted cells, doubled quotes).
fn parse_csv(text: &str) -> Vec<Vec<String>> {
    let mut rows = Vec::new();
    let mut row = Vec::new();
    let mut cell = String::new();
    let mut quoted = false;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                cell.push('"');
                chars.next();
            }
            (true, '"') => quoted = false,
            (true, c) => cell.push(c),
            (false, '"') => quoted = true,
            (false, ',') => row.push(std::mem::take(&mut cell)),
            (false, '\n') => {
                row.push(std::mem::take(&mut cell));
                rows.push(std::mem::take(&mut row));
            }
            (false, c) => cell.push(c),
        }
    }
    rows
}

async fn recorded(dir: &std::path::Path) -> (std::path::PathBuf, bus::RunName, Vec<Sent>) {
    let out = dir.join("log.mcap");
    let run = unique_run("export");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let samples = mixed_traffic(&keys, 25);
    record_traffic(&keys, &out, &samples, |_| {}).await;
    (out, run, samples)
}

fn decode_sent<M: bus::Message>(samples: &[Sent], suffix: &str) -> Vec<M> {
    samples
        .iter()
        .filter(|s| s.key.ends_with(suffix))
        .map(|s| bus::decode_parts::<M>(&s.key, &s.encoding, &s.payload, &bus::Dims::ANY).unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn csv_export_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let (log_path, run, samples) = recorded(dir.path()).await;
    let log = LogFile::open(&log_path).unwrap();
    let csv_dir = dir.path().join("csv");
    let report = export_csv(&log, &csv_dir, false, false).unwrap();

    // Raw, foreign-version and delete channels are skipped, with reasons.
    let skipped: BTreeMap<String, String> = report
        .skipped
        .iter()
        .map(|s| (s.topic.clone(), s.reason.clone()))
        .collect();
    assert_eq!(report.skipped.len(), 3, "{:?}", report.skipped);
    assert!(
        skipped[&format!("pilco/{run}/custom/log")].contains("delete")
            || skipped[&format!("pilco/{run}/custom/log")].contains("text/plain")
    );
    assert!(
        skipped[&format!("pilco/{run}/future")].contains("unknown message type or schema version")
    );
    assert!(report.rejected.is_empty());

    let read = |name: &str| -> Vec<Vec<String>> {
        parse_csv(&std::fs::read_to_string(csv_dir.join(name)).unwrap())
    };
    // StateMsg: episode, step, t_secs, x0, x1.
    let states = read(&format!("pilco.{run}.state.csv"));
    assert_eq!(
        states[0],
        [
            "log_time_ns",
            "publish_time_ns",
            "sequence",
            "episode",
            "step",
            "t_secs",
            "x0",
            "x1"
        ]
    );
    let sent_states = decode_sent::<StateMsg>(&samples, "/state");
    assert_eq!(states.len() - 1, sent_states.len());
    for (row, sent) in states[1..].iter().zip(&sent_states) {
        let back = StateMsg {
            episode: row[3].parse().unwrap(),
            step: row[4].parse().unwrap(),
            t_secs: row[5].parse().unwrap(),
            x: vec![row[6].parse().unwrap(), row[7].parse().unwrap()],
        };
        assert_eq!(&back, sent, "exact round trip of every number");
    }
    // ActionMsg from a JSON channel.
    let actions = read(&format!("pilco.{run}.action.csv"));
    assert_eq!(
        &actions[0][3..],
        ["episode", "step", "policy_version", "u0"]
    );
    let sent_actions = decode_sent::<ActionMsg>(&samples, "/action");
    for (row, sent) in actions[1..].iter().zip(&sent_actions) {
        assert_eq!(row[6].parse::<f64>().unwrap(), sent.u[0]);
        assert_eq!(row[5].parse::<u64>().unwrap(), sent.policy_version);
    }
    // StatusMsg with quotes and commas in its text, and absent options.
    let status = read(&format!("pilco.{run}.status.learner.csv"));
    let header = &status[0];
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let sent_status = decode_sent::<StatusMsg>(&samples, "/status/learner");
    assert_eq!(status[1][col("message")], sent_status[0].message);
    assert_eq!(status[1][col("phase")], "training");
    assert_eq!(status[1][col("timings0.label")], "train");
    let sim = read(&format!("pilco.{run}.status.sim-valve.csv"));
    let header = &sim[0];
    assert_eq!(sim[1][header.iter().position(|h| h == "nlml").unwrap()], "");
    // Rollout matrices.
    let rollout = read(&format!("pilco.{run}.rollout.csv"));
    assert!(rollout[0].contains(&"states25_1".to_owned()));
    assert!(rollout[0].contains(&"actions_applied24_0".to_owned()));
    // Counts match the report.
    for c in &report.channels {
        let rows = parse_csv(&std::fs::read_to_string(c.path.as_ref().unwrap()).unwrap());
        assert_eq!(rows.len() as u64 - 1, c.messages, "{}", c.topic);
        assert!(
            rows.iter().all(|r| r.len() == c.columns.len()),
            "{}",
            c.topic
        );
    }
    // Exporting again refuses to overwrite, unless asked.
    assert!(export_csv(&log, &csv_dir, false, false).is_err());
    export_csv(&log, &csv_dir, false, true).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_mcap_export_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let (log_path, run, samples) = recorded(dir.path()).await;
    let log = LogFile::open(&log_path).unwrap();
    let out = dir.path().join("log.json.mcap");
    let report = export_json_mcap(&log, &out, false, false).unwrap();
    assert_eq!(report.skipped.len(), 3);
    assert!(report.metadata >= 2);

    let exported = read_all(&out);
    for m in &exported {
        assert_eq!(m.message_encoding, "json");
        let (name, encoding) = m.schema.clone().unwrap();
        assert_eq!(encoding, "jsonschema");
        assert!(KnownType::from_schema_name(&name).is_some(), "{name}");
    }
    let states: Vec<StateMsg> = exported
        .iter()
        .filter(|m| m.topic == format!("pilco/{run}/state"))
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    assert_eq!(states, decode_sent::<StateMsg>(&samples, "/state"));
    let status: Vec<StatusMsg> = exported
        .iter()
        .filter(|m| m.topic.ends_with("/status/learner"))
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    assert_eq!(
        status,
        decode_sent::<StatusMsg>(&samples, "/status/learner")
    );
    // Times and sequence numbers are those of the original.
    let original: BTreeMap<(String, u32), (u64, u64)> = read_all(&log_path)
        .into_iter()
        .map(|m| ((m.topic, m.sequence), (m.log_time, m.publish_time)))
        .collect();
    for m in &exported {
        assert_eq!(
            original[&(m.topic.clone(), m.sequence)],
            (m.log_time, m.publish_time)
        );
    }
    // The export is itself a log our tools read.
    let again = LogFile::open(&out).unwrap();
    assert!(again
        .metadata_named(recorder::record::META_RECORDING)
        .unwrap()
        .is_some());
    assert_eq!(
        again.read_typed::<StateMsg>("/state").unwrap().len(),
        states.len()
    );
}
