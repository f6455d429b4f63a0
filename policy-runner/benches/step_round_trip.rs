//! The lockstep step round trip over Zenoh on loopback, against a plain
//! Zenoh ping/pong measured in the same run.
//!
//! * `lockstep/step_round_trip`: the plant side publishes a valve-sized
//!   [`StateMsg`] (2-D state, bincode) with bus's [`TypedPublisher`] on the
//!   run's real `state` key; the real [`policy_runner::Runner`] (its own
//!   session, spawned on the runtime as `policy-runner` runs it) decodes it,
//!   evaluates the 10-centre RBF + sine squash policy, and publishes the
//!   [`ActionMsg`] on `action`; the plant side's [`TypedSubscriber`]
//!   receives and decodes it.
//! * `zenoh/ping_pong_64B`: z_ping/z_pong's pattern (express, blocking
//!   congestion control, pong answering from the subscriber callback) with
//!   64-byte payloads between two sessions configured exactly like the
//!   pair above: peers, explicit `tcp/127.0.0.1:<port>` endpoints, multicast
//!   scouting off.
//!
//! After criterion's groups, both are also timed round trip by round trip,
//! interleaved, and the medians and their ratio printed, so load changes
//! during the run hit both alike. `cargo bench -p policy-runner --bench
//! step_round_trip`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code

use bus::zenoh::bytes::Encoding;
use bus::zenoh::qos::CongestionControl;
use bus::zenoh::{Session, Wait};
use bus::{
    encode, wait_for_alive, ActionMsg, ControllerParams, Dims, EpisodeMode, EpisodeRequest,
    NodeName, PolicyMsg, RunKeys, StateMsg, TypedPublisher, TypedSubscriber, WireFormat,
};
use criterion::{criterion_group, criterion_main, Criterion};
use policy_runner::{Runner, RunnerConfig};
#[path = "../tests/support/mod.rs"]
mod support;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::{Duration, Instant};
use support::session_pair;
use tokio::runtime::Runtime;

const WAIT: Duration = Duration::from_secs(20);
const EPISODE: u64 = 1;
const POLICY_VERSION: u64 = 1;
/// Round trips per side in the interleaved median measurement.
const SAMPLES: usize = 3000;

/// The valve's policy shape: 10 RBF centres on the 2-D state (angle in
/// degrees, angular velocity), one action squashed to ±20 V. Seeded.
fn valve_policy() -> PolicyMsg {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let centres = (0..10)
        .map(|_| vec![rng.gen_range(0.0..90.0), rng.gen_range(-50.0..50.0)])
        .collect();
    let weights = (0..10).map(|_| vec![rng.gen_range(-5.0..5.0)]).collect();
    PolicyMsg {
        version: POLICY_VERSION,
        controller: ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales: vec![vec![20.0_f64.ln(), 30.0_f64.ln()]],
        },
        u_max: vec![20.0],
    }
}

/// The plant's side of the lockstep pair, with the runner serving on the
/// other session.
struct Lockstep {
    states: TypedPublisher<StateMsg>,
    actions: TypedSubscriber<ActionMsg>,
    step: u32,
    _queryable: bus::zenoh::query::Queryable<()>,
    _runner: tokio::task::JoinHandle<()>,
}

