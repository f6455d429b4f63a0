//! Key ownership: which node of a run may write which key. The one table of
//! the protocol's writers; secure mode's access control
//! (`bus::secure::access_control`) is generated from it.
//!
//! | key | written by | how |
//! |---|---|---|
//! | `episode` | the learner | put |
//! | `policy` | the learner | put, and the queryable (declaration and replies) |
//! | `prediction` | the learner | put |
//! | `state`, `rollout` | the plant | put |
//! | `action` | the runner | put |
//! | `status/<node>` | `<node>` | put |
//! | `alive/<node>` | `<node>` | liveliness token |
//!
//! The recorder and `lab` write only their own `status/` and `alive/` keys;
//! every node of the run may read (subscribe to, query) every key.
//!
//! Plain data, no transport.

use crate::keys::{Channel, NameError, NodeName};

/// The learner's default node name.
pub const DEFAULT_LEARNER: &str = "learner";
/// The runner's default node name.
pub const DEFAULT_RUNNER: &str = "policy-runner";
/// The plant's default node name (varies per plant: lab gives each its
/// own).
pub const DEFAULT_PLANT: &str = "sim-valve";
/// The recorder's default node name.
pub const DEFAULT_RECORDER: &str = "recorder";
/// `lab`'s default node name.
pub const DEFAULT_LAB: &str = "lab";

/// The part a node plays in a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// Trains the model, optimises the policy, asks for episodes.
    Learner,
    /// The system being controlled: a simulator or a real-robot bridge.
    Plant,
    /// Evaluates the policy on each state.
    Runner,
    /// Records the bus; only reads.
    Recorder,
    /// The user's entry point (and, embedded, the router); only reads.
    Lab,
}

impl Role {
    /// Every role.
    pub const ALL: [Role; 5] = [
        Role::Learner,
        Role::Plant,
        Role::Runner,
        Role::Recorder,
        Role::Lab,
    ];
}

/// How a key is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Write {
    /// Publications (`put`).
    Put,
    /// A queryable's declaration and its replies.
    Queryable,
    /// A liveliness token.
    LivelinessToken,
}

/// Who writes a channel: a role of the run, or one named node (its own
/// `status/` and `alive/` keys).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Writer {
    /// The node playing this role.
    Role(Role),
    /// This node.
    Node(NodeName),
}

/// The channels written by one role (not counting every node's own
/// `status/<node>` and `alive/<node>`), with how.
const ROLE_WRITES: [(Channel, Role, Write); 7] = [
    (Channel::Episode, Role::Learner, Write::Put),
    (Channel::Policy, Role::Learner, Write::Put),
    (Channel::Policy, Role::Learner, Write::Queryable),
    (Channel::Prediction, Role::Learner, Write::Put),
    (Channel::State, Role::Plant, Write::Put),
    (Channel::Rollout, Role::Plant, Write::Put),
    (Channel::Action, Role::Runner, Write::Put),
];

impl Channel {
    /// Who may write this channel, and how: every way it is written.
    pub fn writers(&self) -> Vec<(Writer, Write)> {
        match self {
            Channel::Status(node) => vec![(Writer::Node(node.clone()), Write::Put)],
            Channel::Alive(node) => vec![(Writer::Node(node.clone()), Write::LivelinessToken)],
            channel => ROLE_WRITES
                .iter()
                .filter(|(c, _, _)| c == channel)
                .map(|(_, role, how)| (Writer::Role(*role), *how))
                .collect(),
        }
    }
}

/// The node names of one run, by role: which node is which, for the
/// router's access control in secure mode (`bus::secure`) and for every
/// node's sender checks (`bus::auth`: who a receiver expects on each key).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunNodes {
    /// The learner.
    pub learner: NodeName,
    /// The plant (its name varies: `sim-valve`, a bridge's `--node`, ...).
    pub plant: NodeName,
    /// The policy runner.
    pub runner: NodeName,
    /// The recorder.
    pub recorder: NodeName,
    /// `lab`.
    pub lab: NodeName,
}

impl RunNodes {
    /// `learner`, `sim-valve`, `policy-runner`, `recorder`, `lab`: the
    /// names `lab` gives a valve run's nodes.
    pub fn defaults() -> Result<Self, NameError> {
        Ok(RunNodes {
            learner: NodeName::new(DEFAULT_LEARNER)?,
            plant: NodeName::new(DEFAULT_PLANT)?,
            runner: NodeName::new(DEFAULT_RUNNER)?,
            recorder: NodeName::new(DEFAULT_RECORDER)?,
            lab: NodeName::new(DEFAULT_LAB)?,
        })
    }

    /// The node playing `role`.
    pub fn node(&self, role: Role) -> &NodeName {
        match role {
            Role::Learner => &self.learner,
            Role::Plant => &self.plant,
            Role::Runner => &self.runner,
            Role::Recorder => &self.recorder,
            Role::Lab => &self.lab,
        }
    }

