//! The Zenoh 1.10.2 liveliness quirk (see `bus::liveliness`) against raw
//! Zenoh, and bus's [`LivelinessWatch`] / `wait_for_alive` unaffected by it.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use bus::zenoh::handlers::FifoChannelHandler;
use bus::zenoh::pubsub::Subscriber;
use bus::zenoh::sample::{Sample, SampleKind};
use bus::zenoh::Session;
use bus::{
    open_session, wait_for_alive, AliveEvent, LivelinessWatch, RunKeys, ZenohArgs, ZenohMode,
};
use common::{free_port, node, unique_keys, within, WAIT};
use std::time::Duration;

/// How long a healthy subscriber may take to see a token that a control
/// subscriber on another session has already seen (delivery takes ~1 ms on
/// loopback): the bound of the one negative assertion below.
const GRACE: Duration = Duration::from_secs(2);

/// A router on loopback and three clients of it (`lab`'s topology),
/// multicast scouting off.
struct Net {
    _router: Session,
    /// The session under test.
    a: Session,
    /// Declares the tokens.
    b: Session,
    /// Control: proves a token has reached the router's other clients.
    c: Session,
}

async fn client_net(keys: &RunKeys) -> Net {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut args = ZenohArgs::new(keys.run().clone());
    args.mode = ZenohMode::Router;
    args.listen = vec![endpoint.clone()];
    let router = within("router", open_session(&args)).await.unwrap();
    args.mode = ZenohMode::Client;
    args.listen = Vec::new();
    args.connect = vec![endpoint];
    let a = within("client a", open_session(&args)).await.unwrap();
    let b = within("client b", open_session(&args)).await.unwrap();
    let c = within("client c", open_session(&args)).await.unwrap();
    Net {
        _router: router,
        a,
        b,
        c,
    }
}

async fn raw_subscriber(
    session: &Session,
    keys: &RunKeys,
    history: bool,
) -> Subscriber<FifoChannelHandler<Sample>> {
    within(
        "liveliness subscriber",
        session
            .liveliness()
            .declare_subscriber(keys.alive_all())
            .history(history),
    )
    .await
    .unwrap()
}

/// Waits for a Put of `name`'s token on `sub`, skipping other samples.
async fn put_of(sub: &Subscriber<FifoChannelHandler<Sample>>, keys: &RunKeys, name: &str) {
    let want = keys.alive(&node(name));
    within(&format!("the Put of {want}"), async {
        loop {
            let sample = sub.recv_async().await.unwrap();
            if sample.kind() == SampleKind::Put && sample.key_expr().as_str() == want.as_str() {
                return;
            }
        }
    })
    .await
}

