//! Recording: every sample under a key expression to one MCAP file.
//!
//! The receive path never touches the disk. The Zenoh subscriber's callback
//! stamps the receive time and moves the sample into a bounded queue
//! (`try_send`: when the queue is full the sample is dropped and counted,
//! never waited for); a dedicated writer thread drains the queue into the
//! MCAP writer. The writer closes the open chunk and flushes the file at
//! least every [`RecordOptions::flush_interval`] (100 ms by default) on a
//! timer, not only when a chunk is full, so a crash loses at most that much
//! (see [`mod@crate::recover`]).
//!
//! The file starts with a `pilco.recording` metadata record (run, key
//! expression, versions, Zenoh id, start time), then `pilco.experiment`
//! (the experiment configuration) if one was given, and ends with
//! `pilco.recording.end` (received, written and dropped counts, why it
//! stopped) before the summary.

use crate::channel::{channel_spec, ChannelSpec};
use crate::error::{RecorderError, Result};
use crate::types::SCHEMA_ENCODING;
use bus::{NodeName, RunKeys};
use mcap::records::{MessageHeader, Metadata};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tokio::sync::watch;
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};
use zenoh::Session;

pub use runlog::layout::{META_EXPERIMENT, META_RECORDING, META_RECORDING_END, PROFILE};

/// Default longest time a chunk stays open.
pub const DEFAULT_FLUSH_INTERVAL: Duration = Duration::from_millis(100);
/// Default target uncompressed chunk size.
pub const DEFAULT_CHUNK_SIZE_BYTES: u64 = 1024 * 1024;
/// Default capacity of the queue between the subscriber and the writer.
pub const DEFAULT_QUEUE_CAPACITY: usize = 1 << 17;

/// How long the writer sleeps when no chunk is open before it looks at the
/// stop flag again.
const IDLE_POLL: Duration = Duration::from_millis(20);
/// Messages written between two looks at the flush timer.
const BATCH: usize = 4096;

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Compression {
    /// zstd (the default): smaller files.
    #[default]
    Zstd,
    /// lz4: faster, larger.
    Lz4,
    /// No compression.
    None,
}

impl Compression {
    pub(crate) fn to_mcap(self) -> Option<mcap::Compression> {
        match self {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        }
    }
}

/// The experiment configuration stored in the log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExperimentConfig {
    /// Where it was read from.
    pub path: String,
    /// Its text.
    pub content: String,
}

impl ExperimentConfig {
    /// Reads the configuration file at `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let content = std::fs::read_to_string(path).map_err(RecorderError::io(
            "reading the experiment configuration",
            path,
        ))?;
        Ok(ExperimentConfig {
            path: path.display().to_string(),
            content,
        })
    }
}

/// What to record and how.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// Key expression subscribed to; `None` means the run's `pilco/<run>/**`.
    pub keyexpr: Option<KeyExpr<'static>>,
    /// The run namespace (metadata, and where the liveliness token lives).
    pub keys: RunKeys,
    /// Name of the liveliness token `pilco/<run>/alive/<node>`.
    pub node: NodeName,
    /// Declare the liveliness token (after the subscriber).
    pub announce: bool,
    /// Chunk compression.
    pub compression: Compression,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size_bytes: u64,
    /// Longest time a chunk stays open before it is closed and flushed.
    pub flush_interval: Duration,
    /// Capacity of the queue between the subscriber and the writer.
    pub queue_capacity: usize,
    /// `fsync` the file at every flush (survives power loss, costs I/O).
    pub fsync: bool,
    /// Replace an existing output file.
    pub overwrite: bool,
    /// Experiment configuration to store in the log.
    pub experiment: Option<ExperimentConfig>,
    /// Extra entries for the `pilco.recording` metadata record.
    pub metadata: BTreeMap<String, String>,
    /// Sender checks: with a run secret, a sample that fails them is still
    /// recorded, but under `pilco/<run>/rejected/<rest of key>`
    /// ([`bus::RunKeys::rejected_topic`]) and logged at warning level, so
    /// nothing reads it as the run's traffic. `None`: everything as received.
    pub auth: Option<bus::Auth>,
}

