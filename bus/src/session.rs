//! Zenoh session setup, quality of service, typed publishers and
//! subscribers, liveliness.

use crate::auth::{self, RunSecret};
use crate::codec::{decode, encode_payload, encoding_for, log_rejected, DecodeError, WireFormat};
use crate::error::BusError;
use crate::keys::{NodeName, RunKeys, RunName};
use crate::liveliness::LivelinessWatch;
use crate::messages::{Delivery, Dims, Message};
use crate::ownership::{self, RunNodes};
use crate::registry::KnownType;
use crate::secure::{access_control, check_tls_endpoint, KeyDir};
use std::fmt;
use std::marker::PhantomData;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use zenoh::handlers::FifoChannelHandler;
use zenoh::key_expr::KeyExpr;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;
use zenoh::{Config, Session};

/// The Zenoh quality of service a message type is published with: its
/// [`Delivery`] ([`Message::DELIVERY`]) as Zenoh understands it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// What a publisher does when the network queue is full.
    pub congestion_control: CongestionControl,
    /// Zenoh priority.
    pub priority: Priority,
    /// Send at once instead of batching.
    pub express: bool,
}

impl Qos {
    /// Episode requests, rollouts, policies: reliable, blocking, never dropped.
    pub const CONTROL: Qos = Qos {
        congestion_control: CongestionControl::Block,
        priority: Priority::Data,
        express: false,
    };
    /// States and actions: reliable, blocking (lockstep must not lose a step),
    /// express and at a high priority for latency.
    pub const STEP: Qos = Qos {
        congestion_control: CongestionControl::Block,
        priority: Priority::InteractiveHigh,
        express: true,
    };
    /// Status/progress: may be dropped under congestion.
    pub const STATUS: Qos = Qos {
        congestion_control: CongestionControl::Drop,
        priority: Priority::DataLow,
        express: false,
    };

    /// The quality of service of message type `M`.
    pub const fn of<M: Message>() -> Qos {
        M::DELIVERY.qos()
    }
}

impl KnownType {
    /// The quality of service the bus publishes this type with.
    pub fn qos(self) -> Qos {
        self.delivery().qos()
    }
}

impl Delivery {
    /// The Zenoh quality of service of this delivery.
    pub const fn qos(self) -> Qos {
        match self {
            Delivery::Reliable => Qos::CONTROL,
            Delivery::Interactive => Qos::STEP,
            Delivery::BestEffort => Qos::STATUS,
        }
    }
}

/// Zenoh role of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ZenohMode {
    /// Peer: talks to other peers directly and to routers.
    #[default]
    Peer,
    /// Client: talks through exactly one router (or peer).
    Client,
    /// Router: routes for clients and peers (what `lab` embeds).
    Router,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

/// The Zenoh arguments every binary shares; `#[command(flatten)]` it.
///
/// ```
/// # use clap::Parser;
/// #[derive(Parser)]
/// struct Cli {
///     #[command(flatten)]
///     zenoh: bus::ZenohArgs,
/// }
/// let cli = Cli::parse_from(["sim", "--run", "valve-1", "--connect", "tcp/127.0.0.1:7447"]);
/// assert_eq!(cli.zenoh.run.as_str(), "valve-1");
/// ```
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh mode.
    #[arg(long, value_enum, default_value_t = ZenohMode::Peer)]
    pub mode: ZenohMode,
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Discover peers by UDP multicast scouting (off by default).
    #[arg(long)]
    pub multicast_scouting: bool,
    /// Zenoh JSON5 configuration file applied before the options above.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Run namespace: every key lives under `pilco/<run>/`.
    #[arg(long, default_value = "default")]
    pub run: RunName,
    /// Secure mode: mutual TLS with the CA <DIR>/ca.pem and this node's
    /// <DIR>/<node>.pem and <DIR>/<node>-key.pem (made by `lab keys`);
    /// only tls/ endpoints. See docs/security.md.
    #[arg(long, value_name = "DIR")]
    pub secure: Option<PathBuf>,
    /// With `secure`: enforce the run's key ownership for these nodes
    /// (the router's access control; `lab` sets it for its embedded router).
    #[arg(skip)]
    pub enforce: Option<RunNodes>,
    /// Sender checks: the run secret and the nodes that own the keys.
    #[command(flatten)]
    pub senders: SenderArgs,
}

