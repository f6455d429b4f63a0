//! Sender checks without secure mode (on by default in `lab run`): an
//! impostor Zenoh session on a running lockstep valve run publishes, on
//! every episode request, a policy of the requested version, one of version
//! 1 000 000, a forged rollout (cost 0) of the current episode, a bogus
//! state and junk bytes. Every node rejects them (warnings naming the
//! sender), the run's results equal bit for bit those of an undisturbed
//! run of the same seed without sender checks (`--no-sender-checks`, which
//! warns and writes no run secret: signing changes no number), and the log
//! re-learns offline to the logged policies, naming what it skipped.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::zenoh::bytes::Encoding;
use bus::{
    declare_alive, encode_payload, encoding_for, ControllerParams, Dims, EpisodeRequest, Message,
    NodeName, PolicyMsg, RolloutMsg, RunKeys, StateMsg, TypedSubscriber, WireFormat,
};
use e2e_tests::{
    assert_success, bin, client, finish, free_port, lab_run, run_dir, temp_dir, unique_run,
    valve_experiment, wait_listening, RUN_WAIT,
};

async fn put<M: Message>(
    session: &bus::zenoh::Session,
    key: bus::zenoh::key_expr::KeyExpr<'static>,
    msg: &M,
) {
    let payload = encode_payload(msg, WireFormat::Bincode).expect("encode");
    session
        .put(key, payload)
        .encoding(encoding_for::<M>(WireFormat::Bincode))
        .await
        .expect("put");
}

/// Everything the impostor sends when it sees `request`.
async fn impersonate(session: &bus::zenoh::Session, keys: &RunKeys, request: &EpisodeRequest) {
    let bogus_policy = |version| PolicyMsg {
        version,
        controller: ControllerParams::Linear {
            w: vec![vec![0.0, 0.0]],
            b: vec![-20.0],
        },
        u_max: vec![20.0],
    };
    put(
        session,
        keys.policy(),
        &bogus_policy(request.policy_version),
    )
    .await;
    put(session, keys.policy(), &bogus_policy(1_000_000)).await;
    let h = request.horizon as usize;
    let forged = RolloutMsg {
        episode: request.episode,
        policy_version: request.policy_version,
        states: vec![vec![90.0, 0.0]; h + 1],
        actions_applied: vec![vec![0.0]; h],
        late_steps: 0,
        step_costs: vec![0.0; h + 1],
        cost: 0.0,
    };
    put(session, keys.rollout(), &forged).await;
    let bogus_state = StateMsg {
        episode: request.episode,
        step: 0,
        t_secs: 0.0,
        x: vec![1.0, 2.0, 3.0],
    };
    put(session, keys.state(), &bogus_state).await;
    session
        .put(keys.policy(), vec![0xde, 0xad, 0xbe, 0xef])
        .encoding(Encoding::APPLICATION_OCTET_STREAM)
        .await
        .expect("put junk");
}

