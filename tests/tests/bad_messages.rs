//! Bad messages from a test publisher on every key are rejected with a
//! logged error naming the key and the reason, and the run completes; a
//! JSON-encoded action from a test publisher is accepted.
//!
//! Sender checks are on (lab's default), so the test signs what it sends
//! with the run secret (`<run dir>/run-secret`) as the key's owner would:
//! its malformed messages pass the sender check and reach validation, which
//! rejects them. The same junk unsigned, or signed by a node that does not
//! own the key, is rejected earlier, by the sender check (a warning naming
//! the sender), and never reaches validation.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::auth::{self, RunSecret};
use bus::zenoh::bytes::Encoding;
use bus::zenoh::Session;
use bus::{
    declare_alive, encode_payload, encoding_for, wait_for_alive, ActionMsg, ControllerParams, Dims,
    EpisodeRequest, Message, NodeName, PolicyMsg, RolloutMsg, RunKeys, RunNodes, StateMsg,
    StatusMsg, TypedPublisher, TypedSubscriber, WireFormat,
};
use e2e_tests::{
    assert_success, client, finish, free_port, lab_run, read_json, read_secret, run_dir,
    run_secret, temp_dir, unique_run, valve_experiment, wait_listening, EVENT_WAIT, RUN_WAIT,
};

fn node(name: &str) -> NodeName {
    NodeName::new(name).expect("node name")
}

/// Who a test message claims to come from.
#[derive(Clone, Copy)]
enum Sign<'a> {
    /// Signed with the run secret as this node (the key's owner, or not).
    As(&'a RunSecret, &'a str),
    /// No attachment, as an outsider's message.
    Unsigned,
}

async fn put_raw(
    session: &Session,
    key: bus::zenoh::key_expr::KeyExpr<'static>,
    payload: Vec<u8>,
    encoding: Encoding,
    sign: Sign<'_>,
) {
    let attachment = match sign {
        Sign::As(secret, by) => Some(auth::attachment(secret, key.as_str(), &node(by), &payload)),
        Sign::Unsigned => None,
    };
    session
        .put(key, payload)
        .encoding(encoding)
        .attachment(attachment)
        .congestion_control(bus::zenoh::qos::CongestionControl::Block)
        .await
        .expect("put");
}

async fn put_bincode<M: Message>(
    session: &Session,
    key: bus::zenoh::key_expr::KeyExpr<'static>,
    msg: &M,
    sign: Sign<'_>,
) {
    let payload = encode_payload(msg, WireFormat::Bincode).expect("encode");
    put_raw(
        session,
        key,
        payload,
        encoding_for::<M>(WireFormat::Bincode),
        sign,
    )
    .await;
}

/// Lines of `log` that report a sample on `key` dropped by the sender check
/// with `sender` and `reason` in it.
fn sender_rejections<'a>(log: &'a str, key: &str, sender: &str, reason: &str) -> Vec<&'a str> {
    log.lines()
        .filter(|l| {
            l.contains("WARN")
                && l.contains("sender check failed")
                && l.contains(&format!("key=\"{key}\""))
                && l.contains(&format!("sender={sender}"))
                && l.contains(reason)
        })
        .collect()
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
    let secret = read_secret(&run_secret(out.path()));
    let session = client(port, &run).await;
    let keys = RunKeys::for_run(&run).expect("keys");
    // Signed as the owner of each key: the malformed messages reach
    // validation.
    let (as_learner, as_plant, as_runner) = (
        Sign::As(&secret, "learner"),
        Sign::As(&secret, "sim-valve"),
        Sign::As(&secret, "policy-runner"),
    );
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
    let bincode = encoding_for::<EpisodeRequest>(WireFormat::Bincode);
    put_raw(
        &session,
        keys.episode(),
        garbage.clone(),
        bincode.clone(),
        as_learner,
    )
    .await;
    put_raw(
        &session,
        keys.episode(),
        br#"{"episode": 1}"#.to_vec(),
        encoding_for::<EpisodeRequest>(WireFormat::Json),
        as_learner,
    )
    .await;
    put_raw(
        &session,
        keys.status(&node("tester")),
        garbage.clone(),
        encoding_for::<StatusMsg>(WireFormat::Bincode),
        Sign::As(&secret, "tester"),
    )
    .await;
    put_raw(
        &session,
        keys.action(),
        b"1.0".to_vec(),
        Encoding::TEXT_PLAIN,
        as_runner,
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
        as_plant,
    )
    .await;
    put_bincode(
        &session,
        keys.action(),
        &ActionMsg {
            u: vec![1.0, 2.0],
            ..action.clone()
        },
        as_runner,
    )
    .await;
    put_bincode(&session, keys.rollout(), &rollout, as_plant).await;
    // NaN.
    put_bincode(
        &session,
        keys.state(),
        &StateMsg {
            x: vec![f64::NAN, 0.0],
            ..state.clone()
        },
        as_plant,
    )
    .await;
    put_bincode(
        &session,
        keys.action(),
        &ActionMsg {
            u: vec![f64::NAN],
            ..action
        },
        as_runner,
    )
    .await;
    put_bincode(&session, keys.policy(), &policy, as_learner).await;
    // The sender check, before validation: the garbage unsigned (an
    // outsider's), and a well-formed state signed by the runner, which does
    // not own `state`.
    put_raw(
        &session,
        keys.episode(),
        garbage.clone(),
        bincode,
        Sign::Unsigned,
    )
    .await;
    put_raw(
        &session,
        keys.rollout(),
        garbage.clone(),
        encoding_for::<RolloutMsg>(WireFormat::Bincode),
        Sign::Unsigned,
    )
    .await;
    put_bincode(&session, keys.state(), &state, as_runner).await;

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
    let unsigned = "unsigned (no pilco-auth attachment)";
    let not_owner = "node policy-runner does not own this key (its owner is sim-valve)";
    let sender_checks: Vec<(&str, &str, String, &str, &str)> = vec![
        ("sim-valve", &plant, k(keys.episode()), "unsigned", unsigned),
        (
            "policy-runner",
            &runner,
            k(keys.episode()),
            "unsigned",
            unsigned,
        ),
        ("learner", &learner, k(keys.rollout()), "unsigned", unsigned),
        ("lab", &lab_log, k(keys.rollout()), "unsigned", unsigned),
        (
            "policy-runner",
            &runner,
            k(keys.state()),
            "policy-runner",
            not_owner,
        ),
        ("lab", &lab_log, k(keys.state()), "policy-runner", not_owner),
    ];
    for (who, text, key, sender, reason) in &sender_checks {
        assert!(
            !sender_rejections(text, key, sender, reason).is_empty(),
            "{who} did not log a sender-check rejection on {key} from {sender} with \
             `{reason}`:\n{text}"
        );
    }
    // What the sender check dropped never reached validation: the unsigned
    // garbage on `episode` was logged as malformed once (the signed copy)
    // by each receiver, not twice.
    for (who, text) in [("sim-valve", &plant), ("policy-runner", &runner)] {
        let malformed = rejections(text, &k(keys.episode()), "malformed bincode payload");
        assert_eq!(malformed.len(), 1, "{who}: {malformed:#?}");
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
    // Signed as the runner, with the run's secret.
    let as_runner = bus::Auth::new(
        keys.clone(),
        node("policy-runner"),
        RunNodes::defaults().expect("default nodes"),
        Some(read_secret(&run_secret(out.path()))),
    );
    let actions =
        TypedPublisher::<ActionMsg>::declare(&session, keys.action(), WireFormat::Json, dims)
            .await
            .expect("pub")
            .signed(&as_runner);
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
