//! Secure mode: mutual TLS with per-node certificates, and the router's
//! access control generated from the key ownership ([`crate::ownership`]).
//!
//! A key directory (`lab keys <dir>` makes one) holds the CA certificate
//! `ca.pem` and, per node, `<node>.pem` (certificate, common name = the node
//! name) and `<node>-key.pem` (its private key). A node started with
//! `--secure <dir>` connects and listens only on `tls/` endpoints, presents
//! its own certificate and accepts only peers whose certificate chains to
//! `ca.pem`. The router that enforces the ownership gets
//! [`access_control`]: default deny, each node (matched by its certificate's
//! common name) allowed to read the run and to write exactly its keys.
//!
//! What this guarantees and what it does not: `docs/security.md`.

use crate::error::BusError;
use crate::keys::{Channel, NodeName, RunKeys};
use crate::ownership::{Role, RunNodes, Write};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The CA certificate's file name in a key directory.
pub const CA_FILE: &str = "ca.pem";
/// The CA private key's file name in a key directory (only `lab keys` uses it).
pub const CA_KEY_FILE: &str = "ca-key.pem";

/// The only link protocol secure mode accepts.
pub const TLS_PREFIX: &str = "tls/";

/// A key directory: `ca.pem`, `<node>.pem`, `<node>-key.pem`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyDir(PathBuf);

impl KeyDir {
    /// The key directory at `dir` (not checked yet; see [`KeyDir::check`]).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        KeyDir(dir.into())
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.0
    }

    /// The CA certificate, `<dir>/ca.pem`.
    pub fn ca(&self) -> PathBuf {
        self.0.join(CA_FILE)
    }

    /// The CA private key, `<dir>/ca-key.pem`.
    pub fn ca_key(&self) -> PathBuf {
        self.0.join(CA_KEY_FILE)
    }

    /// `node`'s certificate, `<dir>/<node>.pem`.
    pub fn cert(&self, node: &str) -> PathBuf {
        self.0.join(format!("{node}.pem"))
    }

    /// `node`'s private key, `<dir>/<node>-key.pem`.
    pub fn key(&self, node: &str) -> PathBuf {
        self.0.join(format!("{node}-key.pem"))
    }

    /// The files `node` needs, checked to exist: CA, certificate, key.
    pub fn check(&self, node: &NodeName) -> Result<[PathBuf; 3], BusError> {
        let files = [self.ca(), self.cert(node.as_str()), self.key(node.as_str())];
        let missing: Vec<String> = files
            .iter()
            .filter(|f| !f.is_file())
            .map(|f| f.display().to_string())
            .collect();
        if missing.is_empty() {
            Ok(files)
        } else {
            Err(BusError::Config {
                key: "secure".into(),
                reason: format!(
                    "node {node} has no key files in {}: missing {} (make them with `lab keys {} --node {node}`)",
                    self.0.display(),
                    missing.join(", "),
                    self.0.display()
                ),
            })
        }
    }

    /// The Zenoh settings (key, JSON value) of mutual TLS for `node`: the
    /// CA, its certificate and key both to listen and to connect, mTLS on,
    /// the peer's name checked on connect.
    pub fn tls_settings(&self, node: &NodeName) -> Result<Vec<(&'static str, Value)>, BusError> {
        let [ca, cert, key] = self.check(node)?;
        let text = |p: &Path| Value::String(p.display().to_string());
        Ok(vec![
            ("transport/link/tls/root_ca_certificate", text(&ca)),
            ("transport/link/tls/listen_certificate", text(&cert)),
            ("transport/link/tls/listen_private_key", text(&key)),
            ("transport/link/tls/connect_certificate", text(&cert)),
            ("transport/link/tls/connect_private_key", text(&key)),
            ("transport/link/tls/enable_mtls", Value::Bool(true)),
            (
                "transport/link/tls/verify_name_on_connect",
                Value::Bool(true),
            ),
        ])
    }
}

/// Refuses an endpoint that is not `tls/...` (secure mode would otherwise
/// open a plain link next to the TLS ones).
pub fn check_tls_endpoint(what: &str, endpoint: &str) -> Result<(), BusError> {
    if endpoint.starts_with(TLS_PREFIX) {
        Ok(())
    } else {
        Err(BusError::Config {
            key: what.into(),
            reason: format!("secure mode accepts only {TLS_PREFIX}... endpoints, not {endpoint:?}"),
        })
    }
}

/// Every Zenoh message kind of a "read": subscribing, querying, watching
/// liveliness.
const READS: [&str; 4] = [
    "declare_subscriber",
    "query",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// Every Zenoh message kind, for what the router sends to a node.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

fn messages_of(how: Write) -> &'static [&'static str] {
    match how {
        Write::Put => &["put"],
        Write::Queryable => &["declare_queryable", "reply"],
        Write::LivelinessToken => &["liveliness_token"],
    }
}