/// The sender-check flags every binary shares (flattened into
/// [`ZenohArgs`]): where the run secret is, and which node owns which key
/// (see [`auth`](crate::auth)): the nodes of the run's writing roles (the
/// recorder and `lab` own no key but their own `status/<node>`).
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct SenderArgs {
    /// File holding the run secret (64 hex digits; `lab run` writes
    /// `<run dir>/run-secret`). Default: the environment variable
    /// PILCO_RUN_SECRET. With neither, nothing is signed and sender checks
    /// are off (a warning says so): `lab run` gives every node it starts
    /// the secret unless run with --no-sender-checks.
    #[arg(long, value_name = "FILE")]
    pub run_secret_file: Option<PathBuf>,
    /// The learner's node name: the only sender accepted on `episode` and `policy`.
    #[arg(long, value_name = "NODE", default_value = ownership::DEFAULT_LEARNER)]
    pub learner_node: NodeName,
    /// The runner's node name: the only sender accepted on `action`.
    #[arg(long, value_name = "NODE", default_value = ownership::DEFAULT_RUNNER)]
    pub runner_node: NodeName,
    /// The plant's node name: the only sender accepted on `state` and `rollout`.
    #[arg(long, value_name = "NODE", default_value = ownership::DEFAULT_PLANT)]
    pub plant_node: NodeName,
}

impl SenderArgs {
    /// The run's nodes these flags name; the recorder and `lab`, which own
    /// no key a sender check looks up, under their default names.
    pub fn nodes(&self) -> RunNodes {
        let defaults = default_nodes();
        RunNodes {
            learner: self.learner_node.clone(),
            plant: self.plant_node.clone(),
            runner: self.runner_node.clone(),
            ..defaults
        }
    }

    /// The run secret: `--run-secret-file`, else `PILCO_RUN_SECRET`, else none.
    pub fn secret(&self) -> Result<Option<RunSecret>, BusError> {
        Ok(match &self.run_secret_file {
            Some(path) => Some(RunSecret::read_file(path)?),
            None => RunSecret::from_env()?,
        })
    }
}

impl ZenohArgs {
    /// Peer mode, no endpoints, no multicast scouting, run `run`.
    pub fn new(run: RunName) -> Self {
        ZenohArgs {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            zenoh_config: None,
            run,
            senders: {
                let nodes = default_nodes();
                SenderArgs {
                    run_secret_file: None,
                    learner_node: nodes.learner,
                    runner_node: nodes.runner,
                    plant_node: nodes.plant,
                }
            },
            secure: None,
            enforce: None,
        }
    }

    /// The sender checks of node `me` in this run: the secret (if any) and
    /// the run's nodes the flags name. Warns once when there is no secret.
    pub fn auth(&self, me: &NodeName) -> Result<Auth, BusError> {
        let auth = Auth::new(
            self.keys()?,
            me.clone(),
            self.senders.nodes(),
            self.senders.secret()?,
        );
        auth.warn_if_off();
        Ok(auth)
    }

    /// The keys of the run.
    pub fn keys(&self) -> Result<RunKeys, BusError> {
        Ok(RunKeys::new(self.run.clone())?)
    }

    /// The Zenoh configuration these arguments describe, for a process
    /// without a node name (refused in secure mode, which needs the node's
    /// certificate: use [`ZenohArgs::to_node_config`]).
    pub fn to_config(&self) -> Result<Config, BusError> {
        self.build_config(None)
    }

    /// The Zenoh configuration of node `node`: in secure mode, mutual TLS
    /// with `node`'s certificate and, with `enforce`, the access control of
    /// the run's key ownership ([`crate::secure`]).
    pub fn to_node_config(&self, node: &NodeName) -> Result<Config, BusError> {
        self.build_config(Some(node))
    }

