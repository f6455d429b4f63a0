//! A study spread over machines through Zenoh: a coordinator (`lab study
//! --workers`, its embedded router on loopback) and two `lab worker`s run a
//! small valve study; one worker is SIGKILLed in the middle of a run (once
//! the plant of its run has published a state on the bus); the study
//! completes, and its `study.json` holds the same per-run numbers as the
//! same study run on one machine (`lab study` without workers).
//!
//! What is compared, run by run (mean, seed): the status, the folder, the
//! error, and the whole `summary.json` except what is about when and where
//! it ran: `run` (the namespace: a worker's attempt has its own), `started`,
//! `wall_secs`, and per episode `rollout_secs` and the learning timings
//! `learn.train_secs`, `learn.optimise_secs`, `learn.wall_secs`. Everything
//! else (every episode's cost, success and score, predicted J, nlml,
//! policy version, wire episode, transitions, late steps; the final cost
//! and success) must be equal to the bit. The study's `version` and
//! resolved `experiment` must be equal too.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_success, client, finish, free_port, lab_command, read_json, run_dir as study_dir,
    temp_dir, valve_experiment, wait_listening, EVENT_WAIT, RUN_WAIT,
};
use serde_json::Value;
use std::ffi::OsStr;
use std::path::Path;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::Child;

/// `study.json`'s runs by (mean, seed), with what may differ between
/// machines removed (see the module docs).
fn comparable_runs(study: &Value) -> Vec<Value> {
    let mut runs: Vec<Value> = study["runs"].as_array().unwrap().clone();
    for run in &mut runs {
        let Some(summary) = run.get_mut("summary").and_then(Value::as_object_mut) else {
            continue;
        };
        for field in ["run", "started", "wall_secs"] {
            assert!(summary.remove(field).is_some(), "summary has {field}");
        }
        for episode in summary["episodes"].as_array_mut().unwrap() {
            let e = episode.as_object_mut().unwrap();
            assert!(e.remove("rollout_secs").is_some());
            if let Some(learn) = e.get_mut("learn").and_then(Value::as_object_mut) {
                for field in ["train_secs", "optimise_secs", "wall_secs"] {
                    learn.remove(field);
                }
            }
        }
    }
    runs
}

/// Reads `child`'s stdout lines until one contains `what`; returns it and
/// the lines so far.
async fn line_with(
    lines: &mut tokio::io::Lines<BufReader<tokio::process::ChildStdout>>,
    what: &str,
    seen: &mut Vec<String>,
) -> String {
    let wait = async {
        while let Some(line) = lines.next_line().await.unwrap() {
            seen.push(line.clone());
            if line.contains(what) {
                return line;
            }
        }
        panic!(
            "stdout ended before {what:?}; it said:\n{}",
            seen.join("\n")
        );
    };
    tokio::time::timeout(EVENT_WAIT, wait)
        .await
        .unwrap_or_else(|_| panic!("no {what:?} within {EVENT_WAIT:?}"))
}

/// `lab` with `args` ([`lab_command`]).
fn lab(args: &[&OsStr]) -> tokio::process::Command {
    let mut cmd = lab_command();
    cmd.args(args);
    cmd
}

fn worker(port: u16, name: &str, jobs: &str, work: &Path) -> Child {
    lab(&[
        "worker".as_ref(),
        "--connect".as_ref(),
        format!("tcp/127.0.0.1:{port}").as_ref(),
        "--name".as_ref(),
        name.as_ref(),
        "--jobs".as_ref(),
        jobs.as_ref(),
        "--work-dir".as_ref(),
        work.as_os_str(),
    ])
    .spawn()
    .expect("spawn lab worker")
}

