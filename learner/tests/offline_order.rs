//! `read_run` pairs rollouts with requests in publish order: the recorder
//! can receive a plant's rollout before the learner's request that caused
//! it (seen in a real Robotino log: the request reached the recorder 15 ms
//! late, 5 ms after the rollout), and that episode must not be lost.
#![allow(clippy::unwrap_used)] // test code: panics are the assertions

use bus::codec::{encode_payload, encoding_for};
use bus::{EpisodeMode, EpisodeRequest, Message, RolloutMsg, WireFormat};
use std::collections::BTreeMap;
use std::io::BufWriter;

fn request(episode: u64) -> EpisodeRequest {
    EpisodeRequest {
        episode,
        policy_version: 0,
        horizon: 2,
        mode: EpisodeMode::Random,
        seed: episode,
    }
}

fn rollout(episode: u64) -> RolloutMsg {
    let x = episode as f64;
    RolloutMsg {
        episode,
        policy_version: 0,
        states: vec![vec![x, 0.0], vec![x, 1.0], vec![x, 2.0]],
        actions_applied: vec![vec![0.5], vec![-0.5]],
        late_steps: 0,
        step_costs: vec![1.0, 1.0, 1.0],
        cost: 3.0,
    }
}

struct Log<W: std::io::Write + std::io::Seek> {
    writer: mcap::Writer<W>,
    channels: BTreeMap<&'static str, u16>,
    sequence: u32,
}

impl Log<BufWriter<std::fs::File>> {
    fn create(path: &std::path::Path) -> Self {
        let file = BufWriter::new(std::fs::File::create(path).unwrap());
        Log {
            writer: mcap::Writer::new(file).unwrap(),
            channels: BTreeMap::new(),
            sequence: 0,
        }
    }
}

impl<W: std::io::Write + std::io::Seek> Log<W> {
    fn channel<M: Message>(&mut self, topic: &'static str) -> u16 {
        if let Some(id) = self.channels.get(topic) {
            return *id;
        }
        let meta = BTreeMap::from([(
            runlog::META_ZENOH_ENCODING.to_string(),
            encoding_for::<M>(WireFormat::Bincode).to_string(),
        )]);
        let id = self.writer.add_channel(0, topic, "bincode", &meta).unwrap();
        self.channels.insert(topic, id);
        id
    }

    fn put<M: Message>(&mut self, topic: &'static str, msg: &M, log_time: u64, publish_time: u64) {
        let channel_id = self.channel::<M>(topic);
        self.sequence += 1;
        let data = encode_payload(msg, WireFormat::Bincode).unwrap();
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    log_time,
                    publish_time,
                },
                &data,
            )
            .unwrap();
    }
}

#[test]
fn a_rollout_received_before_its_request_still_answers_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.mcap");
    let mut log = Log::create(&path);
    let (req, out) = ("pilco/t/episode", "pilco/t/rollout");
    // Episode 0 in causal order.
    log.put(req, &request(0), 100, 90);
    log.put(out, &rollout(0), 200, 190);
    // Episode 1: the rollout (published at 290) is received at 300, the
    // request that caused it (published at 250) only at 310.
    log.put(out, &rollout(1), 300, 290);
    log.put(req, &request(1), 310, 250);
    // Episode 2 in order again.
    log.put(req, &request(2), 400, 390);
    log.put(out, &rollout(2), 500, 490);
    // A stale rollout of episode 1 received after the request of 2 (a
    // re-sent duplicate): not an episode of its own.
    log.put(out, &rollout(1), 510, 505);
    log.writer.finish().unwrap();
    drop(log);

    let run = learner::offline::read_run(&path, false).unwrap();
    let episodes: Vec<u64> = run.episodes.iter().map(|e| e.rollout.episode).collect();
    assert_eq!(
        episodes,
        vec![0, 1, 2],
        "every requested episode is found once"
    );
    for e in &run.episodes {
        assert_eq!(e.request.episode, e.rollout.episode);
    }
    // The receive times are kept as logged.
    let e1 = &run.episodes[1];
    assert_eq!((e1.requested_at_ns, e1.rolled_out_at_ns), (310, 300));
    assert_eq!(run.rollouts().len(), 3);
}

#[test]
fn without_timestamps_an_early_rollout_is_held_until_its_request() {
    // publish_time = receive time (samples without a Zenoh timestamp): the
    // rollout of episode 1 still comes first; it is held and matched.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.mcap");
    let mut log = Log::create(&path);
    let (req, out) = ("pilco/t/episode", "pilco/t/rollout");
    log.put(req, &request(0), 100, 100);
    log.put(out, &rollout(0), 200, 200);
    log.put(out, &rollout(1), 300, 300);
    log.put(req, &request(1), 310, 310);
    log.writer.finish().unwrap();
    drop(log);
    let run = learner::offline::read_run(&path, false).unwrap();
    let episodes: Vec<u64> = run.episodes.iter().map(|e| e.rollout.episode).collect();
    assert_eq!(episodes, vec![0, 1]);
}

#[test]
fn junk_and_rejected_messages_in_a_log_are_skipped_not_fatal() {
    // A log with the experiment (a 2-D state, 1-D action plant) in it,
    // recorded with junk on the run's keys: a rollout of the current
    // episode whose states have 3 entries (it made `--from-mcap` abort with
    // "state 0 has 3 entries, expected 2") and a forged rollout that failed
    // the sender check when recorded (filed under `rejected/`).
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.mcap");
    let mut log = Log::create(&path);
    let exp = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/valve.toml"),
    )
    .unwrap();
    log.writer
        .write_metadata(&mcap::records::Metadata {
            name: runlog::META_EXPERIMENT.into(),
            metadata: BTreeMap::from([("content".to_string(), exp)]),
        })
        .unwrap();
    let (req, out, rejected) = (
        "pilco/t/episode",
        "pilco/t/rollout",
        "pilco/t/rejected/rollout",
    );
    let mut forged = rollout(0);
    forged.cost = 0.0;
    forged.step_costs = vec![0.0; 3];
    let mut junk = rollout(1);
    junk.states = vec![vec![1.0, 0.0, 9.0]; 3];
    log.put(req, &request(0), 100, 100);
    log.put(rejected, &forged, 150, 150);
    log.put(out, &rollout(0), 200, 200);
    log.put(req, &request(1), 300, 300);
    log.put(out, &junk, 350, 350);
    log.put(out, &rollout(1), 400, 400);
    log.writer.finish().unwrap();
    drop(log);

    let run = learner::offline::read_run(&path, false).unwrap();
    let got: Vec<(u64, f64, usize)> = run
        .episodes
        .iter()
        .map(|e| (e.rollout.episode, e.rollout.cost, e.rollout.states[0].len()))
        .collect();
    assert_eq!(
        got,
        vec![(0, 3.0, 2), (1, 3.0, 2)],
        "the real rollouts, in order"
    );
    assert!(
        run.skipped
            .iter()
            .any(|(t, why)| t == rejected && why.contains("sender check")),
        "{:?}",
        run.skipped
    );
    assert!(
        run.skipped
            .iter()
            .any(|(t, why)| t == out && why.contains("3")),
        "{:?}",
        run.skipped
    );
}
