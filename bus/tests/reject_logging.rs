//! A rejected message is logged at error level naming the key and the
//! reason, and a stale action at warn level naming the key. Its own test
//! binary, because it installs the process-wide tracing subscriber.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

mod common;

use bus::{
    encode_payload, encoding_for, wait_for_alive, ActionMsg, Dims, EpisodeMode, EpisodeRequest,
    PlantNode, RolloutMsg, StateMsg, TypedPublisher, TypedSubscriber, WireFormat,
};
use common::{node, session_pair, toy_cost, unique_keys, within, ToyPlant};
use std::io::Write;
use std::sync::{Arc, Mutex};

#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Captured {
    fn lines(&self) -> Vec<String> {
        String::from_utf8(self.0.lock().unwrap().clone())
            .unwrap()
            .lines()
            .map(str::to_owned)
            .collect()
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn rejected_and_stale_actions_are_logged_with_key_and_reason() {
    let captured = Captured::default();
    let writer = captured.clone();
    tracing::subscriber::set_global_default(
        tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::new("bus=warn"))
            .with_ansi(false)
            .with_writer(move || writer.clone())
            .finish(),
    )
    .unwrap();

    let keys = unique_keys("logging");
    let (a, b) = session_pair(&keys).await;
    let dims = Dims::new(2, 1);
    let mut plant_node = PlantNode::builder(ToyPlant::new(), toy_cost)
        .alive_as(node("plant"))
        .build(&a, &keys)
        .await
        .unwrap();
    let task = tokio::spawn(async move { plant_node.run().await });

    let episodes =
        TypedPublisher::<EpisodeRequest>::declare(&b, keys.episode(), WireFormat::Bincode, dims)
            .await
            .unwrap();
    let states = TypedSubscriber::<StateMsg>::declare(&b, keys.state(), dims)
        .await
        .unwrap();
    let rollouts = TypedSubscriber::<RolloutMsg>::declare(&b, keys.rollout(), dims)
        .await
        .unwrap();
    within(
        "plant alive",
        wait_for_alive(&b, &keys, &[node("plant")], common::WAIT),
    )
    .await
    .unwrap();

    let req = EpisodeRequest {
        episode: 1,
        policy_version: 0,
        horizon: 1,
        mode: EpisodeMode::Random,
        seed: 0,
    };
    episodes.put(&req).await.unwrap();
    let state = within("state 0", states.recv()).await.unwrap().unwrap();
    let put = |msg: ActionMsg| {
        let payload = encode_payload(&msg, WireFormat::Bincode).unwrap();
        b.put(keys.action(), payload)
            .encoding(encoding_for::<ActionMsg>(WireFormat::Bincode))
            .priority(bus::Qos::of::<ActionMsg>().priority)
            .express(bus::Qos::of::<ActionMsg>().express)
    };
    let good = ActionMsg {
        episode: 1,
        step: state.step,
        policy_version: 0,
        u: vec![0.5],
    };
    put(ActionMsg {
        u: vec![f64::NAN],
        ..good.clone()
    })
    .await
    .unwrap();
    put(ActionMsg {
        episode: 99,
        ..good.clone()
    })
    .await
    .unwrap();
    put(good).await.unwrap();
    let rollout = within("rollout", rollouts.recv()).await.unwrap().unwrap();
    assert_eq!(rollout.actions_applied, vec![vec![0.5]]);

    let action_key = keys.action().to_string();
    let lines = captured.lines();
    let rejected: Vec<_> = lines
        .iter()
        .filter(|l| l.contains("ERROR") && l.contains("rejected message"))
        .collect();
    assert_eq!(rejected.len(), 1, "{lines:#?}");
    assert!(
        rejected[0].contains(&format!("key={action_key}")),
        "{}",
        rejected[0]
    );
    assert!(
        rejected[0].contains("field `u[0]` is not finite (NaN)"),
        "{}",
        rejected[0]
    );
    let stale: Vec<_> = lines
        .iter()
        .filter(|l| l.contains("WARN") && l.contains("ignored action"))
        .collect();
    assert_eq!(stale.len(), 1, "{lines:#?}");
    assert!(
        stale[0].contains(&format!("key={action_key}")),
        "{}",
        stale[0]
    );
    assert!(stale[0].contains("episode=99"), "{}", stale[0]);
    assert!(
        stale[0].contains("stale: waiting for episode 1 step 0"),
        "{}",
        stale[0]
    );

    a.close().await.unwrap();
    within("plant loop end", task).await.unwrap().unwrap();
    b.close().await.unwrap();
}
