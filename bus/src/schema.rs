//! JSON Schemas of the bus messages, derived from their serde shape (the
//! `schema` feature, which pulls in `serde-reflection`).
//!
//! Every [`KnownType`] has a JSON Schema (draft 2020-12) of its JSON form,
//! titled with its schema name `pilco.<Type>.v<SCHEMA_VERSION>` (e.g.
//! `pilco.StateMsg.v1`): [`KnownType::json_schema`]. The recorder writes it
//! into every log as the channel's MCAP schema record (encoding
//! `jsonschema`); bridge authors and a schema-drift test read the same
//! text. The schema is not written by hand: it is derived at run time from
//! the type's own `serde::Deserialize` implementation (traced with
//! `serde-reflection`), so it follows every change of the bus types. Field
//! names, nesting, enum variants (externally tagged, as serde_json writes
//! them) and integer ranges come from the trace; a field is left out of
//! `required` when deserialising the type without it succeeds (`Option`
//! fields and `#[serde(default)]` fields). Value constraints that live in
//! `Message::validate` (non-empty vectors, finite numbers, dimensions) are
//! not expressed.
//!
//! The same schema describes the bincode form's logical structure; bincode
//! writes the fields in declaration order, which is the order of the
//! schema's `required` list.
//!
//! [`shape`] gives the traced serde shape itself ([`Shape`]: field and
//! variant order as declared), which the recorder's CSV export flattens
//! messages by.

use crate::messages::{ControllerParams, EpisodeMode, Message, ModelKind, Phase, SCHEMA_VERSION};
use crate::registry::{with_type, KnownType, SchemaError};
use serde_json::{json, Map, Value};
use serde_reflection::{
    ContainerFormat, Format, Named, Registry, Tracer, TracerConfig, VariantFormat,
};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::OnceLock;

impl KnownType {
    /// The JSON Schema of the type (derived once, then cached).
    pub fn json_schema(self) -> Result<&'static Value, SchemaError> {
        static SCHEMAS: OnceLock<BTreeMap<KnownType, Result<Value, String>>> = OnceLock::new();
        let schemas = SCHEMAS.get_or_init(|| {
            KnownType::ALL
                .into_iter()
                .map(|t| (t, derive_schema(t)))
                .collect()
        });
        match schemas.get(&self) {
            Some(Ok(v)) => Ok(v),
            Some(Err(reason)) => Err(SchemaError::new(self.type_name(), reason.clone())),
            None => Err(SchemaError::new(self.type_name(), "not derived")),
        }
    }
}

// ---------------------------------------------------------------------------
// Serde shapes.

/// A type of the serde data model, as traced (thread-safe copy of
/// `serde_reflection::Format`).
#[derive(Debug, Clone, PartialEq)]
pub enum Ty {
    /// `()`.
    Unit,
    /// `bool`.
    Bool,
    /// An integer with its range (minimum, maximum).
    Int(Value, Value),
    /// A 128-bit integer (no range written).
    BigInt {
        /// `u128` rather than `i128`.
        unsigned: bool,
    },
    /// `f32` or `f64`.
    Float,
    /// `char`.
    Char,
    /// A string.
    Str,
    /// A byte string.
    Bytes,
    /// An `Option` of the inner type.
    Option(Box<Ty>),
    /// A sequence.
    Seq(Box<Ty>),
    /// A map, by its value type.
    Map(Box<Ty>),
    /// A tuple.
    Tuple(Vec<Ty>),
    /// A fixed-size array.
    Array(Box<Ty>, usize),
    /// A container of the registry, by name.
    Named(String),
}

/// A struct or enum of the serde data model.
#[derive(Debug, Clone, PartialEq)]
pub enum Container {
    /// A unit struct.
    Unit,
    /// A newtype struct.
    NewType(Ty),
    /// A tuple struct.
    Tuple(Vec<Ty>),
    /// A struct: its fields in declaration order.
    Struct(Vec<(String, Ty)>),
    /// An enum: its variants (serde name, content) in declaration order.
    Enum(Vec<(String, Variant)>),
}

/// An enum variant.
#[derive(Debug, Clone, PartialEq)]
pub enum Variant {
    /// No content.
    Unit,
    /// One value.
    NewType(Ty),
    /// A tuple.
    Tuple(Vec<Ty>),
    /// Named fields in declaration order.
    Struct(Vec<(String, Ty)>),
}