impl RecordOptions {
    /// Records `pilco/<run>/**` with the defaults: zstd, 1 MiB chunks closed
    /// at least every 100 ms, liveliness token `alive/recorder`.
    pub fn new(keys: RunKeys) -> Self {
        RecordOptions {
            keyexpr: None,
            keys,
            node: default_node(),
            announce: true,
            compression: Compression::Zstd,
            chunk_size_bytes: DEFAULT_CHUNK_SIZE_BYTES,
            flush_interval: DEFAULT_FLUSH_INTERVAL,
            queue_capacity: DEFAULT_QUEUE_CAPACITY,
            fsync: false,
            overwrite: false,
            experiment: None,
            metadata: BTreeMap::new(),
            auth: None,
        }
    }

    fn subscribed(&self) -> KeyExpr<'static> {
        self.keyexpr.clone().unwrap_or_else(|| self.keys.all())
    }
}

/// `recorder`.
#[allow(clippy::expect_used)]
pub fn default_node() -> NodeName {
    // A literal that the bus' own tests accept; cannot fail.
    NodeName::new("recorder").expect("`recorder` is a valid node name")
}

/// Why a recording ended.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum StopReason {
    /// [`RecordingHandle::stop`] was called (e.g. on SIGINT or SIGTERM).
    Requested(String),
    /// The Zenoh session was closed, which ended the subscription.
    SessionClosed,
    /// Writing failed; the message says how.
    WriteFailed(String),
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::Requested(why) => write!(f, "stopped: {why}"),
            StopReason::SessionClosed => f.write_str("the Zenoh session closed"),
            StopReason::WriteFailed(why) => write!(f, "write failed: {why}"),
        }
    }
}

/// Counters of a running recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Progress {
    /// Samples the subscriber received.
    pub received: u64,
    /// Samples written to the file.
    pub written: u64,
    /// Samples dropped because the queue was full (or the writer had died).
    pub dropped: u64,
    /// The writer has stopped.
    pub finished: bool,
}

/// Messages of one channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelCount {
    /// The key expression.
    pub topic: String,
    /// The channel's message encoding.
    pub message_encoding: String,
    /// Messages written.
    pub messages: u64,
}

/// What a finished recording did.
#[derive(Debug, Clone)]
pub struct RecordStats {
    /// The file.
    pub path: PathBuf,
    /// Samples received.
    pub received: u64,
    /// Samples written.
    pub written: u64,
    /// Samples dropped (zero unless the writer could not keep up).
    pub dropped: u64,
    /// Per channel, in order of first appearance.
    pub channels: Vec<ChannelCount>,
    /// File size in bytes.
    pub bytes: u64,
    /// Chunks written.
    pub chunks: u32,
    /// How long it recorded.
    pub duration: Duration,
    /// Why it ended.
    pub stop_reason: StopReason,
}

struct Shared {
    stop: AtomicBool,
    received: AtomicU64,
    dropped: AtomicU64,
    stop_reason: Mutex<Option<StopReason>>,
}

struct Item {
    recv_ns: u64,
    sample: Sample,
}

/// A running recording; [`RecordingHandle::stop`] finishes the file.
pub struct RecordingHandle {
    subscriber: Option<Subscriber<()>>,
    token: Option<LivelinessToken>,
    shared: Arc<Shared>,
    progress: watch::Receiver<Progress>,
    writer: Option<std::thread::JoinHandle<Result<RecordStats>>>,
    path: PathBuf,
}

impl std::fmt::Debug for RecordingHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingHandle")
            .field("path", &self.path)
            .field("progress", &*self.progress.borrow())
            .finish_non_exhaustive()
    }
}

/// Nanoseconds since the UNIX epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// A file that can be `fsync`ed on flush.
struct SyncFile {
    file: File,
    fsync: bool,
}

impl Write for SyncFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()?;
        if self.fsync {
            self.file.sync_data()?;
        }
        Ok(())
    }
}

impl Seek for SyncFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

type McapWriter = mcap::Writer<BufWriter<SyncFile>>;

/// MCAP write options of the recorder (also used by recover and export).
pub(crate) fn write_options(
    compression: Compression,
    chunk_size_bytes: u64,
    library: &str,
) -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(compression.to_mcap())
        .chunk_size(Some(chunk_size_bytes.max(1)))
        .compression_threads(0)
        .profile(PROFILE)
        .library(format!("{library} ({})", mcap::LIBRARY_IDENTIFIER))
}

