//! Noticing a run that makes no progress, and naming the node that is
//! silent.
//!
//! Every episode is a chain of messages, each of which one node owes the
//! next: the learner's request, then the plant's state `(episode, step)`,
//! the runner's action for it, the plant's next state ... and the plant's
//! rollout; then the learner's next request. [`StallWatch`] follows that
//! chain and, at any time, says whose turn it is and since when
//! ([`Silence`]):
//!
//! * a request with no state of its episode yet, or an answered state with
//!   no later state (or rollout): the **plant** is silent;
//! * a state with no action for it: the **runner** is silent (in real time
//!   the plant keeps stepping, so this counts from the first unanswered
//!   state);
//! * an answered episode with no next request: the **learner** is silent,
//!   unless its last status says it is busy (starting, training or
//!   optimising) — then only its liveliness counts;
//! * a participant whose liveliness token is gone is silent from then on,
//!   until its token is back.
//!
//! `lab` reports a silence longer than [`StallLimits::notice`] on its
//! progress output, says when the node is back, and stops the run with an
//! error naming the node once the silence reaches [`StallLimits::limit`]
//! (see `watch` in `run.rs`). The learner's own re-issue of an interrupted
//! episode (a participant's token reappearing, `learner::node`) is what
//! lets the run go on when the node comes back; this module only watches.

use bus::{ActionMsg, AliveEvent, EpisodeRequest, Phase, StateMsg, StatusMsg};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// How long a node may be silent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StallLimits {
    /// A silence this long is reported, naming the node.
    pub notice: Duration,
    /// A silence this long stops the run with an error naming the node.
    pub limit: Duration,
}

impl Default for StallLimits {
    fn default() -> Self {
        StallLimits {
            notice: Duration::from_millis(1500),
            limit: Duration::from_secs(120),
        }
    }
}

/// A node that owes the run its next message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Silence {
    /// The node's name.
    pub node: String,
    /// Since when it owes it.
    pub since: Instant,
    /// What the run waits for from it, e.g. "the action for episode 2,
    /// step 5".
    pub owes: String,
}

/// The node names the watch assigns silences to.
#[derive(Debug, Clone)]
pub struct Roles {
    /// The plant's node name.
    pub plant: String,
    /// The policy runner's node name.
    pub runner: String,
    /// The learner's node name.
    pub learner: String,
}

/// The newest episode request and how far its episode got.
#[derive(Debug, Clone)]
struct InFlight {
    wire: u64,
    horizon: u32,
    at: Instant,
    /// When each state of this episode was seen, by step.
    states: BTreeMap<u32, Instant>,
    /// The newest action of this episode: step and when.
    action: Option<(u32, Instant)>,
    answered: bool,
}

/// Follows a run's messages; see the module docs.
#[derive(Debug)]
pub struct StallWatch {
    roles: Roles,
    started: Instant,
    episode: Option<InFlight>,
    /// When the newest episode was answered (its rollout accepted).
    answered_at: Option<Instant>,
    /// The learner's newest phase and when it was reported.
    learner_phase: Option<(Phase, Instant)>,
    /// Participants whose liveliness token is gone, and since when.
    gone: BTreeMap<String, Instant>,
}

impl StallWatch {
    /// A watch of a run whose nodes are `roles`, starting at `now`.
    pub fn new(roles: Roles, now: Instant) -> Self {
        StallWatch {
            roles,
            started: now,
            episode: None,
            answered_at: None,
            learner_phase: None,
            gone: BTreeMap::new(),
        }
    }

    /// The learner requested an episode (a re-issue replaces the old one).
    pub fn on_request(&mut self, request: &EpisodeRequest, now: Instant) {
        let newer = self
            .episode
            .as_ref()
            .is_none_or(|e| request.episode > e.wire);
        if newer {
            self.episode = Some(InFlight {
                wire: request.episode,
                horizon: request.horizon,
                at: now,
                states: BTreeMap::new(),
                action: None,
                answered: false,
            });
        }
    }

    /// The plant published a state.
    pub fn on_state(&mut self, state: &StateMsg, now: Instant) {
        let Some(e) = self.episode.as_mut().filter(|e| e.wire == state.episode) else {
            return;
        };
        e.states.entry(state.step).or_insert(now);
    }

    /// The runner published an action.
    pub fn on_action(&mut self, action: &ActionMsg, now: Instant) {
        let Some(e) = self.episode.as_mut().filter(|e| e.wire == action.episode) else {
            return;
        };
        if e.action.is_none_or(|(step, _)| action.step > step) {
            e.action = Some((action.step, now));
        }
    }

    /// An episode was answered: `lab` accepted the rollout of wire episode
    /// `wire`.
    pub fn on_answered(&mut self, wire: u64, now: Instant) {
        if let Some(e) = self.episode.as_mut().filter(|e| e.wire == wire) {
            e.answered = true;
            self.answered_at = Some(now);
        }
    }

    /// A node reported its status.
    pub fn on_status(&mut self, status: &StatusMsg, now: Instant) {
        if status.node == self.roles.learner {
            self.learner_phase = Some((status.phase, now));
        }
    }

