//! The bridge author's documents are generated from the Rust types and
//! checked here against what is committed:
//!
//! * `docs/schemas/pilco.<Type>.v1.json`: the JSON Schema of every message
//!   type (`bus::KnownType::json_schema`);
//! * the worked examples in `docs/protocol.md`, between
//!   `<!-- generated:example:<Name> -->` and `<!-- /generated -->`: each
//!   message encoded by the codec as JSON, and its bincode bytes annotated
//!   field by field (the annotation is derived from the traced serde shape
//!   and checked to reproduce the codec's bytes exactly).
//!
//! When a type changes, this test fails; regenerate with
//!
//! ```sh
//! UPDATE_DOCS=1 cargo test -p bus --test docs
//! ```
//!
//! and commit the changed files.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::codec::{decode_parts, encode_payload};
use bus::messages::{
    ActionBounds, ActionMsg, ControllerParams, Dims, EpisodeMode, EpisodeRequest, Message,
    ModelKind, Phase, PolicyMsg, PredictionMsg, RolloutMsg, StateMsg, StatusMsg, Timing,
};
use bus::schema::{shape, Container, Shape, Ty, Variant};
use bus::{KnownType, WireFormat};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn docs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("bus/ has a parent")
        .join("docs")
}

fn updating() -> bool {
    std::env::var_os("UPDATE_DOCS").is_some_and(|v| !v.is_empty() && v != "0")
}

const HOW: &str = "regenerate with `UPDATE_DOCS=1 cargo test -p bus --test docs` and commit";

/// The file name of a type's schema under `docs/schemas/`.
fn schema_file(t: KnownType) -> String {
    format!("{}.json", t.schema_name())
}

#[test]
fn committed_schemas_match_the_rust_types() {
    let dir = docs_dir().join("schemas");
    let mut stale = Vec::new();
    for t in KnownType::ALL {
        let schema = t.json_schema().expect("schema derives");
        let text = serde_json::to_string_pretty(schema).expect("schema serialises") + "\n";
        let path = dir.join(schema_file(t));
        if updating() {
            std::fs::create_dir_all(&dir).expect("create docs/schemas");
            std::fs::write(&path, &text).expect("write schema");
            continue;
        }
        match std::fs::read_to_string(&path) {
            Ok(committed) if committed == text => {}
            Ok(_) => stale.push(format!("{} differs", path.display())),
            Err(e) => stale.push(format!("{} cannot be read: {e}", path.display())),
        }
    }
    // No schema file of a type that no longer exists.
    if let Ok(entries) = std::fs::read_dir(&dir) {
        let known: Vec<String> = KnownType::ALL.into_iter().map(schema_file).collect();
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.ends_with(".json") && !known.contains(&name) {
                stale.push(format!("{name} is no message type's schema"));
            }
        }
    }
    assert!(stale.is_empty(), "{}; {HOW}", stale.join("; "));
}

// ---------------------------------------------------------------------------
// Worked examples.

/// One worked example: a name (the marker) and the message.
struct Example {
    name: &'static str,
    /// The codec's JSON text (fields in declaration order).
    json_text: String,
    json: Value,
    bincode: Vec<u8>,
    known: KnownType,
}

fn example<M: Message>(name: &'static str, msg: M) -> Example {
    let bincode = encode_payload(&msg, WireFormat::Bincode).expect("bincode encodes");
    let json_bytes = encode_payload(&msg, WireFormat::Json).expect("JSON encodes");
    // Both forms decode back through the receivers' own path, validated.
    let enc = |f| bus::encoding_text::<M>(f);
    let back_b = decode_parts::<M>("docs", &enc(WireFormat::Bincode), &bincode, &Dims::ANY)
        .expect("bincode example decodes and validates");
    let back_j = decode_parts::<M>("docs", &enc(WireFormat::Json), &json_bytes, &Dims::ANY)
        .expect("JSON example decodes and validates");
    assert_eq!(
        format!("{back_b:?}"),
        format!("{msg:?}"),
        "{name}: bincode round trip"
    );
    assert_eq!(
        format!("{back_j:?}"),
        format!("{msg:?}"),
        "{name}: JSON round trip"
    );
    Example {
        name,
        json_text: String::from_utf8(json_bytes.clone()).expect("UTF-8 JSON"),
        json: serde_json::from_slice(&json_bytes).expect("JSON parses"),
        bincode,
        known: KnownType::from_type_name(M::TYPE_NAME).expect("a known type"),
    }
}

