//! Watching the run's liveliness tokens, robust to a Zenoh 1.10 quirk.
//!
//! # The quirk
//!
//! In Zenoh 1.10.2, when a session in **client** mode (how `lab` starts its
//! children) holds two liveliness subscribers on the same key expression,
//! one declared with `history(true)` and one without, undeclaring either
//! one stops the router sending token declarations (Puts) to the other: it
//! still gets Deletes of tokens it already knew, but never sees a new or
//! restarted node again. Two subscribers with the same `history` flag are
//! not affected, nor are peer-to-peer sessions (`tests/liveliness.rs`
//! reproduces it against raw Zenoh and checks this module is immune).
//!
//! Cause, in the zenoh 1.10.2 sources: each liveliness subscriber sends its
//! own interest (`Future` without history, `CurrentFuture` with it). The
//! client's routing table forwards both to the router, and on the `Final`
//! of one, `hat/client/interests.rs` `route_interest_final` finalises every
//! upstream interest equal to it, where `impl PartialEq<RemoteInterest> for
//! InterestState` (`dispatcher/face.rs`) compares only the options and the
//! key expression, not the mode: the surviving subscriber's upstream
//! interest is withdrawn too. (Identical interests are reference counted
//! before that point, hence the same-flag case works.)
//!
//! No public issue describes exactly this. Related ones:
//! eclipse-zenoh/zenoh#2071 (declaring a history subscriber replays known
//! tokens to every liveliness subscriber of the session, whatever its
//! `history` flag: subscribers of one key interfere), eclipse-zenoh/zenoh#1282
//! (liveliness subscribers not undeclared properly, fixed in 1.0), and
//! eclipse-zenoh/zenoh#2278 / PR #2289 (routers and `history(false)`
//! semantics differ from peers).
//!
//! # The remedy
//!
//! Every liveliness subscription bus makes goes through one Zenoh
//! liveliness subscriber per session and key expression, always declared
//! with `history(true)`, shared (reference counted) by every
//! [`LivelinessWatch`] and [`crate::wait_for_alive`] call of that session
//! and fanned out to them. It is undeclared when the last watch is dropped,
//! when no other subscriber of that key is left to be hurt. Code that also
//! declares raw liveliness subscribers on `pilco/<run>/alive/**` in the same
//! session can still trigger the quirk: use a [`LivelinessWatch`] instead.

use crate::error::BusError;
use crate::keys::{Channel, NodeName, RunKeys};
use std::collections::{BTreeSet, HashMap, VecDeque};
use std::fmt;
use std::sync::{Arc, Mutex, MutexGuard, OnceLock, PoisonError, Weak};
use std::time::Duration;
use tokio::sync::broadcast;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};
use zenoh::session::ZenohId;
use zenoh::Session;

/// Events buffered per watch before it lags (and resynchronises).
const EVENT_CAPACITY: usize = 1024;

/// A node's liveliness token appeared (`alive`) or went away.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AliveEvent {
    /// The node of the token `pilco/<run>/alive/<node>`.
    pub node: NodeName,
    /// `true` for a token that appeared (a Put), `false` for one withdrawn.
    pub alive: bool,
}

/// What the one Zenoh subscriber of a (session, key) has seen.
#[derive(Debug)]
struct State {
    alive: BTreeSet<NodeName>,
    /// `None` once Zenoh dropped the subscriber's callback (session closed).
    tx: Option<broadcast::Sender<AliveEvent>>,
}

/// The one Zenoh liveliness subscriber of a session and key expression.
struct Shared {
    _subscriber: Subscriber<()>,
    state: Arc<Mutex<State>>,
}

type Registry = tokio::sync::Mutex<HashMap<(ZenohId, String), Weak<Shared>>>;

fn registry() -> &'static Registry {
    static REGISTRY: OnceLock<Registry> = OnceLock::new();
    REGISTRY.get_or_init(Registry::default)
}

fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    state.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Owned by the subscriber's callback: when Zenoh drops the callback
/// (undeclare or session close) the sender goes, and watches see the end.
struct CloseOnDrop(Arc<Mutex<State>>);

impl Drop for CloseOnDrop {
    fn drop(&mut self) {
        lock(&self.0).tx = None;
    }
}

