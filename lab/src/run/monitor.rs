//! What `lab` learns about a run from the bus: a thin driver of the
//! learner's protocol engine ([`learner::protocol`]). Requests and rollouts
//! are paired by the engine's rule ([`Pairing`]: a rollout answers a
//! request with the same wire episode, policy version and horizon; a
//! re-issued request supersedes the earlier one), whatever order they reach
//! `lab` in; each episode's index is the one the experiment's [`Schedule`]
//! gives its request.

use super::LEARNER;
use crate::resolve::Resolved;
use crate::results::{EpisodeSummary, LearnTimings, Summary};
use bus::{EpisodeRequest, Phase, PolicyMsg, PredictionMsg, RolloutMsg, StatusMsg};
use learner::protocol::{Paired, Pairing, Schedule};
use std::collections::BTreeMap;
use std::time::Instant;

/// What a run's `summary.json` says besides its episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct RunFacts {
    /// The run namespace.
    pub run: String,
    /// Whether the plant stepped in real time.
    pub realtime: bool,
    /// Start time (UTC, RFC 3339).
    pub started: String,
    /// Wall time of the whole run, seconds.
    pub wall_secs: f64,
    /// The run directory it started from (`--from`).
    pub from_run: Option<String>,
}

/// Everything `lab` learns about the run from the bus.
#[derive(Debug)]
pub struct Monitor {
    schedule: Schedule,
    pairing: Pairing,
    /// When each pending request (by wire episode) was seen.
    requested_at: BTreeMap<u64, Instant>,
    last_rollout_at: Option<Instant>,
    /// The accepted rollouts, by episode index (parallel to `episodes`).
    pub rollouts: Vec<RolloutMsg>,
    /// The accepted episodes, by index.
    pub episodes: Vec<EpisodeSummary>,
    /// The policies seen, by ascending version.
    pub policies: Vec<PolicyMsg>,
    /// The learner's predictions seen, by ascending policy version.
    pub predictions: Vec<PredictionMsg>,
    learn: BTreeMap<u32, LearnTimings>,
    learn_wall: BTreeMap<u32, f64>,
    /// Whether the learner said it is done.
    pub learner_done: bool,
    last_status: Option<StatusMsg>,
    /// One past the highest wire episode number seen.
    next_wire: u64,
}

impl Monitor {
    /// A monitor of a run of `resolved`'s experiment.
    pub fn new(resolved: &Resolved) -> Self {
        Monitor {
            schedule: Schedule::new(&resolved.experiment),
            pairing: Pairing::default(),
            requested_at: BTreeMap::new(),
            last_rollout_at: None,
            rollouts: Vec::new(),
            episodes: Vec::new(),
            policies: Vec::new(),
            predictions: Vec::new(),
            learn: BTreeMap::new(),
            learn_wall: BTreeMap::new(),
            learner_done: false,
            last_status: None,
            next_wire: 0,
        }
    }

    /// Episodes accepted so far.
    pub fn done(&self) -> usize {
        self.episodes.len()
    }

    /// The index of the episode `request` asks for: the schedule's; for a
    /// request the schedule does not know, the next free one.
    fn index_of(&self, request: &EpisodeRequest) -> u32 {
        self.schedule.find(request).map_or_else(
            || u32::try_from(self.episodes.len()).unwrap_or(u32::MAX),
            |plan| plan.index,
        )
    }

    /// A request was seen; returns the episode it completes if its rollout
    /// came first.
    pub fn on_request(
        &mut self,
        request: EpisodeRequest,
        resolved: &Resolved,
    ) -> Option<&EpisodeSummary> {
        let index = self.index_of(&request);
        if let Some(at) = self.last_rollout_at {
            self.learn_wall
                .entry(index)
                .or_insert(at.elapsed().as_secs_f64());
        }
        self.requested_at.insert(request.episode, Instant::now());
        self.next_wire = self.next_wire.max(request.episode.saturating_add(1));
        let (request, rollout) = self.pairing.on_request(request)?;
        self.accept(request, rollout, resolved)
    }