/// The examples of docs/protocol.md: one valve episode of two steps.
fn examples() -> Vec<Example> {
    vec![
        example(
            "EpisodeRequest",
            EpisodeRequest {
                episode: 1,
                policy_version: 1,
                horizon: 2,
                mode: EpisodeMode::Policy,
                seed: 7,
            },
        ),
        example(
            "StateMsg",
            StateMsg {
                episode: 1,
                step: 1,
                t_secs: 0.2,
                x: vec![14.5, 22.25],
            },
        ),
        example(
            "ActionMsg",
            ActionMsg {
                episode: 1,
                step: 1,
                policy_version: 1,
                u: vec![12.5],
            },
        ),
        example(
            "RolloutMsg",
            RolloutMsg {
                episode: 1,
                policy_version: 1,
                states: vec![vec![10.0, 0.0], vec![14.5, 22.25], vec![30.0, 60.5]],
                actions_applied: vec![vec![20.0], vec![12.5]],
                late_steps: 0,
                step_costs: vec![1.0, 0.999, 0.875],
                cost: 2.874,
            },
        ),
        example(
            "PolicyMsg-rbf",
            PolicyMsg {
                version: 1,
                controller: ControllerParams::Rbf {
                    centres: vec![vec![10.0, 0.0], vec![90.0, 0.0]],
                    weights: vec![vec![1.5], vec![0.25]],
                    log_lengthscales: vec![vec![3.0, 4.0]],
                },
                u_max: vec![20.0],
            },
        ),
        example(
            "PolicyMsg-linear",
            PolicyMsg {
                version: 2,
                controller: ControllerParams::Linear {
                    w: vec![vec![-0.5, -0.125]],
                    b: vec![45.0],
                },
                u_max: vec![20.0],
            },
        ),
        example(
            "PolicyMsg-random",
            PolicyMsg {
                version: 0,
                controller: ControllerParams::Random {
                    bounds: ActionBounds::symmetric(&[20.0]),
                },
                u_max: vec![20.0],
            },
        ),
        example(
            "StatusMsg",
            StatusMsg {
                node: "learner".into(),
                phase: Phase::Optimising,
                episode: Some(1),
                iteration: Some(0),
                predicted_j: Some(4.5),
                nlml: None,
                elapsed_secs: 3.5,
                timings: vec![Timing {
                    label: "train".into(),
                    secs: 0.75,
                }],
                message: String::new(),
            },
        ),
        example(
            "PredictionMsg",
            PredictionMsg {
                policy_version: 1,
                episode: 1,
                model: ModelKind::Full,
                inducing: None,
                transitions: 15,
                predicted_j: 4.5,
                nlml: -20.25,
                means: vec![vec![10.0, 0.0], vec![31.5, 60.0]],
                covariances: vec![vec![0.04, 0.0, 0.0, 1.0], vec![2.25, 0.5, 0.5, 16.0]],
            },
        ),
    ]
}

/// Writes the bincode bytes of `value` (of serde type `ty`) into `out`, one
/// annotated line per scalar or length.
struct Annotator<'a> {
    shape: &'a Shape,
    bytes: Vec<u8>,
    lines: Vec<(usize, Vec<u8>, String)>,
}

