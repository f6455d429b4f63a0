//! Sender checks: who may write which key of a run, and the tag that proves
//! a sample came from a node holding the run's secret.
//!
//! `lab run` draws a [`RunSecret`] (32 random bytes) per run (by default;
//! `--no-sender-checks` opts out) and hands it to every process it starts in
//! the environment variable [`SECRET_ENV`] (hex), never on the bus; it also
//! writes `<run dir>/run-secret` (mode 0600) for processes started by hand
//! (`--run-secret-file`), and `--resume` reuses that file
//! ([`RunSecret::of_run_dir`]). A node that holds the
//! secret signs everything it publishes: the Zenoh sample's attachment is the
//! UTF-8 text
//!
//! ```text
//! pilco-auth/1 node=<node> tag=<64 lowercase hex digits>
//! ```
//!
//! with `tag = HMAC-SHA256(secret, "pilco-auth/1" 0x00 key 0x00 node 0x00
//! payload)` ([`tag`]): the key expression the sample was published on, the
//! node name the sender claims and the payload bytes exactly as sent. A
//! receiver holding the secret accepts a sample only if the tag verifies
//! (constant time) **and** the claimed node owns the key
//! ([`RunNodes::owner`]): the learner writes `episode` and `policy`, the plant `state`
//! and `rollout`, the runner `action`, and a node its own `status/<node>`.
//!
//! Plain data, no transport: the offline readers and the tests use it as the
//! live nodes do.

use crate::keys::{Channel, NodeName};
use crate::ownership::RunNodes;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::fmt;
use std::io::Read;
use std::path::Path;
use thiserror::Error;

/// The environment variable that carries the run secret (64 hex digits).
pub const SECRET_ENV: &str = "PILCO_RUN_SECRET";

/// The file in a run directory that holds the run secret (hex, mode 0600).
pub const SECRET_FILE: &str = "run-secret";

/// Scheme and version of the tag; the first word of the attachment and the
/// first bytes of the signed message.
pub const SCHEME: &str = "pilco-auth/1";

/// Bytes of a run secret.
pub const SECRET_LEN: usize = 32;

type HmacSha256 = Hmac<Sha256>;

/// Why a secret could not be made or read.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum SecretError {
    /// Not 64 hex digits.
    #[error("run secret from {source_name} is not {} hex digits", 2 * SECRET_LEN)]
    NotHex {
        /// Where it came from (a file, the environment variable).
        source_name: String,
    },
    /// The secret file could not be read or written.
    #[error("run secret file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// A run's shared secret. Its `Debug` form does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct RunSecret([u8; SECRET_LEN]);

impl fmt::Debug for RunSecret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("RunSecret(..)")
    }
}

impl RunSecret {
    /// The secret of these bytes.
    pub fn from_bytes(bytes: [u8; SECRET_LEN]) -> Self {
        RunSecret(bytes)
    }

    /// 32 bytes from the operating system's random source (`/dev/urandom`).
    pub fn generate() -> Result<Self, SecretError> {
        let path = "/dev/urandom";
        let mut bytes = [0u8; SECRET_LEN];
        std::fs::File::open(path)
            .and_then(|mut f| f.read_exact(&mut bytes))
            .map_err(|source| SecretError::Io {
                path: path.into(),
                source,
            })?;
        Ok(RunSecret(bytes))
    }

    /// Parses 64 hex digits (surrounding whitespace ignored); `source_name`
    /// names where they came from in the error.
    pub fn from_hex(text: &str, source_name: &str) -> Result<Self, SecretError> {
        unhex(text.trim())
            .map(RunSecret)
            .ok_or_else(|| SecretError::NotHex {
                source_name: source_name.to_owned(),
            })
    }

    /// The secret as 64 lowercase hex digits.
    pub fn to_hex(&self) -> String {
        hex(&self.0)
    }

