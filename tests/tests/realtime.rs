//! Real-time mode with a runner too slow for the control period: every
//! step's action is late, the plant applies the fallback (hold last; zero
//! at the start, so zero throughout) and counts the late steps.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_success, finish, free_port, lab_run, read_json, run_dir, run_secret, spawn_runner,
    temp_dir, unique_run, valve_experiment, wait_listening, RUN_WAIT,
};

#[tokio::test(flavor = "multi_thread")]
async fn late_actions_are_replaced_and_counted() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "realtime", &[("learn_episodes", "0")]);
    let out = temp_dir();
    let run = unique_run("realtime");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    cmd.args(["--realtime", "--no-spawn", "policy-runner"]);
    let lab = cmd.spawn().expect("spawn lab");
    wait_listening(port).await;
    // Answers take 400 ms; the deadline is one control period (200 ms).
    let runner = spawn_runner(port, &run, &run_secret(out.path()), &["--slow-ms", "400"]);
    let done = finish(lab, "lab run --realtime", RUN_WAIT).await;
    drop(runner);
    assert_success(&done, "lab run --realtime");
    let dir = run_dir(out.path());
    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(summary["realtime"], true);
    assert_eq!(summary["episodes"][0]["late_steps"], 15, "{summary}");
    let rollouts = read_json(&dir.join("rollouts.json"));
    let applied = rollouts[0]["actions_applied"].as_array().expect("actions");
    assert_eq!(applied.len(), 15);
    assert!(applied.iter().all(|u| u[0] == 0.0), "{applied:?}");
    // The episode ran on the wall clock: 15 periods of 0.2 s.
    let secs = summary["episodes"][0]["rollout_secs"]
        .as_f64()
        .expect("secs");
    assert!(secs >= 2.9, "episode took {secs} s");
}