    /// A liveliness token appeared or went.
    pub fn on_alive(&mut self, event: &AliveEvent, now: Instant) {
        let node = event.node.as_str();
        let roles = &self.roles;
        if node != roles.plant && node != roles.runner && node != roles.learner {
            return;
        }
        if event.alive {
            self.gone.remove(node);
        } else {
            self.gone.entry(node.to_owned()).or_insert(now);
        }
    }

    /// The node that owes the run its next message, if any.
    pub fn silence(&self) -> Option<Silence> {
        if let Some((node, &since)) = self.gone.iter().min_by_key(|(_, at)| **at) {
            return Some(Silence {
                node: node.clone(),
                since,
                owes: "its liveliness token to come back".into(),
            });
        }
        let silence = |node: &String, since: Instant, owes: String| {
            Some(Silence {
                node: node.clone(),
                since,
                owes,
            })
        };
        match &self.episode {
            Some(e) if !e.answered => {
                let wire = e.wire;
                // The first state no action answers yet.
                let first_unanswered = match e.action {
                    Some((answered, _)) => e.states.range(answered + 1..).next(),
                    None => e.states.iter().next(),
                };
                if let Some((step, &since)) = first_unanswered {
                    return silence(
                        &self.roles.runner,
                        since,
                        format!("the action for episode {wire}, step {step}"),
                    );
                }
                let newest_state = e.states.values().max().copied();
                let last = [Some(e.at), newest_state, e.action.map(|a| a.1)]
                    .into_iter()
                    .flatten()
                    .max()
                    .unwrap_or(e.at);
                let owes = match e.action {
                    // (With states but no action, the runner owes it.)
                    None => format!("the first state of episode {wire}"),
                    Some((step, _)) if step + 1 >= e.horizon => {
                        format!("the rollout of episode {wire}")
                    }
                    Some((step, _)) => format!("the state of episode {wire}, step {}", step + 1),
                };
                silence(&self.roles.plant, last, owes)
            }
            _ => {
                let busy = self.learner_phase.is_none_or(|(phase, _)| {
                    matches!(phase, Phase::Starting | Phase::Training | Phase::Optimising)
                });
                if busy {
                    return None;
                }
                let since = [
                    Some(self.started),
                    self.answered_at,
                    self.learner_phase.map(|p| p.1),
                ]
                .into_iter()
                .flatten()
                .max()
                .unwrap_or(self.started);
                silence(
                    &self.roles.learner,
                    since,
                    "the next episode request".into(),
                )
            }
        }
    }
}

/// What a [`StallWatch`]'s silence means for the run now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// Nothing to say.
    Quiet,
    /// A node has just become silent for longer than the notice.
    Silent(Silence),
    /// The node reported silent before is speaking again, after this long.
    Back {
        /// Its name.
        node: String,
        /// How long it was silent.
        after: Duration,
    },
    /// A node has been silent for the limit: the run stops.
    TooLong(Silence),
}

/// Turns successive silences into what to report: each silence once when
/// it passes the notice, its end once, and the limit.
#[derive(Debug, Default)]
pub struct Reporter {
    limits: StallLimits,
    noticed: Option<Silence>,
}

impl Reporter {
    /// A reporter with these limits.
    pub fn new(limits: StallLimits) -> Self {
        Reporter {
            limits,
            noticed: None,
        }
    }

