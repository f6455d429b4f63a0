//! Replay: republishes a log to Zenoh with its original timing and encodings.
//!
//! Messages are published in file order, each at its original receive time
//! (`log_time`) relative to the first, divided by the speed factor, or as
//! fast as Zenoh takes them. Payloads and encodings are the recorded ones
//! byte for byte; delete samples are replayed as deletes. Every publisher is
//! reliable and blocking (nothing is dropped on the way out), with the
//! priority and express flag of the bus type where the channel holds one.
//! With a new run name, `pilco/<old run>/...` becomes `pilco/<new run>/...`.
//!
//! A channel that cannot be published (a foreign encoding without
//! `zenoh.encoding` metadata, a topic that is not a key expression) is
//! skipped with a warning; the others are replayed.

use crate::channel::RecordedChannel;
use crate::error::{RecorderError, Result};
use crate::read::{LogFile, LoggedMessage};
use bus::RunName;
use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Session;

/// How fast to replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Original timing divided by this factor (1.0 = real time).
    Speed(f64),
    /// No waiting between messages.
    Fast,
}

/// What to replay.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Timing.
    pub pace: Pace,
    /// Only channels whose (original) topic intersects this key expression.
    pub topics: Option<KeyExpr<'static>>,
    /// Replay into this run namespace instead of the recorded one.
    pub run: Option<RunName>,
    /// Replay an unfinished file up to its cut instead of refusing it.
    pub allow_truncated: bool,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            pace: Pace::Speed(1.0),
            topics: None,
            run: None,
            allow_truncated: false,
        }
    }
}

/// A channel that was not replayed or exported, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedChannel {
    /// Its topic.
    pub topic: String,
    /// Its message encoding.
    pub message_encoding: String,
    /// Why.
    pub reason: String,
}

/// What a replay did.
#[derive(Debug, Clone, Default)]
pub struct ReplayReport {
    /// Messages published.
    pub published: u64,
    /// Messages published per target key.
    pub per_key: BTreeMap<String, u64>,
    /// Messages not selected by `topics`.
    pub filtered_out: u64,
    /// Messages of skipped channels.
    pub skipped_messages: u64,
    /// Channels that could not be replayed.
    pub skipped: Vec<SkippedChannel>,
    /// Wall time of the replay.
    pub duration: Duration,
    /// For an unfinished file: where reading stopped.
    pub stopped_at_cut: Option<String>,
}

/// `pilco/<old>/rest` → `pilco/<new>/rest`; other topics are unchanged.
pub fn remap_run(topic: &str, run: &RunName) -> String {
    let mut parts = topic.splitn(3, '/');
    match (parts.next(), parts.next(), parts.next()) {
        (Some(root), Some(_old), Some(rest)) if root == bus::keys::ROOT => {
            format!("{root}/{run}/{rest}")
        }
        _ => topic.to_owned(),
    }
}

enum Plan {
    Skip,
    Filtered,
    Publish {
        key: String,
        encoding: Encoding,
        delete: bool,
    },
}

fn plan_channel(
    channel: &RecordedChannel,
    options: &ReplayOptions,
) -> std::result::Result<Plan, String> {
    let source = KeyExpr::try_from(channel.topic.clone())
        .map_err(|e| format!("topic is not a Zenoh key expression: {e}"))?;
    if let Some(filter) = &options.topics {
        if !filter.intersects(&source) {
            return Ok(Plan::Filtered);
        }
    }
    let encoding = Encoding::from(channel.encoding()?);
    let key = match &options.run {
        Some(run) => {
            let key = remap_run(&channel.topic, run);
            if key == channel.topic && !channel.topic.starts_with("pilco/") {
                tracing::warn!(topic = %channel.topic, "not under pilco/<run>/: replayed unchanged");
            }
            key
        }
        None => channel.topic.clone(),
    };
    KeyExpr::try_from(key.clone()).map_err(|e| format!("target key `{key}` is invalid: {e}"))?;
    Ok(Plan::Publish {
        key,
        encoding,
        delete: channel.is_delete,
    })
}