fn ty_of(format: &Format) -> Result<Ty, String> {
    Ok(match format {
        Format::Variable(_) => return Err("a format was left unknown by the trace".into()),
        Format::TypeName(name) => Ty::Named(name.clone()),
        Format::Unit => Ty::Unit,
        Format::Bool => Ty::Bool,
        Format::I8 => Ty::Int(json!(i8::MIN), json!(i8::MAX)),
        Format::I16 => Ty::Int(json!(i16::MIN), json!(i16::MAX)),
        Format::I32 => Ty::Int(json!(i32::MIN), json!(i32::MAX)),
        Format::I64 => Ty::Int(json!(i64::MIN), json!(i64::MAX)),
        Format::U8 => Ty::Int(json!(0), json!(u8::MAX)),
        Format::U16 => Ty::Int(json!(0), json!(u16::MAX)),
        Format::U32 => Ty::Int(json!(0), json!(u32::MAX)),
        Format::U64 => Ty::Int(json!(0), json!(u64::MAX)),
        Format::I128 => Ty::BigInt { unsigned: false },
        Format::U128 => Ty::BigInt { unsigned: true },
        Format::F32 | Format::F64 => Ty::Float,
        Format::Char => Ty::Char,
        Format::Str => Ty::Str,
        Format::Bytes => Ty::Bytes,
        Format::Option(inner) => Ty::Option(Box::new(ty_of(inner)?)),
        Format::Seq(inner) => Ty::Seq(Box::new(ty_of(inner)?)),
        Format::Map { value, .. } => Ty::Map(Box::new(ty_of(value)?)),
        Format::Tuple(items) => Ty::Tuple(items.iter().map(ty_of).collect::<Result<_, _>>()?),
        Format::TupleArray { content, size } => Ty::Array(Box::new(ty_of(content)?), *size),
    })
}

fn fields_of(fields: &[Named<Format>]) -> Result<Vec<(String, Ty)>, String> {
    fields
        .iter()
        .map(|f| Ok((f.name.clone(), ty_of(&f.value)?)))
        .collect()
}

fn container_of(container: &ContainerFormat) -> Result<Container, String> {
    Ok(match container {
        ContainerFormat::UnitStruct => Container::Unit,
        ContainerFormat::NewTypeStruct(inner) => Container::NewType(ty_of(inner)?),
        ContainerFormat::TupleStruct(items) => {
            Container::Tuple(items.iter().map(ty_of).collect::<Result<_, _>>()?)
        }
        ContainerFormat::Struct(fields) => Container::Struct(fields_of(fields)?),
        ContainerFormat::Enum(variants) => Container::Enum(
            variants
                .values()
                .map(|v| {
                    let variant = match &v.value {
                        VariantFormat::Variable(_) => {
                            return Err(format!("variant {} left unknown by the trace", v.name))
                        }
                        VariantFormat::Unit => Variant::Unit,
                        VariantFormat::NewType(inner) => Variant::NewType(ty_of(inner)?),
                        VariantFormat::Tuple(items) => {
                            Variant::Tuple(items.iter().map(ty_of).collect::<Result<_, _>>()?)
                        }
                        VariantFormat::Struct(fields) => Variant::Struct(fields_of(fields)?),
                    };
                    Ok((v.name.clone(), variant))
                })
                .collect::<Result<_, String>>()?,
        ),
    })
}

/// The traced serde shape of a known type: its format and the containers it
/// uses (field and variant order as declared).
#[derive(Debug)]
#[non_exhaustive]
pub struct Shape {
    /// The type's own format (a [`Ty::Named`] container for every message).
    pub ty: Ty,
    /// The containers (structs and enums) it uses, by name.
    pub containers: BTreeMap<String, Container>,
    /// Per container (struct name, or `Enum::Variant` for struct variants),
    /// the fields that may be left out of the JSON form.
    pub optional: BTreeMap<String, BTreeSet<String>>,
}

type Check<'a> = &'a dyn Fn(Value) -> bool;

