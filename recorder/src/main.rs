//! `recorder`: record the bus to MCAP, recover, replay, export, inspect.

use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::{ArgMatches, Args, CommandFactory, FromArgMatches, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use recorder::export::{export_csv, export_json_mcap, ExportFormat, ExportReport};
use recorder::read::LogFile;
use recorder::record::{self, Compression, ExperimentConfig, RecordOptions, META_RECORDING};
use recorder::replay::{Pace, ReplayOptions};
use recorder::{RecordedChannel, RecoverOptions};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use zenoh::key_expr::KeyExpr;

/// Records every message of a PILCO Lab run to MCAP, and recovers, replays,
/// exports and inspects the logs.
#[derive(Debug, Parser)]
#[command(
    name = "recorder",
    version,
    after_help = "Examples:
  recorder record --run valve-1 --connect tcp/127.0.0.1:7447 --out runs/valve-1/log.mcap
  recorder recover crashed.mcap fixed.mcap
  recorder replay runs/valve-1/log.mcap --fast --run valve-1-replay --connect tcp/127.0.0.1:7447
  recorder export runs/valve-1/log.mcap --format csv --out runs/valve-1/csv
  recorder info runs/valve-1/log.mcap

Logging: RUST_LOG (default `warn,recorder=info`)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    Record(RecordArgs),
    Recover(RecoverArgs),
    Replay(ReplayArgs),
    Export(ExportArgs),
    Info(InfoArgs),
}

/// Subscribe to pilco/<run>/** (or --keyexpr) and write every sample to an
/// MCAP file until SIGINT or SIGTERM.
///
/// The liveliness token pilco/<run>/alive/<node> is declared once the
/// subscriber is in place: whoever waits for it knows that everything
/// published from then on is recorded. Chunks are closed at least every
/// --flush-ms, so a crash loses at most that much (see `recorder recover`).
///
/// What is recorded: every sample published (put or delete) on a key the
/// key expression matches: episode requests, states, actions, rollouts,
/// policies, statuses, and anything else under the run (kept as raw bytes
/// with its Zenoh encoding). One channel per key; log_time is the receive
/// time, publish_time the Zenoh timestamp.
///
/// What is not: liveliness tokens (pilco/<run>/alive/<node>: who was up
/// when; a restart shows in the log as a re-issued episode request under
/// the next wire number, and in the learner's statuses) and queries with
/// their replies (the policy queryable answers with the latest policy, which
/// was published, and so recorded, before it could be queried). Neither is
/// needed to re-learn, resume or replay a run. Samples published before the
/// token was declared, or that arrive while the writer queue is full
/// (counted as dropped in the summary and in pilco.recording.end), are not
/// in the file either.
#[derive(Debug, Args)]
#[command(after_help = "Example:
  recorder record --run valve-1 --connect tcp/127.0.0.1:7447 \\
      --out runs/valve-1/log.mcap --config experiments/valve.toml")]
struct RecordArgs {
    /// Output MCAP file.
    #[arg(long, short, value_name = "FILE")]
    out: PathBuf,
    /// Key expression to record instead of pilco/<run>/**.
    #[arg(long, value_name = "KEYEXPR")]
    keyexpr: Option<String>,
    /// Experiment configuration to store in the log (metadata `pilco.experiment`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Name of the liveliness token pilco/<run>/alive/<NODE>.
    #[arg(long, default_value = "recorder")]
    node: bus::NodeName,
    /// Chunk compression.
    #[arg(long, value_enum, default_value_t = Compression::Zstd)]
    compression: Compression,
    /// Target uncompressed chunk size, bytes.
    #[arg(long, default_value_t = record::DEFAULT_CHUNK_SIZE_BYTES, value_name = "BYTES")]
    chunk_size: u64,
    /// Longest time a chunk stays open before it is closed and flushed, ms.
    #[arg(long, default_value_t = 100, value_name = "MS")]
    flush_ms: u64,
    /// Capacity of the queue between the subscriber and the writer, samples.
    #[arg(long, default_value_t = record::DEFAULT_QUEUE_CAPACITY, value_name = "N")]
    queue: usize,
    /// fsync the file at every flush (survives power loss, costs I/O).
    #[arg(long)]
    fsync: bool,
    /// Stop after this many seconds.
    #[arg(long, value_name = "SECS")]
    duration: Option<f64>,
    /// Overwrite the output file if it exists.
    #[arg(long)]
    force: bool,
    /// An extra KEY=VALUE entry of the `pilco.recording` metadata
    /// (repeatable), e.g. --meta experiment=valve.
    #[arg(long = "meta", value_name = "KEY=VALUE", value_parser = parse_meta)]
    meta: Vec<(String, String)>,
    #[command(flatten)]
    zenoh: bus::ZenohArgs,
}

