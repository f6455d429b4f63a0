//! Helpers of the recorder end-to-end tests (`recorder_*.rs`).
#![allow(dead_code, clippy::expect_used, clippy::unwrap_used)]

use bus::zenoh::sample::Sample;
use bus::zenoh::Session;
use bus::{declare_alive, NodeName, RunKeys};
use e2e_tests::{
    assert_success, bin, finish, free_port, read_json, valve_experiment, Finished, EVENT_WAIT,
    RUN_WAIT,
};
use runlog::LogFile;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::process::Command;

/// The name of the test's own liveliness token; `lab --wait-for tap` holds
/// the first episode until the test's subscriber is in place.
pub const TAP: &str = "tap";

/// The protocol channels every process publishes deterministically (status
/// messages carry wall-clock timings).
pub const PROTOCOL: [&str; 6] = [
    "episode",
    "state",
    "action",
    "rollout",
    "policy",
    "prediction",
];

/// A small valve experiment: 1 random + `learn` learned episodes, a short
/// optimisation (8 line searches, 1 restart), so a run takes seconds.
pub fn small_valve(dir: &Path, name: &str, learn: u32) -> PathBuf {
    valve_experiment(
        dir,
        name,
        &[
            ("learn_episodes", &learn.to_string()),
            ("max_line_searches", "8"),
            ("restarts", "1"),
        ],
    )
}

/// `lab run --resume <dir>` (`--resume-exact` if `exact`) on a free port,
/// output piped.
pub fn resume(dir: &Path, exact: bool) -> Command {
    let mut cmd = e2e_tests::lab_command();
    cmd.arg("run")
        .arg("--resume")
        .arg(dir)
        .arg("--listen")
        .arg(format!("tcp/127.0.0.1:{}", free_port()));
    if exact {
        cmd.arg("--resume-exact");
    }
    cmd
}

/// Runs `lab run --resume <dir>` to success and checks that the run then
/// has its `total` episodes once each, in order; returns `summary.json` and
/// `rollouts.json`.
pub async fn resumed(dir: &Path, total: usize) -> (serde_json::Value, Vec<bus::RolloutMsg>) {
    let done = finish(
        resume(dir, false).spawn().unwrap(),
        "lab run --resume",
        RUN_WAIT,
    )
    .await;
    assert_success(&done, "lab run --resume");
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), total, "{summary}");
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(e["index"], i);
    }
    let rollouts = serde_json::from_value(read_json(&dir.join("rollouts.json"))).unwrap();
    (summary, rollouts)
}

/// One sample the test's own subscriber saw.
#[derive(Debug, Clone)]
pub struct Tapped {
    /// Topic after `pilco/<run>/`.
    pub channel: String,
    /// The payload.
    pub payload: Vec<u8>,
    /// When the test received it.
    pub at: Instant,
}

/// The test's own subscriber on `pilco/<run>/**`, and its liveliness token
/// `alive/tap`, declared after it.
pub struct Tap {
    seen: Arc<Mutex<Vec<Tapped>>>,
    _subscriber: bus::zenoh::pubsub::Subscriber<()>,
    _token: bus::zenoh::liveliness::LivelinessToken,
}

impl Tap {
    /// Subscribes, then declares the token.
    pub async fn start(session: &Session, run: &str) -> Tap {
        let keys = RunKeys::for_run(run).unwrap();
        let seen = Arc::new(Mutex::new(Vec::new()));
        let prefix = format!("pilco/{run}/");
        let sink = Arc::clone(&seen);
        let subscriber = session
            .declare_subscriber(keys.all())
            .callback(move |sample: Sample| {
                let key = sample.key_expr().as_str();
                let channel = key.strip_prefix(&prefix).unwrap_or(key).to_owned();
                sink.lock().unwrap().push(Tapped {
                    channel,
                    payload: sample.payload().to_bytes().into_owned(),
                    at: Instant::now(),
                });
            })
            .await
            .unwrap();
        let token = declare_alive(session, &keys, &NodeName::new(TAP).unwrap())
            .await
            .unwrap();
        Tap {
            seen,
            _subscriber: subscriber,
            _token: token,
        }
    }

    /// Everything seen so far.
    pub fn seen(&self) -> Vec<Tapped> {
        self.seen.lock().unwrap().clone()
    }

    /// Waits (bounded) until `n` samples of `channel` were seen.
    pub async fn wait_for(&self, channel: &str, n: usize) {
        let deadline = Instant::now() + EVENT_WAIT;
        loop {
            let count = self
                .seen
                .lock()
                .unwrap()
                .iter()
                .filter(|t| t.channel == channel)
                .count();
            if count >= n {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "only {count} of {n} `{channel}` samples within {EVENT_WAIT:?}"
            );
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }
}

/// The payload sequences per channel (topic after `pilco/<run>/`) of a
/// log, in file order.
pub fn log_payloads(path: &Path) -> BTreeMap<String, Vec<Vec<u8>>> {
    let log = LogFile::open(path).unwrap_or_else(|e| panic!("{e}"));
    let mut out: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for m in log.messages().unwrap() {
        let m = m.unwrap_or_else(|e| panic!("{e}"));
        let topic = &m.channel.topic;
        let channel = topic
            .strip_prefix("pilco/")
            .and_then(|t| t.split_once('/'))
            .map_or(topic.as_str(), |(_, rest)| rest)
            .to_owned();
        out.entry(channel).or_default().push(m.data);
    }
    out
}

/// Per-channel counts of [`log_payloads`].
pub fn counts(payloads: &BTreeMap<String, Vec<Vec<u8>>>) -> BTreeMap<String, usize> {
    payloads.iter().map(|(k, v)| (k.clone(), v.len())).collect()
}

/// Runs a binary to completion (bounded), output captured.
pub async fn run_bin(name: &str, args: &[&std::ffi::OsStr]) -> Finished {
    let child = Command::new(bin(name))
        .args(args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {name}: {e}"));
    finish(child, name, RUN_WAIT).await
}

/// The Python with `mcap` and `jsonschema`: `PILCO_PYTHON` (as `.ci/run`
/// provides), else a virtualenv bootstrapped under the target directory
/// (`test-python`). Fails the test, saying how to install them, when
/// there is neither.
pub fn python() -> PathBuf {
    test_python::python()
}

/// Runs `tests/py/check_lab_log.py` and asserts it reports ok.
pub fn python_check(
    python: &Path,
    log: &Path,
    exported: Option<&Path>,
    expected: &serde_json::Value,
    dir: &Path,
) {
    let expected_path = dir.join("expected.json");
    std::fs::write(&expected_path, serde_json::to_vec(expected).unwrap()).unwrap();
    let script = e2e_tests::workspace()
        .join("tests")
        .join("py")
        .join("check_lab_log.py");
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(log)
        .arg(exported.map_or_else(|| PathBuf::from("-"), Path::to_path_buf))
        .arg(&expected_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "python check failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.starts_with("ok:"), "{stdout}");
    eprintln!("python: {stdout}");
}