fn trace_shape<M: Message>() -> Result<Shape, String> {
    let mut tracer = Tracer::new(TracerConfig::default());
    // Enums are traced on their own first so that every variant is known.
    let (_, modes) = tracer
        .trace_simple_type::<EpisodeMode>()
        .map_err(|e| e.to_string())?;
    let (_, controllers) = tracer
        .trace_simple_type::<ControllerParams>()
        .map_err(|e| e.to_string())?;
    let (_, phases) = tracer
        .trace_simple_type::<Phase>()
        .map_err(|e| e.to_string())?;
    let (_, models) = tracer
        .trace_simple_type::<ModelKind>()
        .map_err(|e| e.to_string())?;
    let (format, samples) = tracer.trace_simple_type::<M>().map_err(|e| e.to_string())?;
    let registry = tracer.registry().map_err(|e| e.to_string())?;

    // A field is optional where removing it from a sample still deserialises.
    let mut optional: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut probe = |root_format: &Format, samples: Vec<Value>, check: Check<'_>| {
        for sample in samples {
            let mut fields = Vec::new();
            collect_fields(
                root_format,
                &sample,
                &registry,
                &mut Vec::new(),
                &mut fields,
            );
            for (container, path, field) in fields {
                let mut trial = sample.clone();
                if remove_at(&mut trial, &path, &field) && check(trial) {
                    optional.entry(container).or_default().insert(field);
                }
            }
        }
    };
    let samples: Vec<Value> = samples
        .iter()
        .filter_map(|s| serde_json::to_value(s).ok())
        .collect();
    probe(&format, samples, &|v| {
        serde_json::from_value::<M>(v).is_ok()
    });
    let enum_probes: [(&str, Vec<Value>, Check<'_>); 4] = [
        (
            "EpisodeMode",
            modes
                .iter()
                .filter_map(|s| serde_json::to_value(s).ok())
                .collect(),
            &|v| serde_json::from_value::<EpisodeMode>(v).is_ok(),
        ),
        (
            "ControllerParams",
            controllers
                .iter()
                .filter_map(|s| serde_json::to_value(s).ok())
                .collect(),
            &|v| serde_json::from_value::<ControllerParams>(v).is_ok(),
        ),
        (
            "Phase",
            phases
                .iter()
                .filter_map(|s| serde_json::to_value(s).ok())
                .collect(),
            &|v| serde_json::from_value::<Phase>(v).is_ok(),
        ),
        (
            "ModelKind",
            models
                .iter()
                .filter_map(|s| serde_json::to_value(s).ok())
                .collect(),
            &|v| serde_json::from_value::<ModelKind>(v).is_ok(),
        ),
    ];
    for (name, samples, check) in enum_probes {
        probe(&Format::TypeName(name.into()), samples, check);
    }
    Ok(Shape {
        ty: ty_of(&format)?,
        containers: registry
            .iter()
            .map(|(name, c)| Ok((name.clone(), container_of(c)?)))
            .collect::<Result<_, String>>()?,
        optional,
    })
}

/// The traced shape of `t` (cached).
pub fn shape(t: KnownType) -> Result<&'static Shape, SchemaError> {
    static SHAPES: OnceLock<BTreeMap<KnownType, Result<Shape, String>>> = OnceLock::new();
    let shapes = SHAPES.get_or_init(|| {
        KnownType::ALL
            .into_iter()
            .map(|t| (t, with_type!(t, M => trace_shape::<M>())))
            .collect()
    });
    match shapes.get(&t) {
        Some(Ok(s)) => Ok(s),
        Some(Err(reason)) => Err(SchemaError::new(t.type_name(), reason.clone())),
        None => Err(SchemaError::new(t.type_name(), "not traced")),
    }
}

#[derive(Debug, Clone)]
enum Seg {
    Key(String),
    Index(usize),
}

