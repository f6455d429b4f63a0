//! Bad messages from a test publisher on every key are rejected with a
//! logged error naming the key and the reason, and the run completes; a
//! JSON-encoded action from a test publisher is accepted.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::zenoh::bytes::Encoding;
use bus::zenoh::Session;
use bus::{
    declare_alive, encode_payload, encoding_for, wait_for_alive, ActionMsg, ControllerParams, Dims,
    EpisodeRequest, Message, NodeName, PolicyMsg, RolloutMsg, RunKeys, StateMsg, StatusMsg,
    TypedPublisher, TypedSubscriber, WireFormat,
};
use e2e_tests::{
    assert_success, client, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run,
    valve_experiment, wait_listening, EVENT_WAIT, RUN_WAIT,
};

fn node(name: &str) -> NodeName {
    NodeName::new(name).expect("node name")
}

async fn put_raw(
    session: &Session,
    key: bus::zenoh::key_expr::KeyExpr<'static>,
    payload: Vec<u8>,
    encoding: Encoding,
) {
    session
        .put(key, payload)
        .encoding(encoding)
        .congestion_control(bus::zenoh::qos::CongestionControl::Block)
        .await
        .expect("put");
}

async fn put_bincode<M: Message>(
    session: &Session,
    key: bus::zenoh::key_expr::KeyExpr<'static>,
    msg: &M,
) {
    let payload = encode_payload(msg, WireFormat::Bincode).expect("encode");
    put_raw(
        session,
        key,
        payload,
        encoding_for::<M>(WireFormat::Bincode),
    )
    .await;
}

