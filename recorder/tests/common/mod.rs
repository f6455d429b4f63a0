//! Shared helpers: isolated Zenoh sessions, test traffic, reading back.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use bus::{
    ActionMsg, ControllerParams, EpisodeMode, EpisodeRequest, Message, Phase, PolicyMsg,
    RolloutMsg, RunKeys, RunName, StateMsg, StatusMsg, WireFormat, ZenohArgs,
};
use recorder::record::{self, RecordOptions, RecordingHandle};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// Every wait in the tests is bounded by this.
pub const TIMEOUT: Duration = Duration::from_secs(20);

/// A free TCP port on the loopback interface.
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    listener.local_addr().expect("addr").port()
}

/// A run name no other test (or test process) uses.
pub fn unique_run(prefix: &str) -> RunName {
    static N: AtomicU32 = AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    RunName::new(&format!(
        "{prefix}-{}-{}-{nanos}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
    .unwrap()
}

/// Peer mode, multicast and gossip scouting off, explicit loopback endpoints.
pub async fn open_peer(run: &RunName, listen: Option<u16>, connect: Option<u16>) -> Session {
    let mut args = ZenohArgs::new(run.clone());
    if let Some(p) = listen {
        args.listen = vec![format!("tcp/127.0.0.1:{p}")];
    }
    if let Some(p) = connect {
        args.connect = vec![format!("tcp/127.0.0.1:{p}")];
    }
    let mut config = args.to_config().unwrap();
    config
        .insert_json5("scouting/gossip/enabled", "false")
        .unwrap();
    zenoh::open(config).await.unwrap()
}

/// Two connected sessions on a fresh port: (listener, connector).
pub async fn session_pair(run: &RunName) -> (Session, Session, u16) {
    let port = free_port();
    let a = open_peer(run, Some(port), None).await;
    let b = open_peer(run, None, Some(port)).await;
    (a, b, port)
}

/// Waits (bounded) until `node`'s liveliness token is visible from `session`.
pub async fn wait_alive(session: &Session, keys: &RunKeys, node: &str) {
    bus::wait_for_alive(session, keys, &[bus::NodeName::new(node).unwrap()], TIMEOUT)
        .await
        .unwrap();
}

/// One sample to publish.
#[derive(Debug, Clone, PartialEq)]
pub struct Sent {
    pub key: String,
    pub encoding: Encoding,
    pub payload: Vec<u8>,
    pub kind: SampleKind,
    pub timestamped: bool,
}

fn sent<M: Message>(key: String, msg: &M, format: WireFormat) -> Sent {
    Sent {
        key,
        encoding: bus::encoding_for::<M>(format),
        payload: bus::encode_payload(msg, format).unwrap(),
        kind: SampleKind::Put,
        timestamped: false,
    }
}

/// A state message of episode `e`, step `s`.
pub fn state(e: u64, s: u32) -> StateMsg {
    StateMsg {
        episode: e,
        step: s,
        t_secs: f64::from(s) * 0.1,
        x: vec![10.0 - f64::from(s) / 3.0, f64::from(s).sin()],
    }
}

/// Mixed traffic of one run: every bus type, both formats, a raw channel,
/// a foreign schema version, a delete, and some timestamped samples.
pub fn mixed_traffic(keys: &RunKeys, steps: u32) -> Vec<Sent> {
    let learner = bus::NodeName::new("learner").unwrap();
    let sim = bus::NodeName::new("sim-valve").unwrap();
    let mut out = vec![sent(
        keys.episode().to_string(),
        &EpisodeRequest {
            episode: 0,
            policy_version: 0,
            horizon: steps,
            mode: EpisodeMode::Random,
            seed: 7,
        },
        WireFormat::Bincode,
    )];
    for s in 0..steps {
        let mut st = sent(keys.state().to_string(), &state(0, s), WireFormat::Bincode);
        st.timestamped = s % 2 == 0;
        out.push(st);
        out.push(sent(
            keys.action().to_string(),
            &ActionMsg {
                episode: 0,
                step: s,
                policy_version: 0,
                u: vec![f64::from(s) * 0.25 - 1.0],
            },
            WireFormat::Json,
        ));
        if s % 5 == 0 {
            out.push(sent(
                keys.status(&sim).to_string(),
                &StatusMsg {
                    node: "sim-valve".into(),
                    phase: Phase::Rollout,
                    episode: Some(0),
                    iteration: None,
                    predicted_j: None,
                    nlml: None,
                    elapsed_secs: f64::from(s),
                    timings: vec![],
                    message: String::new(),
                },
                WireFormat::Json,
            ));
        }
    }
    out.push(sent(
        keys.rollout().to_string(),
        &RolloutMsg {
            episode: 0,
            policy_version: 0,
            states: (0..=steps).map(|s| state(0, s).x).collect(),
            actions_applied: (0..steps).map(|s| vec![f64::from(s)]).collect(),
            late_steps: 0,
            step_costs: (0..=steps).map(|s| 1.0 / (1.0 + f64::from(s))).collect(),
            cost: 2.5,
        },
        WireFormat::Bincode,
    ));
    out.push(sent(
        keys.policy().to_string(),
        &PolicyMsg {
            version: 1,
            controller: ControllerParams::Linear {
                w: vec![vec![0.1, -0.2]],
                b: vec![0.05],
            },
            u_max: vec![20.0],
        },
        WireFormat::Bincode,
    ));
    out.push(sent(
        keys.status(&learner).to_string(),
        &StatusMsg {
            node: "learner".into(),
            phase: Phase::Training,
            episode: Some(0),
            iteration: Some(1),
            predicted_j: Some(3.5),
            nlml: Some(-12.25),
            elapsed_secs: 1.0,
            timings: vec![bus::Timing {
                label: "train".into(),
                secs: 0.5,
            }],
            message: "a \"quoted\", comma".into(),
        },
        WireFormat::Json,
    ));
    let custom = format!("{}/custom/log", keys.prefix());
    for i in 0..3 {
        out.push(Sent {
            key: custom.clone(),
            encoding: Encoding::TEXT_PLAIN,
            payload: format!("line {i}").into_bytes(),
            kind: SampleKind::Put,
            timestamped: i == 1,
        });
    }
    out.push(Sent {
        key: format!("{}/future", keys.prefix()),
        encoding: Encoding::from("application/octet-stream;pilco/StateMsg/v2"),
        payload: vec![1, 2, 3],
        kind: SampleKind::Put,
        timestamped: false,
    });
    out.push(Sent {
        key: format!("{}/custom/log", keys.prefix()),
        encoding: Encoding::default(),
        payload: Vec::new(),
        kind: SampleKind::Delete,
        timestamped: false,
    });
    out
}

/// Publishes `samples` in order, reliably; returns the timestamps (ns) of
/// the timestamped ones, by index.
pub async fn publish(session: &Session, samples: &[Sent]) -> BTreeMap<usize, u64> {
    let mut stamps = BTreeMap::new();
    for (i, s) in samples.iter().enumerate() {
        match s.kind {
            SampleKind::Put => {
                let mut put = session
                    .put(s.key.clone(), s.payload.clone())
                    .encoding(s.encoding.clone())
                    .congestion_control(CongestionControl::Block);
                if s.timestamped {
                    let ts = session.new_timestamp();
                    stamps.insert(i, ts.get_time().as_nanos());
                    put = put.timestamp(ts);
                }
                put.await.unwrap();
            }
            SampleKind::Delete => session
                .delete(s.key.clone())
                .congestion_control(CongestionControl::Block)
                .await
                .unwrap(),
        }
    }
    stamps
}

/// Starts a recorder on `session` for `keys` into `out`.
pub async fn start_recorder(
    session: &Session,
    keys: &RunKeys,
    out: &Path,
    tweak: impl FnOnce(&mut RecordOptions),
) -> RecordingHandle {
    let mut options = RecordOptions::new(keys.clone());
    tweak(&mut options);
    record::start(session, out, options).await.unwrap()
}

/// A message as read back by the `mcap` crate's own strict reader.
#[derive(Debug, Clone, PartialEq)]
pub struct Read {
    pub topic: String,
    pub message_encoding: String,
    pub zenoh_encoding: Option<String>,
    pub kind: Option<String>,
    pub schema: Option<(String, String)>,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// Reads every message of a finished file with `mcap::MessageStream`
/// (which requires the end magic).
pub fn read_all(path: &Path) -> Vec<Read> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            Read {
                topic: m.channel.topic.clone(),
                message_encoding: m.channel.message_encoding.clone(),
                zenoh_encoding: m.channel.metadata.get("zenoh.encoding").cloned(),
                kind: m.channel.metadata.get("zenoh.kind").cloned(),
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| (s.name.clone(), s.encoding.clone())),
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data.into_owned(),
            }
        })
        .collect()
}

