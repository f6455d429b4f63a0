//! Key expressions, built in one place from validated names.
//!
//! Every key lives under `pilco/<run>/`, so many runs share one Zenoh network
//! without cross-talk:
//!
//! | key | message |
//! |---|---|
//! | `pilco/<run>/episode` | [`EpisodeRequest`](crate::EpisodeRequest) |
//! | `pilco/<run>/state` | [`StateMsg`](crate::StateMsg) |
//! | `pilco/<run>/action` | [`ActionMsg`](crate::ActionMsg) |
//! | `pilco/<run>/rollout` | [`RolloutMsg`](crate::RolloutMsg) |
//! | `pilco/<run>/policy` | [`PolicyMsg`](crate::PolicyMsg) (publication and queryable) |
//! | `pilco/<run>/prediction` | [`PredictionMsg`](crate::PredictionMsg) |
//! | `pilco/<run>/status/<node>` | [`StatusMsg`](crate::StatusMsg) |
//! | `pilco/<run>/alive/<node>` | liveliness token, no payload |
//!
//! A study spread over machines (`lab study --workers`, `lab worker`) has
//! its own namespace `pilco/study-<id>/` ([`StudyKeys`]): `work`, the
//! coordinator's queryable (workers ask it for runs and report them there),
//! and `alive/<worker>`, each worker's liveliness token.
//!
//! This module is plain text and needs no transport: names are validated
//! strings, [`RunKeys::key_str`] spells a channel's key and
//! [`RunKeys::classify`] reads one back. With the `transport` feature
//! (the default) every name is also checked by Zenoh when it is made, and
//! [`RunKeys`] hands out Zenoh key expressions (`RunKeys::episode()` and the
//! like, in `zenoh_keys.rs`).

use std::fmt;
use std::str::FromStr;
use thiserror::Error;

/// Top-level chunk of every PILCO Lab key.
pub const ROOT: &str = "pilco";

/// The chunk under which a log files samples that failed the sender check:
/// `pilco/<run>/rejected/<rest of the key>` ([`RunKeys::rejected_topic`]).
pub const REJECTED: &str = "rejected";

/// Whether a log topic is one of the rejected ones
/// (`pilco/<run>/rejected/...`), never to be read as the run's traffic.
pub fn is_rejected_topic(topic: &str) -> bool {
    let mut chunks = topic.splitn(4, '/');
    chunks.next() == Some(ROOT) && chunks.next().is_some() && chunks.next() == Some(REJECTED)
}

/// Longest run or node name accepted.
pub const MAX_NAME_LEN: usize = 128;

/// Why a run or node name was refused.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum NameError {
    /// The name is empty.
    #[error("{what} name is empty")]
    Empty {
        /// `run` or `node`.
        what: &'static str,
    },
    /// The name contains a character that is not allowed in one key chunk.
    #[error("{what} name {name:?} contains the forbidden character {ch:?} (no '/', '*', '$', '?', '#', whitespace or control characters)")]
    ForbiddenChar {
        /// `run` or `node`.
        what: &'static str,
        /// The refused name.
        name: String,
        /// The first forbidden character.
        ch: char,
    },
    /// The name starts with `@`, which Zenoh reserves for verbatim chunks
    /// (they would not match `pilco/*/...` wildcards).
    #[error("{what} name {name:?} starts with '@', which Zenoh reserves")]
    ReservedPrefix {
        /// `run` or `node`.
        what: &'static str,
        /// The refused name.
        name: String,
    },
    /// The name is longer than [`MAX_NAME_LEN`] bytes.
    #[error("{what} name is {len} bytes long, more than {MAX_NAME_LEN}")]
    TooLong {
        /// `run` or `node`.
        what: &'static str,
        /// Its length in bytes.
        len: usize,
    },
    /// Zenoh itself refused the name as a key chunk (with the `transport`
    /// feature, which checks every name with Zenoh too; the checks above
    /// make this unreachable in practice).
    #[error("{what} name {name:?} is not a valid key chunk: {reason}")]
    NotAKeyChunk {
        /// `run` or `node`.
        what: &'static str,
        /// The refused name.
        name: String,
        /// Zenoh's reason.
        reason: String,
    },
}