    /// What to report about `silence` at `now`.
    pub fn judge(&mut self, silence: Option<Silence>, now: Instant) -> Verdict {
        let ongoing = silence.filter(|s| now.duration_since(s.since) >= self.limits.notice);
        if let Some(s) = &ongoing {
            if now.duration_since(s.since) >= self.limits.limit {
                return Verdict::TooLong(s.clone());
            }
        }
        let same = |a: &Silence, b: &Silence| a.node == b.node;
        match (self.noticed.take(), ongoing) {
            (Some(old), Some(new)) if same(&old, &new) => {
                self.noticed = Some(old);
                Verdict::Quiet
            }
            (Some(old), _) => Verdict::Back {
                node: old.node,
                after: now.duration_since(old.since),
            },
            (None, Some(new)) => {
                self.noticed = Some(new.clone());
                Verdict::Silent(new)
            }
            (None, None) => Verdict::Quiet,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions
    use super::*;
    use bus::{EpisodeMode, NodeName};

    fn roles() -> Roles {
        Roles {
            plant: "sim-valve".into(),
            runner: "policy-runner".into(),
            learner: "learner".into(),
        }
    }

    fn request(wire: u64) -> EpisodeRequest {
        EpisodeRequest {
            episode: wire,
            policy_version: 0,
            horizon: 3,
            mode: EpisodeMode::Random,
            seed: 7,
        }
    }

    fn state(wire: u64, step: u32) -> StateMsg {
        StateMsg {
            episode: wire,
            step,
            t_secs: 0.0,
            x: vec![0.0, 0.0],
        }
    }

    fn action(wire: u64, step: u32) -> ActionMsg {
        ActionMsg {
            episode: wire,
            step,
            policy_version: 0,
            u: vec![0.0],
        }
    }

    fn status(phase: Phase) -> StatusMsg {
        StatusMsg {
            node: "learner".into(),
            phase,
            episode: None,
            iteration: None,
            predicted_j: None,
            nlml: None,
            elapsed_secs: 0.0,
            timings: Vec::new(),
            message: String::new(),
        }
    }

    fn owner(w: &StallWatch) -> Option<(String, String)> {
        w.silence().map(|s| (s.node, s.owes))
    }

    #[test]
    fn the_node_owing_the_next_message_is_named() {
        let t0 = Instant::now();
        let mut w = StallWatch::new(roles(), t0);
        // Before any status the learner counts as starting: not silent.
        assert_eq!(owner(&w), None);
        w.on_status(&status(Phase::Rollout), t0);
        assert_eq!(owner(&w).unwrap().0, "learner");
        w.on_request(&request(0), t0);
        assert_eq!(
            owner(&w).unwrap(),
            ("sim-valve".into(), "the first state of episode 0".into())
        );
        w.on_state(&state(0, 0), t0);
        assert_eq!(
            owner(&w).unwrap(),
            (
                "policy-runner".into(),
                "the action for episode 0, step 0".into()
            )
        );
        w.on_action(&action(0, 0), t0);
        assert_eq!(
            owner(&w).unwrap(),
            ("sim-valve".into(), "the state of episode 0, step 1".into())
        );
        // Messages of another episode change nothing.
        w.on_state(&state(5, 1), t0);
        assert_eq!(owner(&w).unwrap().0, "sim-valve");
        w.on_state(&state(0, 1), t0);
        w.on_action(&action(0, 1), t0);
        w.on_state(&state(0, 2), t0);
        w.on_action(&action(0, 2), t0);
        assert_eq!(
            owner(&w).unwrap(),
            ("sim-valve".into(), "the rollout of episode 0".into())
        );
        w.on_answered(0, t0);
        // The learner is training: busy, not silent; then idle: silent.
        w.on_status(&status(Phase::Training), t0);
        assert_eq!(owner(&w), None);
        w.on_status(&status(Phase::Rollout), t0);
        assert_eq!(owner(&w).unwrap().0, "learner");
        // A re-issued request starts the chain again.
        w.on_request(&request(1), t0);
        assert_eq!(owner(&w).unwrap().0, "sim-valve");
        // A gone token names its node whatever the chain says.
        let gone = AliveEvent {
            node: NodeName::new("policy-runner").unwrap(),
            alive: false,
        };
        w.on_alive(&gone, t0);
        assert_eq!(
            owner(&w).unwrap(),
            (
                "policy-runner".into(),
                "its liveliness token to come back".into()
            )
        );
        w.on_alive(
            &AliveEvent {
                alive: true,
                ..gone
            },
            t0,
        );
        assert_eq!(owner(&w).unwrap().0, "sim-valve");
    }

    #[test]
    fn in_real_time_a_silent_runner_counts_from_its_first_unanswered_state() {
        let t0 = Instant::now();
        let later = t0 + Duration::from_secs(1);
        let mut w = StallWatch::new(roles(), t0);
        w.on_request(&request(0), t0);
        w.on_state(&state(0, 0), t0);
        // The plant steps on without the action.
        w.on_state(&state(0, 1), later);
        let s = w.silence().unwrap();
        assert_eq!((s.node.as_str(), s.since), ("policy-runner", t0));
        // A late action for step 0 leaves step 1 unanswered, from its time.
        w.on_action(&action(0, 0), later);
        let s = w.silence().unwrap();
        assert_eq!((s.node.as_str(), s.since), ("policy-runner", later));
        assert_eq!(s.owes, "the action for episode 0, step 1");
        w.on_action(&action(0, 1), later);
        assert_eq!(w.silence().unwrap().node, "sim-valve");
    }

    #[test]
    fn the_reporter_says_each_silence_once_its_end_and_the_limit() {
        let limits = StallLimits {
            notice: Duration::from_secs(2),
            limit: Duration::from_secs(10),
        };
        let mut r = Reporter::new(limits);
        let t0 = Instant::now();
        let s = Silence {
            node: "sim-valve".into(),
            since: t0,
            owes: "x".into(),
        };
        let at = |secs: u64| t0 + Duration::from_secs(secs);
        assert_eq!(r.judge(Some(s.clone()), at(1)), Verdict::Quiet);
        assert_eq!(r.judge(Some(s.clone()), at(2)), Verdict::Silent(s.clone()));
        assert_eq!(r.judge(Some(s.clone()), at(3)), Verdict::Quiet);
        assert_eq!(
            r.judge(None, at(4)),
            Verdict::Back {
                node: "sim-valve".into(),
                after: Duration::from_secs(4)
            }
        );
        assert_eq!(r.judge(None, at(5)), Verdict::Quiet);
        assert_eq!(r.judge(Some(s.clone()), at(10)), Verdict::TooLong(s));
    }
}
