//! The plant loop over real Zenoh: two peer sessions in one process on
//! loopback (multicast scouting off, unique ports and run per test), a toy
//! linear plant on session `a`, and the test acting as learner and runner on
//! session `b`. Every wait is bounded by `common::WAIT`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

mod common;

use bus::zenoh::qos::CongestionControl;
use bus::zenoh::Session;
use bus::{
    encode_payload, encoding_for, wait_for_alive, ActionMsg, BusError, Dims, EpisodeMode,
    EpisodeRequest, Fallback, ManualClock, PlantNode, PlantStats, RolloutMsg, RunKeys, StateMsg,
    StepTiming, TypedPublisher, TypedSubscriber, WireFormat,
};
use common::{node, replay, session_pair, toy_cost, toy_policy, unique_keys, within, ToyPlant};
use std::sync::Arc;
use std::time::Duration;
use tokio::task::JoinHandle;

const DIMS: Dims = Dims::new(2, 1);

/// The test's side of the bus: learner (episode, rollout) and runner (state, action).
struct Driver {
    session: Session,
    keys: RunKeys,
    episodes: TypedPublisher<EpisodeRequest>,
    rollouts: TypedSubscriber<RolloutMsg>,
    states: TypedSubscriber<StateMsg>,
    actions: TypedPublisher<ActionMsg>,
}

impl Driver {
    async fn new(session: Session, keys: &RunKeys) -> Self {
        let episodes = TypedPublisher::declare(&session, keys.episode(), WireFormat::Bincode, DIMS)
            .await
            .unwrap();
        let rollouts = TypedSubscriber::declare(&session, keys.rollout(), DIMS)
            .await
            .unwrap();
        let states = TypedSubscriber::declare(&session, keys.state(), DIMS)
            .await
            .unwrap();
        let actions = TypedPublisher::declare(&session, keys.action(), WireFormat::Bincode, DIMS)
            .await
            .unwrap();
        // Seeing the plant's token means the link is up and the plant's
        // subscribers are declared (they precede the token on the link).
        within(
            "the plant's liveliness",
            wait_for_alive(&session, keys, &[node("plant")], common::WAIT),
        )
        .await
        .unwrap();
        Driver {
            session,
            keys: keys.clone(),
            episodes,
            rollouts,
            states,
            actions,
        }
    }

    async fn next_state(&self) -> StateMsg {
        within("a state", self.states.recv())
            .await
            .expect("session open")
            .expect("valid state")
    }

    async fn rollout(&self) -> RolloutMsg {
        within("the rollout", self.rollouts.recv())
            .await
            .expect("session open")
            .expect("valid rollout")
    }

    /// Publishes raw bytes on the action key with the action QoS (same
    /// priority lane as the typed publisher, so ordering is kept).
    async fn put_raw(&self, payload: Vec<u8>, encoding: bus::zenoh::bytes::Encoding) {
        self.session
            .put(self.keys.action(), payload)
            .encoding(encoding)
            .congestion_control(CongestionControl::Block)
            .priority(bus::Qos::of::<ActionMsg>().priority)
            .express(bus::Qos::of::<ActionMsg>().express)
            .await
            .unwrap();
    }

    async fn put_action(&self, msg: &ActionMsg, format: WireFormat) {
        let payload = encode_payload(msg, format).unwrap();
        self.put_raw(payload, encoding_for::<ActionMsg>(format))
            .await;
    }
}

struct Running {
    task: JoinHandle<Result<(), BusError>>,
    stats: PlantStats,
    session: Session,
}

impl Running {
    /// Ordered teardown: closing the plant's session ends its loop cleanly.
    async fn shutdown(self, driver: Driver) {
        within("closing the plant session", self.session.close())
            .await
            .unwrap();
        within("the plant loop to end", self.task)
            .await
            .unwrap()
            .unwrap();
        within("closing the driver session", driver.session.close())
            .await
            .unwrap();
    }
}

async fn start_plant(
    session: &Session,
    keys: &RunKeys,
    plant: ToyPlant,
    configure: impl FnOnce(bus::PlantNodeBuilder<ToyPlant>) -> bus::PlantNodeBuilder<ToyPlant>,
) -> Running {
    let builder = PlantNode::builder(plant, toy_cost).alive_as(node("plant"));
    let mut plant_node = configure(builder).build(session, keys).await.unwrap();
    let stats = plant_node.stats();
    let task = tokio::spawn(async move { plant_node.run().await });
    Running {
        task,
        stats,
        session: session.clone(),
    }
}