/// Lists `(container, path to the object, field)` for every struct field
/// present in `value`.
fn collect_fields(
    format: &Format,
    value: &Value,
    registry: &Registry,
    path: &mut Vec<Seg>,
    out: &mut Vec<(String, Vec<Seg>, String)>,
) {
    match format {
        Format::TypeName(name) => match registry.get(name) {
            Some(ContainerFormat::Struct(fields)) => {
                collect_struct(name, fields, value, registry, path, out)
            }
            Some(ContainerFormat::NewTypeStruct(inner)) => {
                collect_fields(inner, value, registry, path, out)
            }
            Some(ContainerFormat::TupleStruct(items)) => {
                collect_tuple(items, value, registry, path, out)
            }
            Some(ContainerFormat::Enum(variants)) => {
                let Value::Object(map) = value else { return };
                let Some((tag, content)) = map.iter().next() else {
                    return;
                };
                let Some(variant) = variants.values().find(|v| &v.name == tag) else {
                    return;
                };
                path.push(Seg::Key(tag.clone()));
                match &variant.value {
                    VariantFormat::Struct(fields) => collect_struct(
                        &format!("{name}::{tag}"),
                        fields,
                        content,
                        registry,
                        path,
                        out,
                    ),
                    VariantFormat::NewType(inner) => {
                        collect_fields(inner, content, registry, path, out)
                    }
                    VariantFormat::Tuple(items) => {
                        collect_tuple(items, content, registry, path, out)
                    }
                    VariantFormat::Unit | VariantFormat::Variable(_) => {}
                }
                path.pop();
            }
            Some(ContainerFormat::UnitStruct) | None => {}
        },
        Format::Option(inner) if !value.is_null() => {
            collect_fields(inner, value, registry, path, out)
        }
        Format::Seq(inner) | Format::TupleArray { content: inner, .. } => {
            if let Value::Array(items) = value {
                for (i, item) in items.iter().enumerate() {
                    path.push(Seg::Index(i));
                    collect_fields(inner, item, registry, path, out);
                    path.pop();
                }
            }
        }
        Format::Map { value: inner, .. } => {
            if let Value::Object(map) = value {
                for (k, item) in map {
                    path.push(Seg::Key(k.clone()));
                    collect_fields(inner, item, registry, path, out);
                    path.pop();
                }
            }
        }
        Format::Tuple(items) => collect_tuple(items, value, registry, path, out),
        _ => {}
    }
}

fn collect_struct(
    container: &str,
    fields: &[Named<Format>],
    value: &Value,
    registry: &Registry,
    path: &mut Vec<Seg>,
    out: &mut Vec<(String, Vec<Seg>, String)>,
) {
    let Value::Object(map) = value else { return };
    for field in fields {
        if let Some(item) = map.get(&field.name) {
            out.push((container.to_owned(), path.clone(), field.name.clone()));
            path.push(Seg::Key(field.name.clone()));
            collect_fields(&field.value, item, registry, path, out);
            path.pop();
        }
    }
}

fn collect_tuple(
    items: &[Format],
    value: &Value,
    registry: &Registry,
    path: &mut Vec<Seg>,
    out: &mut Vec<(String, Vec<Seg>, String)>,
) {
    if let Value::Array(values) = value {
        for (i, (format, item)) in items.iter().zip(values).enumerate() {
            path.push(Seg::Index(i));
            collect_fields(format, item, registry, path, out);
            path.pop();
        }
    }
}

fn remove_at(value: &mut Value, path: &[Seg], field: &str) -> bool {
    let mut cur = value;
    for seg in path {
        cur = match (seg, cur) {
            (Seg::Key(k), Value::Object(map)) => match map.get_mut(k) {
                Some(v) => v,
                None => return false,
            },
            (Seg::Index(i), Value::Array(items)) => match items.get_mut(*i) {
                Some(v) => v,
                None => return false,
            },
            _ => return false,
        };
    }
    match cur {
        Value::Object(map) => map.remove(field).is_some(),
        _ => false,
    }
}

// ---------------------------------------------------------------------------
// JSON Schema.

fn derive_schema(t: KnownType) -> Result<Value, String> {
    let shape = shape(t).map_err(|e| e.to_string())?;
    let mut schema = match format_schema(&shape.ty, shape)? {
        Value::Object(map) => map,
        other => {
            let mut map = Map::new();
            map.insert("allOf".into(), json!([other]));
            map
        }
    };
    schema.remove("title");
    let mut head = Map::new();
    head.insert(
        "$schema".into(),
        json!("https://json-schema.org/draft/2020-12/schema"),
    );
    head.insert(
        "$id".into(),
        json!(format!("urn:pilco:{}", t.schema_name())),
    );
    head.insert("title".into(), json!(t.schema_name()));
    head.insert(
        "description".into(),
        json!(format!(
            "PILCO Lab bus message {} (schema version {SCHEMA_VERSION}), JSON form as serde_json writes it; derived from the serde shape of bus::{}.",
            t.type_name(),
            t.type_name()
        )),
    );
    head.append(&mut schema);
    Ok(Value::Object(head))
}

