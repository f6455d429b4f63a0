//! An episode whose policy the runner does not hold when the request
//! arrives, and that no queryable gives it, waits for that version: the
//! episode's states are held and answered once the policy is published.
//!
//! This is what a learner killed right after publishing a policy and the
//! request for it leaves behind when the runner reads the request first
//! (its subscribers are read in no fixed order): the query finds no
//! learner, and the policy publication is the next message the runner
//! reads. Before, the episode was dropped ("this episode is not answered")
//! and a lockstep plant waited for its first action until the stall limit.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

mod support;

use bus::{
    wait_for_alive, ActionMsg, ControllerParams, Dims, EpisodeMode, EpisodeRequest, NodeName,
    Phase, PolicyMsg, RunKeys, StateMsg, StatusMsg, TypedPublisher, TypedSubscriber, WireFormat,
};
use policy_runner::{Runner, RunnerConfig};
use std::time::Duration;
use support::session_pair;

const WAIT: Duration = Duration::from_secs(20);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_whose_policy_comes_after_its_request_is_answered() {
    let run = format!("late-policy-{}", std::process::id());
    let keys = RunKeys::for_run(&run).unwrap();
    let (learner, runner_session) = session_pair(&keys).await;

    let dims = Dims::new(2, 1);
    let node = NodeName::new("policy-runner").unwrap();
    let mut config = RunnerConfig::new(node.clone());
    config.dims = dims;
    // No queryable answers in this test: keep the fetches short.
    config.fetch_timeout = Duration::from_millis(200);
    let mut runner = Runner::start(runner_session, keys.clone(), config)
        .await
        .unwrap();
    assert_eq!(runner.policy_version(), None);
    let runner = tokio::spawn(async move { runner.run().await.unwrap() });

    let status: TypedSubscriber<StatusMsg> =
        TypedSubscriber::declare(&learner, keys.status(&node), dims)
            .await
            .unwrap();
    let actions: TypedSubscriber<ActionMsg> =
        TypedSubscriber::declare(&learner, keys.action(), dims)
            .await
            .unwrap();
    let episodes = TypedPublisher::declare(&learner, keys.episode(), WireFormat::Bincode, dims)
        .await
        .unwrap();
    let states = TypedPublisher::declare(&learner, keys.state(), WireFormat::Bincode, dims)
        .await
        .unwrap();
    let policies = TypedPublisher::declare(&learner, keys.policy(), WireFormat::Bincode, dims)
        .await
        .unwrap();
    wait_for_alive(&learner, &keys, &[node], WAIT)
        .await
        .unwrap();

    // The request for version 3, which the runner does not hold and cannot
    // fetch; its status says when it has read it.
    let episode = 1;
    episodes
        .put(&EpisodeRequest {
            episode,
            policy_version: 3,
            horizon: 2,
            mode: EpisodeMode::Policy,
            seed: 7,
        })
        .await
        .unwrap();
    tokio::time::timeout(WAIT, async {
        loop {
            let s = status.recv_valid().await.expect("session open");
            if s.phase == Phase::Rollout && s.episode == Some(episode) {
                return;
            }
        }
    })
    .await
    .expect("the runner to take the request");
    let state = |step: u32, x: [f64; 2]| StateMsg {
        episode,
        step,
        t_secs: f64::from(step) * 0.05,
        x: x.to_vec(),
    };
    states.put(&state(0, [10.0, -2.0])).await.unwrap();
    // Then the policy: π(x) = w x + b, squashed to ±20.
    let (w, b) = ([0.05, 0.01], 0.2);
    policies
        .put(&PolicyMsg {
            version: 3,
            controller: ControllerParams::Linear {
                w: vec![w.to_vec()],
                b: vec![b],
            },
            u_max: vec![20.0],
        })
        .await
        .unwrap();
    let squash = |a: f64| 20.0 * (9.0 * a.sin() + (3.0 * a).sin()) / 8.0;
    let expected = |x: [f64; 2]| squash(w[0] * x[0] + w[1] * x[1] + b);

    let first = tokio::time::timeout(WAIT, actions.recv_valid())
        .await
        .expect("an action for the held state once the policy arrived")
        .expect("session open");
    assert_eq!(
        (first.episode, first.step, first.policy_version),
        (episode, 0, 3)
    );
    // The action is the policy's at the held state (to rounding).
    assert!(
        (first.u[0] - expected([10.0, -2.0])).abs() < 1e-12,
        "{first:?}"
    );

    // The next state is answered as usual.
    states.put(&state(1, [12.0, 1.0])).await.unwrap();
    let second = tokio::time::timeout(WAIT, actions.recv_valid())
        .await
        .expect("an action for step 1")
        .expect("session open");
    assert_eq!((second.episode, second.step), (episode, 1));
    assert!(
        (second.u[0] - expected([12.0, 1.0])).abs() < 1e-12,
        "{second:?}"
    );
    runner.abort();
}
