//! Supervision: a plant, runner or learner that dies mid-run is started
//! again (`lab run --restarts N`, default [`DEFAULT_RESTARTS`] per node; 0
//! stops the run at the first death, naming the node).
//!
//! * Every death is said on the progress output (`learner died (signal: 9
//!   (SIGKILL)); restarting it (attempt 1 of 3)`), logged at warning level
//!   with the node's last stderr lines, and listed in `summary.json`
//!   (`restarts`: node, attempt, how it ended, episodes done by then, its
//!   last stderr lines). A
//!   restarted node logs to `logs/<node>.<attempt>.log`, so the dead one's
//!   log stays as it was.
//! * **Plant and runner** start again at once with the same arguments.
//!   Their new liveliness token makes the learner re-issue an episode in
//!   flight under the next wire number (docs/protocol.md §5.4), and the
//!   runner fetches the policy the request names from the learner's
//!   queryable.
//! * **Learner**: started again with `--resume` on the run's own log as the
//!   recorder writes it (read up to its cut, as `lab run --resume` reads a
//!   log: one rule, `learner::offline`), so it goes on from the episodes so
//!   far; `--resume-exact` makes it re-learn its warm start bit for bit.
//!   The restart waits until the state the log gives is the run's state:
//!   [`SETTLE`] after the death (what the learner sent before it died has
//!   arrived), no episode in flight (the plant and runner finish the one the
//!   dead learner asked for; or it cannot end any more, because the plant,
//!   or in lockstep the runner, was restarted since it was requested), and
//!   the log on disk holding every episode `lab` counted. The new learner
//!   numbers its requests past every wire number used so far
//!   (`learner --first-wire`), so nothing it asks for is mistaken for an
//!   old request. The wait is bounded by `--silent-limit-secs`. A learner
//!   cannot be restarted in a run without a log (`--no-record`) or one
//!   started `--from` another run (the log lacks that run's data): the run
//!   stops as without restarts.
//! * After `N` restarts of one node, its next death stops the run with an
//!   error naming the node and its restarts. The recorder is not restarted
//!   (`recording.rs`: its death stops the run; `lab run --resume` goes on).

use super::{launch, recording, say, LabError, Monitor, Run, LEARNER, RUNNER};
use crate::children::{describe, Children, Exit};
use crate::results::Restart;
use indicatif::ProgressBar;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Restarts per node unless `--restarts` says otherwise.
pub const DEFAULT_RESTARTS: u32 = 3;

/// How long after a learner's death its restart waits at least, so that
/// whatever it published before it died (a request, a policy) has reached
/// `lab` and the recorder.
pub const SETTLE: Duration = Duration::from_secs(1);

/// How often a waiting learner restart reads the log.
const LOG_POLL: Duration = Duration::from_millis(200);

/// What [`Supervisor::on_exit`] made of a child's end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The run goes on (the node is restarted, or will be).
    GoesOn,
    /// The learner died after the run's last episode: nothing is left to
    /// learn, the run is done.
    Finished,
}

/// A learner waiting to be restarted.
#[derive(Debug)]
struct PendingLearner {
    attempt: u32,
    died: Instant,
    /// Whether the wait for the episode in flight was said.
    said_waiting: bool,
    last_read: Option<Instant>,
}

/// The run's supervisor; see the module docs.
#[derive(Debug)]
pub struct Supervisor {
    limit: u32,
    attempts: BTreeMap<String, u32>,
    /// Every restart so far.
    pub restarts: Vec<Restart>,
    learner: Option<PendingLearner>,
    /// When `lab` last restarted a node whose restart ends the episode in
    /// flight (the plant; in lockstep the runner too).
    episode_ended: Option<Instant>,
}

impl Supervisor {
    /// A supervisor restarting each node at most `limit` times.
    pub fn new(limit: u32) -> Self {
        Supervisor {
            limit,
            attempts: BTreeMap::new(),
            restarts: Vec::new(),
            learner: None,
            episode_ended: None,
        }
    }

    /// A child (not the recorder, not a learner that finished) ended:
    /// restarts it, or says why the run stops.
    pub async fn on_exit(
        &mut self,
        run: &Run<'_>,
        children: &mut Children,
        monitor: &Monitor,
        bar: &ProgressBar,
        exit: Exit,
    ) -> Result<Verdict, LabError> {
        let name = exit.name.as_str();
        let plant = launch::plant_node(run);
        let total = run.resolved.experiment.total_episodes() as usize;
        if name == LEARNER && monitor.done() >= total {
            say(
                bar,
                format!(
                    "learner ended ({}) after the run's last episode; nothing is left to learn",
                    describe(exit.status)
                ),
            );
            return Ok(Verdict::Finished);
        }
        let supervised = name == plant || name == RUNNER || name == LEARNER;
        if self.limit == 0 || !supervised {
            return Err(launch::failed(children, name, exit.status));
        }
        let done = *self.attempts.get(name).unwrap_or(&0);
        if done >= self.limit {
            return Err(not_restarted(
                children,
                &exit,
                format!(
                    "it was restarted {done} times already (the limit, --restarts {})",
                    self.limit
                ),
            ));
        }
        if name == LEARNER {
            if let Some(why) = learner_not_restartable(run) {
                return Err(not_restarted(children, &exit, why.to_owned()));
            }
        }
        let attempt = done + 1;
        self.attempts.insert(name.to_owned(), attempt);
        let status = describe(exit.status);
        let tail = children.tail(name);
        tracing::warn!(
            node = name,
            status = %status,
            attempt,
            limit = self.limit,
            episodes_done = monitor.done(),
            last_lines = %tail.join("\n"),
            "node died; restarting it"
        );
        let last = tail
            .iter()
            .rev()
            .find(|l| !l.trim().is_empty())
            .map(|l| format!("; its last line: {}", l.trim()))
            .unwrap_or_default();
        say(
            bar,
            format!(
                "{name} died ({status}); restarting it (attempt {attempt} of {}){last}",
                self.limit
            ),
        );
        self.restarts.push(Restart {
            node: name.to_owned(),
            attempt,
            ended: status,
            after_episodes: monitor.done(),
            last_lines: tail,
        });
        if name == LEARNER {
            self.learner = Some(PendingLearner {
                attempt,
                died: Instant::now(),
                said_waiting: false,
                last_read: None,
            });
            return Ok(Verdict::GoesOn);
        }
        respawn(run, children, name, attempt, None).await?;
        if name == plant || !run.opts.realtime {
            self.episode_ended = Some(Instant::now());
        }
        Ok(Verdict::GoesOn)
    }

