//! Reading logs: checks, summary, metadata and a streaming message iterator.
//!
//! [`LogFile::open`] tells an empty file, a file that is not MCAP and an
//! unfinished (truncated, or still being written) file apart before anything
//! is read. [`LogFile::events`] streams the data section in file order with
//! bounded memory (one chunk at a time), linking every message to its
//! channel; it stops at the data end record, or with
//! [`LogError::Damaged`] where a cut or damaged file cannot be read on.

use crate::channel::RecordedChannel;
use crate::error::{LogError, Result};
use bus::{AnyMessage, KnownType};
use mcap::read::ChannelAccumulator;
use mcap::records::{Metadata, Record};
use mcap::sans_io::{
    LinearReadEvent, LinearReader, LinearReaderOptions, SummaryReadEvent, SummaryReader,
    SummaryReaderOptions,
};
use mcap::{McapError, Summary, MAGIC};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A log file that has been checked to be MCAP.
#[derive(Debug)]
pub struct LogFile {
    path: PathBuf,
    len: u64,
    summary: Option<Summary>,
    unfinished: Option<String>,
}

/// One message of a log.
#[derive(Debug, Clone)]
pub struct LoggedMessage {
    /// Its channel.
    pub channel: Arc<mcap::Channel<'static>>,
    /// Per-channel sequence number.
    pub sequence: u32,
    /// Receive time, ns since the UNIX epoch.
    pub log_time: u64,
    /// Zenoh timestamp (or receive time), ns since the UNIX epoch.
    pub publish_time: u64,
    /// The payload as received.
    pub data: Vec<u8>,
}

/// An item of the data section.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum LogEvent {
    /// A message.
    Message(LoggedMessage),
    /// A metadata record.
    Metadata(Metadata),
}