fn on_sample(state: &Mutex<State>, keys: &RunKeys, sample: &Sample) {
    let Some(Channel::Alive(node)) = keys.classify(sample.key_expr()) else {
        tracing::debug!(key = %sample.key_expr(), "liveliness sample outside the run's alive keys");
        return;
    };
    let alive = sample.kind() == SampleKind::Put;
    let mut state = lock(state);
    if alive {
        state.alive.insert(node.clone());
    } else {
        state.alive.remove(&node);
    }
    if let Some(tx) = &state.tx {
        // No receiver is not an error: nobody is watching right now.
        let _ = tx.send(AliveEvent { node, alive });
    }
}

impl Shared {
    async fn get_or_declare(session: &Session, keys: &RunKeys) -> Result<Arc<Shared>, BusError> {
        let key = keys.alive_all();
        let id = (session.zid(), key.as_str().to_owned());
        let mut registry = registry().lock().await;
        registry.retain(|_, shared| shared.strong_count() > 0);
        if let Some(shared) = registry.get(&id).and_then(Weak::upgrade) {
            if lock(&shared.state).tx.is_some() {
                return Ok(shared);
            }
        }
        let (tx, _) = broadcast::channel(EVENT_CAPACITY);
        let state = Arc::new(Mutex::new(State {
            alive: BTreeSet::new(),
            tx: Some(tx),
        }));
        let guard = CloseOnDrop(state.clone());
        let run_keys = keys.clone();
        let subscriber = session
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .callback(move |sample| on_sample(&guard.0, &run_keys, &sample))
            .await
            .map_err(|source| BusError::Zenoh {
                context: format!("declaring a liveliness subscriber on `{}`", id.1),
                source,
            })?;
        tracing::debug!(key = %id.1, "shared liveliness subscriber declared");
        let shared = Arc::new(Shared {
            _subscriber: subscriber,
            state,
        });
        registry.insert(id, Arc::downgrade(&shared));
        Ok(shared)
    }
}

/// The liveliness tokens `pilco/<run>/alive/*` of a run as a stream of
/// [`AliveEvent`]s: first one `alive` event per node already alive when the
/// watch was made (like a Zenoh subscriber with history), then every change.
///
/// All watches (and [`crate::wait_for_alive`] calls) of one session and run
/// share one Zenoh liveliness subscriber, so making and dropping watches
/// never disturbs another one (see the [module docs](self)).
///
/// ```no_run
/// # async fn demo(session: &bus::zenoh::Session, keys: &bus::RunKeys) -> Result<(), bus::BusError> {
/// # use std::time::Duration;
/// let plant = bus::NodeName::new("sim-valve")?;
/// let mut watch = bus::LivelinessWatch::declare(session, keys).await?;
/// watch.wait_for(&[plant.clone()], Duration::from_secs(10)).await?;
/// while let Some(event) = watch.recv().await {
///     if event.node == plant && event.alive {
///         println!("the plant (re)started");
///     }
/// }
/// # Ok(()) }
/// ```
pub struct LivelinessWatch {
    shared: Arc<Shared>,
    rx: broadcast::Receiver<AliveEvent>,
    /// Nodes alive as far as the events handed out so far tell.
    alive: BTreeSet<NodeName>,
    /// Events to hand out before reading `rx` again.
    pending: VecDeque<AliveEvent>,
}

impl fmt::Debug for LivelinessWatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LivelinessWatch")
            .field("alive", &self.alive)
            .field("pending", &self.pending)
            .finish_non_exhaustive()
    }
}

/// A receiver that reports the end straight away.
fn closed_receiver() -> broadcast::Receiver<AliveEvent> {
    broadcast::channel(1).1
}

impl LivelinessWatch {
    /// Watches the run's liveliness tokens in `session`.
    pub async fn declare(session: &Session, keys: &RunKeys) -> Result<Self, BusError> {
        let shared = Shared::get_or_declare(session, keys).await?;
        let (rx, snapshot) = {
            let state = lock(&shared.state);
            let rx = match &state.tx {
                Some(tx) => tx.subscribe(),
                None => closed_receiver(),
            };
            (rx, state.alive.clone())
        };
        Ok(LivelinessWatch {
            shared,
            rx,
            alive: BTreeSet::new(),
            pending: snapshot
                .into_iter()
                .map(|node| AliveEvent { node, alive: true })
                .collect(),
        })
    }