fn int_schema(min: Value, max: Value) -> Value {
    json!({"type": "integer", "minimum": min, "maximum": max})
}

fn format_schema(ty: &Ty, shape: &Shape) -> Result<Value, String> {
    Ok(match ty {
        Ty::Named(name) => container_schema(name, shape)?,
        Ty::Unit => json!({"type": "null"}),
        Ty::Bool => json!({"type": "boolean"}),
        Ty::Int(min, max) => int_schema(min.clone(), max.clone()),
        Ty::BigInt { unsigned: false } => json!({"type": "integer"}),
        Ty::BigInt { unsigned: true } => json!({"type": "integer", "minimum": 0}),
        Ty::Float => json!({"type": "number"}),
        Ty::Char => json!({"type": "string", "minLength": 1, "maxLength": 1}),
        Ty::Str => json!({"type": "string"}),
        Ty::Bytes => json!({"type": "array", "items": int_schema(json!(0), json!(255))}),
        Ty::Option(inner) => {
            json!({"anyOf": [format_schema(inner, shape)?, {"type": "null"}]})
        }
        Ty::Seq(inner) => json!({"type": "array", "items": format_schema(inner, shape)?}),
        Ty::Map(value) => {
            json!({"type": "object", "additionalProperties": format_schema(value, shape)?})
        }
        Ty::Tuple(items) => tuple_schema(items, shape)?,
        Ty::Array(content, size) => json!({
            "type": "array",
            "items": format_schema(content, shape)?,
            "minItems": size,
            "maxItems": size,
        }),
    })
}

fn tuple_schema(items: &[Ty], shape: &Shape) -> Result<Value, String> {
    let prefix = items
        .iter()
        .map(|f| format_schema(f, shape))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(json!({
        "type": "array",
        "prefixItems": prefix,
        "minItems": items.len(),
        "maxItems": items.len(),
    }))
}

fn struct_schema(container: &str, fields: &[(String, Ty)], shape: &Shape) -> Result<Value, String> {
    let mut properties = Map::new();
    let mut required = Vec::new();
    let optional = shape.optional.get(container);
    for (name, ty) in fields {
        properties.insert(name.clone(), format_schema(ty, shape)?);
        if !optional.is_some_and(|o| o.contains(name)) {
            required.push(json!(name));
        }
    }
    Ok(json!({"type": "object", "properties": properties, "required": required}))
}

