//! The recording contracts, tested by name:
//!
//! * record A == record B: two lockstep runs with the same seed write the
//!   same payload sequence on every protocol channel (episode requests,
//!   states, actions, rollouts, policies). Status messages carry wall-clock
//!   timings and are outside the contract.
//! * re-learning from a log reproduces the logged policies bit for bit:
//!   `learner --from-mcap` (no plant, no bus) rebuilds the dataset from the
//!   recorded rollouts and re-learns every policy with the logged
//!   experiment's seeds.
//!
//! (record A == replay(A) is tested in `recorder/tests/replay.rs`.)

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

mod recorder_support;

use e2e_tests::{
    assert_success, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run, RUN_WAIT,
};
use recorder_support::*;
use std::ffi::OsStr;

#[tokio::test(flavor = "multi_thread")]
async fn contract_record_a_equals_record_b_for_the_same_seed() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "contract-ab", 2);
    let outs: Vec<_> = (0..2).map(|_| temp_dir()).collect();
    let mut children = Vec::new();
    for (i, out) in outs.iter().enumerate() {
        let mut cmd = lab_run(
            &experiment,
            out.path(),
            &unique_run(&format!("contract-ab{i}")),
            free_port(),
        );
        cmd.args(["--seed", "11"]);
        children.push(cmd.spawn().expect("spawn lab"));
    }
    let mut logs = Vec::new();
    for (i, child) in children.into_iter().enumerate() {
        let done = finish(child, &format!("lab run {i}"), RUN_WAIT).await;
        assert_success(&done, &format!("lab run {i}"));
        logs.push(log_payloads(&run_dir(outs[i].path()).join("log.mcap")));
    }
    let (a, b) = (&logs[0], &logs[1]);
    for channel in PROTOCOL {
        let (pa, pb) = (&a[channel], &b[channel]);
        assert!(!pa.is_empty(), "nothing recorded on {channel}");
        assert_eq!(pa.len(), pb.len(), "{channel}: message counts differ");
        if let Some(i) = (0..pa.len()).find(|&i| pa[i] != pb[i]) {
            panic!("{channel}: message {i} differs between the two runs");
        }
    }
    // The same channels, statuses included.
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the runs recorded different channels"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn contract_relearning_from_a_log_reproduces_the_logged_policies_bit_for_bit() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "contract-relearn", 3);
    let out = temp_dir();
    let child = lab_run(&experiment, out.path(), &unique_run("relearn"), free_port())
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run");
    let dir = run_dir(out.path());
    let log = dir.join("log.mcap");
    let relearned_path = tmp.path().join("relearned.json");

    let relearn = run_bin(
        "learner",
        &[
            OsStr::new("--from-mcap"),
            log.as_os_str(),
            OsStr::new("--check"),
            OsStr::new("--out"),
            relearned_path.as_os_str(),
        ],
    )
    .await;
    assert_success(&relearn, "learner --from-mcap --check");
    let identical = relearn
        .stdout
        .lines()
        .filter(|l| l.ends_with("identical to the log"))
        .count();
    assert_eq!(identical, 3, "{}", relearn.stdout);

    // Bit for bit against what lab saw on the bus, too.
    let logged: Vec<bus::PolicyMsg> =
        serde_json::from_value(read_json(&dir.join("policies.json"))).unwrap();
    let relearned: Vec<bus::PolicyMsg> =
        serde_json::from_value(read_json(&relearned_path)).unwrap();
    assert_eq!(logged.len(), 4);
    assert_eq!(relearned.len(), 3);
    for (r, l) in relearned.iter().zip(&logged[1..]) {
        assert!(
            learner::offline::same_bits(r, l),
            "policy v{} differs from the logged one",
            r.version
        );
    }

    // The library gives the same, and the dataset is the recorded one.
    let run = learner::offline::read_run(&log, false).unwrap();
    let exp = run.experiment().unwrap();
    assert_eq!(run.episodes.len(), 4);
    let rollouts: Vec<bus::RolloutMsg> =
        serde_json::from_value(read_json(&dir.join("rollouts.json"))).unwrap();
    assert_eq!(run.rollouts(), rollouts);
    let again = learner::offline::relearn(&run, &exp, None, &mut |_, _| {}).unwrap();
    assert_eq!(again.len(), 3);
    assert!(again.iter().all(|r| r.identical() == Some(true)));

    // `--from`: this run's data and final policy start another experiment.
    let mut next = exp.clone();
    next.protocol.random_episodes = 0;
    let prepared = learner::offline::Preload::from_run(&run, &next)
        .unwrap()
        .prepare(&next)
        .unwrap();
    assert_eq!(prepared.dataset.len(), 60);
    assert_eq!(prepared.episode_offset, 0);
    let warm = prepared.warm_start.expect("a warm start");
    let last = &again[2].improvement.controller;
    for x in [[10.0, 0.0], [45.0, 30.0], [88.0, -5.0]] {
        let (a, b) = (warm.action(&x).unwrap(), last.action(&x).unwrap());
        assert!((a[0] - b[0]).abs() < 1e-9, "at {x:?}: {a:?} vs {b:?}");
    }
    // A run of another experiment is refused with a reason.
    let mut other = exp.clone();
    other.protocol.learn_episodes = 5;
    other.seed += 1;
    let err = learner::offline::Preload::resume(&run, &other).unwrap_err();
    assert!(
        err.to_string()
            .contains("is not episode 0 of this experiment"),
        "{err}"
    );
}
