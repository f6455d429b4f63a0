//! A child that crashes fails the run: `lab` exits non-zero naming the
//! child, its exit status and its last log lines, and leaves no process
//! behind.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::{wait_for_alive, NodeName, RunKeys};
use e2e_tests::{
    client, finish, free_port, lab_run, temp_dir, unique_run, valve_experiment, wait_listening,
    EVENT_WAIT, RUN_WAIT,
};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// The direct children of `pid`, by name (from /proc).
fn children_of(pid: u32) -> Vec<(i32, String)> {
    let mut out = Vec::new();
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).expect("read /proc tasks");
    for task in tasks.flatten() {
        let text = std::fs::read_to_string(task.path().join("children")).unwrap_or_default();
        for child in text.split_whitespace() {
            let child: i32 = child.parse().expect("pid");
            let name = std::fs::read_to_string(format!("/proc/{child}/comm")).unwrap_or_default();
            out.push((child, name.trim().to_owned()));
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread")]
async fn a_crashed_plant_fails_the_run_with_its_status_and_log() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "crash", &[("learn_episodes", "1")]);
    let out = temp_dir();
    let run = unique_run("crash");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    // Hold the run before its first episode, so the kill lands while every
    // child is up.
    cmd.args(["--wait-for", "tester"]);
    let lab = cmd.spawn().expect("spawn lab");
    let lab_pid = lab.id().expect("lab pid");
    wait_listening(port).await;
    let session = client(port, &run).await;
    let keys = RunKeys::for_run(&run).unwrap();
    let nodes: Vec<NodeName> = ["sim-valve", "policy-runner", "learner"]
        .iter()
        .map(|n| n.parse().unwrap())
        .collect();
    wait_for_alive(&session, &keys, &nodes, EVENT_WAIT)
        .await
        .expect("children alive");
    let children = children_of(lab_pid);
    // The plant, the runner, the learner and the recorder.
    assert_eq!(children.len(), 4, "{children:?}");
    let plant = children
        .iter()
        .find(|(_, name)| name == "sim-valve")
        .expect("sim-valve is a child of lab");
    kill(Pid::from_raw(plant.0), Signal::SIGKILL).expect("kill sim-valve");

    let done = finish(lab, "lab run", RUN_WAIT).await;
    assert!(!done.status.success(), "lab succeeded despite the crash");
    assert!(
        done.stderr
            .contains("sim-valve exited early (signal: 9 (SIGKILL))"),
        "{}",
        done.stderr
    );
    // The last log lines of the plant are part of the report.
    assert!(done.stderr.contains("plant ready"), "{}", done.stderr);
    for (pid, name) in &children {
        let gone = kill(Pid::from_raw(*pid), None).is_err();
        assert!(gone, "{name} ({pid}) outlived lab");
    }
}