impl Annotator<'_> {
    fn emit(&mut self, bytes: Vec<u8>, what: String) {
        self.lines.push((self.bytes.len(), bytes.clone(), what));
        self.bytes.extend(bytes);
    }

    fn walk(&mut self, ty: &Ty, value: &Value, path: &str) {
        match ty {
            Ty::Named(name) => self.container(name, value, path),
            Ty::Int(_, max) => {
                let max = max.as_u64().expect("unsigned integers only");
                let v = value.as_u64().expect("an unsigned integer");
                if max == u64::from(u32::MAX) {
                    let v = u32::try_from(v).expect("fits u32");
                    self.emit(v.to_le_bytes().to_vec(), format!("{path}: u32 = {v}"));
                } else {
                    assert_eq!(max, u64::MAX, "{path}: only u32 and u64 are used");
                    self.emit(v.to_le_bytes().to_vec(), format!("{path}: u64 = {v}"));
                }
            }
            Ty::Float => {
                let v = value.as_f64().expect("a number");
                self.emit(v.to_le_bytes().to_vec(), format!("{path}: f64 = {v:?}"));
            }
            Ty::Str => {
                let s = value.as_str().expect("a string");
                self.emit(
                    (s.len() as u64).to_le_bytes().to_vec(),
                    format!("{path}: string length u64 = {}", s.len()),
                );
                if !s.is_empty() {
                    self.emit(s.as_bytes().to_vec(), format!("{path}: UTF-8 {s:?}"));
                }
            }
            Ty::Option(inner) => {
                if value.is_null() {
                    self.emit(vec![0], format!("{path}: Option u8 = 0 (None)"));
                } else {
                    self.emit(vec![1], format!("{path}: Option u8 = 1 (Some)"));
                    self.walk(inner, value, path);
                }
            }
            Ty::Seq(inner) => {
                let items = value.as_array().expect("an array");
                self.emit(
                    (items.len() as u64).to_le_bytes().to_vec(),
                    format!("{path}: length u64 = {}", items.len()),
                );
                for (i, item) in items.iter().enumerate() {
                    self.walk(inner, item, &format!("{path}[{i}]"));
                }
            }
            other => panic!("{path}: no message uses {other:?}"),
        }
    }

    fn fields(&mut self, fields: &[(String, Ty)], value: &Value, path: &str) {
        for (name, ty) in fields {
            let field = if path.is_empty() {
                name.clone()
            } else {
                format!("{path}.{name}")
            };
            let v = value.get(name).unwrap_or(&Value::Null);
            self.walk(ty, v, &field);
        }
    }

    fn container(&mut self, name: &str, value: &Value, path: &str) {
        let shape = self.shape;
        match shape.containers.get(name).expect("traced container") {
            Container::Struct(fields) => self.fields(fields, value, path),
            Container::Enum(variants) => {
                let (tag, content) = match value {
                    Value::String(tag) => (tag.clone(), Value::Null),
                    Value::Object(map) => {
                        let (k, v) = map.iter().next().expect("one variant");
                        (k.clone(), v.clone())
                    }
                    other => panic!("{path}: not an enum value: {other}"),
                };
                let index = variants
                    .iter()
                    .position(|(t, _)| *t == tag)
                    .expect("a declared variant");
                let index = u32::try_from(index).expect("few variants");
                let label = if path.is_empty() { name } else { path };
                self.emit(
                    index.to_le_bytes().to_vec(),
                    format!("{label}: variant u32 = {index} ({tag})"),
                );
                match &variants[index as usize].1 {
                    Variant::Unit => {}
                    Variant::Struct(fields) => {
                        let fields = fields.clone();
                        self.fields(&fields, &content, &format!("{label}.{tag}"));
                    }
                    other => panic!("{path}: no message uses {other:?}"),
                }
            }
            other => panic!("{name}: no message uses {other:?}"),
        }
    }
}

