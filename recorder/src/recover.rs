//! Recovery of truncated or damaged logs.
//!
//! The input is read record by record from the start (it needs no footer or
//! summary). Every chunk that is complete and whose CRC matches is
//! rewritten, message by message with its channel, schema, times and
//! sequence number, into a new, finished file; so are metadata records,
//! attachments and messages outside chunks. A damaged chunk in the middle is
//! skipped and reading goes on after it. Reading stops at the first record
//! that is cut (the file ends inside it) or whose framing is unreadable:
//! that is where the recorder died.
//!
//! The messages of the cut chunk cannot be verified (its CRC and length are
//! written only when it is closed); they are counted as lost, unless
//! [`RecoverOptions::salvage_cut_chunk`] asks to keep every record that
//! decodes completely from it. Since the recorder closes a chunk at least
//! every 100 ms, the cut chunk holds at most that much. The report says
//! what is known to be lost: the gaps in each channel's sequence numbers
//! (a damaged chunk's messages) and, for a cut file, the time from the last
//! kept message to the file's last write.

use crate::error::{RecorderError, Result};
use crate::read::LogFile;
use crate::record::{create_output, now_ns, write_options, Compression, PROFILE};
use mcap::read::ChannelAccumulator;
use mcap::records::{op, ChunkHeader, Metadata, Record};
use mcap::{McapError, MAGIC};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read};
use std::path::Path;

pub use runlog::layout::META_RECOVER;

/// How to recover.
#[derive(Debug, Clone, Default)]
pub struct RecoverOptions {
    /// Keep the records of the cut chunk that decode completely (they
    /// cannot be CRC-checked).
    pub salvage_cut_chunk: bool,
    /// Replace an existing output file.
    pub overwrite: bool,
    /// Chunk compression of the output.
    pub compression: Compression,
}

/// What recovery kept and lost.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecoverReport {
    /// Messages written to the output.
    pub kept: u64,
    /// Messages seen in cut or damaged chunks and not kept. A lower bound:
    /// a cut chunk may hold more than can be decoded from its first bytes.
    pub lost: u64,
    /// Complete, intact chunks rewritten.
    pub chunks: u64,
    /// Chunks skipped because their CRC or compression was damaged.
    pub damaged_chunks: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// Attachments copied.
    pub attachments: u64,
    /// Whether the input reached its data end record (it was not cut).
    pub reached_data_end: bool,
    /// Byte offset where the intact part of the input ends.
    pub intact_bytes: u64,
    /// Size of the input.
    pub input_bytes: u64,
    /// Why reading stopped before the data end, if it did.
    pub stopped_because: Option<String>,
    /// Messages known to be missing: gaps in a channel's sequence numbers
    /// (the recorder numbers each channel's messages 0, 1, 2, ...) between
    /// kept messages, e.g. a damaged chunk's.
    pub missing: Vec<Missing>,
    /// Receive time of the last kept message (ns since the Unix epoch).
    pub last_kept_ns: Option<u64>,
    /// When the input was last written (its modification time, ns since the
    /// Unix epoch): with a cut input, what was recorded after
    /// [`RecoverReport::last_kept_ns`] up to then is lost.
    pub input_written_ns: Option<u64>,
}

/// Messages of one channel known to be missing from its sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Missing {
    /// The channel's topic.
    pub topic: String,
    /// First missing sequence number.
    pub first: u32,
    /// Last missing sequence number.
    pub last: u32,
}

impl std::fmt::Display for Missing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = u64::from(self.last) - u64::from(self.first) + 1;
        if n == 1 {
            write!(f, "{} #{}", self.topic, self.first)
        } else {
            write!(f, "{} #{}..=#{} ({n})", self.topic, self.first, self.last)
        }
    }
}

impl std::fmt::Display for RecoverReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "kept {} messages ({} chunks, {} metadata records, {} attachments); {}{} messages seen and not kept",
            self.kept,
            self.chunks,
            self.metadata,
            self.attachments,
            if self.reached_data_end {
                ""
            } else {
                "at least "
            },
            self.lost,
        )?;
        if self.damaged_chunks > 0 {
            write!(f, "; skipped {} damaged chunks", self.damaged_chunks)?;
        }
        if !self.missing.is_empty() {
            let gaps: Vec<String> = self.missing.iter().map(ToString::to_string).collect();
            write!(f, "; missing from the sequence: {}", gaps.join(", "))?;
        }
        if !self.reached_data_end {
            match (self.last_kept_ns, self.input_written_ns) {
                (Some(kept), Some(written)) if written >= kept => write!(
                    f,
                    "; lost: whatever was recorded after the last kept message (at {kept} ns) \
                     up to the input's last write (at {written} ns, {:.0} ms later)",
                    (written - kept) as f64 * 1e-6
                )?,
                (Some(kept), _) => write!(
                    f,
                    "; lost: whatever was recorded after the last kept message (at {kept} ns)"
                )?,
                (None, _) => write!(f, "; no message could be kept")?,
            }
        }
        if let Some(why) = &self.stopped_because {
            write!(
                f,
                "; input intact up to byte {} of {} ({why})",
                self.intact_bytes, self.input_bytes
            )?;
        }
        Ok(())
    }
}

