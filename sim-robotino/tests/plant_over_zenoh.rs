//! The Robotino plant node over real Zenoh: two peer sessions in one process
//! on loopback (multicast scouting off, unique ports and run name), the
//! plant on session `a`, the test on session `b` acting as learner (episode
//! request, rollout) and as a scripted runner (an action per state, partly
//! outside the bounds). Every wait is bounded by `WAIT`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::zenoh::Session;
use bus::{
    open_session, wait_for_alive, ActionMsg, Dims, EpisodeMode, EpisodeRequest, NodeName,
    PlantNode, RolloutMsg, RunKeys, StateMsg, TypedPublisher, TypedSubscriber, WireFormat,
    ZenohArgs,
};
use sim_robotino::{RobotinoConfig, RobotinoPlant, TaskCost, ACTION_DIM, STATE_DIM};
use std::future::IntoFuture;
use std::net::TcpListener;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(20);
const DIMS: Dims = Dims::new(STATE_DIM, ACTION_DIM);

async fn within<T>(what: &str, fut: impl IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(WAIT, fut).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {WAIT:?} waiting for {what}"),
    }
}

fn free_port() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().port()
}

/// Two peers on loopback: `a` listens, `b` listens on its own port and
/// connects to `a`; multicast scouting off (the `ZenohArgs::new` default).
async fn session_pair(keys: &RunKeys) -> (Session, Session) {
    let a_ep = format!("tcp/127.0.0.1:{}", free_port());
    let b_ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut a_args = ZenohArgs::new(keys.run().clone());
    a_args.listen = vec![a_ep.clone()];
    let mut b_args = ZenohArgs::new(keys.run().clone());
    b_args.listen = vec![b_ep];
    b_args.connect = vec![a_ep];
    assert!(!a_args.multicast_scouting && !b_args.multicast_scouting);
    let a = within("session a", open_session(&a_args)).await.unwrap();
    let b = within("session b", open_session(&b_args)).await.unwrap();
    (a, b)
}

/// The scripted runner: a fixed pattern that overshoots the bounds on some
/// components (base speed 0.25 m/s, ω 0.5 rad/s, Δp ±0.5 bar).
fn scripted_action(step: u32) -> Vec<f64> {
    let s = f64::from(step);
    let sign = if step.is_multiple_of(2) { 1.0 } else { -1.0 };
    vec![
        0.25,
        0.05 * sign,
        -0.5,
        0.5,
        -0.5 * sign,
        0.1,
        0.2 * (s * 0.7).sin(),
        0.5 * sign,
        -0.05,
    ]
}

