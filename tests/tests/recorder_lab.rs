//! The recorder in a real `lab run`: everything the processes publish is in
//! `log.mcap`, which Python's `mcap` reads independently; and a recorder
//! SIGKILLed mid-run loses at most its open chunk (`recorder recover`),
//! stops the run with an error (never silently), leaves results that hold
//! exactly what the log holds, and `lab run --resume` completes the run
//! with every episode once.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

mod recorder_support;

use e2e_tests::{
    assert_success, children_of, client, finish, free_port, lab_run, read_json, run_dir, temp_dir,
    unique_run, wait_listening, RUN_WAIT,
};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use recorder_support::*;
use runlog::LogFile;
use serde_json::json;
use std::ffi::OsStr;
use std::time::{Duration, Instant};

fn schemas() -> serde_json::Value {
    json!({
        "episode": "pilco.EpisodeRequest.v1",
        "state": "pilco.StateMsg.v1",
        "action": "pilco.ActionMsg.v1",
        "rollout": "pilco.RolloutMsg.v1",
        "policy": "pilco.PolicyMsg.v1",
        "prediction": "pilco.PredictionMsg.v1",
        "status/learner": "pilco.StatusMsg.v1",
    })
}

#[tokio::test(flavor = "multi_thread")]
async fn a_lab_run_is_recorded_completely_and_python_mcap_reads_it() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "recorded", 2);
    let out = temp_dir();
    let run = unique_run("recorded");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    // The first episode waits for the test's subscriber.
    cmd.args(["--wait-for", TAP]);
    let lab = cmd.spawn().expect("spawn lab");
    wait_listening(port).await;
    let session = client(port, &run).await;
    let tap = Tap::start(&session, &run).await;
    let done = finish(lab, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run");

    let dir = run_dir(out.path());
    let log = dir.join("log.mcap");
    let recorded = log_payloads(&log);
    let seen = tap.seen();
    // Every protocol message the processes published, in order, byte for
    // byte, as the test's own subscriber received them.
    for channel in PROTOCOL {
        let published: Vec<&Vec<u8>> = seen
            .iter()
            .filter(|t| t.channel == channel)
            .map(|t| &t.payload)
            .collect();
        let logged: Vec<&Vec<u8>> = recorded.get(channel).into_iter().flatten().collect();
        assert!(!published.is_empty(), "nothing published on {channel}");
        assert_eq!(logged.len(), published.len(), "{channel}");
        assert!(logged == published, "{channel}: the payloads differ");
    }
    // Statuses: the test sees them only from its token on; the log has
    // those and the earlier ones.
    let learner_status: Vec<&Vec<u8>> = seen
        .iter()
        .filter(|t| t.channel == "status/learner")
        .map(|t| &t.payload)
        .collect();
    let logged_status = &recorded["status/learner"];
    assert!(logged_status.len() >= learner_status.len());
    assert!(logged_status.ends_with(&learner_status.into_iter().cloned().collect::<Vec<_>>()));

    // And the counts agree with what lab wrote.
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().unwrap();
    let rollouts = read_json(&dir.join("rollouts.json"));
    let policies = read_json(&dir.join("policies.json"));
    let transitions = summary["total_transitions"].as_u64().unwrap() as usize;
    let n = counts(&recorded);
    assert_eq!(n["rollout"], rollouts.as_array().unwrap().len());
    assert_eq!(n["rollout"], 3);
    assert_eq!(n["episode"], episodes.len());
    assert_eq!(n["policy"], policies.as_array().unwrap().len());
    assert_eq!(n["state"], transitions);
    assert_eq!(n["action"], transitions);
    let info = LogFile::open(&log).unwrap();
    assert!(info.unfinished().is_none());
    let end = info
        .metadata_named(runlog::META_RECORDING_END)
        .unwrap()
        .expect("pilco.recording.end");
    assert_eq!(end["dropped"], "0");

    // The JSON export, for Foxglove.
    let exported = tmp.path().join("log.json.mcap");
    let export = run_bin(
        "recorder",
        &[
            OsStr::new("export"),
            log.as_os_str(),
            OsStr::new("--format"),
            OsStr::new("json-mcap"),
            OsStr::new("--out"),
            exported.as_os_str(),
        ],
    )
    .await;
    assert_success(&export, "recorder export");

    let python = python();
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let expected = json!({
        "run": run,
        "config": config,
        "channels": n,
        "schemas": schemas(),
    });
    python_check(&python, &log, Some(&exported), &expected, tmp.path());
}

/// The recorder's chunk interval (its default, which `lab` uses).
const CHUNK_INTERVAL: Duration = Duration::from_millis(100);
/// Scheduling allowance on a loaded machine on top of the interval.
const SLACK: Duration = Duration::from_millis(400);