/// Bytes of a chunk header before the compression string.
const CHUNK_HEADER_FIXED: usize = 8 + 8 + 8 + 4 + 4;

enum Next {
    Record {
        opcode: u8,
        body: Vec<u8>,
    },
    /// The file ends inside a record; `body` is what there is of it.
    Cut {
        opcode: u8,
        body: Vec<u8>,
    },
    /// The file ends between records.
    End,
}

fn read_next(input: &mut impl Read, remaining: u64) -> std::io::Result<Next> {
    let mut head = [0u8; 9];
    let mut n = 0;
    while n < head.len() {
        match input.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    if n == 0 {
        return Ok(Next::End);
    }
    if n < head.len() {
        return Ok(Next::Cut {
            opcode: head[0],
            body: Vec::new(),
        });
    }
    let opcode = head[0];
    let mut len_bytes = [0u8; 8];
    len_bytes.copy_from_slice(&head[1..]);
    let len = u64::from_le_bytes(len_bytes);
    let available = remaining.saturating_sub(9);
    if len > available {
        let mut body = Vec::new();
        input.take(available).read_to_end(&mut body)?;
        return Ok(Next::Cut { opcode, body });
    }
    let mut body = vec![0u8; len as usize];
    input.read_exact(&mut body)?;
    Ok(Next::Record { opcode, body })
}

/// Parses the header of a chunk whose record is cut, so its first records
/// can be decoded.
fn cut_chunk_header(body: &[u8]) -> Option<(ChunkHeader, &[u8])> {
    let u64_at = |at: usize| -> Option<u64> {
        Some(u64::from_le_bytes(body.get(at..at + 8)?.try_into().ok()?))
    };
    let u32_at = |at: usize| -> Option<u32> {
        Some(u32::from_le_bytes(body.get(at..at + 4)?.try_into().ok()?))
    };
    let start = u64_at(0)?;
    let end = u64_at(8)?;
    let uncompressed_size = u64_at(16)?;
    let compression_len = u32_at(28)? as usize;
    let name_end = CHUNK_HEADER_FIXED.checked_add(compression_len)?;
    let compression = std::str::from_utf8(body.get(CHUNK_HEADER_FIXED..name_end)?).ok()?;
    let compressed_size = u64_at(name_end)?;
    let data = body.get(name_end + 8..)?;
    let data = &data[..data
        .len()
        .min(usize::try_from(compressed_size).unwrap_or(usize::MAX))];
    Some((
        ChunkHeader {
            message_start_time: start,
            message_end_time: end,
            uncompressed_size,
            // Zero: the CRC is unknown (or a placeholder) and not checked.
            uncompressed_crc: 0,
            compression: compression.to_owned(),
            compressed_size: data.len() as u64,
        },
        data,
    ))
}

struct Out {
    writer: mcap::Writer<BufWriter<File>>,
    channels: ChannelAccumulator<'static>,
    /// The sequence number expected next, per channel id.
    next_sequence: BTreeMap<u16, u32>,
}

impl Out {
    /// Applies one record from inside or outside a chunk.
    fn apply(&mut self, record: Record<'_>, report: &mut RecoverReport) -> Result<()> {
        match record {
            Record::Schema { header, data } => {
                let data = std::borrow::Cow::Owned(data.into_owned());
                if let Err(e) = self.channels.add_schema(header, data) {
                    tracing::warn!(error = %e, "skipping a conflicting schema");
                }
            }
            Record::Channel(channel) => {
                if let Err(e) = self.channels.add_channel(channel) {
                    tracing::warn!(error = %e, "skipping a channel");
                }
            }
            Record::Message { header, data } => match self.channels.get(header.channel_id) {
                Some(channel) => {
                    let expected = self
                        .next_sequence
                        .insert(header.channel_id, header.sequence.wrapping_add(1))
                        .unwrap_or(0);
                    if header.sequence > expected {
                        report.missing.push(Missing {
                            topic: channel.topic.clone(),
                            first: expected,
                            last: header.sequence - 1,
                        });
                    }
                    report.last_kept_ns = report.last_kept_ns.max(Some(header.log_time));
                    self.writer
                        .write(&mcap::Message {
                            channel,
                            sequence: header.sequence,
                            log_time: header.log_time,
                            publish_time: header.publish_time,
                            data,
                        })
                        .map_err(RecorderError::mcap("writing a recovered message"))?;
                    report.kept += 1;
                }
                None => {
                    tracing::warn!(
                        channel = header.channel_id,
                        "message of an unknown channel (its definition was lost)"
                    );
                    report.lost += 1;
                }
            },
            Record::Metadata(m) => {
                self.writer
                    .write_metadata(&m)
                    .map_err(RecorderError::mcap("writing recovered metadata"))?;
                report.metadata += 1;
            }
            Record::Attachment { header, data, .. } => {
                self.writer
                    .attach(&mcap::Attachment {
                        log_time: header.log_time,
                        create_time: header.create_time,
                        name: header.name,
                        media_type: header.media_type,
                        data,
                    })
                    .map_err(RecorderError::mcap("writing a recovered attachment"))?;
                report.attachments += 1;
            }
            _ => {}
        }
        Ok(())
    }
}

/// Decodes the records of a chunk; `Err` holds how many messages were
/// seen before the damage.
fn chunk_records(
    header: ChunkHeader,
    data: &[u8],
    limit: usize,
) -> std::result::Result<Vec<Record<'static>>, (u64, McapError)> {
    let reader = runlog::record::chunk_records(&header, data, limit);
    let mut records = Vec::new();
    let mut messages = 0;
    for record in reader {
        match record {
            Ok(r) => {
                if matches!(r, Record::Message { .. }) {
                    messages += 1;
                }
                records.push(r.into_owned());
            }
            Err(e) => return Err((messages, e)),
        }
    }
    Ok(records)
}