impl Lockstep {
    async fn new(plant: &Session, runner_session: Session, keys: &RunKeys) -> Self {
        let dims = Dims::new(2, 1);
        // The learner's role: answer the runner's policy query.
        let (payload, encoding) = encode(&valve_policy(), WireFormat::Bincode).unwrap();
        let policy_key = keys.policy();
        let queryable = plant
            .declare_queryable(keys.policy())
            .callback(move |query| {
                query
                    .reply(policy_key.clone(), payload.clone())
                    .encoding::<Encoding>(encoding.clone())
                    .wait()
                    .unwrap();
            })
            .await
            .unwrap();
        let states = TypedPublisher::declare(plant, keys.state(), WireFormat::Bincode, dims)
            .await
            .unwrap();
        let actions = TypedSubscriber::declare(plant, keys.action(), dims)
            .await
            .unwrap();
        let episodes: TypedPublisher<EpisodeRequest> =
            TypedPublisher::declare(plant, keys.episode(), WireFormat::Bincode, dims)
                .await
                .unwrap();

        // The runner fetches the policy once at start: wait until the
        // queryable is visible from its session.
        let off = bus::Auth::off(keys.clone(), NodeName::new("bench").unwrap());
        tokio::time::timeout(WAIT, async {
            while bus::fetch_latest::<PolicyMsg>(&runner_session, keys.policy(), &dims, WAIT, &off)
                .await
                .unwrap()
                .is_none()
            {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        })
        .await
        .unwrap();
        let runner_node = NodeName::new("policy-runner").unwrap();
        let mut config = RunnerConfig::new(runner_node.clone());
        config.dims = dims;
        config.fetch_timeout = WAIT;
        let mut runner = Runner::start(runner_session, keys.clone(), config)
            .await
            .unwrap();
        assert_eq!(runner.policy_version(), Some(POLICY_VERSION));
        let runner = tokio::spawn(async move { runner.run().await.unwrap() });
        wait_for_alive(plant, keys, &[runner_node], WAIT)
            .await
            .unwrap();
        episodes
            .put(&EpisodeRequest {
                episode: EPISODE,
                policy_version: POLICY_VERSION,
                horizon: bus::messages::MAX_HORIZON,
                mode: EpisodeMode::Policy,
                seed: 7,
            })
            .await
            .unwrap();
        let mut lockstep = Lockstep {
            states,
            actions,
            step: 0,
            _queryable: queryable,
            _runner: runner,
        };
        // The runner holds states that beat the request, so the first round
        // trip completes once the request is in.
        tokio::time::timeout(WAIT, lockstep.round_trip())
            .await
            .unwrap();
        lockstep
    }

    /// One step: state out, the runner's action for it back.
    async fn round_trip(&mut self) -> f64 {
        let step = self.step;
        self.step += 1;
        let t = f64::from(step) * 0.2;
        let state = StateMsg {
            episode: EPISODE,
            step,
            t_secs: t,
            x: vec![45.0 + 30.0 * (0.1 * t).sin(), 5.0 * (0.3 * t).cos()],
        };
        self.states.put(&state).await.unwrap();
        loop {
            let action = self.actions.recv_valid().await.unwrap();
            if action.episode == EPISODE && action.step == step {
                return action.u[0];
            }
        }
    }
}

/// z_ping's side of a plain Zenoh ping/pong; the pong side answers from its
/// subscriber callback, as z_pong does.
struct PingPong {
    ping: bus::zenoh::pubsub::Publisher<'static>,
    pongs: bus::zenoh::pubsub::Subscriber<
        bus::zenoh::handlers::FifoChannelHandler<bus::zenoh::sample::Sample>,
    >,
    payload: Vec<u8>,
    _pong: Option<bus::zenoh::pubsub::Subscriber<()>>,
}

/// How the pong side answers.
#[derive(Clone, Copy)]
enum Pong {
    /// From the subscriber callback, on Zenoh's receive thread (z_pong).
    Callback,
    /// From a tokio task reading the subscriber's FIFO channel, as the
    /// runner reads states.
    Task,
}

impl PingPong {
    async fn new(a: &Session, b: &Session, ns: &str, pong_side: Pong) -> Self {
        let ping_key = format!("bench/{ns}/ping");
        let pong_key = format!("bench/{ns}/pong");
        let pong_pub = b
            .declare_publisher(pong_key.clone())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .await
            .unwrap();
        let pong = match pong_side {
            Pong::Callback => Some(
                b.declare_subscriber(ping_key.clone())
                    .callback(move |sample| {
                        pong_pub.put(sample.payload().clone()).wait().unwrap();
                    })
                    .await
                    .unwrap(),
            ),
            Pong::Task => {
                let pings = b.declare_subscriber(ping_key.clone()).await.unwrap();
                tokio::spawn(async move {
                    while let Ok(sample) = pings.recv_async().await {
                        pong_pub.put(sample.payload().clone()).await.unwrap();
                    }
                });
                None
            }
        };
        let ping = a
            .declare_publisher(ping_key)
            .congestion_control(CongestionControl::Block)
            .express(true)
            .await
            .unwrap();
        let pongs = a.declare_subscriber(pong_key).await.unwrap();
        let pp = PingPong {
            ping,
            pongs,
            payload: (0..64u8).collect(),
            _pong: pong,
        };
        // Declarations propagate asynchronously: ping until a pong comes.
        tokio::time::timeout(WAIT, async {
            loop {
                pp.ping.put(pp.payload.clone()).await.unwrap();
                if tokio::time::timeout(Duration::from_millis(50), pp.pongs.recv_async())
                    .await
                    .is_ok()
                {
                    break;
                }
            }
        })
        .await
        .unwrap();
        // Drop any late pongs of the warm-up pings.
        while tokio::time::timeout(Duration::from_millis(100), pp.pongs.recv_async())
            .await
            .is_ok()
        {}
        pp
    }