    fn build_config(&self, node: Option<&NodeName>) -> Result<Config, BusError> {
        let mut config = match &self.zenoh_config {
            Some(path) => Config::from_file(path).map_err(|source| BusError::Zenoh {
                context: format!("reading Zenoh configuration {}", path.display()),
                source,
            })?,
            None => Config::default(),
        };
        let mut set = |key: &str, value: &dyn erased_serde_json::Json| {
            let value = value.json().map_err(|e| BusError::Config {
                key: key.to_owned(),
                reason: e.to_string(),
            })?;
            config
                .insert_json5(key, &value)
                .map_err(|source| BusError::Zenoh {
                    context: format!("setting Zenoh configuration `{key}` to {value}"),
                    source,
                })
        };
        set("mode", &self.mode.as_str())?;
        if !self.listen.is_empty() {
            set("listen/endpoints", &self.listen)?;
        }
        if !self.connect.is_empty() {
            set("connect/endpoints", &self.connect)?;
        }
        set("scouting/multicast/enabled", &self.multicast_scouting)?;
        if let Some(dir) = &self.secure {
            let node = node.ok_or_else(|| BusError::Config {
                key: "secure".into(),
                reason: "secure mode needs the node's name (its certificate is <dir>/<node>.pem)"
                    .into(),
            })?;
            for endpoint in &self.listen {
                check_tls_endpoint("listen/endpoints", endpoint)?;
            }
            for endpoint in &self.connect {
                check_tls_endpoint("connect/endpoints", endpoint)?;
            }
            for (key, value) in KeyDir::new(dir).tls_settings(node)? {
                set(key, &value)?;
            }
            if let Some(nodes) = &self.enforce {
                set("access_control", &access_control(&self.keys()?, nodes))?;
            }
        }
        Ok(config)
    }
}

/// The default node names (literal names, valid: unit tested in
/// `ownership`).
fn default_nodes() -> RunNodes {
    match RunNodes::defaults() {
        Ok(nodes) => nodes,
        Err(_) => unreachable!("the default node names are valid (unit tested)"),
    }
}

/// One node's sender checks ([`auth`](crate::auth)): it signs what it
/// publishes as `me`, and accepts a sample only if its tag verifies with the
/// run secret and its sender owns the key. Without a secret both are off
/// (everything unsigned is accepted, as before sender checks).
#[derive(Debug, Clone)]
pub struct Auth {
    secret: Option<Arc<RunSecret>>,
    keys: RunKeys,
    me: NodeName,
    nodes: RunNodes,
}

impl Auth {
    /// The checks of node `me` in the run of `keys`, whose nodes are
    /// `nodes`.
    pub fn new(keys: RunKeys, me: NodeName, nodes: RunNodes, secret: Option<RunSecret>) -> Self {
        Auth {
            secret: secret.map(Arc::new),
            keys,
            me,
            nodes,
        }
    }

    /// No secret: nothing signed, nothing checked.
    pub fn off(keys: RunKeys, me: NodeName) -> Self {
        Auth::new(keys, me, default_nodes(), None)
    }

    /// Whether a secret is held (signing and checking on).
    pub fn is_on(&self) -> bool {
        self.secret.is_some()
    }

    /// The node this process signs as.
    pub fn node(&self) -> &NodeName {
        &self.me
    }

    /// The run's nodes: who owns which key.
    pub fn nodes(&self) -> &RunNodes {
        &self.nodes
    }

    /// Logs, at warning level, that sender checks are off (no secret).
    pub fn warn_if_off(&self) {
        if !self.is_on() {
            tracing::warn!(
                node = %self.me,
                "no run secret ({} or --run-secret-file): sender checks are off, \
                 messages from any session on the run's keys are accepted",
                auth::SECRET_ENV
            );
        }
    }

    /// The attachment for `payload` published on `key`, if a secret is held.
    pub fn sign(&self, key: &str, payload: &[u8]) -> Option<String> {
        let secret = self.secret.as_deref()?;
        Some(auth::attachment(secret, key, &self.me, payload))
    }