#[tokio::test(flavor = "multi_thread")]
async fn impostor_messages_are_rejected_and_change_nothing() {
    let tmp = temp_dir();
    let experiment = valve_experiment(
        tmp.path(),
        "impostor",
        &[
            ("learn_episodes", "1"),
            ("max_line_searches", "5"),
            ("restarts", "0"),
        ],
    );
    let (quiet_out, noisy_out) = (temp_dir(), temp_dir());
    let quiet_run = unique_run("quiet");
    let noisy_run = unique_run("noisy");
    let mut quiet = lab_run(&experiment, quiet_out.path(), &quiet_run, free_port());
    quiet.args(["--no-sender-checks", "--seed", "3"]);
    let quiet = quiet.spawn().expect("spawn lab");
    let port = free_port();
    let mut noisy = lab_run(&experiment, noisy_out.path(), &noisy_run, port);
    // The run waits for the impostor's token: it sees every request.
    noisy.args(["--seed", "3", "--wait-for", "tester"]);
    let noisy = noisy.spawn().expect("spawn lab");

    wait_listening(port).await;
    let session = client(port, &noisy_run).await;
    let keys = RunKeys::for_run(&noisy_run).expect("keys");
    let requests = TypedSubscriber::<EpisodeRequest>::declare(&session, keys.episode(), Dims::ANY)
        .await
        .expect("subscribe");
    let _token = declare_alive(&session, &keys, &NodeName::new("tester").unwrap())
        .await
        .expect("token");
    let impostor = {
        let session = session.clone();
        let keys = keys.clone();
        tokio::spawn(async move {
            let mut seen = 0;
            while let Some(request) = requests.recv_valid().await {
                impersonate(&session, &keys, &request).await;
                seen += 1;
            }
            seen
        })
    };

    let quiet = finish(quiet, "undisturbed lab run", RUN_WAIT).await;
    assert_success(&quiet, "undisturbed lab run");
    let noisy = finish(noisy, "lab run with an impostor", RUN_WAIT).await;
    assert_success(&noisy, "lab run with an impostor");
    session.close().await.expect("close");
    let seen = impostor.await.expect("impostor task");
    assert!(seen >= 2, "the impostor saw {seen} requests");

    let (qd, nd) = (run_dir(quiet_out.path()), run_dir(noisy_out.path()));
    // The checked run's secret is its owner's alone; the unchecked run has
    // none, and said so.
    use std::os::unix::fs::PermissionsExt;
    let secret = nd.join(bus::auth::SECRET_FILE);
    let mode = std::fs::metadata(&secret)
        .expect("run-secret")
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o600, "{}", secret.display());
    assert!(!qd.join(bus::auth::SECRET_FILE).exists());
    assert!(
        quiet.stderr.contains("--no-sender-checks: no run secret"),
        "{}",
        quiet.stderr
    );
    let bytes = |d: &std::path::Path, f: &str| std::fs::read(d.join(f)).expect("read results");
    for file in ["rollouts.json", "policies.json"] {
        assert!(bytes(&qd, file) == bytes(&nd, file), "{file} differs");
    }
    let costs = |d: &std::path::Path| {
        let s = e2e_tests::read_json(&d.join("summary.json"));
        s["episodes"]
            .as_array()
            .expect("episodes")
            .iter()
            .map(|e| e["cost"].as_f64().expect("cost").to_bits())
            .collect::<Vec<_>>()
    };
    assert_eq!(costs(&qd), costs(&nd));

    let log = |name: &str| {
        std::fs::read_to_string(nd.join("logs").join(format!("{name}.log"))).expect("child log")
    };
    let warned = |text: &str, key: &str| {
        text.lines().any(|l| {
            l.contains("WARN")
                && l.contains("sender check failed")
                && l.contains("sender=unsigned")
                && l.contains(&format!("key=\"{key}\""))
        })
    };
    let k = |c: &str| format!("pilco/{noisy_run}/{c}");
    let warnings = |text: &str| -> String {
        text.lines()
            .filter(|l| l.contains("WARN"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    for (node, key) in [
        ("policy-runner", "policy"),
        ("policy-runner", "state"),
        ("learner", "rollout"),
    ] {
        let text = log(node);
        assert!(
            warned(&text, &k(key)),
            "{node} logged no sender-check warning for `{key}`; its warnings:\n{}",
            warnings(&text)
        );
    }

    let check = tokio::process::Command::new(bin("learner"))
        .arg("--from-mcap")
        .arg(nd.join("log.mcap"))
        .arg("--check")
        .output()
        .await
        .expect("run learner --from-mcap");
    let stdout = String::from_utf8_lossy(&check.stdout);
    let stderr = String::from_utf8_lossy(&check.stderr);
    assert!(check.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("identical to the log"), "{stdout}");
    assert!(!stdout.contains("DIFFERS"), "{stdout}");
    assert!(
        stderr.contains(&format!("{}/rejected/rollout", keys.prefix_str()))
            && stderr.contains("sender check"),
        "{stderr}"
    );
}