fn parse_meta(text: &str) -> std::result::Result<(String, String), String> {
    match text.split_once('=') {
        Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_owned(), v.to_owned())),
        _ => Err(format!("`{text}` is not KEY=VALUE with a non-empty KEY")),
    }
}

/// Rewrite every intact message of a truncated or damaged MCAP file into a
/// valid, finished one, and report what was kept and lost.
///
/// Complete chunks whose CRC matches are kept; the chunk the file is cut in
/// cannot be verified and is counted as lost (unless --salvage-cut-chunk).
/// The report says what is known to be lost: the messages missing from
/// each channel's sequence numbers (a damaged chunk's), and for a cut file
/// the time from the last kept message to the file's last write.
#[derive(Debug, Args)]
#[command(after_help = "Example:
  recorder recover runs/valve-1/log.mcap runs/valve-1/log.recovered.mcap")]
struct RecoverArgs {
    /// The damaged file.
    input: PathBuf,
    /// The recovered file to write.
    output: PathBuf,
    /// Also keep the records that decode completely from the cut chunk
    /// (they cannot be CRC-checked).
    #[arg(long)]
    salvage_cut_chunk: bool,
    /// Chunk compression of the output.
    #[arg(long, value_enum, default_value_t = Compression::Zstd)]
    compression: Compression,
    /// Overwrite the output file if it exists.
    #[arg(long)]
    force: bool,
}

/// Republish a log to Zenoh with its original timing and encodings.
///
/// With --run NEW, pilco/<old run>/... is published as pilco/NEW/...; the
/// Zenoh options (--connect, --listen, ...) are those of `record`.
#[derive(Debug, Args)]
#[command(after_help = "Example:
  recorder replay runs/valve-1/log.mcap --speed 2 --topics 'pilco/*/state' \\
      --run valve-1-replay --connect tcp/127.0.0.1:7447 --wait-alive recorder")]
struct ReplayArgs {
    /// The log to replay.
    file: PathBuf,
    /// Speed factor: 2 plays twice as fast as recorded.
    #[arg(long, default_value_t = 1.0, conflicts_with = "fast", value_name = "X")]
    speed: f64,
    /// Publish as fast as Zenoh takes the messages.
    #[arg(long)]
    fast: bool,
    /// Only replay topics intersecting this key expression (original names).
    #[arg(long, value_name = "KEYEXPR")]
    topics: Option<String>,
    /// Before publishing, wait for these nodes' liveliness tokens in the
    /// target run (repeatable), e.g. a recorder.
    #[arg(long, value_name = "NODE")]
    wait_alive: Vec<bus::NodeName>,
    /// How long to wait for --wait-alive, seconds.
    #[arg(long, default_value_t = 10.0, value_name = "SECS")]
    wait_timeout: f64,
    /// Replay an unfinished (cut) file up to the cut.
    #[arg(long)]
    allow_truncated: bool,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    #[command(flatten)]
    zenoh: bus::ZenohArgs,
}