/// Creates `path` (refusing to replace it unless `overwrite`), creating its
/// parent directories.
pub(crate) fn create_output(path: &Path, overwrite: bool) -> Result<File> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(RecorderError::io("creating the directory of", path))?;
    }
    let mut open = std::fs::OpenOptions::new();
    open.write(true).read(true);
    if overwrite {
        open.create(true).truncate(true);
    } else {
        open.create_new(true);
    }
    open.open(path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::AlreadyExists {
            RecorderError::OutputExists {
                path: path.to_owned(),
            }
        } else {
            RecorderError::Io {
                context: "creating",
                path: path.to_owned(),
                source,
            }
        }
    })
}

/// Versions of what wrote the file.
pub(crate) fn version_metadata() -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("recorder_version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert("pilco_lab_version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert("mcap_version".into(), mcap::VERSION.into());
    m.insert("zenoh_version".into(), zenoh::GIT_VERSION.into());
    m.insert("bus_schema_version".into(), bus::SCHEMA_VERSION.to_string());
    m
}

/// Starts recording everything `options` selects into `out`.
///
/// Order: the file is created and its header and `pilco.recording` metadata
/// flushed; then the subscriber is declared; only then the liveliness token
/// `pilco/<run>/alive/<node>`, so whoever waits for the token knows that
/// everything published from then on is recorded.
pub async fn start(
    session: &Session,
    out: &Path,
    options: RecordOptions,
) -> Result<RecordingHandle> {
    let file = create_output(out, options.overwrite)?;
    let started = Instant::now();
    let mut writer = write_options(
        options.compression,
        options.chunk_size_bytes,
        concat!("pilco-recorder/", env!("CARGO_PKG_VERSION")),
    )
    .create(BufWriter::new(SyncFile {
        file,
        fsync: options.fsync,
    }))
    .map_err(RecorderError::mcap("starting the MCAP file"))?;

    let subscribed = options.subscribed();
    let mut meta = version_metadata();
    meta.insert("run".into(), options.keys.run().to_string());
    meta.insert("keyexpr".into(), subscribed.to_string());
    meta.insert("node".into(), options.node.to_string());
    meta.insert("zenoh_zid".into(), session.zid().to_string());
    meta.insert("started_unix_ns".into(), now_ns().to_string());
    meta.insert(
        "compression".into(),
        format!("{:?}", options.compression).to_lowercase(),
    );
    meta.insert(
        "flush_interval_ms".into(),
        options.flush_interval.as_millis().to_string(),
    );
    meta.insert(
        "channel_mapping".into(),
        "one channel per key expression; message_encoding bincode | json | the Zenoh encoding; metadata zenoh.encoding, zenoh.kind; log_time = receive time, publish_time = Zenoh timestamp or receive time (ns)".into(),
    );
    meta.extend(options.metadata.clone());
    let write_meta = |writer: &mut McapWriter, name: &str, metadata| {
        writer
            .write_metadata(&Metadata {
                name: name.into(),
                metadata,
            })
            .map_err(RecorderError::mcap(format!("writing the {name} metadata")))
    };
    write_meta(&mut writer, META_RECORDING, meta)?;
    if let Some(config) = &options.experiment {
        let mut m = BTreeMap::new();
        m.insert("path".into(), config.path.clone());
        m.insert("content".into(), config.content.clone());
        write_meta(&mut writer, META_EXPERIMENT, m)?;
    }
    writer
        .flush()
        .map_err(RecorderError::mcap("flushing the MCAP header"))?;

    let shared = Arc::new(Shared {
        stop: AtomicBool::new(false),
        received: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
        stop_reason: Mutex::new(None),
    });
    let (tx, rx) = sync_channel::<Item>(options.queue_capacity.max(1));
    let (progress_tx, progress_rx) = watch::channel(Progress::default());

    let state = WriterState {
        writer,
        auth: options.auth.clone(),
        keys: options.keys.clone(),
        channels: HashMap::new(),
        order: Vec::new(),
        written: 0,
        path: out.to_owned(),
        started,
    };
    let thread_shared = shared.clone();
    let flush_interval = options.flush_interval;
    let writer = std::thread::Builder::new()
        .name("mcap-writer".into())
        .spawn(move || writer_loop(state, rx, thread_shared, progress_tx, flush_interval))
        .map_err(RecorderError::io("starting the writer thread for", out))?;

    let cb_shared = shared.clone();
    let subscriber = session
        .declare_subscriber(subscribed.clone())
        .callback(move |sample: Sample| {
            let recv_ns = now_ns();
            cb_shared.received.fetch_add(1, Ordering::Relaxed);
            match tx.try_send(Item { recv_ns, sample }) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                    cb_shared.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
        .await
        .map_err(|source| RecorderError::Zenoh {
            context: format!("declaring the subscriber on `{subscribed}`"),
            source,
        })?;
    let token = if options.announce {
        Some(bus::declare_alive(session, &options.keys, &options.node).await?)
    } else {
        None
    };
    tracing::info!(keyexpr = %subscribed, out = %out.display(), "recording");
    Ok(RecordingHandle {
        subscriber: Some(subscriber),
        token,
        shared,
        progress: progress_rx,
        writer: Some(writer),
        path: out.to_owned(),
    })
}

impl RecordingHandle {
    /// The counters now.
    pub fn progress(&self) -> Progress {
        let mut p = *self.progress.borrow();
        p.received = self.shared.received.load(Ordering::Relaxed);
        p.dropped = self.shared.dropped.load(Ordering::Relaxed);
        p
    }

    /// A receiver of the writer's counters (updated after every batch).
    pub fn watch_progress(&self) -> watch::Receiver<Progress> {
        self.progress.clone()
    }

    /// The output file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Waits until at least `n` samples are written, or fails after `timeout`.
    pub async fn wait_written(&self, n: u64, timeout: Duration) -> Result<Progress> {
        let mut rx = self.progress.clone();
        let waited = tokio::time::timeout(timeout, rx.wait_for(|p| p.written >= n || p.finished))
            .await
            .map(|r| r.map(|p| *p));
        match waited {
            Ok(Ok(p)) if p.written >= n => Ok(self.progress()),
            _ => Err(RecorderError::Timeout {
                what: format!(
                    "{n} recorded samples (written {}, received {}, dropped {})",
                    self.progress().written,
                    self.progress().received,
                    self.progress().dropped
                ),
                waited: timeout,
            }),
        }
    }

    /// Resolves when the writer stopped on its own: the session closed or a
    /// write failed. Call [`RecordingHandle::stop`] afterwards for the stats.
    pub async fn finished(&self) {
        let mut rx = self.progress.clone();
        let _ = rx.wait_for(|p| p.finished).await;
    }

    /// Stops recording: undeclares the token and the subscriber, writes what
    /// is still queued, and finishes the file.
    pub async fn stop(mut self, why: &str) -> Result<RecordStats> {
        // The reason first: undeclaring drops the callback, and the writer
        // may see the queue close before the stop flag.
        if let Ok(mut reason) = self.shared.stop_reason.lock() {
            reason.get_or_insert(StopReason::Requested(why.to_owned()));
        }
        drop(self.token.take());
        if let Some(subscriber) = self.subscriber.take() {
            if let Err(e) = subscriber.undeclare().await {
                tracing::warn!(error = %e, "undeclaring the subscriber");
            }
        }
        self.shared.stop.store(true, Ordering::Release);
        let Some(writer) = self.writer.take() else {
            return Err(RecorderError::WriterDied("already stopped".into()));
        };
        let joined = tokio::task::spawn_blocking(move || writer.join())
            .await
            .map_err(|e| RecorderError::WriterDied(e.to_string()))?;
        let mut stats = joined.map_err(|panic| {
            RecorderError::WriterDied(
                panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                    .unwrap_or_else(|| "panic".into()),
            )
        })??;
        stats.received = self.shared.received.load(Ordering::Relaxed);
        stats.dropped = self.shared.dropped.load(Ordering::Relaxed);
        Ok(stats)
    }
}

impl Drop for RecordingHandle {
    fn drop(&mut self) {
        // Dropped without stop() (an error or a panic on the way out): the
        // writer finishes the file on its own, and is waited for, so that a
        // process exiting right after the drop does not cut the file. It
        // sees the flag within IDLE_POLL and writes only what is queued.
        self.shared.stop.store(true, Ordering::Release);
        if let Some(writer) = self.writer.take() {
            if writer.join().is_err() {
                tracing::error!("the MCAP writer panicked; the file is unfinished");
            }
        }
    }
}

#[derive(Hash, PartialEq, Eq)]
struct ChannelKey {
    key: KeyExpr<'static>,
    encoding: Encoding,
    delete: bool,
}

struct ChannelState {
    id: u16,
    sequence: u32,
    index: usize,
}

struct WriterState {
    writer: McapWriter,
    auth: Option<bus::Auth>,
    keys: RunKeys,
    channels: HashMap<ChannelKey, ChannelState>,
    order: Vec<ChannelCount>,
    written: u64,
    path: PathBuf,
    started: Instant,
}

impl WriterState {
    fn add_channel(&mut self, spec: &ChannelSpec) -> Result<u16> {
        let schema_id = match spec.known {
            Some(t) => {
                let schema =
                    serde_json::to_vec(t.json_schema()?).map_err(|e| RecorderError::Schema {
                        type_name: t.type_name(),
                        reason: e.to_string(),
                    })?;
                self.writer
                    .add_schema(&t.schema_name(), SCHEMA_ENCODING, &schema)
                    .map_err(RecorderError::mcap("adding a schema"))?
            }
            None => 0,
        };
        self.writer
            .add_channel(
                schema_id,
                &spec.topic,
                &spec.message_encoding,
                &spec.metadata,
            )
            .map_err(RecorderError::mcap(format!(
                "adding the channel of `{}`",
                spec.topic
            )))
    }

    fn write(&mut self, item: Item) -> Result<()> {
        let Item { recv_ns, sample } = item;
        let accepted = self.auth.as_ref().is_none_or(|auth| auth.accepts(&sample));
        let topic = if accepted {
            sample.key_expr().clone()
        } else {
            let rejected = self.keys.rejected_topic(sample.key_expr().as_str());
            KeyExpr::try_from(rejected.clone()).map_err(|e| RecorderError::Zenoh {
                context: format!("making the rejected topic `{rejected}`"),
                source: e,
            })?
        };
        let key = ChannelKey {
            key: topic,
            encoding: sample.encoding().clone(),
            delete: sample.kind() == SampleKind::Delete,
        };
        let state = match self.channels.get_mut(&key) {
            Some(state) => state,
            None => {
                let spec = channel_spec(key.key.as_str(), &key.encoding, sample.kind());
                let id = self.add_channel(&spec)?;
                self.order.push(ChannelCount {
                    topic: spec.topic.clone(),
                    message_encoding: spec.message_encoding.clone(),
                    messages: 0,
                });
                if let Some(t) = spec.known {
                    tracing::debug!(topic = %spec.topic, r#type = %t, "new channel");
                } else {
                    tracing::debug!(topic = %spec.topic, encoding = %spec.message_encoding, "new raw channel");
                }
                let index = self.order.len() - 1;
                self.channels.entry(key).or_insert(ChannelState {
                    id,
                    sequence: 0,
                    index,
                })
            }
        };
        let publish_time = sample
            .timestamp()
            .map_or(recv_ns, |ts| ts.get_time().as_nanos());
        let header = MessageHeader {
            channel_id: state.id,
            sequence: state.sequence,
            log_time: recv_ns,
            publish_time,
        };
        state.sequence = state.sequence.wrapping_add(1);
        self.order[state.index].messages += 1;
        let payload = sample.payload().to_bytes();
        self.writer
            .write_to_known_channel(&header, &payload)
            .map_err(RecorderError::mcap("writing a message"))?;
        self.written += 1;
        Ok(())
    }

    fn finish(mut self, shared: &Shared, reason: StopReason) -> Result<RecordStats> {
        let received = shared.received.load(Ordering::Relaxed);
        let dropped = shared.dropped.load(Ordering::Relaxed);
        let mut end = BTreeMap::new();
        end.insert("received".into(), received.to_string());
        end.insert("written".into(), self.written.to_string());
        end.insert("dropped".into(), dropped.to_string());
        end.insert("stop_reason".into(), reason.to_string());
        end.insert("ended_unix_ns".into(), now_ns().to_string());
        self.writer
            .write_metadata(&Metadata {
                name: META_RECORDING_END.into(),
                metadata: end,
            })
            .map_err(RecorderError::mcap("writing the end metadata"))?;
        let summary = self
            .writer
            .finish()
            .map_err(RecorderError::mcap("finishing the MCAP file"))?;
        let mut inner = self.writer.into_inner();
        inner
            .flush()
            .map_err(RecorderError::io("flushing", &self.path))?;
        let bytes = inner
            .get_mut()
            .file
            .metadata()
            .map(|m| m.len())
            .unwrap_or(0);
        if let Ok(file) = inner.into_inner() {
            file.file
                .sync_all()
                .map_err(RecorderError::io("syncing", &self.path))?;
        }
        Ok(RecordStats {
            path: self.path,
            received,
            written: self.written,
            dropped,
            channels: self.order,
            bytes,
            chunks: summary.stats.map_or(0, |s| s.chunk_count),
            duration: self.started.elapsed(),
            stop_reason: reason,
        })
    }
}

fn writer_loop(
    mut state: WriterState,
    rx: Receiver<Item>,
    shared: Arc<Shared>,
    progress: watch::Sender<Progress>,
    flush_interval: Duration,
) -> Result<RecordStats> {
    let result = run_writer(&mut state, &rx, &shared, &progress, flush_interval);
    // No more samples are taken from here on: the callback counts them as dropped.
    drop(rx);
    let reason = match &result {
        Err(e) => StopReason::WriteFailed(e.to_string()),
        Ok(()) => shared
            .stop_reason
            .lock()
            .ok()
            .and_then(|r| r.clone())
            .unwrap_or(StopReason::SessionClosed),
    };
    let finished = match result {
        Ok(()) => state.finish(&shared, reason),
        Err(e) => {
            // Still try to leave a finished file behind with what was written.
            if let Err(finish) = state.finish(&shared, reason) {
                tracing::error!(error = %finish, "could not finish the file after a write error");
            }
            Err(e)
        }
    };
    progress.send_modify(|p| {
        p.finished = true;
        p.received = shared.received.load(Ordering::Relaxed);
        p.dropped = shared.dropped.load(Ordering::Relaxed);
    });
    finished
}

fn run_writer(
    state: &mut WriterState,
    rx: &Receiver<Item>,
    shared: &Shared,
    progress: &watch::Sender<Progress>,
    flush_interval: Duration,
) -> Result<()> {
    let mut chunk_opened: Option<Instant> = None;
    let mut reported = 0u64;
    let flush = |state: &mut WriterState| {
        state
            .writer
            .flush()
            .map_err(RecorderError::mcap("closing a chunk"))
    };
    loop {
        let timeout = match chunk_opened {
            Some(t) => (t + flush_interval).saturating_duration_since(Instant::now()),
            None => IDLE_POLL,
        };
        let mut disconnected = false;
        match rx.recv_timeout(timeout) {
            Ok(item) => {
                state.write(item)?;
                chunk_opened.get_or_insert_with(Instant::now);
                for _ in 0..BATCH {
                    match rx.try_recv() {
                        Ok(item) => state.write(item)?,
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => {
                            disconnected = true;
                            break;
                        }
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => disconnected = true,
        }
        if chunk_opened.is_some_and(|t| t.elapsed() >= flush_interval) {
            flush(state)?;
            chunk_opened = None;
        }
        if state.written != reported {
            reported = state.written;
            progress.send_modify(|p| {
                p.written = reported;
                p.received = shared.received.load(Ordering::Relaxed);
                p.dropped = shared.dropped.load(Ordering::Relaxed);
            });
        }
        if disconnected {
            return Ok(());
        }
        if shared.stop.load(Ordering::Acquire) {
            // The subscriber is gone: write what is still queued.
            while let Ok(item) = rx.try_recv() {
                state.write(item)?;
            }
            progress.send_modify(|p| p.written = state.written);
            return Ok(());
        }
    }
}
