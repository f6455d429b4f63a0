//! The keys of [`crate::keys`] as Zenoh key expressions (the `transport`
//! feature).
//!
//! Every name is checked by Zenoh when it is made ([`ChunkKey::new`]), and a
//! run's keys are built once from checked chunks, so handing out a key
//! expression never fails afterwards.

use crate::keys::{NameError, NodeName, RunKeys, RunName, ROOT};
use zenoh::key_expr::{keyexpr, KeyExpr, OwnedKeyExpr};

/// A name checked by Zenoh as one key chunk.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub(crate) struct ChunkKey(OwnedKeyExpr);

impl ChunkKey {
    pub(crate) fn new(what: &'static str, name: &str) -> Result<Self, NameError> {
        OwnedKeyExpr::new(name)
            .map(ChunkKey)
            .map_err(|e| NameError::NotAKeyChunk {
                what,
                name: name.to_owned(),
                reason: e.to_string(),
            })
    }
}

fn chunk(s: &'static str) -> Result<&'static keyexpr, NameError> {
    keyexpr::new(s).map_err(|e| NameError::NotAKeyChunk {
        what: "literal",
        name: s.to_owned(),
        reason: e.to_string(),
    })
}

/// A run's key expressions, built once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ZenohKeys {
    prefix: OwnedKeyExpr,
    episode: OwnedKeyExpr,
    state: OwnedKeyExpr,
    action: OwnedKeyExpr,
    rollout: OwnedKeyExpr,
    policy: OwnedKeyExpr,
    prediction: OwnedKeyExpr,
    status_prefix: OwnedKeyExpr,
    alive_prefix: OwnedKeyExpr,
    status_all: OwnedKeyExpr,
    alive_all: OwnedKeyExpr,
    all: OwnedKeyExpr,
}

impl ZenohKeys {
    pub(crate) fn new(run: &RunName) -> Result<Self, NameError> {
        let root = OwnedKeyExpr::from(chunk(ROOT)?);
        let prefix = &root / run.as_keyexpr();
        let status_prefix = &prefix / chunk("status")?;
        let alive_prefix = &prefix / chunk("alive")?;
        Ok(ZenohKeys {
            episode: &prefix / chunk("episode")?,
            state: &prefix / chunk("state")?,
            action: &prefix / chunk("action")?,
            rollout: &prefix / chunk("rollout")?,
            policy: &prefix / chunk("policy")?,
            prediction: &prefix / chunk("prediction")?,
            status_all: &status_prefix / chunk("*")?,
            alive_all: &alive_prefix / chunk("*")?,
            all: &prefix / chunk("**")?,
            status_prefix,
            alive_prefix,
            prefix,
        })
    }
}

impl RunName {
    /// The name as a Zenoh key chunk.
    pub fn as_keyexpr(&self) -> &keyexpr {
        &self.chunk_key().0
    }
}

impl NodeName {
    /// The name as a Zenoh key chunk.
    pub fn as_keyexpr(&self) -> &keyexpr {
        &self.chunk_key().0
    }
}

impl RunKeys {
    /// `pilco/<run>`.
    pub fn prefix(&self) -> KeyExpr<'static> {
        self.zenoh().prefix.clone().into()
    }

    /// `pilco/<run>/episode`.
    pub fn episode(&self) -> KeyExpr<'static> {
        self.zenoh().episode.clone().into()
    }

    /// `pilco/<run>/state`.
    pub fn state(&self) -> KeyExpr<'static> {
        self.zenoh().state.clone().into()
    }

    /// `pilco/<run>/action`.
    pub fn action(&self) -> KeyExpr<'static> {
        self.zenoh().action.clone().into()
    }

    /// `pilco/<run>/rollout`.
    pub fn rollout(&self) -> KeyExpr<'static> {
        self.zenoh().rollout.clone().into()
    }

    /// `pilco/<run>/policy`.
    pub fn policy(&self) -> KeyExpr<'static> {
        self.zenoh().policy.clone().into()
    }

    /// `pilco/<run>/prediction`.
    pub fn prediction(&self) -> KeyExpr<'static> {
        self.zenoh().prediction.clone().into()
    }

    /// `pilco/<run>/status/<node>`.
    pub fn status(&self, node: &NodeName) -> KeyExpr<'static> {
        (&self.zenoh().status_prefix / node.as_keyexpr()).into()
    }

    /// `pilco/<run>/status/*`: every node's status.
    pub fn status_all(&self) -> KeyExpr<'static> {
        self.zenoh().status_all.clone().into()
    }

    /// `pilco/<run>/alive/<node>`.
    pub fn alive(&self, node: &NodeName) -> KeyExpr<'static> {
        (&self.zenoh().alive_prefix / node.as_keyexpr()).into()
    }

    /// `pilco/<run>/alive/*`: every node's liveliness token.
    pub fn alive_all(&self) -> KeyExpr<'static> {
        self.zenoh().alive_all.clone().into()
    }

    /// `pilco/<run>/**`: everything of the run.
    pub fn all(&self) -> KeyExpr<'static> {
        self.zenoh().all.clone().into()
    }
}

#[cfg(test)]
mod tests {
    use crate::keys::{Channel, NodeName, RunKeys};
    use zenoh::key_expr::keyexpr;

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
    fn the_key_expressions_spell_the_plain_keys() {
        let keys = RunKeys::for_run("valve-42").unwrap();
        let node = NodeName::new("sim-valve").unwrap();
        assert_eq!(keys.prefix().as_str(), keys.prefix_str());
        for (channel, key) in [
            (Channel::Episode, keys.episode()),
            (Channel::State, keys.state()),
            (Channel::Action, keys.action()),
            (Channel::Rollout, keys.rollout()),
            (Channel::Policy, keys.policy()),
            (Channel::Prediction, keys.prediction()),
            (Channel::Status(node.clone()), keys.status(&node)),
            (Channel::Alive(node.clone()), keys.alive(&node)),
        ] {
            assert_eq!(keys.key_str(&channel), key.as_str());
        }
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
            keys.prediction(),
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
        assert_eq!(keys.classify(&keys.prediction()), Some(Channel::Prediction));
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
}