fn container_schema(name: &str, shape: &Shape) -> Result<Value, String> {
    let Some(container) = shape.containers.get(name) else {
        return Err(format!("container {name} missing from the trace"));
    };
    Ok(match container {
        Container::Unit => json!({"type": "null"}),
        Container::NewType(inner) => format_schema(inner, shape)?,
        Container::Tuple(items) => tuple_schema(items, shape)?,
        Container::Struct(fields) => {
            let mut s = struct_schema(name, fields, shape)?;
            if let Value::Object(map) = &mut s {
                map.insert("title".into(), json!(name));
            }
            s
        }
        Container::Enum(variants) => {
            let mut one_of = Vec::new();
            for (tag, variant) in variants {
                let content = match variant {
                    Variant::Unit => {
                        one_of.push(json!({"type": "string", "const": tag}));
                        continue;
                    }
                    Variant::NewType(inner) => format_schema(inner, shape)?,
                    Variant::Tuple(items) => tuple_schema(items, shape)?,
                    Variant::Struct(fields) => {
                        struct_schema(&format!("{name}::{tag}"), fields, shape)?
                    }
                };
                one_of.push(json!({
                    "type": "object",
                    "properties": {tag.clone(): content},
                    "required": [tag],
                    "additionalProperties": false,
                }));
            }
            json!({"title": name, "oneOf": one_of})
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{PolicyMsg, StateMsg, StatusMsg};
    use crate::registry::tests::samples;

    /// A validator for the subset of JSON Schema this module writes.
    fn valid(schema: &Value, v: &Value) -> bool {
        let Value::Object(s) = schema else {
            return false;
        };
        if let Some(t) = s.get("type").and_then(Value::as_str) {
            let ok = match t {
                "integer" => v.is_i64() || v.is_u64(),
                "number" => v.is_number(),
                "string" => v.is_string(),
                "boolean" => v.is_boolean(),
                "null" => v.is_null(),
                "object" => v.is_object(),
                "array" => v.is_array(),
                _ => false,
            };
            if !ok {
                return false;
            }
        }
        if let Some(c) = s.get("const") {
            if c != v {
                return false;
            }
        }
        if let (Some(min), Some(n)) = (s.get("minimum").and_then(Value::as_f64), v.as_f64()) {
            if n < min {
                return false;
            }
        }
        if let (Some(max), Some(n)) = (s.get("maximum").and_then(Value::as_f64), v.as_f64()) {
            if n > max {
                return false;
            }
        }
        if let Some(Value::Array(any)) = s.get("anyOf") {
            if !any.iter().any(|a| valid(a, v)) {
                return false;
            }
        }
        if let Some(Value::Array(one)) = s.get("oneOf") {
            if one.iter().filter(|a| valid(a, v)).count() != 1 {
                return false;
            }
        }
        if let Value::Object(map) = v {
            let props = s.get("properties").and_then(Value::as_object);
            if let Some(Value::Array(req)) = s.get("required") {
                if req
                    .iter()
                    .any(|r| r.as_str().is_none_or(|r| !map.contains_key(r)))
                {
                    return false;
                }
            }
            for (k, item) in map {
                match props.and_then(|p| p.get(k)) {
                    Some(ps) => {
                        if !valid(ps, item) {
                            return false;
                        }
                    }
                    None => {
                        if s.get("additionalProperties") == Some(&Value::Bool(false)) {
                            return false;
                        }
                    }
                }
            }
        }
        if let (Some(items), Value::Array(arr)) = (s.get("items"), v) {
            if !arr.iter().all(|i| valid(items, i)) {
                return false;
            }
        }
        true
    }

    #[test]
    fn every_message_validates_against_its_schema() {
        for m in samples() {
            let schema = m.known_type().json_schema().unwrap();
            let value = m.to_json_value().unwrap();
            assert!(valid(schema, &value), "{m:?} against {schema}");
            assert_eq!(schema["title"], m.known_type().schema_name());
        }
    }

    #[test]
    fn schemas_reject_what_serde_rejects() {
        let state = KnownType::StateMsg.json_schema().unwrap();
        let good = json!({"episode": 1, "step": 2, "t_secs": 0.5, "x": [1.0]});
        assert!(valid(state, &good));
        for bad in [
            json!({"episode": 1, "step": 2, "t_secs": 0.5}),
            json!({"episode": 1, "step": -2, "t_secs": 0.5, "x": [1.0]}),
            json!({"episode": 1, "step": 2, "t_secs": 0.5, "x": "1.0"}),
            json!({"episode": 1.5, "step": 2, "t_secs": 0.5, "x": [1.0]}),
        ] {
            assert!(!valid(state, &bad), "{bad}");
            assert!(serde_json::from_value::<StateMsg>(bad).is_err());
        }
        let policy = KnownType::PolicyMsg.json_schema().unwrap();
        let two_variants = json!({"version": 1, "u_max": [1.0], "controller": {
            "linear": {"w": [[1.0]], "b": [0.0]},
            "random": {"bounds": {"lower": [0.0], "upper": [1.0]}}}});
        assert!(!valid(policy, &two_variants));
        assert!(serde_json::from_value::<PolicyMsg>(two_variants).is_err());
        let mode = json!({"episode": 1, "policy_version": 0, "horizon": 5, "mode": "sometimes", "seed": 0});
        assert!(!valid(
            KnownType::EpisodeRequest.json_schema().unwrap(),
            &mode
        ));
    }

    #[test]
    fn required_fields_follow_serde_defaults() {
        let status = KnownType::StatusMsg.json_schema().unwrap();
        assert_eq!(status["required"], json!(["node", "phase", "elapsed_secs"]));
        // What serde accepts without the optional fields, the schema accepts too.
        let minimal = json!({"node": "n", "phase": "idle", "elapsed_secs": 1.0});
        assert!(serde_json::from_value::<StatusMsg>(minimal.clone()).is_ok());
        assert!(valid(status, &minimal));
        let state = KnownType::StateMsg.json_schema().unwrap();
        assert_eq!(state["required"], json!(["episode", "step", "t_secs", "x"]));
        let action = KnownType::ActionMsg.json_schema().unwrap();
        assert_eq!(
            action["required"],
            json!(["episode", "step", "policy_version", "u"])
        );
    }
}