    /// A rollout was seen; returns the episode it completes, if any.
    pub fn on_rollout(
        &mut self,
        rollout: RolloutMsg,
        resolved: &Resolved,
    ) -> Option<&EpisodeSummary> {
        let episode = rollout.episode;
        match self.pairing.on_rollout(rollout) {
            Paired::Answered { request, rollout } => self.accept(request, rollout, resolved),
            Paired::Early => {
                tracing::debug!(episode, "rollout before its request");
                None
            }
            Paired::Mismatch { reason } => {
                tracing::warn!(
                    episode,
                    reason,
                    "rollout that does not answer its request ignored"
                );
                None
            }
            _ => {
                tracing::warn!(
                    episode,
                    "rollout of a superseded or unknown request ignored"
                );
                None
            }
        }
    }

    /// Takes an answered request into the episodes, at its index.
    fn accept(
        &mut self,
        request: EpisodeRequest,
        rollout: RolloutMsg,
        resolved: &Resolved,
    ) -> Option<&EpisodeSummary> {
        let rollout_secs = self
            .requested_at
            .remove(&request.episode)
            .map_or(0.0, |at| at.elapsed().as_secs_f64());
        // Requests superseded before this one will not be answered.
        self.requested_at.retain(|&wire, _| wire > request.episode);
        self.last_rollout_at = Some(Instant::now());
        let summary = self.summary(&request, &rollout, rollout_secs, resolved);
        Some(self.insert(summary, rollout))
    }

    /// Takes an episode of a log (a resumed run's earlier part).
    pub fn accept_logged(
        &mut self,
        request: &EpisodeRequest,
        rollout: &RolloutMsg,
        rollout_secs: f64,
        learn_wall_secs: Option<f64>,
        resolved: &Resolved,
    ) {
        if let Some(wall) = learn_wall_secs {
            self.learn_wall.insert(self.index_of(request), wall);
        }
        self.next_wire = self.next_wire.max(request.episode.saturating_add(1));
        let summary = self.summary(request, rollout, rollout_secs, resolved);
        self.insert(summary, rollout.clone());
    }

    fn summary(
        &self,
        request: &EpisodeRequest,
        rollout: &RolloutMsg,
        rollout_secs: f64,
        resolved: &Resolved,
    ) -> EpisodeSummary {
        let index = self.index_of(request);
        let success = resolved.plant.success(&rollout.states);
        let learn = match request.mode {
            bus::EpisodeMode::Random => None,
            bus::EpisodeMode::Policy => {
                let mut learn = self.learn.get(&index).cloned();
                if let Some(wall) = self.learn_wall.get(&index) {
                    learn.get_or_insert_with(LearnTimings::default).wall_secs = Some(*wall);
                }
                learn
            }
        };
        let transitions = rollout.actions_applied.len();
        EpisodeSummary {
            index,
            mode: request.mode,
            policy_version: request.policy_version,
            wire_episode: rollout.episode,
            cost: rollout.cost,
            success: success.map(|s| s.0),
            success_score: success.map(|s| s.1),
            transitions,
            total_transitions: transitions,
            late_steps: rollout.late_steps,
            rollout_secs,
            learn,
        }
    }

    /// Inserts an episode at its index (episodes come in order but for a
    /// rollout that overtook the one before), recounting the running
    /// transition totals.
    fn insert(&mut self, summary: EpisodeSummary, rollout: RolloutMsg) -> &EpisodeSummary {
        let at = self.episodes.partition_point(|e| e.index <= summary.index);
        self.episodes.insert(at, summary);
        self.rollouts.insert(at, rollout);
        let mut total = 0;
        for e in &mut self.episodes {
            total += e.transitions;
            e.total_transitions = total;
        }
        &self.episodes[at]
    }

    /// A policy was seen. A version seen again replaces the copy held (a
    /// learner restarted mid-run publishes the version it re-learned; the
    /// runner and the log's readers take the latest publication too).
    pub fn on_policy(&mut self, policy: PolicyMsg) {
        match self.policies.last_mut() {
            Some(last) if policy.version < last.version => {}
            Some(last) if policy.version == last.version => *last = policy,
            _ => self.policies.push(policy),
        }
    }

    /// A prediction was seen: the model of its iteration. As for policies,
    /// the latest publication of a version counts (a restarted learner
    /// publishes the version it was learning again).
    pub fn on_prediction(&mut self, prediction: PredictionMsg) {
        let index = u32::try_from(prediction.episode).unwrap_or(u32::MAX);
        match self.predictions.last_mut() {
            Some(last) if prediction.policy_version < last.policy_version => return,
            Some(last) if prediction.policy_version == last.policy_version => {
                self.learn.entry(index).or_default().model = Some(prediction.model_description());
                *last = prediction;
                return;
            }
            _ => {}
        }
        self.learn.entry(index).or_default().model = Some(prediction.model_description());
        self.predictions.push(prediction);
    }

