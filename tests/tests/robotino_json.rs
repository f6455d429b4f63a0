//! A short Robotino run with every process publishing JSON
//! (`lab run --format json`, which gives sim-robotino, the runner and the
//! learner the shared `--format json` flag): it completes and the log's
//! states, actions, rollouts, policies and episode requests are JSON.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_json_channel, assert_success, experiment_with, finish, free_port, lab_run, read_json,
    run_dir, temp_dir, unique_run, RUN_WAIT,
};
use runlog::LogFile;

#[tokio::test(flavor = "multi_thread")]
async fn a_short_robotino_run_in_json_completes() {
    let tmp = temp_dir();
    // 1 random episode of 4 steps and 1 learned one of 3, a small policy
    // and few optimiser steps: the run, not the learning, is under test.
    let experiment = experiment_with(
        "robotino-mug",
        tmp.path(),
        "robotino-json",
        &[
            ("random_episodes", "1"),
            ("random_horizon", "4"),
            ("learn_episodes", "1"),
            ("horizon", "3"),
            ("train_line_searches", "10"),
            ("centres", "3"),
            ("max_line_searches", "3"),
            ("max_evals", "30"),
            ("first_restarts", "0"),
        ],
    );
    let out = temp_dir();
    let child = lab_run(
        &experiment,
        out.path(),
        &unique_run("robotino-json"),
        free_port(),
    )
    .args(["--format", "json"])
    .spawn()
    .expect("spawn lab");
    let done = finish(child, "lab run (Robotino, JSON)", RUN_WAIT).await;
    assert_success(&done, "lab run --format json");
    let dir = run_dir(out.path());
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 2, "{summary}");
    assert_eq!(episodes[0]["transitions"], 4, "{summary}");
    assert_eq!(episodes[1]["transitions"], 3, "{summary}");
    let log = LogFile::open(&dir.join("log.mcap")).expect("log.mcap");
    assert_json_channel(&log, "/state", "StateMsg");
    assert_json_channel(&log, "/rollout", "RolloutMsg");
    assert_json_channel(&log, "/action", "ActionMsg");
    assert_json_channel(&log, "/policy", "PolicyMsg");
    assert_json_channel(&log, "/episode", "EpisodeRequest");
}