    /// Reads a secret file (hex).
    pub fn read_file(path: &Path) -> Result<Self, SecretError> {
        let text = std::fs::read_to_string(path).map_err(|source| SecretError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_hex(&text, &path.display().to_string())
    }

    /// Writes the secret to `path` (hex, then a newline), readable by its
    /// owner only (mode 0600, set when the file is created).
    pub fn write_file(&self, path: &Path) -> Result<(), SecretError> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let io = |source| SecretError::Io {
            path: path.display().to_string(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(path)
            .map_err(io)?;
        writeln!(file, "{}", self.to_hex()).map_err(io)
    }

    /// The secret of the run in directory `dir`: with `reuse` (a resumed
    /// run) the one in `<dir>/run-secret` if that file exists, so that
    /// nodes started by hand with `--run-secret-file` keep their secret;
    /// else a new one ([`RunSecret::generate`]), written there (mode 0600).
    pub fn of_run_dir(dir: &Path, reuse: bool) -> Result<Self, SecretError> {
        let path = dir.join(SECRET_FILE);
        if reuse && path.exists() {
            return Self::read_file(&path);
        }
        let secret = Self::generate()?;
        secret.write_file(&path)?;
        Ok(secret)
    }

    /// The secret of the environment variable [`SECRET_ENV`], if set.
    pub fn from_env() -> Result<Option<Self>, SecretError> {
        match std::env::var(SECRET_ENV) {
            Ok(text) => Self::from_hex(&text, SECRET_ENV).map(Some),
            Err(_) => Ok(None),
        }
    }
}

/// Exactly `2 N` hex digits as `N` bytes.
fn unhex<const N: usize>(text: &str) -> Option<[u8; N]> {
    if text.len() != 2 * N || !text.is_ascii() {
        return None;
    }
    let mut bytes = [0u8; N];
    for (i, b) in bytes.iter_mut().enumerate() {
        *b = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(bytes)
}

fn hex(bytes: &[u8]) -> String {
    use fmt::Write;
    bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

fn mac(secret: &RunSecret, key: &str, node: &str, payload: &[u8]) -> HmacSha256 {
    // HMAC takes a key of any length; `new_from_slice` cannot fail for it.
    let mut mac = match HmacSha256::new_from_slice(&secret.0) {
        Ok(mac) => mac,
        Err(_) => unreachable!("HMAC accepts keys of every length"),
    };
    for part in [SCHEME.as_bytes(), key.as_bytes(), node.as_bytes()] {
        mac.update(part);
        mac.update(&[0]);
    }
    mac.update(payload);
    mac
}

/// `HMAC-SHA256(secret, "pilco-auth/1" 0 key 0 node 0 payload)`.
pub fn tag(secret: &RunSecret, key: &str, node: &NodeName, payload: &[u8]) -> [u8; 32] {
    mac(secret, key, node.as_str(), payload)
        .finalize()
        .into_bytes()
        .into()
}

/// The attachment text of a sample `node` publishes on `key`:
/// `pilco-auth/1 node=<node> tag=<hex>`.
pub fn attachment(secret: &RunSecret, key: &str, node: &NodeName, payload: &[u8]) -> String {
    format!(
        "{SCHEME} node={node} tag={}",
        hex(&tag(secret, key, node, payload))
    )
}

/// Why a sample failed the sender check.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum AuthError {
    /// No attachment: the sender does not hold the run secret.
    #[error("unsigned (no pilco-auth attachment)")]
    Unsigned,
    /// The attachment is not `pilco-auth/1 node=<node> tag=<64 hex>`.
    #[error("malformed pilco-auth attachment: {0}")]
    Malformed(String),
    /// The tag does not verify: another secret, key, node or payload.
    #[error("tag does not verify (wrong run secret, or key, node or payload altered)")]
    BadTag,
    /// The tag verifies but the node does not own the key.
    #[error("node {node} does not own this key (its owner is {owner})")]
    NotOwner {
        /// The claimed (and proven) sender.
        node: String,
        /// The node that owns the key.
        owner: String,
    },
    /// Nobody writes this key (it is not a published key of the protocol).
    #[error("no node owns this key")]
    NoOwner,
}

/// The sender an attachment claims, for log lines: the node, or `unsigned`
/// or `malformed`. Never proof of anything.
pub fn claimed_sender(attachment: Option<&[u8]>) -> String {
    match attachment {
        None => "unsigned".into(),
        Some(bytes) => match parse(bytes) {
            Ok((node, _)) => node.to_owned(),
            Err(_) => "malformed".into(),
        },
    }
}

fn parse(bytes: &[u8]) -> Result<(&str, [u8; 32]), AuthError> {
    let bad = |why: &str| AuthError::Malformed(why.to_owned());
    let text = std::str::from_utf8(bytes).map_err(|_| bad("not UTF-8"))?;
    let mut words = text.split(' ');
    if words.next() != Some(SCHEME) {
        return Err(bad("does not start with `pilco-auth/1`"));
    }
    let node = words
        .next()
        .and_then(|w| w.strip_prefix("node="))
        .ok_or_else(|| bad("no `node=`"))?;
    let tag_hex = words
        .next()
        .and_then(|w| w.strip_prefix("tag="))
        .ok_or_else(|| bad("no `tag=`"))?;
    if words.next().is_some() {
        return Err(bad("trailing words"));
    }
    let tag = unhex(tag_hex).ok_or_else(|| bad("tag is not 64 hex digits"))?;
    Ok((node, tag))
}

/// Checks a sample: its attachment's tag against `secret`, `key` and
/// `payload`, and that the node it proves owns `key`'s channel among the
/// run's `nodes`. Returns the sender.
pub fn verify(
    secret: &RunSecret,
    nodes: &RunNodes,
    key: &str,
    channel: &Channel,
    payload: &[u8],
    attachment: Option<&[u8]>,
) -> Result<NodeName, AuthError> {
    let bytes = attachment.ok_or(AuthError::Unsigned)?;
    let (node, tag) = parse(bytes)?;
    mac(secret, key, node, payload)
        .verify_slice(&tag)
        .map_err(|_| AuthError::BadTag)?;
    let node = NodeName::new(node).map_err(|e| AuthError::Malformed(e.to_string()))?;
    let owner = nodes.owner(channel).ok_or(AuthError::NoOwner)?;
    if node != *owner {
        return Err(AuthError::NotOwner {
            node: node.to_string(),
            owner: owner.to_string(),
        });
    }
    Ok(node)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn secret(byte: u8) -> RunSecret {
        RunSecret::from_bytes([byte; SECRET_LEN])
    }

    fn node(name: &str) -> NodeName {
        NodeName::new(name).unwrap()
    }

    const KEY: &str = "pilco/r1/policy";

    #[test]
    fn a_tag_round_trips() {
        let nodes = RunNodes::defaults().unwrap();
        let att = attachment(&secret(7), KEY, &node("learner"), b"payload");
        assert!(att.starts_with("pilco-auth/1 node=learner tag="), "{att}");
        assert_eq!(att.len(), "pilco-auth/1 node=learner tag=".len() + 64);
        let sender = verify(
            &secret(7),
            &nodes,
            KEY,
            &Channel::Policy,
            b"payload",
            Some(att.as_bytes()),
        )
        .unwrap();
        assert_eq!(sender, node("learner"));
        assert_eq!(claimed_sender(Some(att.as_bytes())), "learner");
        assert_eq!(claimed_sender(None), "unsigned");
    }

    #[test]
    fn wrong_secret_node_key_or_payload_is_rejected() {
        let nodes = RunNodes::defaults().unwrap();
        let att = attachment(&secret(7), KEY, &node("learner"), b"payload");
        let check = |s: &RunSecret, key: &str, payload: &[u8], att: &str| {
            verify(
                s,
                &nodes,
                key,
                &Channel::Policy,
                payload,
                Some(att.as_bytes()),
            )
        };
        assert_eq!(
            check(&secret(8), KEY, b"payload", &att),
            Err(AuthError::BadTag)
        );
        assert_eq!(
            check(&secret(7), "pilco/r2/policy", b"payload", &att),
            Err(AuthError::BadTag)
        );
        assert_eq!(
            check(&secret(7), KEY, b"payloaD", &att),
            Err(AuthError::BadTag)
        );
        let renamed = att.replace("node=learner", "node=learnex");
        assert_eq!(
            check(&secret(7), KEY, b"payload", &renamed),
            Err(AuthError::BadTag)
        );
        // Signed correctly, but by a node that does not own the key.
        let by_plant = attachment(&secret(7), KEY, &node("sim-valve"), b"payload");
        assert_eq!(
            check(&secret(7), KEY, b"payload", &by_plant),
            Err(AuthError::NotOwner {
                node: "sim-valve".into(),
                owner: "learner".into()
            })
        );
        assert_eq!(
            verify(&secret(7), &nodes, KEY, &Channel::Policy, b"payload", None),
            Err(AuthError::Unsigned)
        );
        for bad in [
            "pilco-auth/2 node=learner tag=00",
            "pilco-auth/1 tag=00",
            "pilco-auth/1 node=learner tag=zz",
            "pilco-auth/1 node=learner",
        ] {
            assert!(
                matches!(
                    check(&secret(7), KEY, b"payload", bad),
                    Err(AuthError::Malformed(_))
                ),
                "{bad}"
            );
            assert_eq!(claimed_sender(Some(bad.as_bytes())), "malformed");
        }
    }

    #[test]
    fn secrets_parse_and_write() {
        let s = secret(0xab);
        assert_eq!(s.to_hex(), "ab".repeat(32));
        assert_eq!(
            RunSecret::from_hex(&format!(" {}\n", s.to_hex()), "t").unwrap(),
            s
        );
        assert!(RunSecret::from_hex("abc", "t").is_err());
        assert!(RunSecret::from_hex(&"zz".repeat(32), "t").is_err());
        assert!(format!("{s:?}").contains(".."));
        let dir = std::env::temp_dir().join(format!("bus-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(SECRET_FILE);
        s.write_file(&path).unwrap();
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600);
        assert_eq!(RunSecret::read_file(&path).unwrap(), s);
        // A resumed run keeps its secret; a new one gets a new secret.
        assert_eq!(RunSecret::of_run_dir(&dir, true).unwrap(), s);
        let fresh = RunSecret::of_run_dir(&dir, false).unwrap();
        assert_ne!(fresh, s);
        assert_eq!(RunSecret::read_file(&path).unwrap(), fresh);
        std::fs::remove_file(&path).unwrap();
        let made = RunSecret::of_run_dir(&dir, true).unwrap();
        assert_eq!(RunSecret::read_file(&path).unwrap(), made);
        std::fs::write(&path, "not hex\n").unwrap();
        let err = RunSecret::of_run_dir(&dir, true).unwrap_err().to_string();
        assert!(err.contains("run-secret") && err.contains("hex"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
        assert_ne!(
            RunSecret::generate().unwrap(),
            RunSecret::generate().unwrap()
        );
    }
}