    /// Starts a learner waiting to be restarted once the run's log holds
    /// the run's state (see the module docs); called on every tick.
    pub async fn poll(
        &mut self,
        run: &Run<'_>,
        children: &mut Children,
        monitor: &Monitor,
        bar: &ProgressBar,
    ) -> Result<Verdict, LabError> {
        let Some(pending) = &mut self.learner else {
            return Ok(Verdict::GoesOn);
        };
        let now = Instant::now();
        if now.duration_since(pending.died) < SETTLE {
            return Ok(Verdict::GoesOn);
        }
        let limit = run.opts.stall.limit;
        let waited = now.duration_since(pending.died);
        let in_flight = monitor
            .in_flight_since()
            .filter(|&at| self.episode_ended.is_none_or(|ended| ended < at));
        if in_flight.is_some() {
            if !pending.said_waiting {
                pending.said_waiting = true;
                say(
                    bar,
                    "learner restart waits for the episode in flight to end".to_owned(),
                );
            }
            if waited >= limit {
                return Err(restart_failed(
                    run,
                    LEARNER,
                    format!("the episode in flight did not end within {limit:?}"),
                ));
            }
            return Ok(Verdict::GoesOn);
        }
        let total = run.resolved.experiment.total_episodes() as usize;
        if monitor.done() >= total {
            // The episode in flight was the last one.
            self.learner = None;
            say(
                bar,
                "the run's last episode is in; nothing is left to learn".to_owned(),
            );
            return Ok(Verdict::Finished);
        }
        if pending
            .last_read
            .is_some_and(|at| now.duration_since(at) < LOG_POLL)
        {
            return Ok(Verdict::GoesOn);
        }
        pending.last_read = Some(now);
        let log = run.dir.join(recording::LOG_FILE);
        let held = match learner::offline::read_run(&log, true) {
            Ok(logged) => logged.episodes.len(),
            Err(e) => {
                tracing::debug!(log = %log.display(), reason = %e, "log not readable yet");
                0
            }
        };
        let seen = monitor.done();
        if held < seen {
            if waited >= limit {
                return Err(restart_failed(
                    run,
                    LEARNER,
                    format!(
                        "{} holds {held} episodes after {limit:?}, {seen} were seen on the bus",
                        log.display()
                    ),
                ));
            }
            return Ok(Verdict::GoesOn);
        }
        let attempt = pending.attempt;
        self.learner = None;
        let first_wire = monitor.next_wire();
        let args = launch::restarted_learner_args(run, first_wire);
        respawn(run, children, LEARNER, attempt, Some(args)).await?;
        say(
            bar,
            format!(
                "learner restarted (attempt {attempt} of {}): resuming after {held} episodes \
                 from {}, requests from wire episode {first_wire}",
                self.limit,
                recording::LOG_FILE
            ),
        );
        Ok(Verdict::GoesOn)
    }
}

/// Why a learner cannot be restarted in this run, if it cannot.
fn learner_not_restartable(run: &Run<'_>) -> Option<&'static str> {
    if !run.opts.record {
        Some(
            "a restarted learner resumes from the run's log, and this run is not recorded \
             (--no-record)",
        )
    } else if run.opts.from.is_some() {
        Some(
            "a restarted learner resumes from the run's log, which lacks the data of the \
             run this one started --from",
        )
    } else {
        None
    }
}

fn not_restarted(children: &Children, exit: &Exit, why: String) -> LabError {
    LabError::NotRestarted {
        name: exit.name.clone(),
        status: describe(exit.status),
        why,
        tail: children.tail(&exit.name).join("\n"),
    }
}

fn restart_failed(run: &Run<'_>, name: &str, why: String) -> LabError {
    LabError::NotRestarted {
        name: name.to_owned(),
        status: "restart pending".to_owned(),
        why,
        tail: format!("see {}", run.dir.join("logs").display()),
    }
}

/// Starts `name` again as it was started (with `args` instead of its
/// arguments if given), logging to `logs/<name>.<attempt>.log`.
async fn respawn(
    run: &Run<'_>,
    children: &mut Children,
    name: &str,
    attempt: u32,
    args: Option<Vec<std::ffi::OsString>>,
) -> Result<(), LabError> {
    let Some(mut spec) = children.spec(name).cloned() else {
        return Err(restart_failed(
            run,
            name,
            "it was not started by lab".to_owned(),
        ));
    };
    if let Some(args) = args {
        spec.args = args;
    }
    spec.log = run.dir.join("logs").join(format!("{name}.{attempt}.log"));
    children.spawn(spec).await?;
    Ok(())
}