fn request(episode: u64, horizon: u32, seed: u64) -> EpisodeRequest {
    EpisodeRequest {
        episode,
        policy_version: 2,
        horizon,
        mode: EpisodeMode::Policy,
        seed,
    }
}

fn action_for(req: &EpisodeRequest, state: &StateMsg) -> ActionMsg {
    ActionMsg {
        episode: req.episode,
        step: state.step,
        policy_version: req.policy_version,
        u: toy_policy(state.step, &state.x),
    }
}

fn assert_rollout_is(rollout: &RolloutMsg, req: &EpisodeRequest, late_steps: u32) {
    let bounds = ToyPlant::new().bounds;
    let (states, actions, costs) = replay(req.seed, req.horizon, &bounds, toy_policy);
    assert_eq!(rollout.episode, req.episode);
    assert_eq!(rollout.policy_version, req.policy_version);
    assert_eq!(rollout.states, states);
    assert_eq!(rollout.actions_applied, actions);
    assert_eq!(rollout.step_costs, costs);
    assert_eq!(rollout.cost, costs.iter().sum::<f64>());
    assert_eq!(rollout.late_steps, late_steps);
}

#[tokio::test(flavor = "multi_thread")]
async fn lockstep_episode_produces_the_expected_rollout() {
    let keys = unique_keys("lockstep");
    let (a, b) = session_pair(&keys).await;
    let running = start_plant(&a, &keys, ToyPlant::new(), |b| b).await;
    let driver = Driver::new(b, &keys).await;

    let req = request(7, 10, 42);
    driver.episodes.put(&req).await.unwrap();
    let dt = Duration::from_secs_f64(0.1);
    let mut seen = Vec::new();
    for step in 0..req.horizon {
        let state = driver.next_state().await;
        assert_eq!((state.episode, state.step), (req.episode, step));
        // Lockstep runs on simulated time: exactly step · dt.
        assert_eq!(state.t_secs, (dt * step).as_secs_f64());
        let good = action_for(&req, &state);
        if step == 0 {
            // Stale answers first: other episode, other step, other policy.
            for stale in [
                ActionMsg {
                    episode: 6,
                    ..good.clone()
                },
                ActionMsg {
                    step: 5,
                    ..good.clone()
                },
                ActionMsg {
                    policy_version: 1,
                    ..good.clone()
                },
            ] {
                driver.actions.put(&stale).await.unwrap();
            }
        }
        driver.actions.put(&good).await.unwrap();
        seen.push(state.x);
    }
    let rollout = driver.rollout().await;
    assert_rollout_is(&rollout, &req, 0);
    assert_eq!(&rollout.states[..req.horizon as usize], &seen[..]);
    // Step 0's policy output (3.0) was clipped to the bound 1.0.
    assert_eq!(rollout.actions_applied[0], vec![1.0]);

    let stats = running.stats.snapshot();
    assert_eq!(stats.episodes_completed, 1);
    assert_eq!(stats.stale_actions, 3);
    assert_eq!(stats.rejected_messages, 0);
    assert_eq!(stats.late_steps, 0);
    running.shutdown(driver).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn json_actions_are_accepted_like_bincode_ones() {
    let keys = unique_keys("json");
    let (a, b) = session_pair(&keys).await;
    // The plant publishes JSON too, so both directions use JSON.
    let running = start_plant(&a, &keys, ToyPlant::new(), |b| b.format(WireFormat::Json)).await;
    let driver = Driver::new(b, &keys).await;

    let req = request(1, 6, 17);
    driver.episodes.put(&req).await.unwrap();
    for step in 0..req.horizon {
        let state = driver.next_state().await;
        assert_eq!(state.step, step);
        let action = action_for(&req, &state);
        match step % 3 {
            0 => driver.put_action(&action, WireFormat::Json).await,
            1 => driver.put_action(&action, WireFormat::Bincode).await,
            _ => {
                // Written by hand, as a bridge in another language would.
                let text = format!(
                    r#"{{"episode": {}, "step": {}, "policy_version": {}, "u": [{:?}]}}"#,
                    action.episode, action.step, action.policy_version, action.u[0]
                );
                let encoding =
                    bus::zenoh::bytes::Encoding::from("application/json;pilco/ActionMsg/v1");
                driver.put_raw(text.into_bytes(), encoding).await;
            }
        }
    }
    assert_rollout_is(&driver.rollout().await, &req, 0);
    let stats = running.stats.snapshot();
    assert_eq!(stats.rejected_messages, 0);
    assert_eq!(stats.episodes_completed, 1);
    running.shutdown(driver).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_actions_are_rejected_and_the_run_completes() {
    let keys = unique_keys("bad");
    let (a, b) = session_pair(&keys).await;
    let running = start_plant(&a, &keys, ToyPlant::new(), |b| b).await;
    let driver = Driver::new(b, &keys).await;

    let req = request(2, 5, 3);
    driver.episodes.put(&req).await.unwrap();
    let mut bad_sent = 0;
    for step in 0..req.horizon {
        let state = driver.next_state().await;
        let good = action_for(&req, &state);
        if step == 2 {
            let nan = ActionMsg {
                u: vec![f64::NAN],
                ..good.clone()
            };
            driver.put_action(&nan, WireFormat::Bincode).await;
            let wide = ActionMsg {
                u: vec![0.1, 0.2],
                ..good.clone()
            };
            driver.put_action(&wide, WireFormat::Json).await;
            driver
                .put_raw(
                    vec![1, 2, 3],
                    encoding_for::<ActionMsg>(WireFormat::Bincode),
                )
                .await;
            let v9 = bus::zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM
                .with_schema("pilco/ActionMsg/v9");
            driver
                .put_raw(encode_payload(&good, WireFormat::Bincode).unwrap(), v9)
                .await;
            let as_state = encoding_for::<StateMsg>(WireFormat::Bincode);
            driver
                .put_raw(
                    encode_payload(&good, WireFormat::Bincode).unwrap(),
                    as_state,
                )
                .await;
            bad_sent = 5;
        }
        driver.put_action(&good, WireFormat::Bincode).await;
    }
    // The NaN was not applied: the rollout is exactly the clean one.
    assert_rollout_is(&driver.rollout().await, &req, 0);
    let stats = running.stats.snapshot();
    assert_eq!(stats.rejected_messages, bad_sent);
    assert_eq!(stats.episodes_completed, 1);

    // And the node still serves the next episode.
    let req2 = request(3, 2, 5);
    driver.episodes.put(&req2).await.unwrap();
    for _ in 0..req2.horizon {
        let state = driver.next_state().await;
        driver
            .actions
            .put(&action_for(&req2, &state))
            .await
            .unwrap();
    }
    assert_rollout_is(&driver.rollout().await, &req2, 0);
    running.shutdown(driver).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn new_request_preempts_a_running_episode() {
    let keys = unique_keys("preempt");
    let (a, b) = session_pair(&keys).await;
    let running = start_plant(&a, &keys, ToyPlant::new(), |b| b).await;
    let driver = Driver::new(b, &keys).await;

    let first = request(10, 5, 1);
    driver.episodes.put(&first).await.unwrap();
    let state = driver.next_state().await;
    assert_eq!((state.episode, state.step), (10, 0));
    // A repeated request for the running episode is ignored...
    driver.episodes.put(&first).await.unwrap();
    // ...a new one preempts it; nobody answers episode 10.
    let second = request(11, 3, 2);
    driver.episodes.put(&second).await.unwrap();
    for step in 0..second.horizon {
        let state = driver.next_state().await;
        assert_eq!((state.episode, state.step), (11, step));
        driver
            .actions
            .put(&action_for(&second, &state))
            .await
            .unwrap();
    }
    let rollout = driver.rollout().await;
    assert_rollout_is(&rollout, &second, 0);
    let stats = running.stats.snapshot();
    assert_eq!(stats.episodes_aborted, 1);
    assert_eq!(stats.episodes_completed, 1);
    running.shutdown(driver).await;
}

/// Real time on a manual clock: the test is the clock. Steps 1, 3 and 4 are
/// answered only after their deadline; HoldLast replaces them.
#[tokio::test(flavor = "multi_thread")]
async fn realtime_slow_responder_counts_late_steps_and_holds_last() {
    let keys = unique_keys("realtime");
    let (a, b) = session_pair(&keys).await;
    let clock = ManualClock::new();
    let (plant, mut applied) = ToyPlant::reporting();
    let plant_clock = Arc::new(clock.clone());
    let running = start_plant(&a, &keys, plant, |b| {
        b.timing(StepTiming::RealTime {
            fallback: Fallback::HoldLast,
            action_deadline: None,
        })
        .clock(plant_clock)
    })
    .await;
    let driver = Driver::new(b, &keys).await;

    let dt = Duration::from_secs_f64(0.1);
    let late = [1u32, 3, 4];
    let req = request(5, 6, 9);
    driver.episodes.put(&req).await.unwrap();
    let mut expected_applied: Vec<Vec<f64>> = Vec::new();
    for step in 0..req.horizon {
        let state = driver.next_state().await;
        assert_eq!((state.episode, state.step), (req.episode, step));
        assert_eq!(state.t_secs, (dt * step).as_secs_f64());
        let action = action_for(&req, &state);
        let next_tick = dt * (step + 1);
        if late.contains(&step) {
            // Let the deadline (one dt after the tick) pass unanswered.
            clock.advance_to(next_tick);
            let got = within("the fallback step", applied.recv()).await.unwrap();
            let held = expected_applied.last().unwrap().clone();
            assert_eq!(got, held, "step {step} holds the last applied action");
            expected_applied.push(held);
            // The slow answer arrives after the fact and must be ignored.
            driver.actions.put(&action).await.unwrap();
        } else {
            driver.actions.put(&action).await.unwrap();
            let got = within("the plant step", applied.recv()).await.unwrap();
            let clipped = ToyPlant::new().bounds.clip(&action.u);
            assert_eq!(got, clipped, "step {step} applies the runner's action");
            expected_applied.push(clipped);
            clock.advance_to(next_tick);
        }
    }
    let rollout = driver.rollout().await;
    assert_eq!(rollout.late_steps, 3);
    assert_eq!(rollout.actions_applied, expected_applied);
    assert_eq!(rollout.states.len(), 7);
    let stats = running.stats.snapshot();
    assert_eq!(stats.late_steps, 3);
    assert_eq!(stats.stale_actions, 3, "each slow answer is ignored once");
    running.shutdown(driver).await;
}

/// Real time on the wall clock with a runner that never answers: every step
/// is late, Zero (clipped into bounds that exclude zero) is applied, and the
/// episode takes at least horizon · dt.
#[tokio::test(flavor = "multi_thread")]
async fn realtime_wall_clock_applies_zero_fallback_when_nobody_answers() {
    let keys = unique_keys("wall");
    let (a, b) = session_pair(&keys).await;
    let mut plant = ToyPlant::new();
    plant.dt_secs = 0.05;
    plant.bounds = bus::ActionBounds {
        lower: vec![0.2],
        upper: vec![1.0],
    };
    let running = start_plant(&a, &keys, plant, |b| b.realtime(Fallback::Zero)).await;
    let driver = Driver::new(b, &keys).await;

    let req = request(1, 4, 0);
    let started = tokio::time::Instant::now();
    driver.episodes.put(&req).await.unwrap();
    let mut last_t = -1.0;
    for step in 0..req.horizon {
        let state = driver.next_state().await;
        assert_eq!(state.step, step);
        assert!(
            state.t_secs >= 0.05 * f64::from(step) - 1e-9,
            "{}",
            state.t_secs
        );
        assert!(state.t_secs > last_t);
        last_t = state.t_secs;
    }
    let rollout = driver.rollout().await;
    assert!(started.elapsed() >= Duration::from_millis(200));
    assert_eq!(rollout.late_steps, 4);
    assert_eq!(rollout.actions_applied, vec![vec![0.2]; 4]);
    running.shutdown(driver).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn wait_for_alive_names_the_missing_nodes() {
    let keys = unique_keys("alive");
    let (a, b) = session_pair(&keys).await;
    let _token = bus::declare_alive(&a, &keys, &node("plant")).await.unwrap();
    within(
        "plant alive",
        wait_for_alive(&b, &keys, &[node("plant")], common::WAIT),
    )
    .await
    .unwrap();
    let err = wait_for_alive(
        &b,
        &keys,
        &[node("plant"), node("ghost"), node("learner")],
        Duration::from_millis(300),
    )
    .await
    .unwrap_err();
    match &err {
        BusError::NotAlive { missing, .. } => assert_eq!(missing, &["ghost", "learner"]),
        other => panic!("unexpected {other}"),
    }
    assert!(err.to_string().contains("ghost, learner"), "{err}");
    // Another run's token does not count.
    let other = unique_keys("alive-other");
    let _other_token = bus::declare_alive(&a, &other, &node("ghost"))
        .await
        .unwrap();
    assert!(
        wait_for_alive(&b, &keys, &[node("ghost")], Duration::from_millis(300))
            .await
            .is_err()
    );
    a.close().await.unwrap();
    b.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn fetch_latest_reads_a_queryable() {
    let keys = unique_keys("query");
    let (a, b) = session_pair(&keys).await;
    let policy = bus::PolicyMsg {
        version: 3,
        controller: bus::ControllerParams::Linear {
            w: vec![vec![0.5, -0.5]],
            b: vec![0.1],
        },
        u_max: vec![1.0],
    };
    let queryable = a.declare_queryable(keys.policy()).await.unwrap();
    let served = policy.clone();
    let reply_key = keys.policy();
    let server = tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
            let (payload, encoding) = bus::encode(&served, WireFormat::Json).unwrap();
            query
                .reply(reply_key.clone(), payload)
                .encoding(encoding)
                .await
                .unwrap();
        }
    });
    let _token = bus::declare_alive(&a, &keys, &node("learner"))
        .await
        .unwrap();
    within(
        "learner alive",
        wait_for_alive(&b, &keys, &[node("learner")], common::WAIT),
    )
    .await
    .unwrap();
    let off = bus::Auth::off(keys.clone(), node("runner"));
    let got: Option<bus::PolicyMsg> =
        bus::fetch_latest(&b, keys.policy(), &DIMS, Duration::from_secs(10), &off)
            .await
            .unwrap();
    assert_eq!(got, Some(policy));
    let none: Option<bus::PolicyMsg> = bus::fetch_latest(
        &b,
        keys.status(&node("nobody")),
        &DIMS,
        Duration::from_millis(300),
        &off,
    )
    .await
    .unwrap();
    assert_eq!(none, None);
    a.close().await.unwrap();
    within("the queryable task", server).await.unwrap();
    b.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_misbehaving_plant_aborts_only_its_episode() {
    let keys = unique_keys("nanplant");
    let (a, b) = session_pair(&keys).await;
    let mut plant = ToyPlant::new();
    plant.poison_seed = Some(666);
    let running = start_plant(&a, &keys, plant, |b| b).await;
    let driver = Driver::new(b, &keys).await;

    let poisoned = request(1, 3, 666);
    driver.episodes.put(&poisoned).await.unwrap();
    let state = driver.next_state().await;
    assert_eq!((state.episode, state.step), (1, 0));
    driver
        .actions
        .put(&action_for(&poisoned, &state))
        .await
        .unwrap();
    // The NaN observation aborts episode 1 before any further state; the
    // next request is served normally and its rollout is the first one out.
    let healthy = request(2, 3, 4);
    driver.episodes.put(&healthy).await.unwrap();
    for step in 0..healthy.horizon {
        let state = driver.next_state().await;
        assert_eq!((state.episode, state.step), (2, step));
        driver
            .actions
            .put(&action_for(&healthy, &state))
            .await
            .unwrap();
    }
    assert_rollout_is(&driver.rollout().await, &healthy, 0);
    let stats = running.stats.snapshot();
    assert_eq!(stats.episodes_aborted, 1);
    assert_eq!(stats.episodes_completed, 1);
    running.shutdown(driver).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn builder_refuses_unusable_plants() {
    let keys = unique_keys("builder");
    let (a, b) = session_pair(&keys).await;
    let build = |plant: ToyPlant, timing: StepTiming| {
        let a = a.clone();
        let keys = keys.clone();
        async move {
            PlantNode::builder(plant, toy_cost)
                .timing(timing)
                .build(&a, &keys)
                .await
                .map(|_| ())
        }
    };
    let mut zero_dt = ToyPlant::new();
    zero_dt.dt_secs = 0.0;
    let mut nan_dt = ToyPlant::new();
    nan_dt.dt_secs = f64::NAN;
    let mut bad_bounds = ToyPlant::new();
    bad_bounds.bounds = bus::ActionBounds {
        lower: vec![1.0],
        upper: vec![-1.0],
    };
    let mut short_bounds = ToyPlant::new();
    short_bounds.bounds.lower.clear();
    let slow = StepTiming::RealTime {
        fallback: Fallback::Zero,
        action_deadline: Some(Duration::from_millis(150)),
    };
    for (plant, timing, text) in [
        (
            zero_dt,
            StepTiming::Lockstep,
            "dt_secs 0 is not a positive duration",
        ),
        (
            nan_dt,
            StepTiming::Lockstep,
            "dt_secs NaN is not a positive duration",
        ),
        (
            bad_bounds,
            StepTiming::Lockstep,
            "lower bound 1 is above upper bound -1",
        ),
        (short_bounds, StepTiming::Lockstep, "action_bounds.lower"),
        (ToyPlant::new(), slow, "must be positive and at most dt"),
    ] {
        let err = build(plant, timing).await.unwrap_err();
        assert!(matches!(err, BusError::PlantConfig(_)), "{err:?}");
        assert!(
            err.to_string().contains(text),
            "`{err}` should contain `{text}`"
        );
    }
    build(ToyPlant::new(), StepTiming::Lockstep).await.unwrap();
    a.close().await.unwrap();
    b.close().await.unwrap();
}
