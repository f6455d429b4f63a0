//! Secure mode end to end (`lab keys`, `lab run --secure`): impostors with
//! no certificate, with a certificate of another CA, and with a valid
//! certificate that is no node of the run try to publish policies,
//! rollouts and states on the run's keys throughout a run. None is
//! delivered, and the run's results equal those of an undisturbed secure
//! run and of a plain run of the same seed, bit for bit.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::zenoh::{self, Session};
use bus::{
    ControllerParams, Dims, EpisodeMode, EpisodeRequest, Message, NodeName, PolicyMsg, RolloutMsg,
    RunKeys, RunName, StateMsg, WireFormat, ZenohArgs, ZenohMode,
};
use e2e_tests::{
    assert_success, bin, finish, free_port, lab_run, lab_run_on, run_dir, temp_dir, unique_run,
    valve_experiment, wait_listening, EVENT_WAIT, RUN_WAIT,
};
use runlog::LogFile;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The value every impostor message carries, so the log can be searched
/// for it.
const MARK: f64 = 1234.5;

fn lab_keys(dir: &Path, extra: &[&str]) {
    let out = std::process::Command::new(bin("lab"))
        .arg("keys")
        .arg(dir)
        .args(extra)
        .output()
        .expect("run lab keys");
    assert!(
        out.status.success(),
        "lab keys failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("wrote a development CA"));
}

/// A client of `endpoint` in run `run`, in secure mode with `keys` as
/// node `node` (or, with `keys` `None`, plain).
fn impostor_args(run: &str, endpoint: &str, keys: Option<&Path>) -> ZenohArgs {
    let mut args = ZenohArgs::new(RunName::new(run).unwrap());
    args.mode = ZenohMode::Client;
    args.connect = vec![endpoint.to_owned()];
    args.secure = keys.map(Path::to_path_buf);
    args
}

/// Opening must fail (in time): no session gets onto the bus.
async fn refused(config: zenoh::Config, what: &str) {
    match tokio::time::timeout(EVENT_WAIT, zenoh::open(config)).await {
        Ok(Ok(session)) => {
            let _ = session.close().await;
            panic!("{what}: the router accepted the session");
        }
        Ok(Err(_)) => {}
        Err(_) => panic!("{what}: opening neither failed nor succeeded in {EVENT_WAIT:?}"),
    }
}

/// A TLS client that trusts the run's CA but presents no certificate.
fn no_certificate(run: &str, endpoint: &str, ca: &Path) -> zenoh::Config {
    let mut config = impostor_args(run, endpoint, None).to_config().unwrap();
    config
        .insert_json5(
            "transport/link/tls/root_ca_certificate",
            &format!("{:?}", ca.display().to_string()),
        )
        .unwrap();
    config
}

/// Valid-looking messages of the valve run, every one marked with [`MARK`],
/// put with congestion control `Drop`: a blocking put (the protocol's QoS
/// for policies, rollouts and requests) can wait forever once lab's router
/// is gone, and Zenoh's put blocks its thread.
struct Forgeries {
    session: Session,
    keys: RunKeys,
}

impl Forgeries {
    async fn declare(session: &Session, keys: &RunKeys) -> Self {
        Forgeries {
            session: session.clone(),
            keys: keys.clone(),
        }
    }

    async fn put<M: Message>(&self, key: zenoh::key_expr::KeyExpr<'static>, msg: &M) {
        let f = WireFormat::Bincode;
        let payload = bus::encode_payload(msg, f).expect("encode a forgery");
        // Refused or undeliverable puts are what this test is about.
        let _ = self
            .session
            .put(key, payload)
            .encoding(bus::encoding_for::<M>(f))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .await;
    }

    async fn publish(&self, n: u64) {
        let version = n % 3;
        self.put(
            self.keys.policy(),
            &PolicyMsg {
                version,
                controller: ControllerParams::Linear {
                    w: vec![vec![MARK, 0.0]],
                    b: vec![MARK],
                },
                u_max: vec![MARK],
            },
        )
        .await;
        self.put(
            self.keys.rollout(),
            &RolloutMsg {
                episode: n % 2,
                policy_version: version,
                states: vec![vec![MARK, 0.0]; 16],
                actions_applied: vec![vec![0.0]; 15],
                late_steps: 0,
                step_costs: vec![0.0; 16],
                cost: 0.0,
            },
        )
        .await;
        self.put(
            self.keys.state(),
            &StateMsg {
                episode: n % 2,
                step: (n % 15) as u32,
                t_secs: 0.0,
                x: vec![MARK, 0.0],
            },
        )
        .await;
        self.put(
            self.keys.episode(),
            &EpisodeRequest {
                episode: 7 + n,
                policy_version: 0,
                horizon: 15,
                mode: EpisodeMode::Random,
                seed: 99,
            },
        )
        .await;
    }
}

fn marked(x: &[f64]) -> bool {
    x.contains(&MARK)
}

/// The whole attack test's limit: a hang anywhere is a failure, never a
/// stuck CI job (three short valve runs take well under a minute).
const ATTACK_WAIT: Duration = Duration::from_secs(420);

#[tokio::test(flavor = "multi_thread")]
async fn impostors_deliver_nothing_and_a_secure_run_equals_an_undisturbed_one() {
    tokio::time::timeout(ATTACK_WAIT, attack())
        .await
        .expect("the attack test did not finish in time");
}

async fn attack() {
    let tmp = temp_dir();
    let keys_dir = tmp.path().join("keys");
    let other_dir = tmp.path().join("other-ca");
    // The run's CA, with a certificate for a node that is not in the run;
    // and a second CA with its own "learner".
    lab_keys(&keys_dir, &["--node", "impostor"]);
    lab_keys(&other_dir, &[]);
    let keys_arg = keys_dir.display().to_string();

    // 1 random + 1 learned episode, short optimisation.
    let experiment = valve_experiment(
        tmp.path(),
        "secure",
        &[
            ("learn_episodes", "1"),
            ("max_line_searches", "8"),
            ("restarts", "1"),
        ],
    );
    let outs: Vec<_> = (0..3).map(|_| temp_dir()).collect();

    // The two undisturbed runs (plain, secure) alongside the attacked one.
    let plain = lab_run(
        &experiment,
        outs[0].path(),
        &unique_run("plain"),
        free_port(),
    )
    .spawn()
    .expect("spawn lab");
    let quiet = lab_run_on(
        &experiment,
        outs[1].path(),
        &unique_run("secure-quiet"),
        &format!("tls/127.0.0.1:{}", free_port()),
    )
    .args(["--secure", &keys_arg])
    .spawn()
    .expect("spawn lab");

    let run = unique_run("secure-attacked");
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let attacked = lab_run_on(&experiment, outs[2].path(), &run, &endpoint)
        .args(["--secure", &keys_arg])
        .spawn()
        .expect("spawn lab");
    wait_listening(port).await;
    eprintln!("attack: router listening");
    let keys = RunKeys::for_run(&run).unwrap();

    // (c) A certificate of the run's CA whose name is no node: it gets on
    // the bus, and may neither write nor read.
    let impostor = NodeName::new("impostor").unwrap();
    let inside =
        bus::open_node_session(&impostor_args(&run, &endpoint, Some(&keys_dir)), &impostor)
            .await
            .expect("a valid certificate connects");
    let eavesdropper = inside
        .declare_subscriber(format!("{}/**", keys.prefix_str()))
        .await
        .unwrap();
    let forgeries = Forgeries::declare(&inside, &keys).await;
    eprintln!("attack: impostor with a valid certificate is on the bus");

    let done = Arc::new(AtomicBool::new(false));
    let attempts = Arc::new(AtomicU64::new(0));
    // Zenoh's `open` and `put` futures are `Ready`: awaiting them blocks
    // the thread. Run the attackers' loops on blocking threads, so that the
    // runtime's workers stay free to drive the timers and the child
    // processes' pipes (on the 2 workers of a 2-core machine, two loops of
    // blocking calls starved `finish` forever).
    let handle = tokio::runtime::Handle::current();
    // (a) and (b): sessions without a certificate, over plain TCP, and with
    // another CA's certificate, tried during the run.
    let outsiders = {
        let (done, attempts) = (done.clone(), attempts.clone());
        let (run, endpoint) = (run.clone(), endpoint.clone());
        let (ca, other_dir) = (keys_dir.join("ca.pem"), other_dir.clone());
        let handle = handle.clone();
        std::thread::spawn(move || {
            handle.block_on(async move {
                let learner = NodeName::new("learner").unwrap();
                // A few rounds while the run goes on (each one 3 refused
                // connections), not after it: with lab's router gone
                // there is nothing left to refuse them.
                while !done.load(Ordering::SeqCst) && attempts.load(Ordering::SeqCst) < 3 {
                    refused(no_certificate(&run, &endpoint, &ca), "no certificate").await;
                    let tcp = endpoint.replace("tls/", "tcp/");
                    refused(
                        impostor_args(&run, &tcp, None).to_config().unwrap(),
                        "plain TCP",
                    )
                    .await;
                    let other = impostor_args(&run, &endpoint, Some(&other_dir));
                    refused(
                        other.to_node_config(&learner).unwrap(),
                        "another CA's learner",
                    )
                    .await;
                    attempts.fetch_add(1, Ordering::SeqCst);
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            })
        })
    };
    // (c) publishes forgeries all through the run, from a thread of its
    // own that is never joined: Zenoh's put blocks its thread, and once
    // lab's router is gone it may block for good.
    let forged = Arc::new(AtomicU64::new(0));
    {
        let (done, forged) = (done.clone(), forged.clone());
        let handle = handle.clone();
        std::thread::spawn(move || {
            handle.block_on(async move {
                let mut n = 0;
                while !done.load(Ordering::SeqCst) {
                    forgeries.publish(n).await;
                    n += 1;
                    forged.store(n, Ordering::SeqCst);
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
            })
        });
    }

    let attacked = finish(attacked, "the attacked secure run", RUN_WAIT).await;
    done.store(true, Ordering::SeqCst);
    eprintln!("attack: the attacked run finished");
    let forged = forged.load(Ordering::SeqCst);
    eprintln!("attack: {forged} rounds of forgeries published");
    assert_success(&attacked, "the attacked secure run");
    assert!(
        forged > 10,
        "only {forged} rounds of forgeries were published"
    );
    // The outsiders' rounds all started while the run was going on (they
    // stop once it is done); wait for the last one to end, and fail with
    // its message if a connection was accepted.
    let deadline = std::time::Instant::now() + EVENT_WAIT;
    while !outsiders.is_finished() && std::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        outsiders.is_finished(),
        "the outsiders' attempts did not end"
    );
    if let Err(panic) = outsiders.join() {
        std::panic::resume_unwind(panic);
    }
    assert!(
        attempts.load(Ordering::SeqCst) >= 1,
        "no outsider attempt was made during the run"
    );
    // A certificate of no node of the run read nothing of it: its
    // subscriber gets its own session's forgeries (Zenoh delivers a
    // session's puts to its own subscribers without the router), and
    // nothing else.
    let dims = Dims::new(2, 1);
    let mut own = 0;
    while let Ok(Some(sample)) = eavesdropper.try_recv() {
        let key = sample.key_expr().as_str().to_owned();
        let forged = if key == keys.state().as_str() {
            bus::decode::<StateMsg>(&sample, &dims).is_ok_and(|m| marked(&m.x))
        } else if key == keys.rollout().as_str() {
            bus::decode::<RolloutMsg>(&sample, &dims)
                .is_ok_and(|m| m.states.iter().all(|x| marked(x)))
        } else if key == keys.policy().as_str() {
            bus::decode::<PolicyMsg>(&sample, &dims).is_ok_and(|m| marked(&m.u_max))
        } else if key == keys.episode().as_str() {
            bus::decode::<EpisodeRequest>(&sample, &dims).is_ok_and(|m| m.seed == 99)
        } else {
            false
        };
        assert!(forged, "a certificate of no node read the run's {key}");
        own += 1;
    }
    assert!(
        own > 0,
        "the eavesdropper did not even see its own forgeries"
    );

    // Nothing forged is in the run's log: the recorder reads every key of
    // the run, so whatever the router delivered to a node it delivered to
    // the recorder too.
    let dir = run_dir(outs[2].path());
    let log = LogFile::open(&dir.join("log.mcap")).unwrap();
    let logged_states = log.read_typed::<StateMsg>("/state").unwrap();
    assert!(logged_states.len() >= 15);
    assert!(logged_states.iter().all(|(_, m)| !marked(&m.x)));
    let rollouts = log.read_typed::<RolloutMsg>("/rollout").unwrap();
    assert_eq!(rollouts.len(), 2);
    assert!(rollouts
        .iter()
        .all(|(_, m)| m.states.iter().all(|x| !marked(x))));
    let policies = log.read_typed::<PolicyMsg>("/policy").unwrap();
    assert!(!policies.is_empty());
    assert!(policies.iter().all(|(_, m)| !marked(&m.u_max)));
    let episodes = log.read_typed::<EpisodeRequest>("/episode").unwrap();
    assert!(episodes.iter().all(|(_, m)| m.seed != 99 || m.episode < 7));

    // The same results as the undisturbed runs, bit for bit.
    let quiet = finish(quiet, "the undisturbed secure run", RUN_WAIT).await;
    assert_success(&quiet, "the undisturbed secure run");
    let plain = finish(plain, "the plain run", RUN_WAIT).await;
    assert_success(&plain, "the plain run");
    let dirs: Vec<_> = outs.iter().map(|o| run_dir(o.path())).collect();
    let bytes = |d: &Path, f: &str| std::fs::read(d.join(f)).expect("read results");
    for file in ["rollouts.json", "policies.json"] {
        assert!(
            bytes(&dirs[2], file) == bytes(&dirs[1], file),
            "{file}: the attacked run differs from the undisturbed secure run"
        );
        assert!(
            bytes(&dirs[2], file) == bytes(&dirs[0], file),
            "{file}: the secure run differs from the plain run"
        );
    }
    let costs = |d: &Path| -> Vec<u64> {
        let summary = e2e_tests::read_json(&d.join("summary.json"));
        summary["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["cost"].as_f64().unwrap().to_bits())
            .collect()
    };
    assert_eq!(costs(&dirs[2]), costs(&dirs[1]));
    assert_eq!(costs(&dirs[2]), costs(&dirs[0]));
}

#[tokio::test(flavor = "multi_thread")]
async fn secure_mode_names_what_is_missing() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "secure-bad", &[("learn_episodes", "1")]);
    // No keys at all: lab names the missing file and exits non-zero.
    let child = lab_run_on(
        &experiment,
        tmp.path(),
        &unique_run("secure-nokeys"),
        &format!("tls/127.0.0.1:{}", free_port()),
    )
    .args(["--secure"])
    .arg(tmp.path().join("nokeys"))
    .spawn()
    .expect("spawn lab");
    let done = finish(child, "lab run --secure <empty dir>", EVENT_WAIT).await;
    assert!(!done.status.success());
    assert!(
        done.stderr.contains("lab.pem") && done.stderr.contains("lab keys"),
        "{}",
        done.stderr
    );
    // A plain endpoint in secure mode is refused, naming it.
    let keys_dir = tmp.path().join("keys");
    lab_keys(&keys_dir, &[]);
    let child = lab_run(
        &experiment,
        tmp.path(),
        &unique_run("secure-tcp"),
        free_port(),
    )
    .arg("--secure")
    .arg(&keys_dir)
    .spawn()
    .expect("spawn lab");
    let done = finish(child, "lab run --secure --listen tcp/...", EVENT_WAIT).await;
    assert!(!done.status.success());
    assert!(done.stderr.contains("only tls/"), "{}", done.stderr);
    // lab keys refuses to overwrite.
    let out = std::process::Command::new(bin("lab"))
        .arg("keys")
        .arg(&keys_dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--force"));
}