#[tokio::test(flavor = "multi_thread")]
async fn a_recorder_killed_mid_run_loses_at_most_its_open_chunk() {
    let tmp = temp_dir();
    // 20 restarts make the learning iteration after episode 1 take seconds
    // (3.5 s here; the default 3 take about 0.7 s, too close to the kill
    // 0.6 s after that episode), so the kill lands in it.
    let experiment = e2e_tests::valve_experiment(
        tmp.path(),
        "killed",
        &[("learn_episodes", "2"), ("restarts", "20")],
    );
    let out = temp_dir();
    let run = unique_run("killed");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    cmd.args(["--wait-for", TAP]);
    let lab = cmd.spawn().expect("spawn lab");
    let lab_pid = lab.id().expect("lab pid");
    wait_listening(port).await;
    let session = client(port, &run).await;
    let tap = Tap::start(&session, &run).await;
    tap.wait_for("rollout", 2).await;
    // Let what was published so far age past the chunk interval (what the
    // test checks), then kill.
    tokio::time::sleep(CHUNK_INTERVAL + SLACK + Duration::from_millis(100)).await;
    let recorder_pid = children_of(lab_pid)
        .into_iter()
        .find(|(_, name)| name == "recorder")
        .expect("the recorder is a child of lab")
        .0;
    let killed_at = Instant::now();
    kill(Pid::from_raw(recorder_pid), Signal::SIGKILL).expect("kill the recorder");
    let seen = tap.seen();

    // The run stops, and says why.
    let done = finish(lab, "lab run", RUN_WAIT).await;
    assert!(!done.status.success(), "lab succeeded without its recorder");
    assert!(
        done.stderr.contains("the recorder ended mid-run"),
        "{}",
        done.stderr
    );

    let dir = run_dir(out.path());
    let log = dir.join("log.mcap");
    // The results hold exactly the episodes the log holds.
    let logged = learner::offline::read_run(&log, true).unwrap();
    let rollouts: Vec<bus::RolloutMsg> =
        serde_json::from_value(read_json(&dir.join("rollouts.json"))).unwrap();
    assert!(
        logged.episodes.len() >= 2,
        "{} logged",
        logged.episodes.len()
    );
    assert_eq!(rollouts, logged.rollouts());
    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(
        summary["episodes"].as_array().unwrap().len(),
        logged.episodes.len()
    );
    let cut = LogFile::open(&log).unwrap();
    assert!(
        cut.unfinished().is_some(),
        "the killed recorder's file is finished"
    );
    let recovered = tmp.path().join("recovered.mcap");
    let rec = run_bin(
        "recorder",
        &[
            OsStr::new("recover"),
            log.as_os_str(),
            recovered.as_os_str(),
        ],
    )
    .await;
    assert_success(&rec, "recorder recover");
    let fixed = LogFile::open(&recovered).unwrap();
    assert!(fixed.unfinished().is_none());
    assert!(fixed.summary().is_some());

    let payloads = log_payloads(&recovered);
    let cutoff = killed_at - (CHUNK_INTERVAL + SLACK);
    let mut old_rollouts = 0;
    for channel in PROTOCOL {
        let tapped: Vec<&Vec<u8>> = seen
            .iter()
            .filter(|t| t.channel == channel)
            .map(|t| &t.payload)
            .collect();
        let must = seen
            .iter()
            .filter(|t| t.channel == channel && t.at < cutoff)
            .count();
        if channel == "rollout" {
            old_rollouts = must;
        }
        let kept: Vec<&Vec<u8>> = payloads.get(channel).into_iter().flatten().collect();
        // In order, nothing invented: a prefix of what was published ...
        assert!(
            kept.len() <= tapped.len() && kept[..] == tapped[..kept.len()],
            "{channel}: the recovered messages are not a prefix of the published ones"
        );
        // ... holding every message older than the chunk interval.
        assert!(
            kept.len() >= must,
            "{channel}: {} recovered, but {must} were published more than {:?} before the kill",
            kept.len(),
            CHUNK_INTERVAL + SLACK
        );
    }
    assert!(
        old_rollouts >= 2,
        "the check covered {old_rollouts} episodes"
    );

    let python = python();
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let expected = json!({
        "run": run,
        "config": config,
        "channels": counts(&payloads),
        "schemas": schemas(),
        "recording_end": false,
    });
    python_check(&python, &recovered, None, &expected, tmp.path());

    // Resumed: the run completes, every episode once, the logged ones as
    // they were; the log chain holds exactly the results.
    let (_, after) = resumed(&dir, 3).await;
    assert_eq!(after[..rollouts.len()], rollouts[..]);
    let whole = learner::offline::read_run(&dir.join("log.mcap"), true).unwrap();
    assert_eq!(whole.rollouts(), after);
}