/// A chunk of a finished file that fails its check.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DamagedChunk {
    /// Where the chunk starts in the file.
    pub offset: u64,
    /// What is wrong (CRC, compression, framing).
    pub reason: String,
}

/// Checks every chunk of a finished file (`log` with a summary) by
/// decoding it, CRC included: a file with a flipped byte in a chunk is
/// not intact even though its footer and summary are. Empty for a file
/// without a summary (nothing to check it against: see
/// [`LogFile::unfinished`]).
pub fn damaged_chunks(log: &LogFile) -> Result<Vec<DamagedChunk>> {
    let Some(summary) = log.summary() else {
        return Ok(Vec::new());
    };
    let bytes = std::fs::read(log.path()).map_err(RecorderError::io("reading", log.path()))?;
    let mut damaged = Vec::new();
    for index in &summary.chunk_indexes {
        let failed = match summary.stream_chunk(&bytes, index) {
            Ok(messages) => messages.filter_map(std::result::Result::err).next(),
            Err(e) => Some(e),
        };
        if let Some(e) = failed {
            damaged.push(DamagedChunk {
                offset: index.chunk_start_offset,
                reason: e.to_string(),
            });
        }
    }
    Ok(damaged)
}

/// Rewrites every intact message of `input` into a finished file `output`.
pub fn recover(input: &Path, output: &Path, options: &RecoverOptions) -> Result<RecoverReport> {
    let log = LogFile::open(input)?;
    let len = log.len();
    let limit = runlog::record::record_length_limit(len);
    let file = File::open(input).map_err(RecorderError::io("opening", input))?;
    let mut reader = BufReader::with_capacity(1 << 20, file);
    let mut magic = [0u8; 8];
    reader
        .read_exact(&mut magic)
        .map_err(RecorderError::io("reading", input))?;
    if magic != MAGIC {
        return Err(RecorderError::NotMcap {
            path: input.to_owned(),
            found: magic.to_vec(),
        });
    }
    let input_written_ns = std::fs::metadata(input)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .and_then(|d| u64::try_from(d.as_nanos()).ok());
    let mut report = RecoverReport {
        input_bytes: len,
        input_written_ns,
        ..RecoverReport::default()
    };
    let mut offset = MAGIC.len() as u64;
    let mut out: Option<Out> = None;
    let make_out = |profile: &str| -> Result<Out> {
        let file = create_output(output, options.overwrite)?;
        let writer = write_options(
            options.compression,
            crate::record::DEFAULT_CHUNK_SIZE_BYTES,
            concat!("pilco-recorder/", env!("CARGO_PKG_VERSION"), " recover"),
        )
        .profile(profile)
        .create(BufWriter::new(file))
        .map_err(RecorderError::mcap("starting the recovered file"))?;
        Ok(Out {
            writer,
            channels: ChannelAccumulator::default(),
            next_sequence: BTreeMap::new(),
        })
    };
    loop {
        let next =
            read_next(&mut reader, len - offset).map_err(RecorderError::io("reading", input))?;
        let (opcode, body) = match next {
            Next::End => {
                report.stopped_because = Some("the file ends before its data end record".into());
                break;
            }
            Next::Cut { opcode, body } => {
                report.stopped_because = Some(format!(
                    "cut inside a record (opcode {opcode:#04x}) that starts at byte {offset}"
                ));
                let target = match &mut out {
                    Some(o) => o,
                    None => out.insert(make_out(PROFILE)?),
                };
                if opcode == op::CHUNK {
                    salvage(target, &body, options.salvage_cut_chunk, limit, &mut report)?;
                } else if opcode == op::MESSAGE {
                    report.lost += 1;
                }
                break;
            }
            Next::Record { opcode, body } => (opcode, body),
        };
        let record_len = 9 + body.len() as u64;
        if opcode == op::DATA_END || opcode == op::FOOTER {
            report.reached_data_end = true;
            report.intact_bytes = offset + record_len;
            break;
        }
        let record = match runlog::record::parse_record(opcode, &body) {
            Ok(r) => r,
            Err(e) => {
                report.stopped_because = Some(format!(
                    "unreadable record (opcode {opcode:#04x}) at byte {offset}: {e}"
                ));
                break;
            }
        };
        if let Record::Header(h) = &record {
            if out.is_none() {
                out = Some(make_out(if h.profile.is_empty() {
                    PROFILE
                } else {
                    &h.profile
                })?);
            }
            offset += record_len;
            report.intact_bytes = offset;
            continue;
        }
        let target = match &mut out {
            Some(o) => o,
            None => out.insert(make_out(PROFILE)?),
        };
        match record {
            Record::Chunk { header, data } => match chunk_records(header, &data, limit) {
                Ok(records) => {
                    for r in records {
                        target.apply(r, &mut report)?;
                    }
                    report.chunks += 1;
                }
                Err((seen, e)) => {
                    tracing::warn!(offset, error = %e, "skipping a damaged chunk");
                    report.damaged_chunks += 1;
                    report.lost += seen;
                }
            },
            other => target.apply(other, &mut report)?,
        }
        offset += record_len;
        report.intact_bytes = offset;
    }
    let mut out = match out {
        Some(o) => o,
        None => make_out(PROFILE)?,
    };
    let mut meta = BTreeMap::new();
    meta.insert("source".into(), input.display().to_string());
    meta.insert("kept".into(), report.kept.to_string());
    meta.insert("lost_at_least".into(), report.lost.to_string());
    meta.insert("intact_bytes".into(), report.intact_bytes.to_string());
    meta.insert("input_bytes".into(), report.input_bytes.to_string());
    meta.insert("recovered_unix_ns".into(), now_ns().to_string());
    if let Some(why) = &report.stopped_because {
        meta.insert("stopped_because".into(), why.clone());
    }
    if !report.missing.is_empty() {
        let gaps: Vec<String> = report.missing.iter().map(ToString::to_string).collect();
        meta.insert("missing".into(), gaps.join(", "));
    }
    if let Some(ns) = report.last_kept_ns {
        meta.insert("last_kept_ns".into(), ns.to_string());
    }
    out.writer
        .write_metadata(&Metadata {
            name: META_RECOVER.into(),
            metadata: meta,
        })
        .map_err(RecorderError::mcap("writing the recover metadata"))?;
    out.writer
        .finish()
        .map_err(RecorderError::mcap("finishing the recovered file"))?;
    let mut inner = out.writer.into_inner();
    std::io::Write::flush(&mut inner).map_err(RecorderError::io("flushing", output))?;
    Ok(report)
}

/// Counts (and with `keep`, writes) the records decodable from a cut chunk.
fn salvage(
    out: &mut Out,
    body: &[u8],
    keep: bool,
    limit: usize,
    report: &mut RecoverReport,
) -> Result<()> {
    let Some((header, data)) = cut_chunk_header(body) else {
        return Ok(());
    };
    let reader = runlog::record::chunk_records(&header, data, limit);
    for record in reader {
        let Ok(record) = record else { break };
        if keep {
            out.apply(record, report)?;
        } else if matches!(record, Record::Message { .. }) {
            report.lost += 1;
        }
    }
    Ok(())
}