#[tokio::test(flavor = "multi_thread")]
async fn one_episode_over_zenoh_gives_a_consistent_rollout() {
    let keys = RunKeys::for_run(&format!("robotino-t{}-episode", std::process::id())).unwrap();
    let plant_node_name = NodeName::new("sim-robotino").unwrap();
    let (a, b) = session_pair(&keys).await;

    let config = RobotinoConfig::default();
    let task = TaskCost::new(&config);
    let plant = RobotinoPlant::new(config, 5).unwrap();
    let bounds = bus::Plant::action_bounds(&plant);
    let cost = plant.cost_fn();
    let mut node = PlantNode::builder(plant, cost)
        .alive_as(plant_node_name.clone())
        .build(&a, &keys)
        .await
        .unwrap();
    let plant_task = tokio::spawn(async move { node.run().await });

    let episodes = TypedPublisher::declare(&b, keys.episode(), WireFormat::Bincode, DIMS)
        .await
        .unwrap();
    let rollouts = TypedSubscriber::<RolloutMsg>::declare(&b, keys.rollout(), DIMS)
        .await
        .unwrap();
    let states = TypedSubscriber::<StateMsg>::declare(&b, keys.state(), DIMS)
        .await
        .unwrap();
    let actions = TypedPublisher::declare(&b, keys.action(), WireFormat::Bincode, DIMS)
        .await
        .unwrap();
    within(
        "the plant's liveliness",
        wait_for_alive(&b, &keys, &[plant_node_name], WAIT),
    )
    .await
    .unwrap();

    let request = EpisodeRequest {
        episode: 3,
        policy_version: 1,
        horizon: 20,
        mode: EpisodeMode::Policy,
        seed: 99,
    };
    episodes.put(&request).await.unwrap();
    let mut seen = Vec::new();
    for step in 0..request.horizon {
        let state = within("a state", states.recv())
            .await
            .expect("session open")
            .expect("valid state");
        assert_eq!((state.episode, state.step), (request.episode, step));
        assert_eq!(state.x.len(), STATE_DIM);
        assert!((state.t_secs - 0.5 * f64::from(step)).abs() < 1e-12);
        seen.push(state.x);
        actions
            .put(&ActionMsg {
                episode: request.episode,
                step,
                policy_version: request.policy_version,
                u: scripted_action(step),
            })
            .await
            .unwrap();
    }
    let rollout = within("the rollout", rollouts.recv())
        .await
        .expect("session open")
        .expect("valid rollout");

    // Dimensions.
    assert_eq!(rollout.episode, request.episode);
    assert_eq!(rollout.policy_version, request.policy_version);
    assert_eq!(rollout.states.len(), 21);
    assert_eq!(rollout.actions_applied.len(), 20);
    assert_eq!(rollout.step_costs.len(), 21);
    assert!(rollout.states.iter().all(|x| x.len() == STATE_DIM));
    assert!(rollout
        .actions_applied
        .iter()
        .all(|u| u.len() == ACTION_DIM));
    assert_eq!(rollout.late_steps, 0);
    // The states published during the episode are the rollout's first 20.
    assert_eq!(rollout.states[..20], seen[..]);

    // Applied actions: inside the bounds, and the clipped script on the base
    // (pressure changes may be cut further where a set-point hits 0 or 1.5 bar).
    for (t, u) in rollout.actions_applied.iter().enumerate() {
        let clipped = bounds.clip(&scripted_action(t as u32));
        for k in 0..ACTION_DIM {
            assert!(
                bounds.lower[k] <= u[k] && u[k] <= bounds.upper[k],
                "step {t} component {k}: {} outside [{}, {}]",
                u[k],
                bounds.lower[k],
                bounds.upper[k]
            );
            if k < 3 {
                assert_eq!(u[k], clipped[k], "step {t} component {k}");
            } else {
                assert!(u[k].abs() <= clipped[k].abs() + 1e-15 && u[k] * clipped[k] >= 0.0);
            }
        }
    }
    assert_eq!(rollout.actions_applied[0][..4], [0.1, 0.05, -0.3, 0.3]);

    // Cost: TaskCost on the recorded states.
    for (t, x) in rollout.states.iter().enumerate() {
        let x: [f64; STATE_DIM] = x.as_slice().try_into().unwrap();
        assert_eq!(rollout.step_costs[t], task.evaluate(&x), "step {t}");
    }
    let total: f64 = rollout.step_costs.iter().sum();
    assert_eq!(rollout.cost, total);
    assert!(rollout.step_costs[0] > 1.5, "{}", rollout.step_costs[0]);

    // Reproducible: the same plant seed and episode seed replay exactly.
    let mut replay = RobotinoPlant::new(RobotinoConfig::default(), 5).unwrap();
    let mut x = bus::Plant::reset(&mut replay, request.seed).unwrap();
    assert_eq!(x, rollout.states[0]);
    for t in 0..20u32 {
        let out = bus::Plant::step(&mut replay, &bounds.clip(&scripted_action(t))).unwrap();
        assert_eq!(out.applied_action, rollout.actions_applied[t as usize]);
        x = out.observation;
        assert_eq!(x, rollout.states[t as usize + 1]);
    }

    within("closing the plant session", a.close())
        .await
        .unwrap();
    within("the plant loop to end", plant_task)
        .await
        .unwrap()
        .unwrap();
    within("closing the test session", b.close()).await.unwrap();
}
