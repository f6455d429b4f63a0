//! Sender checks over Zenoh: a subscriber holding the run secret passes on
//! only what the key's owner signed; unsigned samples, samples signed with
//! another secret and samples signed by a node that does not own the key
//! never reach it.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

mod common;

use bus::auth::RunSecret;
use bus::{declare_alive, wait_for_alive, Auth, ControllerParams, Dims, PolicyMsg, WireFormat};
use bus::{TypedPublisher, TypedSubscriber};
use common::{node, session_pair, unique_keys, within, WAIT};

fn policy(version: u64) -> PolicyMsg {
    PolicyMsg {
        version,
        controller: ControllerParams::Linear {
            w: vec![vec![0.5, -0.5]],
            b: vec![0.1],
        },
        u_max: vec![1.0],
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn only_the_owner_signed_policies_get_through() {
    let keys = unique_keys("sender");
    let (a, b) = session_pair(&keys).await;
    let dims = Dims::new(2, 1);
    let secret = RunSecret::from_bytes([7; 32]);
    let nodes = bus::RunNodes::defaults().unwrap();
    let as_node = |name: &str, secret: &RunSecret| {
        Auth::new(
            keys.clone(),
            node(name),
            nodes.clone(),
            Some(secret.clone()),
        )
    };
    let runner = as_node("policy-runner", &secret);
    let sub = TypedSubscriber::<PolicyMsg>::declare(&b, keys.policy(), dims)
        .await
        .unwrap()
        .verified(&runner);
    let _token = declare_alive(&b, &keys, &node("policy-runner"))
        .await
        .unwrap();
    within(
        "runner alive",
        wait_for_alive(&a, &keys, &[node("policy-runner")], WAIT),
    )
    .await
    .unwrap();

    let publisher = |auth: Option<Auth>| {
        let a = a.clone();
        let key = keys.policy();
        async move {
            let p = TypedPublisher::<PolicyMsg>::declare(&a, key, WireFormat::Bincode, dims)
                .await
                .unwrap();
            match auth {
                Some(auth) => p.signed(&auth),
                None => p,
            }
        }
    };
    let unsigned = publisher(None).await;
    let foreign = publisher(Some(as_node("learner", &RunSecret::from_bytes([8; 32])))).await;
    let not_owner = publisher(Some(as_node("sim-valve", &secret))).await;
    let learner = publisher(Some(as_node("learner", &secret))).await;
    unsigned.put(&policy(1_000_000)).await.unwrap();
    foreign.put(&policy(1_000_001)).await.unwrap();
    not_owner.put(&policy(1_000_002)).await.unwrap();
    learner.put(&policy(4)).await.unwrap();
    unsigned.put(&policy(1_000_003)).await.unwrap();
    learner.put(&policy(5)).await.unwrap();

    let first = within("the first policy", sub.recv_valid()).await.unwrap();
    let second = within("the second policy", sub.recv_valid()).await.unwrap();
    assert_eq!((first.version, second.version), (4, 5));

    // Without a secret, the same subscriber takes everything.
    let open = TypedSubscriber::<PolicyMsg>::declare(&b, keys.policy(), dims)
        .await
        .unwrap()
        .verified(&Auth::off(keys.clone(), node("policy-runner")));
    let _token2 = declare_alive(&b, &keys, &node("open")).await.unwrap();
    within(
        "open alive",
        wait_for_alive(&a, &keys, &[node("open")], WAIT),
    )
    .await
    .unwrap();
    unsigned.put(&policy(6)).await.unwrap();
    let got = within("the unsigned policy", open.recv_valid())
        .await
        .unwrap();
    assert_eq!(got.version, 6);
    a.close().await.unwrap();
    b.close().await.unwrap();
}
