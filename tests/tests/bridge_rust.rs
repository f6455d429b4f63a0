//! The Rust bridge template (`bridges/rust`, binary `stub-robot`) answers
//! lab's contract and serves a short lockstep learning run: resolved from
//! the experiment, started by `lab run`, its rollouts costed with the
//! experiment's cost.

#![allow(clippy::expect_used, clippy::unwrap_used)]

use bus::RolloutMsg;
use e2e_tests::{
    assert_success, bin, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run,
    RUN_WAIT,
};
use runlog::LogFile;

const EXPERIMENT: &str = r#"
name = "stub-cart"
seed = 3

[plant]
binary = "stub-robot"
dt_secs = 0.1

[protocol]
random_episodes = 1
learn_episodes = 1
horizon = 8

[task]
action_max = [4.0]
start_mean = [0.0, 0.0]
start_std = [0.01, 0.01]

[task.success]
states = [0]
target = [1.0]
last = 2
measure = "max_abs"
below = 0.1
unit = " m"

[cost]
target = [1.0, 0.0]
weights = [4.0, 0.5]

[policy]
centres = 5
restarts = 0
"#;

#[test]
fn the_template_resolves_and_refuses_like_a_plant() {
    let tmp = temp_dir();
    let path = tmp.path().join("stub-cart.toml");
    std::fs::write(&path, EXPERIMENT).unwrap();
    let out = std::process::Command::new(bin("stub-robot"))
        .args(["resolve", "--experiment"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: toml::Table = toml::from_str(&String::from_utf8_lossy(&out.stdout)).unwrap();
    assert_eq!(printed["plots"].as_bool(), Some(false));
    assert_eq!(printed["settings"]["force_max_n"].as_float(), Some(4.0));
    // A conflicting bound in [plant] is refused, naming the field.
    std::fs::write(
        &path,
        EXPERIMENT.replace("dt_secs = 0.1", "dt_secs = 0.1\nforce_max_n = 9.0"),
    )
    .unwrap();
    let out = std::process::Command::new(bin("stub-robot"))
        .args(["resolve", "--experiment"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("plant.force_max_n"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn the_template_serves_a_lockstep_run() {
    let tmp = temp_dir();
    let experiment = tmp.path().join("stub-cart.toml");
    std::fs::write(&experiment, EXPERIMENT).unwrap();
    let out = tmp.path().join("runs");
    let child = lab_run(&experiment, &out, &unique_run("stub-cart"), free_port())
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run (stub robot)", RUN_WAIT).await;
    assert_success(&done, "lab run");
    let dir = run_dir(&out);
    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(
        summary["episodes"].as_array().unwrap().len(),
        2,
        "{summary}"
    );
    let log = LogFile::open(&dir.join("log.mcap")).unwrap();
    let rollouts = log.read_typed::<RolloutMsg>("/rollout").unwrap();
    assert_eq!(rollouts.len(), 2);
    for (_, r) in &rollouts {
        assert_eq!(r.states.len(), 9);
        assert_eq!(r.states[0], vec![0.0, 0.0], "homed at task.start_mean");
        // The experiment's cost, evaluated by the plant: at the start
        // 1 − exp(−½ · 4 · 1²).
        assert!((r.step_costs[0] - (1.0 - (-2.0f64).exp())).abs() < 1e-12);
        assert!(r.actions_applied.iter().all(|u| u[0].abs() <= 4.0));
    }
}