    /// Every channel `role`'s node may write, with how: its role's
    /// channels, its own `status/<node>` and `alive/<node>`.
    pub fn writes(&self, role: Role) -> Vec<(Channel, Write)> {
        let node = self.node(role);
        let mut writes: Vec<(Channel, Write)> = ROLE_WRITES
            .iter()
            .filter(|(_, r, _)| *r == role)
            .map(|(c, _, how)| (c.clone(), *how))
            .collect();
        for own in [Channel::Status(node.clone()), Channel::Alive(node.clone())] {
            writes.extend(own.writers().into_iter().map(|(_, how)| (own.clone(), how)));
        }
        writes
    }

    /// The node that alone may put on `channel`: the owner a receiver
    /// expects, read off the one table of writers ([`Channel::writers`]);
    /// `None` for liveliness tokens (no payload: Zenoh's own).
    pub fn owner<'a>(&'a self, channel: &'a Channel) -> Option<&'a NodeName> {
        let (writer, _) = channel
            .writers()
            .into_iter()
            .find(|(_, how)| *how == Write::Put)?;
        match (writer, channel) {
            (Writer::Role(role), _) => Some(self.node(role)),
            (Writer::Node(_), Channel::Status(node)) => Some(node),
            (Writer::Node(_), _) => None,
        }
    }
}

/// The nodes of a valve run under their usual names (for the tests of
/// this table and of what is generated from it).
#[cfg(test)]
#[allow(clippy::expect_used)] // test support: a bad literal name is a test bug
pub(crate) fn test_nodes() -> RunNodes {
    RunNodes {
        plant: NodeName::new("valve").expect("a valid node name"),
        ..RunNodes::defaults().expect("the default names are valid")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::ownership::test_nodes as nodes;

    #[test]
    fn each_protocol_key_has_its_owner() {
        assert_eq!(
            Channel::Episode.writers(),
            [(Writer::Role(Role::Learner), Write::Put)]
        );
        assert_eq!(
            Channel::Policy.writers(),
            [
                (Writer::Role(Role::Learner), Write::Put),
                (Writer::Role(Role::Learner), Write::Queryable)
            ]
        );
        assert_eq!(
            Channel::Prediction.writers(),
            [(Writer::Role(Role::Learner), Write::Put)]
        );
        assert_eq!(
            Channel::State.writers(),
            [(Writer::Role(Role::Plant), Write::Put)]
        );
        assert_eq!(
            Channel::Rollout.writers(),
            [(Writer::Role(Role::Plant), Write::Put)]
        );
        assert_eq!(
            Channel::Action.writers(),
            [(Writer::Role(Role::Runner), Write::Put)]
        );
        let me = NodeName::new("me").unwrap();
        assert_eq!(
            Channel::Status(me.clone()).writers(),
            [(Writer::Node(me.clone()), Write::Put)]
        );
        assert_eq!(
            Channel::Alive(me.clone()).writers(),
            [(Writer::Node(me), Write::LivelinessToken)]
        );
    }

    #[test]
    fn readers_write_only_their_own_status_and_token() {
        let nodes = nodes();
        for role in [Role::Recorder, Role::Lab] {
            let node = nodes.node(role).clone();
            assert_eq!(
                nodes.writes(role),
                [
                    (Channel::Status(node.clone()), Write::Put),
                    (Channel::Alive(node), Write::LivelinessToken)
                ],
                "{role:?}"
            );
        }
        let plant = nodes.writes(Role::Plant);
        assert!(plant.contains(&(Channel::State, Write::Put)));
        assert!(plant.contains(&(Channel::Rollout, Write::Put)));
        assert!(!plant
            .iter()
            .any(|(c, _)| matches!(c, Channel::Policy | Channel::Episode | Channel::Action)));
        assert!(plant.contains(&(Channel::Alive(nodes.plant.clone()), Write::LivelinessToken)));
    }

    #[test]
    fn each_put_key_has_one_owner_node() {
        let n = |s: &str| NodeName::new(s).unwrap();
        let nodes = RunNodes {
            learner: n("l"),
            plant: n("p"),
            runner: n("r"),
            recorder: n("rec"),
            lab: n("lab"),
        };
        let status = n("some-node");
        for (channel, expected) in [
            (Channel::Episode, Some("l")),
            (Channel::Policy, Some("l")),
            (Channel::Prediction, Some("l")),
            (Channel::State, Some("p")),
            (Channel::Rollout, Some("p")),
            (Channel::Action, Some("r")),
            (Channel::Status(status.clone()), Some("some-node")),
            (Channel::Alive(status), None),
        ] {
            assert_eq!(
                nodes.owner(&channel).map(NodeName::as_str),
                expected,
                "{channel:?}"
            );
        }
        let defaults = RunNodes::defaults().unwrap();
        assert_eq!(defaults.plant.as_str(), DEFAULT_PLANT);
        assert_eq!(defaults.lab.as_str(), DEFAULT_LAB);
    }
}
