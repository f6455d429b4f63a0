//! `lab run --from`: a run that starts from another run's data and policy
//! (the Robotino generalisation protocol, on the valve for speed).

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_success, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run,
    valve_experiment, RUN_WAIT,
};

#[tokio::test(flavor = "multi_thread")]
async fn lab_run_from_reuses_the_data_and_policy_of_a_finished_run() {
    let tmp = temp_dir();
    // 1 random + 1 learned episode: 30 transitions and policy v1.
    let experiment = valve_experiment(tmp.path(), "short", &[("learn_episodes", "1")]);
    let first_out = tmp.path().join("first");
    let child = lab_run(&experiment, &first_out, &unique_run("from-a"), free_port())
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "the first lab run", RUN_WAIT).await;
    assert_success(&done, "the first lab run");
    let first = run_dir(&first_out);

    // The second run starts from it: no random episode, one learned one.
    let second_out = tmp.path().join("second");
    let child = lab_run(&experiment, &second_out, &unique_run("from-b"), free_port())
        .arg("--from")
        .arg(&first)
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run --from", RUN_WAIT).await;
    assert_success(&done, "lab run --from");
    let second = run_dir(&second_out);
    let summary = read_json(&second.join("summary.json"));
    assert_eq!(summary["from_run"], first.display().to_string());
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 1, "{summary}");
    assert_eq!(episodes[0]["mode"], "policy");
    assert_eq!(episodes[0]["policy_version"], 1);
    // The config of the run says what it ran: no random phase.
    let config = std::fs::read_to_string(second.join("config.toml")).unwrap();
    assert!(config.contains("random_episodes = 0"), "{config}");
    // The learner trained on the first run's 30 transitions and started
    // from its last policy.
    let log = std::fs::read_to_string(second.join("logs").join("learner.log")).unwrap();
    assert!(
        log.contains("starting from another run") && log.contains("rollouts=2"),
        "{log}"
    );
    assert!(log.contains("warm_start=true"), "{log}");
    assert!(log.contains("transitions=45"), "{log}");

    // A directory without a log is refused with a message naming it.
    let child = lab_run(&experiment, &second_out, &unique_run("from-c"), free_port())
        .arg("--from")
        .arg(tmp.path())
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run --from <no log>", RUN_WAIT).await;
    assert!(!done.status.success());
    assert!(
        done.stderr.contains("cannot start from") && done.stderr.contains("log.mcap"),
        "{}",
        done.stderr
    );
}