fn validate_chunk(what: &'static str, name: &str) -> Result<Chunk, NameError> {
    if name.is_empty() {
        return Err(NameError::Empty { what });
    }
    if name.len() > MAX_NAME_LEN {
        return Err(NameError::TooLong {
            what,
            len: name.len(),
        });
    }
    if let Some(ch) = name
        .chars()
        .find(|c| matches!(c, '/' | '*' | '$' | '?' | '#') || c.is_whitespace() || c.is_control())
    {
        return Err(NameError::ForbiddenChar {
            what,
            name: name.to_owned(),
            ch,
        });
    }
    if name.starts_with('@') {
        return Err(NameError::ReservedPrefix {
            what,
            name: name.to_owned(),
        });
    }
    Ok(Chunk {
        #[cfg(feature = "transport")]
        key: crate::zenoh_keys::ChunkKey::new(what, name)?,
        text: name.to_owned(),
    })
}

/// A validated key chunk: its text and, with the transport, Zenoh's form.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct Chunk {
    text: String,
    #[cfg(feature = "transport")]
    key: crate::zenoh_keys::ChunkKey,
}

macro_rules! name_type {
    ($(#[$doc:meta])* $ty:ident, $what:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Hash)]
        pub struct $ty(Chunk);

        impl $ty {
            /// Validates `name`: one non-empty key chunk without '/', '*',
            /// '$', '?', '#', whitespace or control characters, not
            /// starting with '@', at most [`MAX_NAME_LEN`] bytes.
            pub fn new(name: &str) -> Result<Self, NameError> {
                validate_chunk($what, name).map($ty)
            }

            /// The name.
            pub fn as_str(&self) -> &str {
                &self.0.text
            }

            #[cfg(feature = "transport")]
            pub(crate) fn chunk_key(&self) -> &crate::zenoh_keys::ChunkKey {
                &self.0.key
            }
        }

        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl FromStr for $ty {
            type Err = NameError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::new(s)
            }
        }

        impl PartialOrd for $ty {
            fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(other))
            }
        }

        impl Ord for $ty {
            fn cmp(&self, other: &Self) -> std::cmp::Ordering {
                self.as_str().cmp(other.as_str())
            }
        }

        impl AsRef<str> for $ty {
            fn as_ref(&self) -> &str {
                self.as_str()
            }
        }
    };
}

name_type!(
    /// A validated run name: the `<run>` of `pilco/<run>/...`.
    RunName,
    "run"
);
name_type!(
    /// A validated node name: the `<node>` of `status/<node>` and `alive/<node>`.
    NodeName,
    "node"
);

/// What a key of a run carries; see [`RunKeys::classify`].
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Channel {
    /// `episode`: [`EpisodeRequest`](crate::EpisodeRequest).
    Episode,
    /// `state`: [`StateMsg`](crate::StateMsg).
    State,
    /// `action`: [`ActionMsg`](crate::ActionMsg).
    Action,
    /// `rollout`: [`RolloutMsg`](crate::RolloutMsg).
    Rollout,
    /// `policy`: [`PolicyMsg`](crate::PolicyMsg).
    Policy,
    /// `prediction`: [`PredictionMsg`](crate::PredictionMsg).
    Prediction,
    /// `status/<node>`: [`StatusMsg`](crate::StatusMsg).
    Status(NodeName),
    /// `alive/<node>`: liveliness token.
    Alive(NodeName),
}

impl Channel {
    /// The key's part after `pilco/<run>/`, e.g. `rollout` or `status/learner`.
    pub fn suffix(&self) -> String {
        match self {
            Channel::Episode => "episode".into(),
            Channel::State => "state".into(),
            Channel::Action => "action".into(),
            Channel::Rollout => "rollout".into(),
            Channel::Policy => "policy".into(),
            Channel::Prediction => "prediction".into(),
            Channel::Status(node) => format!("status/{node}"),
            Channel::Alive(node) => format!("alive/{node}"),
        }
    }
}

/// The key expressions of one run, `pilco/<run>/...`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunKeys {
    run: RunName,
    prefix: String,
    #[cfg(feature = "transport")]
    zenoh: crate::zenoh_keys::ZenohKeys,
}

impl RunKeys {
    /// The keys of run `run`.
    ///
    /// The only error is a literal chunk refused by Zenoh (with the
    /// `transport` feature), which the unit tests rule out; it is reported
    /// rather than panicking.
    pub fn new(run: RunName) -> Result<Self, NameError> {
        Ok(RunKeys {
            prefix: format!("{ROOT}/{run}"),
            #[cfg(feature = "transport")]
            zenoh: crate::zenoh_keys::ZenohKeys::new(&run)?,
            run,
        })
    }