/// Lines of `log` that report a rejected message on `key` containing `reason`.
fn rejections<'a>(log: &'a str, key: &str, reason: &str) -> Vec<&'a str> {
    log.lines()
        .filter(|l| {
            l.contains("ERROR")
                && l.contains("rejected message")
                && l.contains(&format!("key={key}"))
                && l.contains(reason)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_messages_on_every_key_are_logged_and_ignored() {
    let tmp = temp_dir();
    let experiment = valve_experiment(
        tmp.path(),
        "bad",
        &[
            ("learn_episodes", "1"),
            ("max_line_searches", "5"),
            ("restarts", "0"),
        ],
    );
    let out = temp_dir();
    let run = unique_run("bad");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    // The run waits for the test's token, so every bad message is in
    // before the first episode.
    cmd.args(["--wait-for", "tester"]);
    let lab = cmd.spawn().expect("spawn lab");
    wait_listening(port).await;
    let session = client(port, &run).await;
    let keys = RunKeys::for_run(&run).expect("keys");
    let nodes = [
        node("sim-valve"),
        node("policy-runner"),
        node("learner"),
        node("lab"),
    ];
    wait_for_alive(&session, &keys, &nodes, EVENT_WAIT)
        .await
        .expect("all nodes alive");

    let state = StateMsg {
        episode: 0,
        step: 0,
        t_secs: 0.0,
        x: vec![10.0, 0.0],
    };
    let action = ActionMsg {
        episode: 0,
        step: 0,
        policy_version: 0,
        u: vec![1.0],
    };
    let rollout = RolloutMsg {
        episode: 0,
        policy_version: 0,
        states: vec![vec![10.0, 0.0, 1.0], vec![11.0, 0.0, 1.0]],
        actions_applied: vec![vec![1.0]],
        late_steps: 0,
        step_costs: vec![1.0, 1.0],
        cost: 2.0,
    };
    let policy = PolicyMsg {
        version: 9,
        controller: ControllerParams::Rbf {
            centres: vec![vec![10.0, 0.0]],
            weights: vec![vec![f64::NAN]],
            log_lengthscales: vec![vec![1.0, 1.0]],
        },
        u_max: vec![20.0],
    };
    // Malformed: bytes that are no bincode message, and JSON missing fields.
    let garbage = vec![0xff, 0x01, 0x02];
    put_raw(
        &session,
        keys.episode(),
        garbage.clone(),
        encoding_for::<EpisodeRequest>(WireFormat::Bincode),
    )
    .await;
    put_raw(
        &session,
        keys.episode(),
        br#"{"episode": 1}"#.to_vec(),
        encoding_for::<EpisodeRequest>(WireFormat::Json),
    )
    .await;
    put_raw(
        &session,
        keys.status(&node("tester")),
        garbage.clone(),
        encoding_for::<StatusMsg>(WireFormat::Bincode),
    )
    .await;
    put_raw(
        &session,
        keys.action(),
        b"1.0".to_vec(),
        Encoding::TEXT_PLAIN,
    )
    .await;
    // Wrong dimension.
    put_bincode(
        &session,
        keys.state(),
        &StateMsg {
            x: vec![10.0, 0.0, 0.0],
            ..state.clone()
        },
    )
    .await;
    put_bincode(
        &session,
        keys.action(),
        &ActionMsg {
            u: vec![1.0, 2.0],
            ..action.clone()
        },
    )
    .await;
    put_bincode(&session, keys.rollout(), &rollout).await;
    // NaN.
    put_bincode(
        &session,
        keys.state(),
        &StateMsg {
            x: vec![f64::NAN, 0.0],
            ..state
        },
    )
    .await;
    put_bincode(
        &session,
        keys.action(),
        &ActionMsg {
            u: vec![f64::NAN],
            ..action
        },
    )
    .await;
    put_bincode(&session, keys.policy(), &policy).await;

    let _token = declare_alive(&session, &keys, &node("tester"))
        .await
        .expect("token");
    let done = finish(lab, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run with bad messages");
    let dir = run_dir(out.path());
    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(
        summary["episodes"].as_array().map(Vec::len),
        Some(2),
        "{summary}"
    );

    let log = |name: &str| {
        std::fs::read_to_string(dir.join("logs").join(format!("{name}.log"))).expect("log")
    };
    let (plant, runner, learner) = (log("sim-valve"), log("policy-runner"), log("learner"));
    let lab_log = done.stderr;
    let k = |key: bus::zenoh::key_expr::KeyExpr<'static>| key.as_str().to_owned();
    let status_key = k(keys.status(&node("tester")));
    let checks: Vec<(&str, &str, String, &str)> = vec![
        (
            "sim-valve",
            &plant,
            k(keys.episode()),
            "malformed bincode payload",
        ),
        (
            "sim-valve",
            &plant,
            k(keys.episode()),
            "malformed JSON payload",
        ),
        (
            "sim-valve",
            &plant,
            k(keys.action()),
            "unknown encoding `text/plain`",
        ),
        (
            "sim-valve",
            &plant,
            k(keys.action()),
            "field `u` has the wrong dimension: expected 1, found 2",
        ),
        (
            "sim-valve",
            &plant,
            k(keys.action()),
            "field `u[0]` is not finite (NaN)",
        ),
        (
            "policy-runner",
            &runner,
            k(keys.episode()),
            "malformed bincode payload",
        ),
        (
            "policy-runner",
            &runner,
            k(keys.state()),
            "field `x` has the wrong dimension: expected 2, found 3",
        ),
        (
            "policy-runner",
            &runner,
            k(keys.state()),
            "field `x[0]` is not finite (NaN)",
        ),
        (
            "policy-runner",
            &runner,
            k(keys.policy()),
            "field `controller.rbf.weights[0][0]` is not finite (NaN)",
        ),
        (
            "learner",
            &learner,
            k(keys.rollout()),
            "field `states[0]` has the wrong dimension: expected 2, found 3",
        ),
        (
            "lab",
            &lab_log,
            k(keys.rollout()),
            "field `states[0]` has the wrong dimension",
        ),
        ("lab", &lab_log, k(keys.policy()), "is not finite (NaN)"),
        ("lab", &lab_log, status_key, "malformed bincode payload"),
    ];
    for (who, text, key, reason) in &checks {
        assert!(
            !rejections(text, key, reason).is_empty(),
            "{who} did not log a rejection on {key} with `{reason}`:\n{text}"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_json_action_from_a_test_publisher_is_accepted() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "json", &[("learn_episodes", "0")]);
    let out = temp_dir();
    let run = unique_run("json");
    let port = free_port();
    let mut cmd = lab_run(&experiment, out.path(), &run, port);
    cmd.args(["--no-spawn", "policy-runner"]);
    let lab = cmd.spawn().expect("spawn lab");
    wait_listening(port).await;
    let session = client(port, &run).await;
    let keys = RunKeys::for_run(&run).expect("keys");
    let dims = Dims::new(2, 1);
    // The test is the runner: it answers every state with a JSON action.
    let requests = TypedSubscriber::<EpisodeRequest>::declare(&session, keys.episode(), dims)
        .await
        .expect("sub");
    let states = TypedSubscriber::<StateMsg>::declare(&session, keys.state(), dims)
        .await
        .expect("sub");
    let actions =
        TypedPublisher::<ActionMsg>::declare(&session, keys.action(), WireFormat::Json, dims)
            .await
            .expect("pub");
    let _token = declare_alive(&session, &keys, &node("policy-runner"))
        .await
        .expect("token");
    let voltage = |step: u32| 5.0 + 0.25 * f64::from(step);
    let serve = async {
        let request = requests.recv_valid().await.expect("request");
        for _ in 0..request.horizon {
            let state = states.recv_valid().await.expect("state");
            let msg = ActionMsg {
                episode: state.episode,
                step: state.step,
                policy_version: request.policy_version,
                u: vec![voltage(state.step)],
            };
            actions.put(&msg).await.expect("publish the JSON action");
        }
    };
    tokio::time::timeout(RUN_WAIT, serve)
        .await
        .expect("episode served in time");
    let done = finish(lab, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run with a JSON runner");
    let rollouts = read_json(&run_dir(out.path()).join("rollouts.json"));
    let applied: Vec<f64> = rollouts[0]["actions_applied"]
        .as_array()
        .expect("actions")
        .iter()
        .map(|u| u[0].as_f64().expect("number"))
        .collect();
    let expected: Vec<f64> = (0..15).map(voltage).collect();
    assert_eq!(applied, expected);
}