fn annotate(e: &Example) -> String {
    let shape = shape(e.known).expect("shape traces");
    let mut a = Annotator {
        shape,
        bytes: Vec::new(),
        lines: Vec::new(),
    };
    a.walk(&shape.ty, &e.json, "");
    assert_eq!(
        a.bytes, e.bincode,
        "{}: the annotated layout must be the codec's bytes",
        e.name
    );
    let mut out = format!("offset  {:<23}  field\n", "bytes (hex)");
    for (offset, bytes, what) in &a.lines {
        // Long strings: 8 bytes a line.
        for (k, chunk) in bytes.chunks(8).enumerate() {
            let hex: Vec<String> = chunk.iter().map(|b| format!("{b:02x}")).collect();
            let label = if k == 0 { what.as_str() } else { "" };
            let _ = writeln!(out, "{:>6}  {:<23}  {label}", offset + 8 * k, hex.join(" "));
        }
    }
    let _ = writeln!(out, "({} bytes)", a.bytes.len());
    out
}

fn rendered(e: &Example) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Encoding `{}` (JSON) or `{}` (bincode).\n",
        e.known.encoding_text(WireFormat::Json),
        e.known.encoding_text(WireFormat::Bincode)
    );
    let _ = writeln!(out, "```json\n{}\n```\n", e.json_text);
    let _ = write!(out, "```text\n{}```", annotate(e));
    out
}

const OPEN: &str = "<!-- generated:example:";
const CLOSE: &str = "<!-- /generated -->";

/// `text` with every generated section replaced by `render(name)`.
fn regenerate(text: &str, render: &dyn Fn(&str) -> Option<String>) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = text;
    while let Some(at) = rest.find(OPEN) {
        let (before, from) = rest.split_at(at);
        out.push_str(before);
        let head_end = from.find("-->").ok_or("unterminated generated marker")? + 3;
        let name = from[OPEN.len()..head_end - 3].trim();
        let body = render(name).ok_or_else(|| format!("no example named {name}"))?;
        let close = from
            .find(CLOSE)
            .ok_or_else(|| format!("{name}: no {CLOSE}"))?;
        let _ = write!(out, "{}\n{body}\n{CLOSE}", &from[..head_end]);
        rest = &from[close + CLOSE.len()..];
    }
    out.push_str(rest);
    Ok(out)
}

#[test]
fn protocol_md_examples_are_the_codecs_output() {
    let path = docs_dir().join("protocol.md");
    let text = std::fs::read_to_string(&path).expect("docs/protocol.md exists");
    let examples = examples();
    let render = |name: &str| examples.iter().find(|e| e.name == name).map(rendered);
    let new = regenerate(&text, &render).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    for e in &examples {
        assert!(
            text.contains(&format!("{OPEN}{} -->", e.name)),
            "{} has no section {OPEN}{} -->",
            path.display(),
            e.name
        );
    }
    if updating() {
        std::fs::write(&path, new).expect("write docs/protocol.md");
        return;
    }
    assert!(
        new == text,
        "the worked examples in {} are stale; {HOW}",
        path.display()
    );
}

#[test]
fn the_annotation_catches_a_wrong_layout() {
    // The annotator is checked against the codec on every example; a
    // changed byte must be noticed (it is the test's own guard).
    let mut e = examples().remove(1);
    e.bincode[0] ^= 1;
    let caught = std::panic::catch_unwind(|| annotate(&e)).is_err();
    assert!(caught);
}

#[test]
fn protocol_md_sender_tag_example_is_the_tag() {
    let text =
        std::fs::read_to_string(docs_dir().join("protocol.md")).expect("docs/protocol.md exists");
    let secret = bus::auth::RunSecret::from_bytes(std::array::from_fn(|i| i as u8));
    let node = bus::NodeName::new("sim-valve").unwrap();
    let att = bus::auth::attachment(
        &secret,
        "pilco/valve-1/state",
        &node,
        br#"{"episode":3,"step":0,"t_secs":0.0,"x":[10.0,0.0]}"#,
    );
    let block = format!("<!-- checked:auth-example -->\n```text\n{att}\n```");
    assert!(
        text.contains(&block),
        "docs/protocol.md: the sender tag example should read\n{block}"
    );
}