    /// The sender check of one sample, without logging: `Ok` when there is
    /// no secret or the sample's tag verifies and its node owns the key.
    pub fn verify(
        &self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<(), auth::AuthError> {
        let Some(secret) = self.secret.as_deref() else {
            return Ok(());
        };
        let channel = self.keys.classify(key).ok_or(auth::AuthError::NoOwner)?;
        auth::verify(secret, &self.nodes, key, &channel, payload, attachment).map(|_| ())
    }

    /// [`Auth::verify`] of a Zenoh sample; a rejected one is logged at
    /// warning level with its key, the sender it claims and the reason.
    pub fn accepts(&self, sample: &Sample) -> bool {
        if !self.is_on() {
            return true;
        }
        let payload = sample.payload().to_bytes();
        let attachment = sample.attachment().map(|a| a.to_bytes());
        let key = sample.key_expr().as_str();
        match self.verify(key, &payload, attachment.as_deref()) {
            Ok(()) => true,
            Err(reason) => {
                tracing::warn!(
                    key,
                    sender = %auth::claimed_sender(attachment.as_deref()),
                    %reason,
                    "rejected message: sender check failed"
                );
                false
            }
        }
    }
}

mod erased_serde_json {
    /// A value that serialises to JSON text, usable as `&dyn Json`.
    pub(super) trait Json {
        fn json(&self) -> serde_json::Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> serde_json::Result<String> {
            serde_json::to_string(self)
        }
    }
}

/// Opens a Zenoh session as `args` describe. Needs a multi-threaded tokio
/// runtime (Zenoh panics on a current-thread one).
pub async fn open_session(args: &ZenohArgs) -> Result<Session, BusError> {
    open_config(args.to_config()?).await
}

/// Opens node `node`'s Zenoh session as `args` describe (in secure mode
/// with `node`'s certificate, [`ZenohArgs::to_node_config`]).
pub async fn open_node_session(args: &ZenohArgs, node: &NodeName) -> Result<Session, BusError> {
    open_config(args.to_node_config(node)?).await
}

async fn open_config(config: Config) -> Result<Session, BusError> {
    zenoh::open(config).await.map_err(|source| BusError::Zenoh {
        context: "opening the Zenoh session".into(),
        source,
    })
}

fn zenoh_err(context: String) -> impl FnOnce(zenoh::Error) -> BusError {
    move |source| BusError::Zenoh { context, source }
}

/// A publisher of one message type on one key, with the type's QoS
/// ([`Qos::of`], from [`Message::DELIVERY`]) and encoding. It validates every message before sending.
pub struct TypedPublisher<M> {
    publisher: Publisher<'static>,
    key: String,
    format: WireFormat,
    dims: Dims,
    auth: Option<Auth>,
    _msg: PhantomData<fn(M)>,
}

impl<M> fmt::Debug for TypedPublisher<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TypedPublisher")
            .field("key", &self.key)
            .field("format", &self.format)
            .field("dims", &self.dims)
            .finish()
    }
}

impl<M: Message> TypedPublisher<M> {
    /// Declares the publisher.
    pub async fn declare(
        session: &Session,
        key: KeyExpr<'static>,
        format: WireFormat,
        dims: Dims,
    ) -> Result<Self, BusError> {
        let key_str = key.as_str().to_owned();
        let qos = Qos::of::<M>();
        let publisher = session
            .declare_publisher(key)
            .encoding(encoding_for::<M>(format))
            .congestion_control(qos.congestion_control)
            .priority(qos.priority)
            .express(qos.express)
            .await
            .map_err(zenoh_err(format!("declaring a publisher on `{key_str}`")))?;
        Ok(TypedPublisher {
            publisher,
            key: key_str,
            format,
            dims,
            auth: None,
            _msg: PhantomData,
        })
    }

    /// Signs every message with `auth` (when it holds a secret).
    pub fn signed(mut self, auth: &Auth) -> Self {
        self.auth = Some(auth.clone());
        self
    }

    /// Validates and publishes `msg`.
    pub async fn put(&self, msg: &M) -> Result<(), BusError> {
        msg.validate(&self.dims)
            .map_err(|source| BusError::Invalid {
                key: self.key.clone(),
                source,
            })?;
        let payload = encode_payload(msg, self.format)?;
        let tag = self
            .auth
            .as_ref()
            .and_then(|auth| auth.sign(&self.key, &payload));
        self.publisher
            .put(payload)
            .attachment(tag)
            .await
            .map_err(zenoh_err(format!("publishing on `{}`", self.key)))
    }

    /// The key published on.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The wire format used.
    pub fn format(&self) -> WireFormat {
        self.format
    }
}

/// A subscriber to one message type on one key expression; decodes and
/// validates every sample against its [`Dims`].
pub struct TypedSubscriber<M> {
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
    key: String,
    dims: Dims,
    auth: Option<Auth>,
    _msg: PhantomData<fn() -> M>,
}

impl<M> fmt::Debug for TypedSubscriber<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TypedSubscriber")
            .field("key", &self.key)
            .field("dims", &self.dims)
            .finish()
    }
}

impl<M: Message> TypedSubscriber<M> {
    /// Declares the subscriber.
    pub async fn declare(
        session: &Session,
        key: KeyExpr<'static>,
        dims: Dims,
    ) -> Result<Self, BusError> {
        let key_str = key.as_str().to_owned();
        let subscriber = session
            .declare_subscriber(key)
            .await
            .map_err(zenoh_err(format!("declaring a subscriber on `{key_str}`")))?;
        Ok(TypedSubscriber {
            subscriber,
            key: key_str,
            dims,
            auth: None,
            _msg: PhantomData,
        })
    }