    async fn round_trip(&mut self) -> usize {
        self.ping.put(self.payload.clone()).await.unwrap();
        self.pongs.recv_async().await.unwrap().payload().len()
    }
}

struct Setup {
    rt: Runtime,
    lockstep: Lockstep,
    ping_pong: PingPong,
    ping_pong_task: PingPong,
    _sessions: Vec<Session>,
}

fn setup() -> Setup {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let (lockstep, ping_pong, ping_pong_task, sessions) = rt.block_on(async {
        let keys = RunKeys::for_run(&format!("bench{}", std::process::id())).unwrap();
        let (plant, runner) = session_pair(&keys).await;
        let lockstep = Lockstep::new(&plant, runner.clone(), &keys).await;
        let (ping, pong) = session_pair(&keys).await;
        let ns = keys.run().as_str();
        let ping_pong = PingPong::new(&ping, &pong, &format!("{ns}-cb"), Pong::Callback).await;
        let (ping2, pong2) = session_pair(&keys).await;
        let ping_pong_task = PingPong::new(&ping2, &pong2, &format!("{ns}-task"), Pong::Task).await;
        (
            lockstep,
            ping_pong,
            ping_pong_task,
            vec![plant, runner, ping, pong, ping2, pong2],
        )
    });
    Setup {
        rt,
        lockstep,
        ping_pong,
        ping_pong_task,
        _sessions: sessions,
    }
}

fn median_micros(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v[v.len() / 2].as_secs_f64() * 1e6
}

fn percentile_micros(v: &[Duration], p: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort();
    v[((v.len() - 1) as f64 * p) as usize].as_secs_f64() * 1e6
}

fn bench(c: &mut Criterion) {
    let mut s = setup();
    let Setup {
        rt,
        lockstep,
        ping_pong,
        ping_pong_task,
        ..
    } = &mut s;

    let mut parts = c.benchmark_group("parts");
    let policy =
        policy_runner::policy::EpisodePolicy::new(&valve_policy(), EpisodeMode::Policy, 7).unwrap();
    parts.bench_function("rbf10_squashed_action", |b| {
        b.iter(|| {
            policy
                .action(3, std::hint::black_box(&[40.0, -3.0]))
                .unwrap()
        })
    });
    let state = StateMsg {
        episode: EPISODE,
        step: 3,
        t_secs: 0.6,
        x: vec![40.0, -3.0],
    };
    parts.bench_function("encode_state_bincode", |b| {
        b.iter(|| bus::encode_payload(std::hint::black_box(&state), WireFormat::Bincode).unwrap())
    });
    let payload = bus::encode_payload(&state, WireFormat::Bincode).unwrap();
    let encoding = bus::encoding_for::<StateMsg>(WireFormat::Bincode);
    let dims = Dims::new(2, 1);
    parts.bench_function("decode_state_bincode", |b| {
        b.iter(|| {
            bus::decode_parts::<StateMsg>("k", &encoding, std::hint::black_box(&payload), &dims)
                .unwrap()
        })
    });
    parts.finish();

    let mut group = c.benchmark_group("round_trip");
    group.bench_function("lockstep/step_round_trip", |b| {
        b.iter_custom(|iters| {
            rt.block_on(async {
                let start = Instant::now();
                for _ in 0..iters {
                    std::hint::black_box(lockstep.round_trip().await);
                }
                start.elapsed()
            })
        })
    });
    group.bench_function("zenoh/ping_pong_64B", |b| {
        b.iter_custom(|iters| {
            rt.block_on(async {
                let start = Instant::now();
                for _ in 0..iters {
                    std::hint::black_box(ping_pong.round_trip().await);
                }
                start.elapsed()
            })
        })
    });
    group.bench_function("zenoh/ping_pong_64B_task", |b| {
        b.iter_custom(|iters| {
            rt.block_on(async {
                let start = Instant::now();
                for _ in 0..iters {
                    std::hint::black_box(ping_pong_task.round_trip().await);
                }
                start.elapsed()
            })
        })
    });
    group.finish();

    // Round trip by round trip, interleaved.
    let (ours, plain, task) = rt.block_on(async {
        let mut ours = Vec::with_capacity(SAMPLES);
        let mut plain = Vec::with_capacity(SAMPLES);
        let mut task = Vec::with_capacity(SAMPLES);
        for _ in 0..SAMPLES {
            let t = Instant::now();
            std::hint::black_box(lockstep.round_trip().await);
            ours.push(t.elapsed());
            let t = Instant::now();
            std::hint::black_box(ping_pong.round_trip().await);
            plain.push(t.elapsed());
            let t = Instant::now();
            std::hint::black_box(ping_pong_task.round_trip().await);
            task.push(t.elapsed());
        }
        (ours, plain, task)
    });
    let p90 = [&ours, &plain, &task].map(|v| percentile_micros(v, 0.9));
    let [m_ours, m_plain, m_task] = [ours, plain, task].map(median_micros);
    println!(
        "interleaved, {SAMPLES} round trips each, medians (p90): lockstep step {m_ours:.1} µs \
         ({:.1}); plain ping/pong 64 B {m_plain:.1} µs ({:.1}); ping/pong answered from a \
         task {m_task:.1} µs ({:.1}); lockstep / plain = {:.2}",
        p90[0],
        p90[1],
        p90[2],
        m_ours / m_plain
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(60)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