    /// Validates `run` and returns its keys.
    pub fn for_run(run: &str) -> Result<Self, NameError> {
        Self::new(RunName::new(run)?)
    }

    /// The run name.
    pub fn run(&self) -> &RunName {
        &self.run
    }

    /// `pilco/<run>`, as text.
    pub fn prefix_str(&self) -> &str {
        &self.prefix
    }

    /// The key of `channel`, as text, e.g. `pilco/<run>/rollout`.
    pub fn key_str(&self, channel: &Channel) -> String {
        format!("{}/{}", self.prefix, channel.suffix())
    }

    #[cfg(feature = "transport")]
    pub(crate) fn zenoh(&self) -> &crate::zenoh_keys::ZenohKeys {
        &self.zenoh
    }

    /// The log topic of a sample on `key` that failed the sender check:
    /// `pilco/<run>/rejected/<rest of key>` (a key outside the run keeps all
    /// its text after `rejected/`).
    pub fn rejected_topic(&self, key: &str) -> String {
        let rest = key
            .strip_prefix(self.prefix.as_str())
            .and_then(|r| r.strip_prefix('/'))
            .unwrap_or(key);
        format!("{}/{REJECTED}/{rest}", self.prefix)
    }

    /// What a concrete key of this run carries, or `None` for a key outside
    /// the run or not part of the protocol. Takes any text (a Zenoh key
    /// expression derefs to it).
    pub fn classify(&self, key: &str) -> Option<Channel> {
        let rest = key.strip_prefix(self.prefix.as_str())?.strip_prefix('/')?;
        match rest {
            "episode" => Some(Channel::Episode),
            "state" => Some(Channel::State),
            "action" => Some(Channel::Action),
            "rollout" => Some(Channel::Rollout),
            "policy" => Some(Channel::Policy),
            "prediction" => Some(Channel::Prediction),
            _ => {
                let (kind, node) = rest.split_once('/')?;
                let node = NodeName::new(node).ok()?;
                match kind {
                    "status" => Some(Channel::Status(node)),
                    "alive" => Some(Channel::Alive(node)),
                    _ => None,
                }
            }
        }
    }
}

/// Prefix of a study's namespace: `pilco/study-<id>/`.
pub const STUDY_PREFIX: &str = "study-";

/// The keys of a study spread over machines: the run namespace
/// `study-<id>` (so liveliness uses the same [`RunKeys`] machinery as a
/// run: `pilco/study-<id>/alive/<worker>`), and `pilco/study-<id>/work`,
/// the coordinator's queryable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StudyKeys {
    id: String,
    run: RunKeys,
}

impl StudyKeys {
    /// The keys of study `id` (a valid run-name chunk once prefixed).
    pub fn new(id: &str) -> Result<Self, NameError> {
        Ok(StudyKeys {
            id: id.to_owned(),
            run: RunKeys::for_run(&format!("{STUDY_PREFIX}{id}"))?,
        })
    }

    /// The study id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The study's namespace as a run's keys (for its liveliness tokens).
    pub fn run_keys(&self) -> &RunKeys {
        &self.run
    }

    /// `pilco/study-<id>/work`: the coordinator's queryable.
    pub fn work_str(&self) -> String {
        format!("{}/work", self.run.prefix_str())
    }

    /// `pilco/*/work`: every study's queryable (a worker looking for one).
    pub fn any_work_str() -> String {
        format!("{ROOT}/*/work")
    }