    /// Passes on only samples that pass `auth`'s sender check (when it holds
    /// a secret); the others are logged at warning level and dropped.
    pub fn verified(mut self, auth: &Auth) -> Self {
        self.auth = Some(auth.clone());
        self
    }

    /// The next sample that passes the sender check, decoded; `None` once
    /// the session is closed. Cancel-safe.
    pub async fn recv(&self) -> Option<Result<M, DecodeError>> {
        loop {
            let sample = self.subscriber.recv_async().await.ok()?;
            if self.auth.as_ref().is_none_or(|auth| auth.accepts(&sample)) {
                return Some(decode(&sample, &self.dims));
            }
        }
    }

    /// The next valid message, logging every rejected sample at error level
    /// (key and reason); `None` once the session is closed. Cancel-safe.
    pub async fn recv_valid(&self) -> Option<M> {
        loop {
            match self.recv().await? {
                Ok(msg) => return Some(msg),
                Err(err) => log_rejected(&err),
            }
        }
    }

    /// The key expression subscribed to.
    pub fn key(&self) -> &str {
        &self.key
    }
}

/// Fetches the current value of `key` from its queryable (e.g. the learner's
/// policy), or `None` if no queryable answered within `timeout`. Replies that
/// fail `auth`'s sender check or do not decode are logged and skipped.
pub async fn fetch_latest<M: Message>(
    session: &Session,
    key: KeyExpr<'static>,
    dims: &Dims,
    timeout: Duration,
    auth: &Auth,
) -> Result<Option<M>, BusError> {
    let key_str = key.as_str().to_owned();
    let replies = session
        .get(key)
        .timeout(timeout)
        .await
        .map_err(zenoh_err(format!("querying `{key_str}`")))?;
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) if !auth.accepts(sample) => {}
            Ok(sample) => match decode::<M>(sample, dims) {
                Ok(msg) => return Ok(Some(msg)),
                Err(err) => log_rejected(&err),
            },
            Err(err) => tracing::warn!(key = %key_str, reason = ?err, "query error reply"),
        }
    }
    Ok(None)
}

/// Declares the liveliness token `pilco/<run>/alive/<node>`. The node is
/// seen alive while the token is held; drop it to withdraw.
pub async fn declare_alive(
    session: &Session,
    keys: &RunKeys,
    node: &NodeName,
) -> Result<LivelinessToken, BusError> {
    let key = keys.alive(node);
    let key_str = key.as_str().to_owned();
    session
        .liveliness()
        .declare_token(key)
        .await
        .map_err(zenoh_err(format!(
            "declaring the liveliness token `{key_str}`"
        )))
}