/// Waits for `name` coming alive on `watch`, skipping other events.
async fn alive_event(watch: &mut LivelinessWatch, name: &str) {
    let want = AliveEvent {
        node: node(name),
        alive: true,
    };
    within(&format!("{name} alive"), async {
        loop {
            if watch.recv().await.unwrap() == want {
                return;
            }
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread")]
async fn raw_zenoh_second_subscriber_with_other_history_silences_the_first() {
    let keys = unique_keys("quirk-raw");
    let net = client_net(&keys).await;
    // With history, so that it cannot miss a token that reaches the router
    // before its own interest does.
    let control = raw_subscriber(&net.c, &keys, true).await;

    // The long-lived subscriber works...
    let first = raw_subscriber(&net.a, &keys, true).await;
    let _before = net
        .b
        .liveliness()
        .declare_token(keys.alive(&node("before")))
        .await
        .unwrap();
    put_of(&first, &keys, "before").await;
    put_of(&control, &keys, "before").await;

    // ...until a second one on the same key, with the other history flag,
    // comes and goes in the same session.
    let second = raw_subscriber(&net.a, &keys, false).await;
    second.undeclare().await.unwrap();
    // Undeclaring only queues the interest's Final: make sure the router
    // has handled it before the next token can reach it by another link.
    // A liveliness query on the same link (same priority, so after the
    // Final) ends only once the router has answered it.
    let replies = within(
        "liveliness query",
        net.a.liveliness().get(keys.alive_all()).timeout(WAIT),
    )
    .await
    .unwrap();
    while within("liveliness replies", replies.recv_async())
        .await
        .is_ok()
    {}

    let _after = net
        .b
        .liveliness()
        .declare_token(keys.alive(&node("after")))
        .await
        .unwrap();
    put_of(&control, &keys, "after").await; // the router has it and forwards it
    let seen = tokio::time::timeout(GRACE, put_of(&first, &keys, "after")).await;
    assert!(
        seen.is_err(),
        "the Zenoh liveliness quirk is gone in this Zenoh version: bus::liveliness's \
         workaround (and its docs) can be revisited"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn bus_watch_survives_other_watches_and_waits_in_the_same_session() {
    let keys = unique_keys("quirk-bus");
    let net = client_net(&keys).await;

    let mut first = LivelinessWatch::declare(&net.a, &keys).await.unwrap();
    let _before = net
        .b
        .liveliness()
        .declare_token(keys.alive(&node("before")))
        .await
        .unwrap();
    alive_event(&mut first, "before").await;

    // What broke the raw subscriber above: other subscriptions on the same
    // key coming and going in the same session. Through bus they all share
    // `first`'s one Zenoh subscriber (always `history(true)`), so no Zenoh
    // subscriber is undeclared while `first` lives.
    let mut second = LivelinessWatch::declare(&net.a, &keys).await.unwrap();
    alive_event(&mut second, "before").await; // the shared state, as history
    drop(second);
    wait_for_alive(&net.a, &keys, &[node("before")], WAIT)
        .await
        .unwrap();
    let err = wait_for_alive(&net.a, &keys, &[node("nobody")], Duration::from_millis(200))
        .await
        .unwrap_err();
    assert!(err.to_string().contains("nobody"), "{err}");

    // A new node, and a restart (Delete then Put), still reach the first watch.
    let after = net
        .b
        .liveliness()
        .declare_token(keys.alive(&node("after")))
        .await
        .unwrap();
    alive_event(&mut first, "after").await;
    drop(after);
    let gone = within("after gone", first.recv()).await.unwrap();
    assert_eq!(
        gone,
        AliveEvent {
            node: node("after"),
            alive: false
        }
    );
    let _again = net
        .c
        .liveliness()
        .declare_token(keys.alive(&node("after")))
        .await
        .unwrap();
    alive_event(&mut first, "after").await;
    assert!(first.alive().contains(&node("before")) && first.alive().contains(&node("after")));
}

#[tokio::test(flavor = "multi_thread")]
async fn watch_wait_for_then_keeps_reporting_and_ends_with_the_session() {
    let keys = unique_keys("watch-wait");
    let (a, b) = common::session_pair(&keys).await;
    let plant = node("plant");
    let runner = node("runner");
    let _plant = b
        .liveliness()
        .declare_token(keys.alive(&plant))
        .await
        .unwrap();
    let mut watch = LivelinessWatch::declare(&a, &keys).await.unwrap();
    let runner_token = b
        .liveliness()
        .declare_token(keys.alive(&runner))
        .await
        .unwrap();
    watch
        .wait_for(&[plant.clone(), runner.clone()], WAIT)
        .await
        .unwrap();
    assert!(watch.alive().contains(&plant) && watch.alive().contains(&runner));

    drop(runner_token);
    let event = within("runner gone", async {
        loop {
            let e = watch.recv().await.unwrap();
            if !e.alive {
                return e;
            }
        }
    })
    .await;
    assert_eq!(event.node, runner);
    let err = watch
        .wait_for(std::slice::from_ref(&runner), Duration::from_millis(200))
        .await
        .unwrap_err();
    assert!(
        matches!(err, bus::BusError::NotAlive { ref missing, .. } if missing == &["runner".to_owned()])
    );

    a.close().await.unwrap();
    assert_eq!(within("end of the watch", watch.recv()).await, None);
}
