//! `lab run --resume <run dir>`: a run whose `lab` was killed mid-run (with
//! every child: a crash of the machine, say) continues from its log and
//! completes; the summary covers every episode. With `--resume-exact` the
//! resumed run is bit-identical to one that was never interrupted.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

mod recorder_support;

use e2e_tests::{
    assert_success, children_of, finish, free_port, lab_run, read_json, run_dir, temp_dir,
    unique_run, EVENT_WAIT, RUN_WAIT,
};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use recorder_support::*;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, BufReader};

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// Runs lab until it has printed episode `after` and the recorder has put
/// `after` whole episodes on disk, then SIGKILLs lab and every child
/// (nothing is shut down cleanly); returns the run directory.
///
/// The second condition is waited for, not assumed: the recorder closes a
/// chunk at most `--flush-ms` (100 ms) after it opened, and a small valve
/// run's episodes come about 100 ms apart, so when lab prints episode
/// `after` the previous episode's chunk may still be open.
async fn killed_run(experiment: &Path, out: &Path, after: u32) -> PathBuf {
    let mut cmd = lab_run(experiment, out, &unique_run("resume"), free_port());
    cmd.args(["--seed", "4"]);
    let mut lab = cmd.spawn().expect("spawn lab");
    let lab_pid = lab.id().expect("lab pid");
    let mut lines = BufReader::new(lab.stdout.take().unwrap()).lines();
    let wanted = format!("episode {after} (");
    let seen = tokio::time::timeout(RUN_WAIT, async {
        while let Some(line) = lines.next_line().await.unwrap() {
            if line.starts_with(&wanted) {
                return true;
            }
        }
        false
    })
    .await
    .expect("lab printed the episode in time");
    assert!(seen, "lab ended before episode {after}");
    let log = run_dir(out).join("log.mcap");
    let on_disk = tokio::time::timeout(EVENT_WAIT, async {
        loop {
            // The writer is mid-chunk: read up to its cut; a read that
            // fails (a header half written, say) is retried.
            if let Ok(run) = learner::offline::read_run(&log, true) {
                if run.episodes.len() >= after as usize {
                    return run.episodes.len();
                }
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .unwrap_or_else(|_| panic!("{after} episodes were not on disk in {EVENT_WAIT:?}"));
    let children = children_of(lab_pid);
    assert_eq!(
        children.len(),
        4,
        "the run ended while {on_disk} episodes were on disk: {children:?}"
    );
    kill(Pid::from_raw(lab_pid as i32), Signal::SIGKILL).unwrap();
    for (pid, _) in &children {
        let _ = kill(Pid::from_raw(*pid), Signal::SIGKILL);
    }
    let status = tokio::time::timeout(RUN_WAIT, lab.wait())
        .await
        .unwrap()
        .unwrap();
    assert!(!status.success());
    run_dir(out)
}

#[tokio::test(flavor = "multi_thread")]
async fn lab_run_resume_after_lab_is_killed_completes_the_run() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "resume", 4);

    // The reference: the same run, never interrupted.
    let reference_out = temp_dir();
    let mut cmd = lab_run(
        &experiment,
        reference_out.path(),
        &unique_run("ref"),
        free_port(),
    );
    cmd.args(["--seed", "4"]);
    let done = finish(cmd.spawn().unwrap(), "reference run", RUN_WAIT).await;
    assert_success(&done, "reference run");
    let reference = run_dir(reference_out.path());

    let out = temp_dir();
    let dir = killed_run(&experiment, out.path(), 2).await;
    assert!(
        !dir.join("summary.json").exists(),
        "lab wrote results after SIGKILL"
    );
    let copy = tmp.path().join("copy");
    copy_dir(&dir, &copy);

    // Resumed from the logged policy, with the run's own secret (a node
    // started by hand with --run-secret-file keeps working).
    let secret = std::fs::read(dir.join(bus::auth::SECRET_FILE)).expect("the run secret");
    let (summary, rollouts) = resumed(&dir, 5).await;
    assert!(
        std::fs::read(dir.join(bus::auth::SECRET_FILE)).unwrap() == secret,
        "--resume replaced the run secret"
    );
    for (i, e) in summary["episodes"].as_array().unwrap().iter().enumerate() {
        assert_eq!(e["policy_version"], i);
        assert_eq!(e["transitions"], 15);
    }
    assert_eq!(summary["total_transitions"], 75);
    let reference_rollouts: Vec<bus::RolloutMsg> =
        serde_json::from_value(read_json(&reference.join("rollouts.json"))).unwrap();
    assert_eq!(rollouts.len(), 5);
    // The episodes done before the kill are kept as they were.
    let kept = learner::offline::read_run(&dir.join("log.1.mcap"), true)
        .unwrap()
        .episodes
        .len();
    assert!(kept >= 2, "only {kept} episodes survived in the log");
    assert_eq!(rollouts[..kept], reference_rollouts[..kept]);
    // The log chain reads as the whole run.
    let whole = learner::offline::read_run(&dir.join("log.mcap"), false).unwrap();
    assert_eq!(whole.files.len(), 2);
    assert_eq!(whole.rollouts(), rollouts);
    assert!(dir.join("logs.1").join("learner.log").is_file());

    // Resumed exactly: bit-identical to the uninterrupted run.
    let done = finish(
        resume(&copy, true).spawn().unwrap(),
        "lab run --resume --resume-exact",
        RUN_WAIT,
    )
    .await;
    assert_success(&done, "lab run --resume --resume-exact");
    for file in ["rollouts.json", "policies.json"] {
        let a = std::fs::read(copy.join(file)).unwrap();
        let b = std::fs::read(reference.join(file)).unwrap();
        assert!(
            a == b,
            "{file} of the exactly resumed run differs from the uninterrupted run's"
        );
    }

    // A complete run cannot be resumed; nor a directory without a log.
    let done = finish(
        resume(&reference, false).spawn().unwrap(),
        "resume a complete run",
        RUN_WAIT,
    )
    .await;
    assert!(!done.status.success());
    assert!(
        done.stderr.contains("the run is complete"),
        "{}",
        done.stderr
    );
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::copy(reference.join("config.toml"), empty.join("config.toml")).unwrap();
    let done = finish(
        resume(&empty, false).spawn().unwrap(),
        "resume without a log",
        RUN_WAIT,
    )
    .await;
    assert!(!done.status.success());
    assert!(done.stderr.contains("has no log.mcap"), "{}", done.stderr);
    assert!(!done.stderr.contains("panicked"), "{}", done.stderr);
}