/// Waits until every node of `nodes` has a liveliness token in the run, or
/// fails with [`BusError::NotAlive`] naming the missing ones after `timeout`.
///
/// Uses the session's shared liveliness subscriber ([`LivelinessWatch`]), so
/// calling it never disturbs another watch of the same session: a process
/// that keeps watching afterwards should make one [`LivelinessWatch`] and
/// call [`LivelinessWatch::wait_for`] on it instead.
pub async fn wait_for_alive(
    session: &Session,
    keys: &RunKeys,
    nodes: &[NodeName],
    timeout: Duration,
) -> Result<(), BusError> {
    if nodes.is_empty() {
        return Ok(());
    }
    LivelinessWatch::declare(session, keys)
        .await?
        .wait_for(nodes, timeout)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Cli {
        #[command(flatten)]
        zenoh: ZenohArgs,
    }

    #[test]
    fn every_delivery_has_its_qos() {
        use crate::messages::{
            ActionMsg, EpisodeRequest, PolicyMsg, RolloutMsg, StateMsg, StatusMsg,
        };
        assert_eq!(Qos::of::<EpisodeRequest>(), Qos::CONTROL);
        assert_eq!(Qos::of::<RolloutMsg>(), Qos::CONTROL);
        assert_eq!(Qos::of::<PolicyMsg>(), Qos::CONTROL);
        assert_eq!(Qos::of::<StateMsg>(), Qos::STEP);
        assert_eq!(Qos::of::<ActionMsg>(), Qos::STEP);
        assert_eq!(Qos::of::<StatusMsg>(), Qos::STATUS);
        assert_eq!(Qos::CONTROL.congestion_control, CongestionControl::Block);
        assert_eq!(Qos::STEP.congestion_control, CongestionControl::Block);
        assert_eq!(Qos::STEP.priority, Priority::InteractiveHigh);
        assert_eq!(Qos::STATUS.congestion_control, CongestionControl::Drop);
    }

    #[test]
    fn defaults_are_an_isolated_peer() {
        let cli = Cli::parse_from(["node"]);
        assert_eq!(cli.zenoh, ZenohArgs::new(RunName::new("default").unwrap()));
        let config = cli.zenoh.to_config().unwrap();
        assert_eq!(config.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
    }

    #[test]
    fn flags_reach_the_zenoh_config() {
        let cli = Cli::parse_from([
            "node",
            "--mode",
            "client",
            "--connect",
            "tcp/127.0.0.1:7447",
            "--connect",
            "tcp/127.0.0.1:7448",
            "--listen",
            "tcp/127.0.0.1:0",
            "--multicast-scouting",
            "--run",
            "valve-3",
        ]);
        assert_eq!(cli.zenoh.mode, ZenohMode::Client);
        assert_eq!(cli.zenoh.run.as_str(), "valve-3");
        assert_eq!(
            cli.zenoh.keys().unwrap().state().as_str(),
            "pilco/valve-3/state"
        );
        let config = cli.zenoh.to_config().unwrap();
        assert_eq!(config.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "true"
        );
        let connect = config.get_json("connect/endpoints").unwrap();
        assert!(
            connect.contains("tcp/127.0.0.1:7447") && connect.contains("tcp/127.0.0.1:7448"),
            "{connect}"
        );
        let listen = config.get_json("listen/endpoints").unwrap();
        assert!(listen.contains("tcp/127.0.0.1:0"), "{listen}");
    }

    #[test]
    fn secure_mode_needs_the_node_its_files_and_tls() {
        let dir = std::env::temp_dir().join(format!("bus-session-secure-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let kd = KeyDir::new(&dir);
        for f in [kd.ca(), kd.cert("lab"), kd.key("lab")] {
            std::fs::write(f, "x").unwrap();
        }
        let cli = Cli::parse_from([
            "node",
            "--secure",
            dir.to_str().unwrap(),
            "--listen",
            "tls/127.0.0.1:0",
            "--run",
            "r9",
        ]);
        let lab = NodeName::new("lab").unwrap();
        let err = cli.zenoh.to_config().unwrap_err().to_string();
        assert!(err.contains("node's name"), "{err}");
        let config = cli.zenoh.to_node_config(&lab).unwrap();
        let cert = config
            .get_json("transport/link/tls/connect_certificate")
            .unwrap();
        assert!(cert.contains("lab.pem"), "{cert}");
        assert_eq!(
            config.get_json("transport/link/tls/enable_mtls").unwrap(),
            "true"
        );
        // No access control unless asked for.
        assert_eq!(config.get_json("access_control/enabled").unwrap(), "false");
        let mut router = cli.zenoh.clone();
        let n = |s: &str| NodeName::new(s).unwrap();
        router.enforce = Some(crate::ownership::test_nodes());
        let config = router.to_node_config(&lab).unwrap();
        assert_eq!(config.get_json("access_control/enabled").unwrap(), "true");
        assert_eq!(
            config
                .get_json("access_control/default_permission")
                .unwrap(),
            "\"deny\""
        );
        // Another node has no files; a plain endpoint is refused.
        let err = cli
            .zenoh
            .to_node_config(&n("learner"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("learner.pem") && err.contains("learner-key.pem"),
            "{err}"
        );
        let mut plain = cli.zenoh.clone();
        plain.listen = vec!["tcp/127.0.0.1:0".into()];
        let err = plain.to_node_config(&lab).unwrap_err().to_string();
        assert!(
            err.contains("only tls/") && err.contains("tcp/127.0.0.1:0"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_run_names_and_endpoints_are_refused() {
        let err = Cli::try_parse_from(["node", "--run", "a/b"]).unwrap_err();
        assert!(err.to_string().contains("forbidden character"), "{err}");
        let mut args = ZenohArgs::new(RunName::new("r").unwrap());
        args.connect = vec!["not an endpoint".into()];
        let err = args.to_config().unwrap_err();
        assert!(err.to_string().contains("connect/endpoints"), "{err}");
    }
}
