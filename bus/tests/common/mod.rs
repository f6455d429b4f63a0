//! Test support: isolated session pairs, a toy linear plant, a toy policy.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)] // test code

use bus::zenoh::Session;
use bus::{
    open_session, ActionBounds, NodeName, Plant, PlantError, RunKeys, RunName, StepOutcome,
    ZenohArgs,
};
use std::future::IntoFuture;
use std::net::TcpListener;
use std::time::Duration;
use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};

/// Every wait in these tests is bounded by this.
pub const WAIT: Duration = Duration::from_secs(20);

/// Awaits `fut` for at most [`WAIT`], panicking with `what` otherwise.
pub async fn within<T>(what: &str, fut: impl IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(WAIT, fut).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {WAIT:?} waiting for {what}"),
    }
}

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().port()
}

/// A run namespace unique to this test process and `test`.
pub fn unique_keys(test: &str) -> RunKeys {
    RunKeys::for_run(&format!("t{}-{test}", std::process::id())).unwrap()
}

pub fn node(name: &str) -> NodeName {
    NodeName::new(name).unwrap()
}

/// Two peers on loopback, multicast scouting off: `a` listens, `b` listens
/// on its own port and connects to `a`.
pub async fn session_pair(keys: &RunKeys) -> (Session, Session) {
    let run: RunName = keys.run().clone();
    let a_ep = format!("tcp/127.0.0.1:{}", free_port());
    let b_ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut a_args = ZenohArgs::new(run.clone());
    a_args.listen = vec![a_ep.clone()];
    let mut b_args = ZenohArgs::new(run);
    b_args.listen = vec![b_ep];
    b_args.connect = vec![a_ep];
    let a = within("session a", open_session(&a_args)).await.unwrap();
    let b = within("session b", open_session(&b_args)).await.unwrap();
    (a, b)
}

/// `x' = [x0 + 0.1 x1, 0.9 x1 + 0.5 u]`, `u ∈ bounds`, `x_0 = [seed / 100, 0]`.
/// Reports every applied action on `applied` if set.
#[derive(Debug, Clone)]
pub struct ToyPlant {
    pub x: Vec<f64>,
    pub bounds: ActionBounds,
    pub dt_secs: f64,
    pub applied: Option<UnboundedSender<Vec<f64>>>,
    /// After a reset with this seed, `step` reports a NaN observation.
    pub poison_seed: Option<u64>,
    poisoned: bool,
}

impl ToyPlant {
    pub fn new() -> Self {
        ToyPlant {
            x: vec![0.0, 0.0],
            bounds: ActionBounds::symmetric(&[1.0]),
            dt_secs: 0.1,
            applied: None,
            poison_seed: None,
            poisoned: false,
        }
    }

    /// A plant that reports each applied action on the returned receiver.
    pub fn reporting() -> (Self, UnboundedReceiver<Vec<f64>>) {
        let (tx, rx) = unbounded_channel();
        let mut plant = Self::new();
        plant.applied = Some(tx);
        (plant, rx)
    }
}

impl Plant for ToyPlant {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn action_bounds(&self) -> ActionBounds {
        self.bounds.clone()
    }
    fn dt_secs(&self) -> f64 {
        self.dt_secs
    }
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, PlantError> {
        self.x = vec![seed as f64 / 100.0, 0.0];
        self.poisoned = self.poison_seed == Some(seed);
        Ok(self.x.clone())
    }
    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, PlantError> {
        let u = action[0];
        self.x = vec![self.x[0] + 0.1 * self.x[1], 0.9 * self.x[1] + 0.5 * u];
        if let Some(tx) = &self.applied {
            let _ = tx.send(action.to_vec());
        }
        if self.poisoned {
            self.x[1] = f64::NAN;
        }
        Ok(StepOutcome {
            observation: self.x.clone(),
            applied_action: action.to_vec(),
        })
    }
}

/// Toy policy; overshoots the bounds at step 0 so clipping is exercised.
pub fn toy_policy(step: u32, x: &[f64]) -> Vec<f64> {
    if step == 0 {
        vec![3.0]
    } else {
        vec![-0.8 * x[0] - 0.3 * x[1] + 0.25]
    }
}

/// Per-state cost used by the tests.
pub fn toy_cost(x: &[f64]) -> f64 {
    1.0 - (-0.5 * (x[0] - 1.0).powi(2)).exp()
}

/// What the plant should report for `horizon` steps of `actions(step, x)`
/// (actions clipped to `bounds`): `(states, applied actions, step costs)`.
pub fn replay(
    seed: u64,
    horizon: u32,
    bounds: &ActionBounds,
    mut actions: impl FnMut(u32, &[f64]) -> Vec<f64>,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<f64>) {
    let mut plant = ToyPlant::new();
    let mut states = vec![plant.reset(seed).unwrap()];
    let mut applied = Vec::new();
    for step in 0..horizon {
        let u = bounds.clip(&actions(step, states.last().unwrap()));
        let out = plant.step(&u).unwrap();
        states.push(out.observation);
        applied.push(out.applied_action);
    }
    let costs = states.iter().map(|x| toy_cost(x)).collect();
    (states, applied, costs)
}
