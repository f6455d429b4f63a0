//! A policy runner killed in the middle of an episode and restarted: the
//! new runner fetches the current policy from the learner's queryable, the
//! learner re-issues the interrupted episode, and the run completes.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::zenoh::sample::SampleKind;
use bus::RunKeys;
use e2e_tests::{
    assert_success, client, finish, free_port, lab_run, read_json, run_dir, run_secret,
    spawn_runner, temp_dir, unique_run, valve_experiment, valve_states, wait_listening, EVENT_WAIT,
    RUN_WAIT,
};

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_runner_catches_up_and_the_run_completes() {
    let tmp = temp_dir();
    let experiment = valve_experiment(
        tmp.path(),
        "restart",
        &[
            ("learn_episodes", "2"),
            ("max_line_searches", "8"),
            ("restarts", "0"),
        ],
    );
    let out = temp_dir();
    let run = unique_run("restart");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    cmd.args(["--no-spawn", "policy-runner"]);
    let lab = cmd.spawn().expect("spawn lab");
    wait_listening(port).await;
    let secret = run_secret(out.path());

    let session = client(port, &run).await;
    let keys = RunKeys::for_run(&run).expect("run keys");
    let states = valve_states(&session, &run).await;
    let liveliness = session
        .liveliness()
        .declare_subscriber(keys.alive(&"policy-runner".parse().expect("node")))
        .await
        .expect("liveliness subscriber");

    // The first runner answers slowly (200 ms per step), so killing it as
    // soon as step 5 of the first policy episode (wire episode 1) is
    // published lands in the middle of that episode.
    let mut first = spawn_runner(port, &run, &secret, &["--slow-ms", "200"]);
    let wait_step = async {
        loop {
            let state = states.recv_valid().await.expect("session open");
            if state.episode == 1 && state.step == 5 {
                return;
            }
        }
    };
    tokio::time::timeout(RUN_WAIT, wait_step)
        .await
        .expect("step 5 of episode 1 in time");
    first.start_kill().expect("kill the first runner");
    let gone = async {
        loop {
            let sample = liveliness.recv_async().await.expect("liveliness");
            if sample.kind() == SampleKind::Delete {
                return;
            }
        }
    };
    tokio::time::timeout(EVENT_WAIT, gone)
        .await
        .expect("the killed runner's token to go");
    let _ = first.wait().await;

    let second = spawn_runner(port, &run, &secret, &[]);
    let done = finish(lab, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run with a restarted runner");
    let runner_log = finish(second_killed(second).await, "second runner", EVENT_WAIT).await;

    let summary = read_json(&run_dir(out.path()).join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 3, "{summary}");
    // Episode 1 was re-issued under wire number 2, with the same policy.
    assert_eq!(episodes[1]["wire_episode"], 2, "{summary}");
    assert_eq!(episodes[1]["policy_version"], 1);
    assert_eq!(episodes[1]["transitions"], 15);
    assert_eq!(episodes[2]["wire_episode"], 3);
    assert_eq!(episodes[2]["policy_version"], 2);
    // The second runner started after policy 1 was published: it had it
    // from the queryable.
    assert!(
        runner_log.stderr.contains("policy received version=1"),
        "{}",
        runner_log.stderr
    );
    drop(session);
}

/// Stops a runner that is still serving (lab does not own it).
async fn second_killed(mut child: tokio::process::Child) -> tokio::process::Child {
    if let Some(pid) = child.id() {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
    } else {
        let _ = child.start_kill();
    }
    child
}