    /// The study whose `work` key `key` is, if it is one.
    pub fn from_work_key(key: &str) -> Option<Self> {
        let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
        let (run, tail) = rest.split_once('/')?;
        let id = run.strip_prefix(STUDY_PREFIX)?;
        (tail == "work").then(|| Self::new(id).ok()).flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_keys_of_a_run() {
        let keys = RunKeys::for_run("valve-42").unwrap();
        let node = NodeName::new("sim-valve").unwrap();
        assert_eq!(keys.prefix_str(), "pilco/valve-42");
        assert_eq!(keys.key_str(&Channel::Episode), "pilco/valve-42/episode");
        assert_eq!(keys.key_str(&Channel::State), "pilco/valve-42/state");
        assert_eq!(keys.key_str(&Channel::Action), "pilco/valve-42/action");
        assert_eq!(keys.key_str(&Channel::Rollout), "pilco/valve-42/rollout");
        assert_eq!(keys.key_str(&Channel::Policy), "pilco/valve-42/policy");
        assert_eq!(
            keys.key_str(&Channel::Prediction),
            "pilco/valve-42/prediction"
        );
        assert_eq!(
            keys.key_str(&Channel::Status(node.clone())),
            "pilco/valve-42/status/sim-valve"
        );
        assert_eq!(
            keys.key_str(&Channel::Alive(node)),
            "pilco/valve-42/alive/sim-valve"
        );
        assert_eq!(keys.run().as_str(), "valve-42");
    }

    #[test]
    fn plain_classify_round_trips() {
        let keys = RunKeys::for_run("r1").unwrap();
        let node = NodeName::new("learner").unwrap();
        for channel in [
            Channel::Episode,
            Channel::State,
            Channel::Action,
            Channel::Rollout,
            Channel::Policy,
            Channel::Prediction,
            Channel::Status(node.clone()),
            Channel::Alive(node),
        ] {
            assert_eq!(keys.classify(&keys.key_str(&channel)), Some(channel));
        }
        let other = RunKeys::for_run("r10").unwrap();
        assert_eq!(keys.classify(&other.key_str(&Channel::State)), None);
        assert_eq!(keys.classify("pilco/r1/bogus"), None);
        assert_eq!(keys.classify("pilco/r1/status/a/b"), None);
    }

    #[test]
    fn study_keys_round_trip() {
        let k = StudyKeys::new("valve-20261221-020000").unwrap();
        assert_eq!(k.work_str(), "pilco/study-valve-20261221-020000/work");
        assert_eq!(k.run_keys().run().as_str(), "study-valve-20261221-020000");
        assert_eq!(StudyKeys::from_work_key(&k.work_str()), Some(k));
        assert_eq!(StudyKeys::from_work_key("pilco/valve-1/work"), None);
        assert_eq!(StudyKeys::from_work_key("pilco/study-x/state"), None);
        assert_eq!(StudyKeys::from_work_key("pilco/study-x/work/y"), None);
        assert!(StudyKeys::new("a/b").is_err());
        assert_eq!(StudyKeys::any_work_str(), "pilco/*/work");
    }

    #[test]
    fn rejected_topics() {
        let keys = RunKeys::for_run("r1").unwrap();
        let topic = keys.rejected_topic("pilco/r1/state");
        assert_eq!(topic, "pilco/r1/rejected/state");
        assert!(is_rejected_topic(&topic));
        assert_eq!(keys.classify(&topic), None);
        assert_eq!(
            keys.rejected_topic("pilco/r1/status/learner"),
            "pilco/r1/rejected/status/learner"
        );
        assert!(!is_rejected_topic("pilco/r1/state"));
        assert!(!is_rejected_topic("pilco/rejected"));
        assert!(!is_rejected_topic("other/r1/rejected/state"));
    }

    #[test]
    fn run_names_are_validated() {
        for ok in ["a", "valve", "robotino-mug_2024.01", "Run-ÄÖ"] {
            RunName::new(ok).unwrap_or_else(|e| panic!("{ok}: {e}"));
        }
        assert_eq!(RunName::new(""), Err(NameError::Empty { what: "run" }));
        for (bad, ch) in [
            ("a/b", '/'),
            ("a*", '*'),
            ("**", '*'),
            ("$x", '$'),
            ("a?b", '?'),
            ("a#b", '#'),
            ("a b", ' '),
            ("a\tb", '\t'),
        ] {
            let err = RunName::new(bad).unwrap_err();
            assert_eq!(
                err,
                NameError::ForbiddenChar {
                    what: "run",
                    name: bad.into(),
                    ch
                },
                "{bad}"
            );
            assert!(err.to_string().contains("forbidden character"), "{err}");
        }
        assert!(matches!(
            RunName::new("@admin"),
            Err(NameError::ReservedPrefix { .. })
        ));
        let long = "x".repeat(MAX_NAME_LEN + 1);
        assert!(matches!(
            RunName::new(&long),
            Err(NameError::TooLong { .. })
        ));
        assert!(RunName::new(&"x".repeat(MAX_NAME_LEN)).is_ok());
        assert_eq!(
            NodeName::new("a/b").unwrap_err().to_string(),
            "node name \"a/b\" contains the forbidden character '/' (no '/', '*', '$', '?', '#', whitespace or control characters)"
        );
        let parsed: RunName = "valve".parse().unwrap();
        assert_eq!(parsed.to_string(), "valve");
    }
}