/// Republishes `log` on `session`. `on_progress` is called after every
/// message with the number handled so far (published, filtered or skipped).
pub async fn replay(
    session: &Session,
    log: &LogFile,
    options: &ReplayOptions,
    on_progress: &mut (dyn FnMut(u64) + Send),
) -> Result<ReplayReport> {
    log.require_finished(options.allow_truncated)?;
    let unfinished = log.unfinished().is_some();
    let events = log.messages()?;
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Result<LoggedMessage>>(1024);
    let reader = tokio::task::spawn_blocking(move || {
        for item in events {
            let stop = item.is_err();
            if tx.blocking_send(item).is_err() || stop {
                break;
            }
        }
    });

    let mut report = ReplayReport::default();
    let mut plans: HashMap<u16, Plan> = HashMap::new();
    let mut publishers: HashMap<String, Publisher<'static>> = HashMap::new();
    let mut handled = 0u64;
    let mut clock: Option<(Instant, u64)> = None;
    let started = Instant::now();
    while let Some(item) = rx.recv().await {
        let message = match item {
            Ok(m) => m,
            Err(e) if unfinished => {
                tracing::warn!(error = %e, "stopping at the cut");
                report.stopped_at_cut = Some(e.to_string());
                break;
            }
            Err(e) => return Err(e),
        };
        handled += 1;
        let plan = plans.entry(message.channel.id).or_insert_with(|| {
            let channel = RecordedChannel::from_mcap(&message.channel);
            match plan_channel(&channel, options) {
                Ok(p) => p,
                Err(reason) => {
                    tracing::warn!(topic = %channel.topic, encoding = %channel.message_encoding, "skipping channel: {reason}");
                    report.skipped.push(SkippedChannel {
                        topic: channel.topic.clone(),
                        message_encoding: channel.message_encoding.clone(),
                        reason,
                    });
                    Plan::Skip
                }
            }
        });
        let (key, encoding, delete) = match plan {
            Plan::Skip => {
                report.skipped_messages += 1;
                on_progress(handled);
                continue;
            }
            Plan::Filtered => {
                report.filtered_out += 1;
                on_progress(handled);
                continue;
            }
            Plan::Publish {
                key,
                encoding,
                delete,
            } => (key, encoding, *delete),
        };
        if !publishers.contains_key(key) {
            let qos = crate::types::KnownType::from_encoding(encoding).map(|(t, _)| t.qos());
            let publisher = session
                .declare_publisher(key.clone())
                .congestion_control(CongestionControl::Block)
                .priority(qos.map_or(Priority::Data, |q| q.priority))
                .express(qos.is_some_and(|q| q.express))
                .await
                .map_err(|source| RecorderError::Zenoh {
                    context: format!("declaring a publisher on `{key}`"),
                    source,
                })?;
            publishers.insert(key.clone(), publisher);
        }
        if let Pace::Speed(speed) = options.pace {
            let (start, t0) = *clock.get_or_insert((Instant::now(), message.log_time));
            let offset_ns = message.log_time.saturating_sub(t0) as f64 / speed;
            let due = start + Duration::from_nanos(offset_ns as u64);
            tokio::time::sleep_until(due.into()).await;
        }
        let Some(publisher) = publishers.get(key) else {
            continue;
        };
        let sent = if delete {
            publisher.delete().await
        } else {
            publisher.put(message.data).encoding(encoding.clone()).await
        };
        sent.map_err(|source| RecorderError::Zenoh {
            context: format!("publishing on `{key}`"),
            source,
        })?;
        report.published += 1;
        *report.per_key.entry(key.clone()).or_default() += 1;
        on_progress(handled);
    }
    drop(rx);
    let _ = reader.await;
    report.duration = started.elapsed();
    if report.published == 0 && report.skipped_messages > 0 {
        return Err(RecorderError::NothingToDo {
            what: "replay",
            path: log.path().to_owned(),
            reason: format!(
                "every channel was skipped: {}",
                report
                    .skipped
                    .iter()
                    .map(|s| format!("{} ({})", s.topic, s.reason))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remaps_the_run_chunk_only() {
        let run = RunName::new("new").unwrap();
        assert_eq!(remap_run("pilco/old/state", &run), "pilco/new/state");
        assert_eq!(
            remap_run("pilco/old/status/learner", &run),
            "pilco/new/status/learner"
        );
        assert_eq!(remap_run("other/old/state", &run), "other/old/state");
        assert_eq!(remap_run("pilco/old", &run), "pilco/old");
    }
}