/// Payload sequences per (topic, zenoh encoding, kind).
pub fn by_channel(messages: &[Read]) -> BTreeMap<(String, String, String), Vec<Vec<u8>>> {
    let mut out: BTreeMap<_, Vec<Vec<u8>>> = BTreeMap::new();
    for m in messages {
        out.entry((
            m.topic.clone(),
            m.zenoh_encoding.clone().unwrap_or_default(),
            m.kind.clone().unwrap_or_default(),
        ))
        .or_default()
        .push(m.data.clone());
    }
    out
}

/// The same, for what was published.
pub fn sent_by_channel(samples: &[Sent]) -> BTreeMap<(String, String, String), Vec<Vec<u8>>> {
    let mut out: BTreeMap<_, Vec<Vec<u8>>> = BTreeMap::new();
    for s in samples {
        let kind = match s.kind {
            SampleKind::Put => "put",
            SampleKind::Delete => "delete",
        };
        out.entry((s.key.clone(), s.encoding.to_string(), kind.to_owned()))
            .or_default()
            .push(s.payload.clone());
    }
    out
}

/// Records `samples` published from a second session into `out`; returns
/// the recorder's stats and the publisher's timestamps.
pub async fn record_traffic(
    keys: &RunKeys,
    out: &Path,
    samples: &[Sent],
    tweak: impl FnOnce(&mut RecordOptions),
) -> (recorder::RecordStats, BTreeMap<usize, u64>) {
    let (rec_session, pub_session, _port) = session_pair(keys.run()).await;
    let handle = start_recorder(&rec_session, keys, out, tweak).await;
    wait_alive(&pub_session, keys, "recorder").await;
    let stamps = publish(&pub_session, samples).await;
    handle
        .wait_written(samples.len() as u64, TIMEOUT)
        .await
        .unwrap();
    let stats = handle.stop("test done").await.unwrap();
    pub_session.close().await.unwrap();
    rec_session.close().await.unwrap();
    (stats, stamps)
}