    /// When the newest request still waiting for its rollout was seen, if
    /// one is (an episode in flight).
    pub fn in_flight_since(&self) -> Option<Instant> {
        self.requested_at.values().max().copied()
    }

    /// One past the highest wire episode number requested so far (0 if
    /// none): where a learner restarted mid-run starts numbering.
    pub fn next_wire(&self) -> u64 {
        self.next_wire
    }

    /// A status was seen.
    pub fn on_status(&mut self, status: StatusMsg) {
        if status.node == LEARNER {
            if status.phase == Phase::Done {
                self.learner_done = true;
            }
            if let (Some(episode), false) = (status.episode, status.timings.is_empty()) {
                let index = u32::try_from(episode).unwrap_or(u32::MAX);
                let t = self.learn.entry(index).or_default();
                for timing in &status.timings {
                    match timing.label.as_str() {
                        "train" => t.train_secs = Some(timing.secs),
                        "optimise" => t.optimise_secs = Some(timing.secs),
                        _ => {}
                    }
                }
                t.predicted_j = status.predicted_j;
                t.nlml = status.nlml;
            }
        }
        self.last_status = Some(status);
    }

    /// A resumed run goes on from here: the old learner's `Done` and the
    /// policies learned after the last completed episode do not count.
    pub fn resume_from_here(&mut self) {
        let done = self.episodes.len() as u64;
        let r = u64::from(self.schedule.random_episodes());
        let last_version = done.saturating_sub(r);
        self.policies.retain(|p| p.version <= last_version);
        self.predictions
            .retain(|p| p.policy_version <= last_version);
        self.pairing = Pairing::default();
        self.requested_at.clear();
        self.last_rollout_at = None;
        self.learner_done = false;
    }

    /// The run's `summary.json`: its episodes so far and `facts`.
    pub fn run_summary(&self, resolved: &Resolved, facts: RunFacts) -> Summary {
        let exp = &resolved.experiment;
        let last = self.episodes.last();
        Summary {
            experiment: exp.name.clone(),
            run: facts.run,
            seed: exp.seed,
            mean: exp.model.mean.to_string(),
            realtime: facts.realtime,
            started: facts.started,
            wall_secs: facts.wall_secs,
            final_cost: last.map(|e| e.cost),
            final_success: last.and_then(|e| e.success),
            success_unit: resolved.plant.declared_unit().map(str::to_owned),
            total_transitions: last.map_or(0, |e| e.total_transitions),
            from_run: facts.from_run,
            episodes: self.episodes.clone(),
            // What lab restarted is not on the bus: the caller adds it.
            restarts: Vec::new(),
        }
    }

    /// The progress bar's message.
    pub fn progress_message(&self) -> String {
        let mut parts = Vec::new();
        if let Some(s) = &self.last_status {
            if s.node == LEARNER {
                let phase = format!("{:?}", s.phase).to_lowercase();
                parts.push(phase);
                if s.phase == Phase::Optimising {
                    if let Some(it) = s.iteration {
                        parts.push(format!("eval {it}"));
                    }
                    if let Some(j) = s.predicted_j {
                        parts.push(format!("J {j:.3}"));
                    }
                }
            }
        }
        if let Some(e) = self.episodes.last() {
            parts.push(format!("last cost {:.3}", e.cost));
        }
        parts.join(" · ")
    }
}

