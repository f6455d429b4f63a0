//! `lab run` end to end: the real valve experiment, and lockstep
//! reproducibility (same seed ⇒ byte-identical rollouts and policies).

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_success, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run,
    valve_experiment, workspace, RUN_WAIT,
};

#[tokio::test(flavor = "multi_thread")]
async fn lab_run_valve_learns_and_writes_its_results() {
    let out = temp_dir();
    let run = unique_run("valve");
    let experiment = workspace().join("experiments").join("valve.toml");
    let child = lab_run(&experiment, out.path(), &run, free_port())
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run valve", RUN_WAIT).await;
    assert_success(&done, "lab run valve");
    assert!(
        done.stdout
            .contains("episode 4 (policy, policy v4, full GP)"),
        "{}",
        done.stdout
    );

    let dir = run_dir(out.path());
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 5);
    assert_eq!(summary["total_transitions"], 75);
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(e["index"], i);
        assert_eq!(e["policy_version"], i);
        assert_eq!(e["transitions"], 15);
        let cost = e["cost"].as_f64().expect("cost");
        assert!((0.0..=16.0).contains(&cost), "episode {i} cost {cost}");
        assert!(e["success"].is_boolean());
    }
    assert_eq!(episodes[0]["mode"], "random");
    assert!(episodes[0]["learn"].is_null());
    assert!(
        episodes[1]["learn"]["train_secs"].as_f64().is_some(),
        "{}",
        episodes[1]
    );
    // Learning happened: the last episode costs less than the random one.
    let first = episodes[0]["cost"].as_f64().expect("cost");
    let last = episodes[4]["cost"].as_f64().expect("cost");
    assert!(last < first, "no improvement: {first} -> {last}");

    let rollouts = read_json(&dir.join("rollouts.json"));
    assert_eq!(rollouts.as_array().map(Vec::len), Some(5));
    assert_eq!(rollouts[4]["states"].as_array().map(Vec::len), Some(16));
    let policies = read_json(&dir.join("policies.json"));
    assert_eq!(policies.as_array().map(Vec::len), Some(5));
    assert!(policies[0]["controller"]["random"].is_object());
    let centres = &policies[4]["controller"]["rbf"]["centres"];
    assert_eq!(centres.as_array().map(Vec::len), Some(10));

    for file in ["learning-curve.svg", "learning-curve.png"] {
        let len = std::fs::metadata(dir.join(file))
            .map(|m| m.len())
            .unwrap_or(0);
        assert!(len > 1000, "{file} is {len} bytes");
    }
    let svg = std::fs::read_to_string(dir.join("learning-curve.svg")).expect("svg");
    assert!(
        svg.contains("episode") && svg.contains("cost"),
        "axis labels missing"
    );
    let config = std::fs::read_to_string(dir.join("config.toml")).expect("config.toml");
    assert!(config.contains("horizon_steps = 15"), "{config}");
    for log in ["sim-valve", "policy-runner", "learner"] {
        assert!(
            dir.join("logs").join(format!("{log}.log")).is_file(),
            "{log}.log"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn lockstep_runs_with_the_same_seed_are_identical() {
    let tmp = temp_dir();
    let experiment = valve_experiment(
        tmp.path(),
        "repro",
        &[
            ("learn_episodes", "2"),
            ("max_line_searches", "8"),
            ("restarts", "1"),
        ],
    );
    let outs: Vec<_> = (0..3).map(|_| temp_dir()).collect();
    // Three runs at once on three routers: the first two with the same
    // seed, the third with another. Running them together also checks that
    // runs on one machine do not cross-talk.
    let mut children = Vec::new();
    for (i, out) in outs.iter().enumerate() {
        let mut cmd = lab_run(
            &experiment,
            out.path(),
            &unique_run(&format!("repro{i}")),
            free_port(),
        );
        cmd.args(["--seed", if i < 2 { "5" } else { "6" }]);
        children.push(cmd.spawn().expect("spawn lab"));
    }
    let mut dirs = Vec::new();
    for (i, child) in children.into_iter().enumerate() {
        let done = finish(child, &format!("lab run {i}"), RUN_WAIT).await;
        assert_success(&done, &format!("lab run {i}"));
        dirs.push(run_dir(outs[i].path()));
    }
    let bytes = |d: &std::path::Path, f: &str| std::fs::read(d.join(f)).expect("read results");
    for file in ["rollouts.json", "policies.json"] {
        assert!(
            bytes(&dirs[0], file) == bytes(&dirs[1], file),
            "{file} differs for the same seed"
        );
        assert!(
            bytes(&dirs[0], file) != bytes(&dirs[2], file),
            "{file} equal for different seeds"
        );
    }
    assert_eq!(
        read_json(&dirs[0].join("policies.json"))
            .as_array()
            .map(Vec::len),
        Some(3)
    );
}