/// The router's `access_control` block for run `keys` with nodes `nodes`:
/// default deny; every node (subject: its certificate's common name) may
/// read every key of the run, receive anything of the run, and write
/// exactly what [`RunNodes::writes`] gives it. A certificate of another
/// common name, or none, may do nothing.
pub fn access_control(keys: &RunKeys, nodes: &RunNodes) -> Value {
    let all = format!("{}/**", keys.prefix_str());
    let mut rules = vec![
        json!({"id": "read", "messages": READS, "flows": ["ingress"],
               "permission": "allow", "key_exprs": [all]}),
        json!({"id": "receive", "messages": ALL_MESSAGES, "flows": ["egress"],
               "permission": "allow", "key_exprs": [all]}),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for role in Role::ALL {
        let node = nodes.node(role);
        let mut own_rules = vec!["read".to_owned(), "receive".to_owned()];
        for how in [Write::Put, Write::Queryable, Write::LivelinessToken] {
            let key_exprs: Vec<String> = nodes
                .writes(role)
                .iter()
                .filter(|(_, h)| *h == how)
                .map(|(c, _): &(Channel, Write)| keys.key_str(c))
                .collect();
            if key_exprs.is_empty() {
                continue;
            }
            let id = format!("{node}-{how:?}").to_lowercase();
            rules.push(
                json!({"id": id, "messages": messages_of(how), "flows": ["ingress"],
                              "permission": "allow", "key_exprs": key_exprs}),
            );
            own_rules.push(id);
        }
        subjects.push(json!({"id": node.as_str(), "cert_common_names": [node.as_str()]}));
        policies
            .push(json!({"id": node.as_str(), "rules": own_rules, "subjects": [node.as_str()]}));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::ownership::test_nodes as nodes;

    /// Whether `cn` may send `message` on `key` to the router, by the
    /// generated block (as Zenoh decides: a subject's allow rules whose key
    /// expression includes `key`; unknown subjects get the default).
    fn allowed(acl: &Value, cn: &str, message: &str, key: &str) -> bool {
        let subject = acl["subjects"].as_array().unwrap().iter().find(|s| {
            s["cert_common_names"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c == cn)
        });
        let Some(subject) = subject else {
            return acl["default_permission"] == "allow";
        };
        let policy = acl["policies"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["subjects"].as_array().unwrap().contains(&subject["id"]))
            .unwrap();
        policy["rules"].as_array().unwrap().iter().any(|id| {
            let rule = acl["rules"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| &r["id"] == id)
                .unwrap();
            assert_eq!(rule["permission"], "allow");
            rule["flows"]
                .as_array()
                .unwrap()
                .contains(&json!("ingress"))
                && rule["messages"]
                    .as_array()
                    .unwrap()
                    .contains(&json!(message))
                && rule["key_exprs"].as_array().unwrap().iter().any(|k| {
                    let k = k.as_str().unwrap();
                    k == key || k.strip_suffix("/**").is_some_and(|p| key.starts_with(p))
                })
        })
    }

    #[test]
    fn every_node_writes_exactly_its_keys() {
        let keys = RunKeys::for_run("r1").unwrap();
        let nodes = nodes();
        let acl = access_control(&keys, &nodes);
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(acl["enabled"], true);
        let k = |s: &str| format!("pilco/r1/{s}");
        let everyone = ["learner", "valve", "policy-runner", "recorder", "lab"];
        let cases: [(&str, &str, &[&str]); 12] = [
            ("put", &k("episode"), &["learner"]),
            ("put", &k("prediction"), &["learner"]),
            ("put", &k("policy"), &["learner"]),
            ("declare_queryable", &k("policy"), &["learner"]),
            ("reply", &k("policy"), &["learner"]),
            ("put", &k("state"), &["valve"]),
            ("put", &k("rollout"), &["valve"]),
            ("put", &k("action"), &["policy-runner"]),
            ("put", &k("status/recorder"), &["recorder"]),
            ("liveliness_token", &k("alive/valve"), &["valve"]),
            ("liveliness_token", &k("alive/lab"), &["lab"]),
            ("declare_subscriber", &k("**"), &everyone),
        ];
        for (message, key, writers) in cases {
            for cn in everyone.iter().chain(&["impostor", ""]) {
                assert_eq!(
                    allowed(&acl, cn, message, key),
                    writers.contains(cn),
                    "{cn} {message} {key}"
                );
            }
        }
        // Another run's keys are nobody's.
        for cn in everyone {
            assert!(!allowed(&acl, cn, "put", "pilco/r2/state"));
            assert!(!allowed(&acl, cn, "declare_subscriber", "pilco/r2/**"));
        }
        // Zenoh accepts the block (field names, enums).
        let mut config = zenoh::Config::default();
        config
            .insert_json5("access_control", &acl.to_string())
            .unwrap();
    }

    #[test]
    fn missing_files_are_named() {
        let dir = std::env::temp_dir().join(format!("bus-secure-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let kd = KeyDir::new(&dir);
        std::fs::write(kd.ca(), "x").unwrap();
        std::fs::write(kd.cert("learner"), "x").unwrap();
        let err = kd
            .check(&NodeName::new("learner").unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("learner-key.pem"), "{err}");
        assert!(!err.contains("learner.pem,"), "{err}");
        std::fs::write(kd.key("learner"), "x").unwrap();
        let settings = kd.tls_settings(&NodeName::new("learner").unwrap()).unwrap();
        assert!(settings
            .iter()
            .any(|(k, v)| *k == "transport/link/tls/enable_mtls" && v == &json!(true)));
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(check_tls_endpoint("listen/endpoints", "tcp/127.0.0.1:1").is_err());
        assert!(check_tls_endpoint("listen/endpoints", "tls/127.0.0.1:1").is_ok());
    }
}