impl LogFile {
    /// Opens `path`, checking that it is a non-empty MCAP file, and reads
    /// its summary if it is finished.
    pub fn open(path: &Path) -> Result<Self> {
        let mut file = File::open(path).map_err(LogError::io("opening", path))?;
        let len = file
            .metadata()
            .map_err(LogError::io("reading the size of", path))?
            .len();
        if len == 0 {
            return Err(LogError::EmptyFile {
                path: path.to_owned(),
            });
        }
        let mut head = [0u8; 8];
        let n = read_up_to(&mut file, &mut head).map_err(LogError::io("reading", path))?;
        if n < MAGIC.len() {
            return Err(if MAGIC.starts_with(&head[..n]) {
                LogError::Unfinished {
                    path: path.to_owned(),
                    detail: format!("only {n} bytes, cut inside the magic"),
                }
            } else {
                LogError::NotMcap {
                    path: path.to_owned(),
                    found: head[..n].to_vec(),
                }
            });
        }
        if head != MAGIC {
            return Err(LogError::NotMcap {
                path: path.to_owned(),
                found: head.to_vec(),
            });
        }
        let mut tail = [0u8; 8];
        let ends_with_magic = len >= 16
            && file.seek(SeekFrom::End(-8)).is_ok()
            && read_up_to(&mut file, &mut tail).is_ok_and(|n| n == 8)
            && tail == MAGIC;
        let (summary, unfinished) = if !ends_with_magic {
            (
                None,
                Some("no end magic: the recorder was killed, or the file is cut or still being written".to_owned()),
            )
        } else {
            match read_summary(&mut file, len) {
                Ok(summary) => (summary, None),
                Err(e) => (None, Some(format!("unreadable footer or summary: {e}"))),
            }
        };
        Ok(LogFile {
            path: path.to_owned(),
            len,
            summary,
            unfinished,
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file's size in bytes.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether the file holds nothing (never: [`LogFile::open`] refuses empty files).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The summary, for a finished file that has one.
    pub fn summary(&self) -> Option<&Summary> {
        self.summary.as_ref()
    }

    /// `None` for a finished file; otherwise what is missing.
    pub fn unfinished(&self) -> Option<&str> {
        self.unfinished.as_deref()
    }

    /// Fails with [`LogError::Unfinished`] unless the file is finished
    /// or `allow_truncated`; logs a warning in the latter case.
    pub fn require_finished(&self, allow_truncated: bool) -> Result<()> {
        match &self.unfinished {
            None => Ok(()),
            Some(detail) if allow_truncated => {
                tracing::warn!(path = %self.path.display(), "{detail}; using every intact message");
                Ok(())
            }
            Some(detail) => Err(LogError::Unfinished {
                path: self.path.clone(),
                detail: detail.clone(),
            }),
        }
    }

    /// Total message count from the summary, if known.
    pub fn message_count(&self) -> Option<u64> {
        self.summary
            .as_ref()?
            .stats
            .as_ref()
            .map(|s| s.message_count)
    }

    /// The channels, from the summary, or by reading the whole file when it
    /// has none.
    pub fn channels(&self) -> Result<Vec<RecordedChannel>> {
        let mut channels: Vec<RecordedChannel> = match &self.summary {
            Some(s) if !s.channels.is_empty() => s
                .channels
                .values()
                .map(|c| RecordedChannel::from_mcap(c))
                .collect(),
            _ => {
                let mut seen = BTreeMap::new();
                for event in self.events()? {
                    match event {
                        Ok(LogEvent::Message(m)) => {
                            seen.entry(m.channel.id)
                                .or_insert_with(|| RecordedChannel::from_mcap(&m.channel));
                        }
                        Ok(_) => {}
                        Err(e) if self.unfinished.is_some() => {
                            tracing::debug!(error = %e, "end of the intact part");
                            break;
                        }
                        Err(e) => return Err(e),
                    }
                }
                seen.into_values().collect()
            }
        };
        channels.sort_by_key(|c| c.id);
        Ok(channels)
    }

    /// Every metadata record: through the summary's index, or by reading
    /// the data section when there is none.
    pub fn metadata(&self) -> Result<Vec<Metadata>> {
        if let Some(summary) = &self.summary {
            if !summary.metadata_indexes.is_empty() {
                let mut file =
                    File::open(&self.path).map_err(LogError::io("opening", &self.path))?;
                let mut out = Vec::new();
                for index in &summary.metadata_indexes {
                    if index.length > self.len {
                        return Err(LogError::Damaged {
                            path: self.path.clone(),
                            offset: index.offset,
                            source: McapError::BadIndex,
                        });
                    }
                    let mut buf = vec![0u8; index.length as usize];
                    file.seek(SeekFrom::Start(index.offset))
                        .and_then(|_| file.read_exact(&mut buf))
                        .map_err(LogError::io("reading metadata from", &self.path))?;
                    if buf.len() < 9 {
                        continue;
                    }
                    match crate::record::parse_record(buf[0], &buf[9..]) {
                        Ok(Record::Metadata(m)) => out.push(m),
                        Ok(_) | Err(_) => {
                            return Err(LogError::Damaged {
                                path: self.path.clone(),
                                offset: index.offset,
                                source: McapError::BadIndex,
                            })
                        }
                    }
                }
                return Ok(out);
            }
        }
        let mut out = Vec::new();
        for event in self.events()? {
            match event {
                Ok(LogEvent::Metadata(m)) => out.push(m),
                Ok(_) => {}
                Err(_) if self.unfinished.is_some() => break,
                Err(e) => return Err(e),
            }
        }
        Ok(out)
    }

    /// The metadata record named `name`, if any.
    pub fn metadata_named(&self, name: &str) -> Result<Option<BTreeMap<String, String>>> {
        Ok(self
            .metadata()?
            .into_iter()
            .find(|m| m.name == name)
            .map(|m| m.metadata))
    }

    /// Streams the data section in file order.
    pub fn events(&self) -> Result<Events> {
        let file = File::open(&self.path).map_err(LogError::io("opening", &self.path))?;
        let limit = crate::record::record_length_limit(self.len);
        Ok(Events {
            file,
            path: self.path.clone(),
            // Chunks come whole and are read by `record::chunk_records`
            // after `record::check_chunk_records` (the linear reader's own
            // descent into a chunk underflows on a record running past it).
            reader: LinearReader::new_with_options(
                LinearReaderOptions::default()
                    .with_skip_end_magic(true)
                    .with_emit_chunks(true)
                    .with_record_length_limit(limit),
            ),
            limit,
            chunk: None,
            channels: ChannelAccumulator::default(),
            offset: 0,
            done: false,
        })
    }

    /// Every message of the file (stopping with an error at damage).
    pub fn messages(&self) -> Result<impl Iterator<Item = Result<LoggedMessage>>> {
        Ok(self.events()?.filter_map(|e| match e {
            Ok(LogEvent::Message(m)) => Some(Ok(m)),
            Ok(_) => None,
            Err(e) => Some(Err(e)),
        }))
    }

    /// Every valid message of type `M` on channels whose topic ends with
    /// `suffix` (e.g. `/rollout`; empty for all), in file order, with its
    /// topic, skipping the `rejected/` topics. Messages that do not decode or
    /// validate are logged and skipped, as a live subscriber would; an unfinished file is read up
    /// to its cut. This is what the learner's offline mode reads.
    pub fn read_typed<M: bus::Message>(&self, suffix: &str) -> Result<Vec<(String, M)>> {
        let Some(wanted) = KnownType::from_type_name(M::TYPE_NAME) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        let mut decodable: BTreeMap<u16, Option<String>> = BTreeMap::new();
        for message in self.messages()? {
            let message = match message {
                Ok(m) => m,
                Err(e) if self.unfinished.is_some() => {
                    tracing::warn!(error = %e, "stopping at the cut");
                    break;
                }
                Err(e) => return Err(e),
            };
            let encoding = decodable
                .entry(message.channel.id)
                .or_insert_with(|| {
                    let ch = RecordedChannel::from_mcap(&message.channel);
                    match ch.decodable() {
                        // Samples that failed the sender check when recorded
                        // (`pilco/<run>/rejected/...`) are never the run's.
                        Some((t, e))
                            if t == wanted
                                && ch.topic.ends_with(suffix)
                                && !bus::keys::is_rejected_topic(&ch.topic) =>
                        {
                            Some(e)
                        }
                        _ => None,
                    }
                })
                .clone();
            let Some(encoding) = encoding else { continue };
            match bus::decode_parts::<M>(
                &message.channel.topic,
                &encoding,
                &message.data,
                &bus::Dims::ANY,
            ) {
                Ok(m) => out.push((message.channel.topic.clone(), m)),
                Err(e) => bus::log_rejected(&e),
            }
        }
        Ok(out)
    }

    /// Decodes a message of a channel holding a known type.
    pub fn decode(
        message: &LoggedMessage,
    ) -> Option<std::result::Result<AnyMessage, bus::DecodeError>> {
        Self::decode_checked(message, &bus::Dims::ANY)
    }

    /// [`LogFile::decode`], validating against `dims` exactly as a live
    /// subscriber does (a 3-entry state of a 2-D plant is rejected).
    pub fn decode_checked(
        message: &LoggedMessage,
        dims: &bus::Dims,
    ) -> Option<std::result::Result<AnyMessage, bus::DecodeError>> {
        let ch = RecordedChannel::from_mcap(&message.channel);
        let (t, encoding) = ch.decodable()?;
        Some(t.decode_checked(&message.channel.topic, &encoding, &message.data, dims))
    }
}

fn read_up_to(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn read_summary(file: &mut File, len: u64) -> std::result::Result<Option<Summary>, McapError> {
    crate::record::check_summary_lengths(file, len)?;
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(len)
            .with_record_length_limit(crate::record::record_length_limit(len)),
    );
    while let Some(event) = reader.next_event() {
        match event? {
            SummaryReadEvent::ReadRequest(n) => {
                let read = file.read(reader.insert(n))?;
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to)?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}

/// Streaming iterator over the data section; see [`LogFile::events`].
pub struct Events {
    file: File,
    path: PathBuf,
    reader: LinearReader,
    /// The record length limit (see [`crate::record::record_length_limit`]).
    limit: usize,
    /// The records of the chunk being read.
    chunk: Option<crate::record::ChunkRecords>,
    channels: ChannelAccumulator<'static>,
    offset: u64,
    done: bool,
}

impl std::fmt::Debug for Events {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Events")
            .field("path", &self.path)
            .field("offset", &self.offset)
            .finish_non_exhaustive()
    }
}

impl Events {
    fn damaged(&mut self, source: McapError) -> Option<Result<LogEvent>> {
        self.done = true;
        Some(Err(LogError::Damaged {
            path: self.path.clone(),
            offset: self.offset,
            source,
        }))
    }
}

/// What one record of the data section (or of a chunk) gives the stream:
/// an event, nothing (a schema, a channel, an index...) or the damage.
fn on_record(
    channels: &mut ChannelAccumulator<'static>,
    record: Record<'_>,
) -> std::result::Result<Option<LogEvent>, McapError> {
    match record {
        Record::Schema { header, data } => {
            let data = std::borrow::Cow::Owned(data.into_owned());
            channels.add_schema(header, data)?;
        }
        Record::Channel(channel) => channels.add_channel(channel)?,
        Record::Message { header, data } => {
            let Some(channel) = channels.get(header.channel_id) else {
                return Err(McapError::UnknownChannel(
                    header.sequence,
                    header.channel_id,
                ));
            };
            return Ok(Some(LogEvent::Message(LoggedMessage {
                channel,
                sequence: header.sequence,
                log_time: header.log_time,
                publish_time: header.publish_time,
                data: data.into_owned(),
            })));
        }
        Record::Metadata(m) => return Ok(Some(LogEvent::Metadata(m))),
        _ => {}
    }
    Ok(None)
}

impl Iterator for Events {
    type Item = Result<LogEvent>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            if let Some(chunk) = &mut self.chunk {
                match chunk.next() {
                    None => self.chunk = None,
                    Some(Err(e)) => return self.damaged(e),
                    Some(Ok(record)) => match on_record(&mut self.channels, record) {
                        Ok(Some(event)) => return Some(Ok(event)),
                        Ok(None) => {}
                        Err(e) => return self.damaged(e),
                    },
                }
                continue;
            }
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return None;
                }
                Some(Err(e)) => return self.damaged(e),
                Some(Ok(event)) => event,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need);
                    let read = loop {
                        match self.file.read(buf) {
                            Ok(n) => break Ok(n),
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(e) => break Err(e),
                        }
                    };
                    match read {
                        Ok(n) => {
                            self.offset += n as u64;
                            self.reader.notify_read(n);
                        }
                        Err(e) => return self.damaged(McapError::Io(e)),
                    }
                }
                LinearReadEvent::Record { opcode, data } => {
                    if opcode == mcap::records::op::DATA_END {
                        self.done = true;
                        return None;
                    }
                    let record = match crate::record::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => return self.damaged(e),
                    };
                    let outcome = match record {
                        Record::Chunk { header, data } => {
                            match crate::record::check_chunk_records(&header, &data) {
                                Ok(()) => {
                                    self.chunk = Some(crate::record::chunk_records(
                                        &header, &data, self.limit,
                                    ));
                                    Ok(None)
                                }
                                Err(e) => Err(e),
                            }
                        }
                        other => on_record(&mut self.channels, other),
                    };
                    match outcome {
                        Ok(Some(event)) => return Some(Ok(event)),
                        Ok(None) => {}
                        Err(e) => return self.damaged(e),
                    }
                }
            }
        }
    }
}
