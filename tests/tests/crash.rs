//! A child that crashes fails the run: `lab` exits non-zero naming the
//! child, its exit status and its last log lines, and leaves no process
//! behind. A `lab` that is itself SIGKILLed leaves no child behind either:
//! each stops as on SIGTERM (the recorder finishing its file).

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::{wait_for_alive, NodeName, RunKeys};
use e2e_tests::{
    children_of, client, finish, free_port, lab_run, process_gone, temp_dir, unique_run,
    valve_experiment, wait_listening, EVENT_WAIT, RUN_WAIT,
};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// A lab run held before its first episode (by `--wait-for tester`) with
/// every child up: lab, its output directory and lab's
/// four children.
async fn held_run(name: &str) -> (tokio::process::Child, tempfile::TempDir, Vec<(i32, String)>) {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), name, &[("learn_episodes", "1")]);
    let out = temp_dir();
    let run = unique_run(name);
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
    let nodes: Vec<NodeName> = ["recorder", "sim-valve", "policy-runner", "learner"]
        .iter()
        .map(|n| n.parse().unwrap())
        .collect();
    wait_for_alive(&session, &keys, &nodes, EVENT_WAIT)
        .await
        .expect("children alive");
    let children = children_of(lab_pid);
    // The plant, the runner, the learner and the recorder.
    assert_eq!(children.len(), 4, "{children:?}");
    (lab, out, children)
}

#[tokio::test(flavor = "multi_thread")]
async fn a_sigkilled_lab_leaves_no_child_behind_and_the_log_finished() {
    let (mut lab, out, children) = held_run("lab-killed").await;
    let lab_pid = lab.id().expect("lab pid");
    kill(Pid::from_raw(lab_pid as i32), Signal::SIGKILL).expect("kill lab");
    let status = lab.wait().await.expect("wait for lab");
    assert!(!status.success());
    let started = std::time::Instant::now();
    let stopped = tokio::time::timeout(EVENT_WAIT, async {
        while !children.iter().all(|(pid, _)| process_gone(*pid)) {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    })
    .await;
    let left: Vec<&(i32, String)> = children
        .iter()
        .filter(|(pid, _)| !process_gone(*pid))
        .collect();
    assert!(stopped.is_ok(), "outlived lab: {left:?}");
    let took = started.elapsed();
    assert!(
        took < std::time::Duration::from_secs(5),
        "the children took {took:?} to stop after lab died"
    );
    // The recorder stopped as on SIGTERM: its file is finished.
    let log = e2e_tests::run_dir(out.path()).join("log.mcap");
    let file = runlog::LogFile::open(&log).expect("open the log");
    assert!(
        file.unfinished().is_none(),
        "the recorder left {} unfinished ({})",
        log.display(),
        file.unfinished().unwrap_or_default()
    );
    assert!(file.summary().is_some());
}

#[tokio::test(flavor = "multi_thread")]
async fn a_crashed_plant_fails_the_run_with_its_status_and_log() {
    let (lab, _out, children) = held_run("crash").await;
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
