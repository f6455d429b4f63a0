//! Export: CSV per channel, and a JSON-encoded MCAP that Foxglove opens.
//!
//! # CSV
//!
//! One file per channel in the output directory, named after the topic with
//! `/` replaced by `.` (`pilco.valve-1.state.csv`; `-<channel id>` is added
//! when two channels share a topic). Columns: `log_time_ns`,
//! `publish_time_ns`, `sequence`, then the message flattened in field
//! declaration order: a scalar field is one column (`episode`), a vector one
//! column per element (`x0`, `x1`, ...), a matrix one per element
//! (`states0_0`, `states0_1`, ...), a nested struct or enum variant joins
//! names with `.` (`controller.linear.w0_0`). Vectors get as many columns as
//! the longest one on the channel; shorter rows leave the rest empty, as do
//! absent options. Unit enum variants are their name (`random`). A value
//! whose shape changes between rows in a way that has no common columns is
//! written as compact JSON in one cell.
//!
//! Known message types are decoded (bincode or JSON) and validated as a
//! receiver would; messages that fail are counted and skipped. JSON channels
//! without a known type are flattened the same way (keys sorted). Raw
//! channels and delete samples are skipped with a warning.
//!
//! # JSON MCAP
//!
//! Every decodable channel becomes a channel with `message_encoding` `json`
//! and its `pilco.<Type>.v1` schema (encoding `jsonschema`); JSON channels
//! without a known type are copied without a schema. Times and sequence
//! numbers are kept; the metadata records are copied.