/// Export a log as CSV files (one per channel) or as a JSON-encoded MCAP
/// file that Foxglove opens directly.
#[derive(Debug, Args)]
#[command(after_help = "Examples:
  recorder export runs/valve-1/log.mcap --format csv --out runs/valve-1/csv
  recorder export runs/valve-1/log.mcap --format json-mcap --out runs/valve-1/log.json.mcap")]
struct ExportArgs {
    /// The log to export.
    file: PathBuf,
    /// Output format.
    #[arg(long, value_enum)]
    format: ExportFormat,
    /// Output directory (csv) or file (json-mcap).
    #[arg(long, short, value_name = "DIR|FILE")]
    out: PathBuf,
    /// Export an unfinished (cut) file up to the cut.
    #[arg(long)]
    allow_truncated: bool,
    /// Overwrite existing output files.
    #[arg(long)]
    force: bool,
}

/// Print a log's state (finished, DAMAGED: a chunk fails its CRC or
/// decoding, or UNFINISHED), channels, counts, schemas and metadata.
#[derive(Debug, Args)]
#[command(after_help = "Example:
  recorder info runs/valve-1/log.mcap")]
struct InfoArgs {
    /// The log.
    file: PathBuf,
}

fn main() -> ExitCode {
    bus::cli::init_tracing_or("warn,recorder=info");
    let matches = Cli::command().get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let result = match cli.command {
        Command::Recover(args) => recover(args),
        Command::Export(args) => export(args),
        Command::Info(args) => info(args),
        Command::Record(args) => runtime().and_then(|rt| rt.block_on(record(args))),
        Command::Replay(args) => {
            let run_given = matches
                .subcommand_matches("replay")
                .is_some_and(|m: &ArgMatches| {
                    m.value_source("run") == Some(ValueSource::CommandLine)
                });
            runtime().and_then(|rt| rt.block_on(replay(args, run_given)))
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // `recorder info | head`: the reader has what it wanted.
        Err(e) if is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            bus::cli::print_stderr(format_args!("error: {e:#}"));
            ExitCode::FAILURE
        }
    }
}

/// Whether `e` is a write to a stdout whose reader has gone.
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

fn keyexpr(text: &str) -> Result<KeyExpr<'static>> {
    KeyExpr::try_from(text.to_owned())
        .map_err(|e| anyhow::anyhow!("invalid key expression `{text}`: {e}"))
}