/// The progress line of a finished episode.
pub fn episode_line(e: &EpisodeSummary, unit: &str) -> String {
    let success = match e.success {
        Some(true) => "success",
        Some(false) => "no success",
        None => "",
    };
    let score = e
        .success_score
        .map(|s| format!(" (final error {s:.2}{unit})"))
        .unwrap_or_default();
    let mode = match e.mode {
        bus::EpisodeMode::Random => "random",
        bus::EpisodeMode::Policy => "policy",
    };
    let model = e
        .learn
        .as_ref()
        .and_then(|l| l.model.as_deref())
        .map(|m| format!(", {m}"))
        .unwrap_or_default();
    format!(
        "episode {} ({mode}, policy v{}{model}): cost {:.3}, {success}{score}, {} transitions",
        e.index, e.policy_version, e.cost, e.total_transitions
    )
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions
    use super::*;
    use crate::resolve::{resolve, Overrides};
    use std::path::Path;

    fn request(wire: u64, index: u32, resolved: &Resolved) -> EpisodeRequest {
        Schedule::new(&resolved.experiment)
            .plan(index)
            .unwrap()
            .request(wire)
    }

    fn rollout(wire: u64, r: &EpisodeRequest, cost: f64) -> RolloutMsg {
        let n = r.horizon as usize;
        RolloutMsg {
            episode: wire,
            policy_version: r.policy_version,
            states: vec![vec![10.0, 0.0]; n + 1],
            actions_applied: vec![vec![0.0]; n],
            late_steps: 0,
            step_costs: vec![cost / (n + 1) as f64; n + 1],
            cost,
        }
    }

    #[test]
    fn monitor_matches_rollouts_to_requests_whatever_the_order() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/valve.toml");
        let resolved = resolve(&path, &Overrides::default(), &crate::resolve::PassThrough).unwrap();
        let mut m = Monitor::new(&resolved);
        let req: Vec<EpisodeRequest> = (0..5).map(|i| request(0, i, &resolved)).collect();
        let at = |i: usize, wire: u64| EpisodeRequest {
            episode: wire,
            ..req[i].clone()
        };
        // In order.
        m.on_request(at(0, 0), &resolved);
        assert!(m.on_rollout(rollout(0, &req[0], 1.0), &resolved).is_some());
        // The next request seen before the rollout of the one before.
        m.on_request(at(1, 1), &resolved);
        m.on_request(at(2, 2), &resolved);
        assert!(m.on_rollout(rollout(1, &req[1], 2.0), &resolved).is_some());
        // A rollout seen before its request: paired when the request comes.
        assert!(m.on_rollout(rollout(3, &req[3], 4.0), &resolved).is_none());
        assert_eq!(m.on_request(at(3, 3), &resolved).unwrap().index, 3);
        assert!(m.on_rollout(rollout(2, &req[2], 3.0), &resolved).is_some());
        // A re-issued request (same seed) supersedes the old wire number.
        m.on_request(at(4, 4), &resolved);
        m.on_request(at(4, 5), &resolved);
        assert!(m.on_rollout(rollout(4, &req[4], 9.0), &resolved).is_none());
        // A rollout of the wrong horizon does not answer.
        let mut short = rollout(5, &req[4], 8.0);
        short.states.pop();
        assert!(m.on_rollout(short, &resolved).is_none());
        assert!(m.on_rollout(rollout(5, &req[4], 5.0), &resolved).is_some());
        let costs: Vec<f64> = m.episodes.iter().map(|e| e.cost).collect();
        assert_eq!(costs, [1.0, 2.0, 3.0, 4.0, 5.0]);
        let indices: Vec<u32> = m.episodes.iter().map(|e| e.index).collect();
        assert_eq!(indices, [0, 1, 2, 3, 4]);
        let totals: Vec<usize> = m.episodes.iter().map(|e| e.total_transitions).collect();
        assert_eq!(totals, [15, 30, 45, 60, 75]);
        assert_eq!(m.pairing.pending().count(), 0);
        assert_eq!(m.next_wire(), 6);
        assert!(m.in_flight_since().is_none());
    }

    #[test]
    fn a_republished_policy_version_replaces_the_copy_held() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/valve.toml");
        let resolved = resolve(&path, &Overrides::default(), &crate::resolve::PassThrough).unwrap();
        let mut m = Monitor::new(&resolved);
        let policy = |version: u64, u: f64| PolicyMsg {
            version,
            controller: bus::ControllerParams::Random {
                bounds: bus::ActionBounds::symmetric(&[u]),
            },
            u_max: vec![u],
        };
        m.on_policy(policy(0, 1.0));
        m.on_policy(policy(1, 1.0));
        // A restarted learner: version 0 again, then the re-learned 1.
        m.on_policy(policy(0, 1.0));
        m.on_policy(policy(1, 2.0));
        m.on_policy(policy(2, 3.0));
        let held: Vec<(u64, f64)> = m.policies.iter().map(|p| (p.version, p.u_max[0])).collect();
        assert_eq!(held, [(0, 1.0), (1, 2.0), (2, 3.0)]);
        // A request in flight until its rollout is in.
        let r = request(0, 0, &resolved);
        m.on_request(r.clone(), &resolved);
        assert!(m.in_flight_since().is_some());
        assert!(m.on_rollout(rollout(0, &r, 1.0), &resolved).is_some());
        assert!(m.in_flight_since().is_none());
    }
}