use crate::channel::RecordedChannel;
use crate::error::{RecorderError, Result};
use crate::read::{LogEvent, LogFile, LoggedMessage};
use crate::record::{create_output, write_options, Compression};
use crate::replay::SkippedChannel;
use crate::types::{shape, AnyMessage, Container, KnownType, Shape, Ty, Variant, SCHEMA_ENCODING};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Output format of `export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// One CSV file per channel in a directory.
    Csv,
    /// One MCAP file with JSON messages and JSON Schemas (for Foxglove).
    JsonMcap,
}

/// One exported channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportedChannel {
    /// Its topic.
    pub topic: String,
    /// The CSV file (CSV export only).
    pub path: Option<PathBuf>,
    /// Rows or messages written.
    pub messages: u64,
    /// Column names (CSV export only).
    pub columns: Vec<String>,
}

/// Messages of a channel that did not decode or validate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejected {
    /// The channel's topic.
    pub topic: String,
    /// How many.
    pub count: u64,
    /// The first reason.
    pub first_reason: String,
}

/// What an export did.
#[derive(Debug, Clone, Default)]
pub struct ExportReport {
    /// Exported channels, in channel id order.
    pub channels: Vec<ExportedChannel>,
    /// Channels left out and why.
    pub skipped: Vec<SkippedChannel>,
    /// Messages left out because they did not decode.
    pub rejected: Vec<Rejected>,
    /// Metadata records copied (JSON MCAP only).
    pub metadata: u64,
    /// For an unfinished file: where reading stopped.
    pub stopped_at_cut: Option<String>,
}

#[derive(Clone)]
enum Decoder {
    Known(KnownType, String),
    Json,
}

fn decoder_for(channel: &RecordedChannel) -> std::result::Result<Decoder, String> {
    if channel.is_delete {
        return Err("delete samples carry no payload".into());
    }
    if let Some((t, encoding)) = channel.decodable() {
        return Ok(Decoder::Known(t, encoding));
    }
    if channel.message_encoding == crate::channel::JSON {
        return Ok(Decoder::Json);
    }
    if channel.message_encoding == crate::channel::BINCODE {
        return Err(format!(
            "bincode of an unknown message type or schema version (`{}`)",
            channel
                .zenoh_encoding
                .as_deref()
                .unwrap_or("no zenoh.encoding")
        ));
    }
    Err(format!(
        "unknown encoding `{}`: only pilco message types (bincode or JSON) and JSON can be exported",
        channel.message_encoding
    ))
}

enum Decoded {
    Known(AnyMessage),
    Json(Value),
}

fn decode(decoder: &Decoder, message: &LoggedMessage) -> std::result::Result<Decoded, String> {
    match decoder {
        Decoder::Known(t, encoding) => t
            .decode(&message.channel.topic, encoding, &message.data)
            .map(Decoded::Known)
            .map_err(|e| e.kind.to_string()),
        Decoder::Json => serde_json::from_slice(&message.data)
            .map(Decoded::Json)
            .map_err(|e| format!("malformed JSON: {e}")),
    }
}

/// Per-channel bookkeeping shared by both exports.
struct Channels {
    decoders: HashMap<u16, Option<Decoder>>,
    report: ExportReport,
    rejected: BTreeMap<u16, Rejected>,
}

impl Channels {
    fn new() -> Self {
        Channels {
            decoders: HashMap::new(),
            report: ExportReport::default(),
            rejected: BTreeMap::new(),
        }
    }

    fn decoder(&mut self, message: &LoggedMessage) -> Option<Decoder> {
        let report = &mut self.report;
        self.decoders
            .entry(message.channel.id)
            .or_insert_with(|| {
                let channel = RecordedChannel::from_mcap(&message.channel);
                match decoder_for(&channel) {
                    Ok(d) => Some(d),
                    Err(reason) => {
                        tracing::warn!(topic = %channel.topic, "skipping channel: {reason}");
                        report.skipped.push(SkippedChannel {
                            topic: channel.topic.clone(),
                            message_encoding: channel.message_encoding.clone(),
                            reason,
                        });
                        None
                    }
                }
            })
            .clone()
    }

    fn decode(&mut self, message: &LoggedMessage) -> Option<Decoded> {
        let decoder = self.decoder(message)?;
        match decode(&decoder, message) {
            Ok(d) => Some(d),
            Err(reason) => {
                let r = self
                    .rejected
                    .entry(message.channel.id)
                    .or_insert_with(|| Rejected {
                        topic: message.channel.topic.clone(),
                        count: 0,
                        first_reason: reason,
                    });
                r.count += 1;
                None
            }
        }
    }

    fn finish(mut self, log: &LogFile, what: &'static str) -> Result<ExportReport> {
        for r in self.rejected.values() {
            tracing::warn!(topic = %r.topic, count = r.count, "skipped messages that do not decode: {}", r.first_reason);
        }
        self.report.rejected = self.rejected.into_values().collect();
        if self.report.channels.is_empty() && !self.report.skipped.is_empty() {
            return Err(RecorderError::NothingToDo {
                what,
                path: log.path().to_owned(),
                reason: format!(
                    "every channel was skipped: {}",
                    self.report
                        .skipped
                        .iter()
                        .map(|s| format!("{} ({})", s.topic, s.reason))
                        .collect::<Vec<_>>()
                        .join("; ")
                ),
            });
        }
        Ok(self.report)
    }
}

/// Iterates the messages (and metadata) of `log`, stopping at the cut of an
/// unfinished file; returns where it stopped.
fn for_each_event(
    log: &LogFile,
    mut f: impl FnMut(LogEvent) -> Result<()>,
) -> Result<Option<String>> {
    for event in log.events()? {
        match event {
            Ok(e) => f(e)?,
            Err(e) if log.unfinished().is_some() => {
                tracing::warn!(error = %e, "stopping at the cut");
                return Ok(Some(e.to_string()));
            }
            Err(e) => return Err(e),
        }
    }
    Ok(None)
}

// ---------------------------------------------------------------------------
// Flattening.

/// A value with its object keys in the order to write them.
#[derive(Debug, Clone, PartialEq)]
enum Node {
    Null,
    Leaf(String),
    Obj(Vec<(String, Node)>),
    Arr(Vec<Node>),
}

fn leaf(value: &Value) -> Node {
    match value {
        Value::Null => Node::Null,
        Value::String(s) => Node::Leaf(s.clone()),
        other => Node::Leaf(other.to_string()),
    }
}

/// `value` ordered like `ty` (declaration order); falls back to the
/// value's own order where the type does not say.
fn typed_node(value: &Value, ty: &Ty, shape: &Shape) -> Node {
    let fields_node = |fields: &[(String, Ty)], map: &serde_json::Map<String, Value>| {
        Node::Obj(
            fields
                .iter()
                .map(|(name, ty)| {
                    let v = map.get(name).unwrap_or(&Value::Null);
                    (name.clone(), typed_node(v, ty, shape))
                })
                .collect(),
        )
    };
    match (ty, value) {
        (Ty::Named(name), _) => match (shape.containers.get(name), value) {
            (Some(Container::Struct(fields)), Value::Object(map)) => fields_node(fields, map),
            (Some(Container::NewType(inner)), _) => typed_node(value, inner, shape),
            (Some(Container::Enum(variants)), Value::Object(map)) if map.len() == 1 => {
                let Some((tag, content)) = map.iter().next() else {
                    return untyped_node(value);
                };
                let variant = variants.iter().find(|(n, _)| n == tag).map(|(_, v)| v);
                let content = match (variant, content) {
                    (Some(Variant::Struct(fields)), Value::Object(cmap)) => {
                        fields_node(fields, cmap)
                    }
                    (Some(Variant::NewType(inner)), _) => typed_node(content, inner, shape),
                    _ => untyped_node(content),
                };
                Node::Obj(vec![(tag.clone(), content)])
            }
            _ => untyped_node(value),
        },
        (Ty::Option(inner), v) if !v.is_null() => typed_node(v, inner, shape),
        (Ty::Seq(inner), Value::Array(items)) | (Ty::Array(inner, _), Value::Array(items)) => {
            Node::Arr(items.iter().map(|i| typed_node(i, inner, shape)).collect())
        }
        _ => untyped_node(value),
    }
}

fn untyped_node(value: &Value) -> Node {
    match value {
        Value::Object(map) => Node::Obj(
            map.iter()
                .map(|(k, v)| (k.clone(), untyped_node(v)))
                .collect(),
        ),
        Value::Array(items) => Node::Arr(items.iter().map(untyped_node).collect()),
        other => leaf(other),
    }
}

/// The columns of a channel: the union of the shapes of its rows.
#[derive(Debug, Clone, PartialEq)]
enum Cols {
    Unset,
    Leaf,
    /// Shapes that do not merge: the whole value as JSON in one cell.
    Json,
    Obj(Vec<(String, Cols)>),
    Arr(Vec<Cols>),
}

impl Cols {
    fn merge(&mut self, node: &Node) {
        match (&mut *self, node) {
            (_, Node::Null) | (Cols::Json, _) => {}
            (Cols::Unset, Node::Leaf(_)) => *self = Cols::Leaf,
            (Cols::Unset, Node::Obj(_)) => {
                *self = Cols::Obj(Vec::new());
                self.merge(node);
            }
            (Cols::Unset, Node::Arr(_)) => {
                *self = Cols::Arr(Vec::new());
                self.merge(node);
            }
            (Cols::Leaf, Node::Leaf(_)) => {}
            (Cols::Obj(fields), Node::Obj(items)) => {
                for (k, v) in items {
                    match fields.iter_mut().find(|(name, _)| name == k) {
                        Some((_, c)) => c.merge(v),
                        None => {
                            let mut c = Cols::Unset;
                            c.merge(v);
                            fields.push((k.clone(), c));
                        }
                    }
                }
            }
            (Cols::Arr(elems), Node::Arr(items)) => {
                for (i, v) in items.iter().enumerate() {
                    if i == elems.len() {
                        elems.push(Cols::Unset);
                    }
                    elems[i].merge(v);
                }
            }
            _ => *self = Cols::Json,
        }
    }

    fn names(&self, prefix: &str, out: &mut Vec<String>) {
        match self {
            Cols::Unset | Cols::Leaf | Cols::Json => out.push(prefix.to_owned()),
            Cols::Obj(fields) => {
                for (k, c) in fields {
                    let name = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    c.names(&name, out);
                }
            }
            Cols::Arr(elems) => {
                let sep = if prefix.ends_with(|c: char| c.is_ascii_digit()) {
                    "_"
                } else {
                    ""
                };
                for (i, c) in elems.iter().enumerate() {
                    c.names(&format!("{prefix}{sep}{i}"), out);
                }
            }
        }
    }

    fn cells(&self, node: Option<&Node>, out: &mut Vec<String>) {
        match self {
            Cols::Unset | Cols::Leaf => out.push(match node {
                Some(Node::Leaf(s)) => s.clone(),
                Some(other @ (Node::Obj(_) | Node::Arr(_))) => node_json(other).to_string(),
                _ => String::new(),
            }),
            Cols::Json => out.push(match node {
                None | Some(Node::Null) => String::new(),
                Some(Node::Leaf(s)) => s.clone(),
                Some(n) => node_json(n).to_string(),
            }),
            Cols::Obj(fields) => {
                for (k, c) in fields {
                    let child = match node {
                        Some(Node::Obj(items)) => {
                            items.iter().find(|(name, _)| name == k).map(|(_, v)| v)
                        }
                        _ => None,
                    };
                    c.cells(child, out);
                }
            }
            Cols::Arr(elems) => {
                for (i, c) in elems.iter().enumerate() {
                    let child = match node {
                        Some(Node::Arr(items)) => items.get(i),
                        _ => None,
                    };
                    c.cells(child, out);
                }
            }
        }
    }
}

fn node_json(node: &Node) -> Value {
    match node {
        Node::Null => Value::Null,
        Node::Leaf(s) => serde_json::from_str(s).unwrap_or_else(|_| Value::String(s.clone())),
        Node::Obj(items) => Value::Object(
            items
                .iter()
                .map(|(k, v)| (k.clone(), node_json(v)))
                .collect(),
        ),
        Node::Arr(items) => Value::Array(items.iter().map(node_json).collect()),
    }
}

fn to_node(decoded: &Decoded) -> Result<Node> {
    match decoded {
        Decoded::Known(m) => {
            let t = m.known_type();
            let value = m.to_json_value().map_err(|e| RecorderError::Schema {
                type_name: t.type_name(),
                reason: e.to_string(),
            })?;
            let s = shape(t)?;
            Ok(typed_node(&value, &s.ty, s))
        }
        Decoded::Json(v) => Ok(untyped_node(v)),
    }
}

/// Escapes one CSV cell (RFC 4180).
fn csv_cell(cell: &str) -> std::borrow::Cow<'_, str> {
    if cell.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", cell.replace('"', "\"\"")).into()
    } else {
        cell.into()
    }
}

fn csv_line(cells: &[String]) -> String {
    let mut line = cells
        .iter()
        .map(|c| csv_cell(c))
        .collect::<Vec<_>>()
        .join(",");
    line.push('\n');
    line
}

/// `pilco/valve-1/state` → `pilco.valve-1.state`.
pub fn file_stem(topic: &str) -> String {
    let stem: String = topic
        .chars()
        .map(|c| match c {
            '/' => '.',
            c if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') => c,
            _ => '_',
        })
        .collect();
    let stem = stem.trim_matches('.');
    if stem.is_empty() {
        "channel".into()
    } else {
        stem.into()
    }
}

/// Common leading columns of every CSV file.
pub const CSV_TIME_COLUMNS: [&str; 3] = ["log_time_ns", "publish_time_ns", "sequence"];

/// Writes one CSV file per exportable channel of `log` into `dir`.
pub fn export_csv(
    log: &LogFile,
    dir: &Path,
    allow_truncated: bool,
    overwrite: bool,
) -> Result<ExportReport> {
    log.require_finished(allow_truncated)?;
    // Pass 1: the columns of every channel.
    let mut channels = Channels::new();
    let mut cols: BTreeMap<u16, (String, Cols)> = BTreeMap::new();
    let stopped = for_each_event(log, |event| {
        if let LogEvent::Message(m) = event {
            if let Some(decoded) = channels.decode(&m) {
                let node = to_node(&decoded)?;
                cols.entry(m.channel.id)
                    .or_insert_with(|| (m.channel.topic.clone(), Cols::Unset))
                    .1
                    .merge(&node);
            }
        }
        Ok(())
    })?;
    std::fs::create_dir_all(dir).map_err(RecorderError::io("creating the directory", dir))?;
    // File names, made unique.
    let mut stems: BTreeMap<String, usize> = BTreeMap::new();
    for (topic, _) in cols.values() {
        *stems.entry(file_stem(topic)).or_default() += 1;
    }
    struct Sink {
        out: BufWriter<File>,
        cols: Cols,
        index: usize,
    }
    let mut sinks: BTreeMap<u16, Sink> = BTreeMap::new();
    for (id, (topic, c)) in cols {
        let stem = file_stem(&topic);
        let name = if stems.get(&stem).copied().unwrap_or(0) > 1 {
            format!("{stem}-{id}.csv")
        } else {
            format!("{stem}.csv")
        };
        let path = dir.join(name);
        let file = create_output(&path, overwrite)?;
        let mut out = BufWriter::new(file);
        let mut names: Vec<String> = CSV_TIME_COLUMNS.iter().map(|s| (*s).to_owned()).collect();
        let mut body = Vec::new();
        c.names("", &mut body);
        if body == [String::new()] {
            body = vec!["value".into()];
        }
        names.extend(body.iter().cloned());
        out.write_all(csv_line(&names).as_bytes())
            .map_err(RecorderError::io("writing", &path))?;
        channels.report.channels.push(ExportedChannel {
            topic,
            path: Some(path),
            messages: 0,
            columns: names,
        });
        sinks.insert(
            id,
            Sink {
                out,
                cols: c,
                index: channels.report.channels.len() - 1,
            },
        );
    }
    // Pass 2: the rows.
    let mut decoders = Channels::new();
    for_each_event(log, |event| {
        let LogEvent::Message(m) = event else {
            return Ok(());
        };
        let Some(sink) = sinks.get_mut(&m.channel.id) else {
            return Ok(());
        };
        let Some(decoded) = decoders.decode(&m) else {
            return Ok(());
        };
        let node = to_node(&decoded)?;
        let mut cells = vec![
            m.log_time.to_string(),
            m.publish_time.to_string(),
            m.sequence.to_string(),
        ];
        sink.cols.cells(Some(&node), &mut cells);
        let exported = &mut channels.report.channels[sink.index];
        sink.out
            .write_all(csv_line(&cells).as_bytes())
            .map_err(|source| RecorderError::Io {
                context: "writing",
                path: exported.path.clone().unwrap_or_default(),
                source,
            })?;
        exported.messages += 1;
        Ok(())
    })?;
    for (_, mut sink) in sinks {
        let path = channels.report.channels[sink.index]
            .path
            .clone()
            .unwrap_or_default();
        sink.out
            .flush()
            .map_err(RecorderError::io("writing", path))?;
    }
    channels.report.stopped_at_cut = stopped;
    channels.finish(log, "export")
}

/// Writes `log` as an MCAP file with JSON messages and JSON Schemas.
pub fn export_json_mcap(
    log: &LogFile,
    out_path: &Path,
    allow_truncated: bool,
    overwrite: bool,
) -> Result<ExportReport> {
    log.require_finished(allow_truncated)?;
    let file = create_output(out_path, overwrite)?;
    let mut writer = write_options(
        Compression::Zstd,
        crate::record::DEFAULT_CHUNK_SIZE_BYTES,
        concat!("pilco-recorder/", env!("CARGO_PKG_VERSION"), " export"),
    )
    .create(BufWriter::new(file))
    .map_err(RecorderError::mcap("starting the JSON MCAP file"))?;
    let mut channels = Channels::new();
    let mut out_channels: BTreeMap<u16, (u16, usize)> = BTreeMap::new();
    let mut metadata = 0u64;
    let stopped = for_each_event(log, |event| {
        let m = match event {
            LogEvent::Metadata(meta) => {
                writer
                    .write_metadata(&meta)
                    .map_err(RecorderError::mcap("copying metadata"))?;
                metadata += 1;
                return Ok(());
            }
            LogEvent::Message(m) => m,
            // `LogEvent` is `runlog`'s and may grow: nothing else is copied.
            _ => return Ok(()),
        };
        let Some(decoded) = channels.decode(&m) else {
            return Ok(());
        };
        let (data, known) = match &decoded {
            Decoded::Known(msg) => (
                msg.to_json_vec().map_err(|e| RecorderError::Schema {
                    type_name: msg.known_type().type_name(),
                    reason: e.to_string(),
                })?,
                Some(msg.known_type()),
            ),
            Decoded::Json(_) => (m.data.clone(), None),
        };
        let (out_id, index) = match out_channels.get(&m.channel.id) {
            Some(ids) => *ids,
            None => {
                let schema_id = match known {
                    Some(t) => {
                        let schema = serde_json::to_vec(t.json_schema()?).map_err(|e| {
                            RecorderError::Schema {
                                type_name: t.type_name(),
                                reason: e.to_string(),
                            }
                        })?;
                        writer
                            .add_schema(&t.schema_name(), SCHEMA_ENCODING, &schema)
                            .map_err(RecorderError::mcap("adding a schema"))?
                    }
                    None => 0,
                };
                let mut meta = m.channel.metadata.clone();
                meta.insert(
                    "source.message_encoding".into(),
                    m.channel.message_encoding.clone(),
                );
                if let Some(t) = known {
                    // The payload is now JSON: say so, as the wire would.
                    if let Some(original) = meta.insert(
                        crate::channel::META_ZENOH_ENCODING.into(),
                        t.encoding(bus::WireFormat::Json).to_string(),
                    ) {
                        meta.insert("source.zenoh.encoding".into(), original);
                    }
                }
                let id = writer
                    .add_channel(schema_id, &m.channel.topic, crate::channel::JSON, &meta)
                    .map_err(RecorderError::mcap("adding a channel"))?;
                channels.report.channels.push(ExportedChannel {
                    topic: m.channel.topic.clone(),
                    path: None,
                    messages: 0,
                    columns: Vec::new(),
                });
                let ids = (id, channels.report.channels.len() - 1);
                out_channels.insert(m.channel.id, ids);
                ids
            }
        };
        writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: out_id,
                    sequence: m.sequence,
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                },
                &data,
            )
            .map_err(RecorderError::mcap("writing a JSON message"))?;
        channels.report.channels[index].messages += 1;
        Ok(())
    })?;
    writer
        .finish()
        .map_err(RecorderError::mcap("finishing the JSON MCAP file"))?;
    let mut inner = writer.into_inner();
    inner
        .flush()
        .map_err(RecorderError::io("writing", out_path))?;
    channels.report.metadata = metadata;
    channels.report.stopped_at_cut = stopped;
    channels.finish(log, "export")
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::{ActionMsg, StateMsg};

    fn columns_of(messages: &[AnyMessage]) -> (Vec<String>, Vec<Vec<String>>) {
        let mut cols = Cols::Unset;
        let nodes: Vec<Node> = messages
            .iter()
            .map(|m| to_node(&Decoded::Known(m.clone())).unwrap())
            .collect();
        for n in &nodes {
            cols.merge(n);
        }
        let mut names = Vec::new();
        cols.names("", &mut names);
        let rows = nodes
            .iter()
            .map(|n| {
                let mut cells = Vec::new();
                cols.cells(Some(n), &mut cells);
                cells
            })
            .collect();
        (names, rows)
    }

    #[test]
    fn state_columns_follow_the_declaration_order() {
        let (names, rows) = columns_of(&[
            StateMsg {
                episode: 1,
                step: 2,
                t_secs: 0.5,
                x: vec![1.0, -2.5],
            }
            .into(),
            StateMsg {
                episode: 1,
                step: 3,
                t_secs: 0.75,
                x: vec![3.0, 4.0, 5.0],
            }
            .into(),
        ]);
        assert_eq!(names, ["episode", "step", "t_secs", "x0", "x1", "x2"]);
        assert_eq!(rows[0], ["1", "2", "0.5", "1.0", "-2.5", ""]);
        assert_eq!(rows[1], ["1", "3", "0.75", "3.0", "4.0", "5.0"]);
        let (names, _) = columns_of(&[ActionMsg {
            episode: 0,
            step: 0,
            policy_version: 4,
            u: vec![0.1],
        }
        .into()]);
        assert_eq!(names, ["episode", "step", "policy_version", "u0"]);
    }

    #[test]
    fn matrices_and_enums_flatten() {
        let (names, rows) = columns_of(&[bus::PolicyMsg {
            version: 2,
            controller: bus::ControllerParams::Linear {
                w: vec![vec![0.1, 0.2]],
                b: vec![0.0],
            },
            u_max: vec![20.0],
        }
        .into()]);
        assert_eq!(
            names,
            [
                "version",
                "controller.linear.w0_0",
                "controller.linear.w0_1",
                "controller.linear.b0",
                "u_max0"
            ]
        );
        assert_eq!(rows[0][1], "0.1");
        let (names, rows) = columns_of(&[bus::EpisodeRequest {
            episode: 1,
            policy_version: 0,
            horizon: 30,
            mode: bus::EpisodeMode::Random,
            seed: 7,
        }
        .into()]);
        assert_eq!(
            names,
            ["episode", "policy_version", "horizon", "mode", "seed"]
        );
        assert_eq!(rows[0][3], "random");
    }

    #[test]
    fn csv_escaping() {
        assert_eq!(csv_cell("plain"), "plain");
        assert_eq!(csv_cell("a,b"), "\"a,b\"");
        assert_eq!(csv_cell("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(
            file_stem("pilco/valve-1/status/learner"),
            "pilco.valve-1.status.learner"
        );
        assert_eq!(file_stem("/camera image"), "camera_image");
    }
}