    /// The next event; `None` once the session is closed. Cancel-safe.
    pub async fn recv(&mut self) -> Option<AliveEvent> {
        loop {
            if let Some(event) = self.pending.pop_front() {
                return Some(self.apply(event));
            }
            match self.rx.recv().await {
                Ok(event) => return Some(self.apply(event)),
                Err(broadcast::error::RecvError::Lagged(missed)) => self.resync(missed),
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    }

    /// The next event if one is ready, without waiting.
    pub fn try_recv(&mut self) -> Option<AliveEvent> {
        loop {
            if let Some(event) = self.pending.pop_front() {
                return Some(self.apply(event));
            }
            match self.rx.try_recv() {
                Ok(event) => return Some(self.apply(event)),
                Err(broadcast::error::TryRecvError::Lagged(missed)) => self.resync(missed),
                Err(_) => return None,
            }
        }
    }

    /// The nodes alive according to the events received so far.
    pub fn alive(&self) -> &BTreeSet<NodeName> {
        &self.alive
    }

    /// Receives events until every node of `nodes` is alive, or fails with
    /// [`BusError::NotAlive`] naming the missing ones after `timeout` (or
    /// when the session closes). The watch stays usable afterwards: later
    /// events (a node leaving, restarting) are still delivered.
    pub async fn wait_for(
        &mut self,
        nodes: &[NodeName],
        timeout: Duration,
    ) -> Result<(), BusError> {
        let all_alive = |alive: &BTreeSet<NodeName>| nodes.iter().all(|n| alive.contains(n));
        let wait = async {
            while !all_alive(&self.alive) {
                if self.recv().await.is_none() {
                    return false;
                }
            }
            true
        };
        if tokio::time::timeout(timeout, wait).await.unwrap_or(false) {
            return Ok(());
        }
        let missing: BTreeSet<&NodeName> =
            nodes.iter().filter(|n| !self.alive.contains(n)).collect();
        Err(BusError::NotAlive {
            missing: missing.iter().map(|n| n.to_string()).collect(),
            waited: timeout,
        })
    }

    fn apply(&mut self, event: AliveEvent) -> AliveEvent {
        if event.alive {
            self.alive.insert(event.node.clone());
        } else {
            self.alive.remove(&event.node);
        }
        event
    }

    /// After missing events, restarts from the shared state: queues the
    /// difference between what this watch believes and what is alive now.
    fn resync(&mut self, missed: u64) {
        tracing::warn!(
            missed,
            "liveliness watch lagged; resynchronising (a quick restart may go unseen)"
        );
        let state = lock(&self.shared.state);
        self.rx = match &state.tx {
            Some(tx) => tx.subscribe(),
            None => closed_receiver(),
        };
        let now = &state.alive;
        self.pending.clear();
        self.pending
            .extend(self.alive.difference(now).map(|node| AliveEvent {
                node: node.clone(),
                alive: false,
            }));
        self.pending
            .extend(now.difference(&self.alive).map(|node| AliveEvent {
                node: node.clone(),
                alive: true,
            }));
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // test code
    use super::*;
    use crate::{open_session, ZenohArgs};

    #[tokio::test(flavor = "multi_thread")]
    async fn watches_of_one_session_share_one_subscriber_until_the_last_goes() {
        let keys = RunKeys::for_run(&format!("t{}-share", std::process::id())).unwrap();
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut args = ZenohArgs::new(keys.run().clone());
        args.listen = vec![format!("tcp/127.0.0.1:{port}")];
        let session = open_session(&args).await.unwrap();
        let other = RunKeys::for_run(&format!("t{}-share-other", std::process::id())).unwrap();

        let w1 = LivelinessWatch::declare(&session, &keys).await.unwrap();
        let w2 = LivelinessWatch::declare(&session, &keys).await.unwrap();
        let w3 = LivelinessWatch::declare(&session, &other).await.unwrap();
        assert!(Arc::ptr_eq(&w1.shared, &w2.shared));
        assert!(!Arc::ptr_eq(&w1.shared, &w3.shared));
        let weak = Arc::downgrade(&w1.shared);
        drop(w1);
        assert!(weak.upgrade().is_some(), "w2 still holds the subscriber");
        drop(w2);
        assert!(weak.upgrade().is_none(), "undeclared with the last watch");
        let w4 = LivelinessWatch::declare(&session, &keys).await.unwrap();
        assert!(lock(&w4.shared.state).tx.is_some());
        drop((w3, w4));
        session.close().await.unwrap();
    }
}