#[tokio::test(flavor = "multi_thread")]
async fn a_study_over_two_workers_survives_a_killed_worker_with_the_numbers_of_one_machine() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "spread", &[("learn_episodes", "1")]);
    let study_args = |out: &Path| -> Vec<std::ffi::OsString> {
        vec![
            "study".into(),
            experiment.clone().into_os_string(),
            "--seeds".into(),
            "1-2".into(),
            "--means".into(),
            "linear,zero".into(),
            "--out".into(),
            out.as_os_str().to_owned(),
        ]
    };

    // The reference: the same study on one machine.
    let local_out = temp_dir();
    let mut args = study_args(local_out.path());
    args.extend(["--jobs".into(), "2".into()]);
    let argv: Vec<&OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let local = finish(lab(&argv).spawn().unwrap(), "lab study", RUN_WAIT).await;
    assert_success(&local, "lab study");
    let local_study = read_json(&study_dir(local_out.path()).join("study.json"));

    // The coordinator, listening on loopback.
    let port = free_port();
    let dist_out = temp_dir();
    let mut args = study_args(dist_out.path());
    let listen = format!("tcp/127.0.0.1:{port}");
    args.extend(["--workers".into(), "--listen".into(), listen.into()]);
    let argv: Vec<&OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let coordinator = lab(&argv).spawn().expect("spawn the coordinator");
    wait_listening(port).await;

    // The doomed worker first, so that it surely gets a run.
    let work = temp_dir();
    let mut doomed = worker(port, "doomed", "1", work.path());
    let mut lines = BufReader::new(doomed.stdout.take().unwrap()).lines();
    let mut seen = Vec::new();
    let line = line_with(&mut lines, "running ", &mut seen).await;
    // "worker doomed: running <run> (attempt 1, run <namespace>)"
    let run_dir_name = line
        .split("running ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .unwrap()
        .to_owned();
    let namespace = line
        .rsplit("run ")
        .next()
        .and_then(|r| r.strip_suffix(')'))
        .unwrap()
        .to_owned();
    assert!(line.contains("(attempt 1,"), "{line}");
    let survivor = worker(port, "survivor", "2", work.path());

    // Mid-run: once its plant has published a state, SIGKILL the worker.
    let session = client(port, &namespace).await;
    let states = e2e_tests::valve_states(&session, &namespace).await;
    tokio::time::timeout(EVENT_WAIT, states.recv_valid())
        .await
        .expect("a state of the doomed worker's run in time")
        .expect("a state");
    doomed.start_kill().expect("SIGKILL the worker");
    let status = doomed.wait().await.unwrap();
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&status),
        Some(9)
    );
    drop(states);
    drop(session);

    let done = finish(coordinator, "the coordinator", RUN_WAIT).await;
    assert_success(&done, "the coordinator");
    let said = format!("{}{}", done.stdout, done.stderr);
    assert!(
        said.contains(&format!(
            "worker doomed gone: run {run_dir_name} (attempt 1) discarded and queued again"
        )),
        "{said}"
    );
    assert!(
        said.contains(&format!(
            "run {run_dir_name} (attempt 2) to worker survivor"
        )),
        "{said}"
    );
    let survived = finish(survivor, "the surviving worker", EVENT_WAIT).await;
    assert_success(&survived, "the surviving worker");
    assert!(
        survived
            .stdout
            .contains("worker survivor: the study is finished"),
        "{}",
        survived.stdout
    );

    let dir = study_dir(dist_out.path());
    let dist_study = read_json(&dir.join("study.json"));
    for (mean, seed) in [("linear", 1), ("linear", 2), ("zero", 1), ("zero", 2)] {
        let run = dir.join(format!("runs/{mean}-seed{seed}"));
        for f in ["log.mcap", "summary.json", "config.toml"] {
            assert!(run.join(f).is_file(), "{}", run.join(f).display());
        }
    }
    // The killed attempt: set aside, with the part of the run it logged.
    let aside = dir.join(format!("runs/{run_dir_name}.attempt-1"));
    assert!(aside.join("log.mcap").is_file(), "{}", aside.display());

    assert_eq!(dist_study["version"], local_study["version"]);
    assert_eq!(dist_study["experiment"], local_study["experiment"]);
    let (dist, local) = (comparable_runs(&dist_study), comparable_runs(&local_study));
    assert_eq!(dist.len(), 4);
    for (d, l) in dist.iter().zip(&local) {
        assert_eq!(d["status"], "done", "{d}");
        assert_eq!(
            d, l,
            "the run computed by workers differs from the local one"
        );
    }
    // The comparison compares something: two episodes with real costs.
    for d in &dist {
        let episodes = d["summary"]["episodes"].as_array().unwrap();
        assert_eq!(episodes.len(), 2);
        assert!(episodes.iter().all(|e| e["cost"].as_f64().unwrap() > 0.0));
    }
}