async fn record(args: RecordArgs) -> Result<()> {
    let keys = args.zenoh.keys()?;
    let mut options = RecordOptions::new(keys);
    options.keyexpr = args.keyexpr.as_deref().map(keyexpr).transpose()?;
    options.auth = Some(args.zenoh.auth(&args.node)?);
    options.node = args.node;
    options.compression = args.compression;
    options.chunk_size_bytes = args.chunk_size;
    if args.flush_ms == 0 {
        bail!("--flush-ms must be positive");
    }
    options.flush_interval = Duration::from_millis(args.flush_ms);
    options.queue_capacity = args.queue;
    options.fsync = args.fsync;
    options.overwrite = args.force;
    options.experiment = args
        .config
        .as_deref()
        .map(ExperimentConfig::read)
        .transpose()?;
    options.metadata.extend(args.meta.iter().cloned());
    options.metadata.insert(
        "command_line".into(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    let session = bus::open_node_session(&args.zenoh, &options.node).await?;
    let handle = record::start(&session, &args.out, options).await?;
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("installing the SIGTERM handler")?;
    let duration = args.duration.map(Duration::from_secs_f64);
    // Started by lab: stop (as on SIGTERM) when lab dies.
    let parent_gone = bus::cli::parent_gone()?;
    let why = if parent_gone {
        "the supervising parent is gone"
    } else {
        tokio::select! {
        r = tokio::signal::ctrl_c() => {
            r.context("waiting for SIGINT")?;
            "SIGINT"
        }
        _ = term.recv() => "SIGTERM",
        _ = handle.finished() => "the writer stopped",
        _ = async {
            match duration {
                Some(d) => tokio::time::sleep(d).await,
                None => std::future::pending().await,
            }
        } => "--duration elapsed",
        }
    };
    tracing::info!("stopping: {why}");
    let stats = handle.stop(why).await;
    if let Err(e) = session.close().await {
        tracing::warn!(error = %e, "closing the Zenoh session");
    }
    let stats = stats?;
    // Printed even when stderr is gone (lab died: the SIGTERM of
    // PR_SET_PDEATHSIG), where `eprintln!` would panic.
    bus::cli::print_stderr(format_args!(
        "recorded {} messages on {} channels to {} ({} bytes, {} chunks) in {:.1} s; received {}, dropped {} ({})",
        stats.written,
        stats.channels.len(),
        stats.path.display(),
        stats.bytes,
        stats.chunks,
        stats.duration.as_secs_f64(),
        stats.received,
        stats.dropped,
        stats.stop_reason,
    ));
    for c in &stats.channels {
        bus::cli::print_stderr(format_args!(
            "  {:>8}  {} [{}]",
            c.messages, c.topic, c.message_encoding
        ));
    }
    if stats.dropped > 0 {
        tracing::warn!(
            dropped = stats.dropped,
            "samples were dropped because the writer could not keep up (raise --queue, or use --compression lz4)"
        );
    }
    Ok(())
}

fn recover(args: RecoverArgs) -> Result<()> {
    let report = recorder::recover(
        &args.input,
        &args.output,
        &RecoverOptions {
            salvage_cut_chunk: args.salvage_cut_chunk,
            overwrite: args.force,
            compression: args.compression,
        },
    )?;
    eprintln!("{}: {report}", args.output.display());
    Ok(())
}

async fn replay(args: ReplayArgs, run_given: bool) -> Result<()> {
    let log = LogFile::open(&args.file)?;
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed must be a positive number, not {}", args.speed);
    }
    let options = ReplayOptions {
        pace: if args.fast {
            Pace::Fast
        } else {
            Pace::Speed(args.speed)
        },
        topics: args.topics.as_deref().map(keyexpr).transpose()?,
        run: run_given.then(|| args.zenoh.run.clone()),
        allow_truncated: args.allow_truncated,
    };
    log.require_finished(options.allow_truncated)?;
    let session = bus::open_session(&args.zenoh).await?;
    if !args.wait_alive.is_empty() {
        let run = match &options.run {
            Some(run) => run.clone(),
            None => {
                let recorded = log
                    .metadata_named(META_RECORDING)?
                    .and_then(|m| m.get("run").cloned())
                    .unwrap_or_else(|| "default".into());
                bus::RunName::new(&recorded)?
            }
        };
        let keys = bus::RunKeys::new(run)?;
        bus::wait_for_alive(
            &session,
            &keys,
            &args.wait_alive,
            Duration::from_secs_f64(args.wait_timeout),
        )
        .await?;
    }
    let bar = if args.no_progress {
        ProgressBar::hidden()
    } else {
        match log.message_count() {
            Some(n) => ProgressBar::new(n),
            None => ProgressBar::new_spinner(),
        }
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} messages ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress_bar = bar.clone();
    let report = recorder::replay(&session, &log, &options, &mut move |n| {
        progress_bar.set_position(n)
    })
    .await;
    bar.finish_and_clear();
    if let Err(e) = session.close().await {
        tracing::warn!(error = %e, "closing the Zenoh session");
    }
    let report = report?;
    eprintln!(
        "replayed {} messages on {} keys in {:.2} s",
        report.published,
        report.per_key.len(),
        report.duration.as_secs_f64()
    );
    for (key, n) in &report.per_key {
        eprintln!("  {n:>8}  {key}");
    }
    if report.filtered_out > 0 {
        eprintln!(
            "  ({} messages not selected by --topics)",
            report.filtered_out
        );
    }
    for s in &report.skipped {
        eprintln!(
            "  skipped {} [{}]: {}",
            s.topic, s.message_encoding, s.reason
        );
    }
    if let Some(cut) = &report.stopped_at_cut {
        eprintln!("  stopped at the cut: {cut}");
    }
    Ok(())
}

fn print_export(report: &ExportReport) {
    for c in &report.channels {
        match &c.path {
            Some(p) => eprintln!("  {:>8}  {} -> {}", c.messages, c.topic, p.display()),
            None => eprintln!("  {:>8}  {}", c.messages, c.topic),
        }
    }
    for s in &report.skipped {
        eprintln!(
            "  skipped {} [{}]: {}",
            s.topic, s.message_encoding, s.reason
        );
    }
    for r in &report.rejected {
        eprintln!(
            "  left out {} messages of {} that do not decode: {}",
            r.count, r.topic, r.first_reason
        );
    }
    if let Some(cut) = &report.stopped_at_cut {
        eprintln!("  stopped at the cut: {cut}");
    }
}

fn export(args: ExportArgs) -> Result<()> {
    let log = LogFile::open(&args.file)?;
    let report = match args.format {
        ExportFormat::Csv => export_csv(&log, &args.out, args.allow_truncated, args.force)?,
        ExportFormat::JsonMcap => {
            export_json_mcap(&log, &args.out, args.allow_truncated, args.force)?
        }
    };
    eprintln!(
        "exported {} channels of {} to {}",
        report.channels.len(),
        args.file.display(),
        args.out.display()
    );
    print_export(&report);
    Ok(())
}

fn info(args: InfoArgs) -> Result<()> {
    let log = LogFile::open(&args.file)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "file: {} ({} bytes)", args.file.display(), log.len())?;
    let damaged = recorder::damaged_chunks(&log)?;
    match (log.unfinished(), damaged.first()) {
        (None, None) => writeln!(out, "state: finished")?,
        (None, Some(first)) => writeln!(
            out,
            "state: DAMAGED ({} of its chunks fail their check, the first at byte {}: {}; \
             `recorder recover` keeps the intact ones)",
            damaged.len(),
            first.offset,
            first.reason
        )?,
        (Some(why), _) => writeln!(out, "state: UNFINISHED ({why})")?,
    }
    let counts = log
        .summary()
        .and_then(|s| s.stats.as_ref())
        .map(|s| s.channel_message_counts.clone());
    if let Some(stats) = log.summary().and_then(|s| s.stats.as_ref()) {
        writeln!(
            out,
            "messages: {} in {} chunks, {:.3} s from {} to {} (ns)",
            stats.message_count,
            stats.chunk_count,
            stats
                .message_end_time
                .saturating_sub(stats.message_start_time) as f64
                * 1e-9,
            stats.message_start_time,
            stats.message_end_time
        )?;
    }
    writeln!(out, "channels:")?;
    for c in log.channels()? {
        let RecordedChannel {
            id,
            topic,
            message_encoding,
            schema_name,
            ..
        } = &c;
        let n = counts
            .as_ref()
            .and_then(|m| m.get(id))
            .map_or("?".to_owned(), |n| n.to_string());
        writeln!(
            out,
            "  {id:>3}  {n:>8}  {topic}  [{message_encoding}{}]",
            schema_name
                .as_deref()
                .map(|s| format!(", schema {s}"))
                .unwrap_or_default()
        )?;
    }
    writeln!(out, "metadata:")?;
    for m in log.metadata()? {
        writeln!(out, "  {}", m.name)?;
        for (k, v) in &m.metadata {
            let v = if v.len() > 200 {
                let cut = (0..=200)
                    .rev()
                    .find(|&i| v.is_char_boundary(i))
                    .unwrap_or(0);
                format!("{}... ({} bytes)", &v[..cut], v.len())
            } else {
                v.clone()
            };
            writeln!(out, "    {k}: {v}")?;
        }
    }
    Ok(())
}
