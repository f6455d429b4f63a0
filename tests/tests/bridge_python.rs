//! The Python bridge end to end: `lab run` with plants written in Python on
//! `pilco_bridge` (bridges/python), the interpreter from `test-python`
//! (`PILCO_PYTHON`, as `.ci/run` sets it, or a bootstrapped virtualenv; a
//! missing one fails the test).
//!
//! * The valve of sim-valve written again in Python
//!   (`bridges/python/examples/valve_plant.py`), learned in real time: the
//!   run completes and the log holds the Python plant's JSON states and
//!   rollouts; the plant runs under a node name of lab's choosing
//!   (`--plant-node`).
//! * Gymnasium's Pendulum-v1 through the adapter (`pilco-gym`, found on
//!   `PATH` as a user's install would be) with `experiments/pendulum.toml`
//!   cut to a few episodes, every process publishing JSON
//!   (`lab run --format json`).

#![allow(clippy::expect_used, clippy::unwrap_used)]

use bus::{ActionMsg, PolicyMsg, RolloutMsg, StateMsg};
use e2e_tests::{
    assert_json_channel, assert_success, encodings, finish, free_port, lab_run, read_json, run_dir,
    set_lines, temp_dir, unique_run, valve_experiment, workspace, RUN_WAIT,
};
use runlog::LogFile;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The directory the bridge interpreter's console scripts go to.
fn scripts_dir(python: &Path) -> PathBuf {
    let out = Command::new(python)
        .args([
            "-c",
            "import sysconfig; print(sysconfig.get_path('scripts'))",
        ])
        .output()
        .expect("run the bridge's python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}

/// `PATH` with the bridge's scripts first.
fn path_with(dir: &Path) -> std::ffi::OsString {
    let mut paths = vec![dir.to_path_buf()];
    if let Some(p) = std::env::var_os("PATH") {
        paths.extend(std::env::split_paths(&p));
    }
    std::env::join_paths(paths).expect("join PATH")
}

#[tokio::test(flavor = "multi_thread")]
async fn python_valve_plant_learns_in_real_time() {
    let python = test_python::python();
    let tmp = temp_dir();
    // The plant's program: the example run by the bridge's interpreter. Its
    // file name is the plant's node name.
    let program = tmp.path().join("py-valve");
    let example = workspace().join("bridges/python/examples/valve_plant.py");
    std::fs::write(
        &program,
        format!(
            "#!/bin/sh\nexec '{}' '{}' \"$@\"\n",
            python.display(),
            example.display()
        ),
    )
    .unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&program, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let binary = format!("\"{}\"", program.display());
    let experiment = valve_experiment(
        tmp.path(),
        "py-valve",
        &[("binary", &binary), ("learn_episodes", "1")],
    );
    let out = tmp.path().join("runs");
    let run = unique_run("py-valve");
    let child = lab_run(&experiment, &out, &run, free_port())
        .arg("--realtime")
        // Not the program's file name: lab gives it as --node and waits for it.
        .args(["--plant-node", "bridge-valve"])
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run (Python valve, real time)", RUN_WAIT).await;
    assert_success(&done, "lab run");
    let dir = run_dir(&out);

    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(summary["realtime"], true);
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 2, "1 random + 1 learned: {summary}");

    let log = LogFile::open(&dir.join("log.mcap")).expect("open the log");
    log.require_finished(false).expect("a finished log");
    assert_json_channel(&log, "/state", "StateMsg");
    assert_json_channel(&log, "/rollout", "RolloutMsg");
    let rollouts = log.read_typed::<RolloutMsg>("/rollout").unwrap();
    assert_eq!(rollouts.len(), 2);
    for (_, r) in &rollouts {
        assert_eq!(r.states.len(), 16);
        assert_eq!(r.actions_applied.len(), 15);
        // The valve starts at rest at 10° (observation noise 0.2°).
        assert!((r.states[0][0] - 10.0).abs() < 2.0, "{:?}", r.states[0]);
        let sum: f64 = r.step_costs.iter().sum();
        assert!((r.cost - sum).abs() < 1e-9);
    }
    let states = log.read_typed::<StateMsg>("/state").unwrap();
    assert_eq!(states.len(), 30, "15 states an episode, none for step H");
    // The Rust runner answered in bincode, which the Python plant decoded.
    assert_eq!(encodings(&log, "/action")[0].0, "bincode");
    // The plant's own log names it and its mode.
    let plant_log = std::fs::read_to_string(dir.join("logs/bridge-valve.log")).unwrap();
    assert!(
        plant_log.contains("plant bridge-valve ready") && plant_log.contains("(real time)"),
        "{plant_log}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn gym_pendulum_runs_through_the_adapter_in_json() {
    let python = test_python::python();
    let tmp = temp_dir();
    let text = std::fs::read_to_string(workspace().join("experiments/pendulum.toml")).unwrap();
    let text = set_lines(
        &text,
        &[
            ("random_episodes", "2"),
            ("learn_episodes", "1"),
            ("horizon", "12"),
            ("centres", "10"),
            ("restarts", "0"),
        ],
    );
    let experiment = tmp.path().join("pendulum.toml");
    std::fs::write(&experiment, text).unwrap();
    let out = tmp.path().join("runs");
    let run = unique_run("gym-pendulum");
    let child = lab_run(&experiment, &out, &run, free_port())
        .args(["--format", "json"])
        .env("PATH", path_with(&scripts_dir(&python)))
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run (Pendulum-v1)", RUN_WAIT).await;
    assert_success(&done, "lab run");
    let dir = run_dir(&out);

    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 3, "{summary}");
    // Scored by the declared [task.success] (|θ| < 0.2 rad, last 10 steps).
    assert!(
        episodes.iter().all(|e| e["success"].is_boolean()),
        "{summary}"
    );
    let config = std::fs::read_to_string(dir.join("plant.toml")).unwrap();
    assert!(config.contains("env = \"Pendulum-v1\""), "{config}");

    let log = LogFile::open(&dir.join("log.mcap")).expect("open the log");
    log.require_finished(false).expect("a finished log");
    assert_json_channel(&log, "/state", "StateMsg");
    assert_json_channel(&log, "/rollout", "RolloutMsg");
    // `--format json` reached the runner and the learner too.
    assert_json_channel(&log, "/action", "ActionMsg");
    assert_json_channel(&log, "/policy", "PolicyMsg");
    assert_json_channel(&log, "/episode", "EpisodeRequest");
    let rollouts = log.read_typed::<RolloutMsg>("/rollout").unwrap();
    assert_eq!(rollouts.len(), 3);
    for (_, r) in &rollouts {
        assert_eq!(r.states.len(), 13);
        assert_eq!(r.late_steps, 0, "lockstep");
        // Hanging down at the start: θ ≈ π (start_std 0.1), at rest.
        assert!((r.states[0][0] - std::f64::consts::PI).abs() < 0.6);
        assert!(r.actions_applied.iter().all(|u| u[0].abs() <= 2.0));
    }
    assert_eq!(log.read_typed::<ActionMsg>("/action").unwrap().len(), 36);
    assert!(!log.read_typed::<PolicyMsg>("/policy").unwrap().is_empty());
}
