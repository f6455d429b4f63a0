//! Zenoh sessions for the runner's tests and benchmark (`#[path]`-included
//! by `benches/step_round_trip.rs`).

use bus::zenoh::Session;
use bus::{open_session, RunKeys, ZenohArgs};
use std::net::TcpListener;

/// A free loopback TCP port.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .expect("bind a loopback port")
        .local_addr()
        .expect("its address")
        .port()
}

/// Two peers, each listening on its own loopback port, `b` connecting to
/// `a`, multicast scouting off (bus's default).
pub async fn session_pair(keys: &RunKeys) -> (Session, Session) {
    let a_ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut a_args = ZenohArgs::new(keys.run().clone());
    a_args.listen = vec![a_ep.clone()];
    let mut b_args = ZenohArgs::new(keys.run().clone());
    b_args.listen = vec![format!("tcp/127.0.0.1:{}", free_port())];
    b_args.connect = vec![a_ep];
    let a = open_session(&a_args).await.expect("open session a");
    let b = open_session(&b_args).await.expect("open session b");
    (a, b)
}
