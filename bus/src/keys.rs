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
//! | `pilco/<run>/status/<node>` | [`StatusMsg`](crate::StatusMsg) |
//! | `pilco/<run>/alive/<node>` | liveliness token, no payload |

use std::fmt;
use std::str::FromStr;
use thiserror::Error;
use zenoh::key_expr::{keyexpr, KeyExpr, OwnedKeyExpr};

/// Top-level chunk of every PILCO Lab key.
pub const ROOT: &str = "pilco";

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
    /// Zenoh itself refused the name as a key chunk.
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

fn validate_chunk(what: &'static str, name: &str) -> Result<OwnedKeyExpr, NameError> {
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
    OwnedKeyExpr::new(name).map_err(|e| NameError::NotAKeyChunk {
        what,
        name: name.to_owned(),
        reason: e.to_string(),
    })
}

macro_rules! name_type {
    ($(#[$doc:meta])* $ty:ident, $what:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Hash)]
        pub struct $ty(OwnedKeyExpr);

        impl $ty {
            /// Validates `name`: one non-empty key chunk without '/', '*',
            /// '$', '?', '#', whitespace or control characters, not
            /// starting with '@', at most [`MAX_NAME_LEN`] bytes.
            pub fn new(name: &str) -> Result<Self, NameError> {
                validate_chunk($what, name).map($ty)
            }

            /// The name.
            pub fn as_str(&self) -> &str {
                self.0.as_str()
            }

            /// The name as a key chunk.
            pub fn as_keyexpr(&self) -> &keyexpr {
                &self.0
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
    /// `status/<node>`: [`StatusMsg`](crate::StatusMsg).
    Status(NodeName),
    /// `alive/<node>`: liveliness token.
    Alive(NodeName),
}

/// The key expressions of one run, `pilco/<run>/...`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunKeys {
    run: RunName,
    prefix: OwnedKeyExpr,
    episode: OwnedKeyExpr,
    state: OwnedKeyExpr,
    action: OwnedKeyExpr,
    rollout: OwnedKeyExpr,
    policy: OwnedKeyExpr,
    status_prefix: OwnedKeyExpr,
    alive_prefix: OwnedKeyExpr,
    status_all: OwnedKeyExpr,
    alive_all: OwnedKeyExpr,
    all: OwnedKeyExpr,
}

fn chunk(s: &'static str) -> Result<&'static keyexpr, NameError> {
    keyexpr::new(s).map_err(|e| NameError::NotAKeyChunk {
        what: "literal",
        name: s.to_owned(),
        reason: e.to_string(),
    })
}

impl RunKeys {
    /// The keys of run `run`.
    ///
    /// The only error is a literal chunk refused by Zenoh, which the unit
    /// tests rule out; it is reported rather than panicking.
    pub fn new(run: RunName) -> Result<Self, NameError> {
        let root = OwnedKeyExpr::from(chunk(ROOT)?);
        let prefix = &root / run.as_keyexpr();
        let status_prefix = &prefix / chunk("status")?;
        let alive_prefix = &prefix / chunk("alive")?;
        Ok(RunKeys {
            episode: &prefix / chunk("episode")?,
            state: &prefix / chunk("state")?,
            action: &prefix / chunk("action")?,
            rollout: &prefix / chunk("rollout")?,
            policy: &prefix / chunk("policy")?,
            status_all: &status_prefix / chunk("*")?,
            alive_all: &alive_prefix / chunk("*")?,
            all: &prefix / chunk("**")?,
            status_prefix,
            alive_prefix,
            prefix,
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

    /// `pilco/<run>`.
    pub fn prefix(&self) -> KeyExpr<'static> {
        self.prefix.clone().into()
    }

    /// `pilco/<run>/episode`.
    pub fn episode(&self) -> KeyExpr<'static> {
        self.episode.clone().into()
    }

    /// `pilco/<run>/state`.
    pub fn state(&self) -> KeyExpr<'static> {
        self.state.clone().into()
    }

    /// `pilco/<run>/action`.
    pub fn action(&self) -> KeyExpr<'static> {
        self.action.clone().into()
    }

    /// `pilco/<run>/rollout`.
    pub fn rollout(&self) -> KeyExpr<'static> {
        self.rollout.clone().into()
    }

    /// `pilco/<run>/policy`.
    pub fn policy(&self) -> KeyExpr<'static> {
        self.policy.clone().into()
    }

    /// `pilco/<run>/status/<node>`.
    pub fn status(&self, node: &NodeName) -> KeyExpr<'static> {
        (&self.status_prefix / node.as_keyexpr()).into()
    }

    /// `pilco/<run>/status/*`: every node's status.
    pub fn status_all(&self) -> KeyExpr<'static> {
        self.status_all.clone().into()
    }

    /// `pilco/<run>/alive/<node>`.
    pub fn alive(&self, node: &NodeName) -> KeyExpr<'static> {
        (&self.alive_prefix / node.as_keyexpr()).into()
    }

    /// `pilco/<run>/alive/*`: every node's liveliness token.
    pub fn alive_all(&self) -> KeyExpr<'static> {
        self.alive_all.clone().into()
    }

    /// `pilco/<run>/**`: everything of the run.
    pub fn all(&self) -> KeyExpr<'static> {
        self.all.clone().into()
    }

    /// What a concrete key of this run carries, or `None` for a key outside
    /// the run or not part of the protocol.
    pub fn classify(&self, key: &keyexpr) -> Option<Channel> {
        let rest = key
            .as_str()
            .strip_prefix(self.prefix.as_str())?
            .strip_prefix('/')?;
        match rest {
            "episode" => Some(Channel::Episode),
            "state" => Some(Channel::State),
            "action" => Some(Channel::Action),
            "rollout" => Some(Channel::Rollout),
            "policy" => Some(Channel::Policy),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_of_a_run() {
        let keys = RunKeys::for_run("valve-42").unwrap();
        let node = NodeName::new("sim-valve").unwrap();
        assert_eq!(keys.prefix().as_str(), "pilco/valve-42");
        assert_eq!(keys.episode().as_str(), "pilco/valve-42/episode");
        assert_eq!(keys.state().as_str(), "pilco/valve-42/state");
        assert_eq!(keys.action().as_str(), "pilco/valve-42/action");
        assert_eq!(keys.rollout().as_str(), "pilco/valve-42/rollout");
        assert_eq!(keys.policy().as_str(), "pilco/valve-42/policy");
        assert_eq!(
            keys.status(&node).as_str(),
            "pilco/valve-42/status/sim-valve"
        );
        assert_eq!(keys.alive(&node).as_str(), "pilco/valve-42/alive/sim-valve");
        assert_eq!(keys.status_all().as_str(), "pilco/valve-42/status/*");
        assert_eq!(keys.alive_all().as_str(), "pilco/valve-42/alive/*");
        assert_eq!(keys.all().as_str(), "pilco/valve-42/**");
        assert_eq!(keys.run().as_str(), "valve-42");
    }

    #[test]
    fn all_matches_every_key_and_no_other_run() {
        let keys = RunKeys::for_run("a").unwrap();
        let other = RunKeys::for_run("ab").unwrap();
        let node = NodeName::new("n").unwrap();
        for k in [
            keys.episode(),
            keys.state(),
            keys.action(),
            keys.rollout(),
            keys.policy(),
            keys.status(&node),
            keys.alive(&node),
        ] {
            assert!(keys.all().intersects(&k), "{k}");
            assert!(!other.all().intersects(&k), "{k}");
        }
        assert!(keys.alive_all().intersects(&keys.alive(&node)));
        assert!(!keys.alive_all().intersects(&keys.status(&node)));
    }

    #[test]
    fn classify_round_trips() {
        let keys = RunKeys::for_run("r1").unwrap();
        let node = NodeName::new("learner").unwrap();
        assert_eq!(keys.classify(&keys.episode()), Some(Channel::Episode));
        assert_eq!(keys.classify(&keys.state()), Some(Channel::State));
        assert_eq!(keys.classify(&keys.action()), Some(Channel::Action));
        assert_eq!(keys.classify(&keys.rollout()), Some(Channel::Rollout));
        assert_eq!(keys.classify(&keys.policy()), Some(Channel::Policy));
        assert_eq!(
            keys.classify(&keys.status(&node)),
            Some(Channel::Status(node.clone()))
        );
        assert_eq!(
            keys.classify(&keys.alive(&node)),
            Some(Channel::Alive(node.clone()))
        );
        let other = RunKeys::for_run("r10").unwrap();
        assert_eq!(keys.classify(&other.state()), None);
        let junk = keyexpr::new("pilco/r1/bogus").unwrap();
        assert_eq!(keys.classify(junk), None);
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
