//! Sustained recording rate: small `StateMsg`s published as fast as Zenoh
//! takes them (reliable, blocking) from one session to a recorder on a
//! second session in the same process, over TCP loopback. Every batch is
//! timed from its first put until the recorder has written its last
//! message; at the end the bench checks that nothing was dropped and
//! prints the overall rate. Target: at least 200 k msg/s.
//!
//! `cargo bench -p recorder` (set `RECORDER_BENCH_BATCH` to change the
//! batch size, default 50 000).

#![allow(clippy::expect_used)] // a bench aborts on setup failure

use bus::{RunKeys, RunName, StateMsg, WireFormat, ZenohArgs};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use recorder::record::{self, RecordOptions};
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

fn session(run: &RunName, listen: Option<u16>, connect: Option<u16>) -> zenoh::Config {
    let mut args = ZenohArgs::new(run.clone());
    if let Some(p) = listen {
        args.listen = vec![format!("tcp/127.0.0.1:{p}")];
    }
    if let Some(p) = connect {
        args.connect = vec![format!("tcp/127.0.0.1:{p}")];
    }
    let mut config = args.to_config().expect("config");
    config
        .insert_json5("scouting/gossip/enabled", "false")
        .expect("gossip");
    config
}

fn bench(c: &mut Criterion) {
    let batch: u64 = std::env::var("RECORDER_BENCH_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50_000);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("bench.mcap");
    let run = RunName::new(&format!("bench-{}", std::process::id())).expect("run");
    let keys = RunKeys::new(run.clone()).expect("keys");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("port")
        .port();

    let (rec_session, pub_session, handle, publisher) = rt.block_on(async {
        let rec_session = zenoh::open(session(&run, Some(port), None))
            .await
            .expect("open");
        let pub_session = zenoh::open(session(&run, None, Some(port)))
            .await
            .expect("open");
        let handle = record::start(&rec_session, &out, RecordOptions::new(keys.clone()))
            .await
            .expect("start recorder");
        bus::wait_for_alive(
            &pub_session,
            &keys,
            &[record::default_node()],
            Duration::from_secs(20),
        )
        .await
        .expect("recorder alive");
        let publisher = pub_session
            .declare_publisher(keys.state())
            .encoding(bus::encoding_for::<StateMsg>(WireFormat::Bincode))
            .congestion_control(CongestionControl::Block)
            .await
            .expect("publisher");
        (rec_session, pub_session, handle, publisher)
    });
    // Small messages: a 2-dimensional state, 44 bytes of bincode.
    let payloads: Vec<ZBytes> = (0..1024u32)
        .map(|step| {
            let msg = StateMsg {
                episode: 1,
                step,
                t_secs: f64::from(step) * 0.05,
                x: vec![f64::from(step).cos(), f64::from(step).sin()],
            };
            ZBytes::from(bus::encode_payload(&msg, WireFormat::Bincode).expect("encode"))
        })
        .collect();

    let mut published = 0u64;
    let mut busy = Duration::ZERO;
    let mut group = c.benchmark_group("record");
    group.throughput(Throughput::Elements(batch));
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(15));
    group.bench_function("state_msgs_to_mcap", |b| {
        b.iter_custom(|iters| {
            let start = Instant::now();
            for _ in 0..iters {
                for i in 0..batch {
                    publisher
                        .put(payloads[(i % 1024) as usize].clone())
                        .wait()
                        .expect("put");
                }
                published += batch;
                rt.block_on(handle.wait_written(published, Duration::from_secs(60)))
                    .expect("the recorder fell behind for a minute");
            }
            let elapsed = start.elapsed();
            busy += elapsed;
            elapsed
        })
    });
    group.finish();

    let stats = rt.block_on(handle.stop("bench done")).expect("stop");
    println!(
        "recorded {} of {} published small messages in {:.2} s of publishing: {:.0} msg/s sustained; dropped {}; file {} bytes in {} chunks",
        stats.written,
        published,
        busy.as_secs_f64(),
        published as f64 / busy.as_secs_f64(),
        stats.dropped,
        stats.bytes,
        stats.chunks
    );
    assert_eq!(stats.dropped, 0, "the recorder dropped samples");
    assert_eq!(stats.written, published, "messages were lost");
    rt.block_on(async {
        drop(publisher);
        let _ = pub_session.close().await;
        let _ = rec_session.close().await;
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
