//! Randomized fault injection (issue 18): SIGKILL of every child of a valve
//! run (plant, runner, learner, recorder) and of `lab` itself, at seeded
//! random points, in lockstep and in real time.
//!
//! * The kill points are drawn from one seed, printed first (`fault
//!   injection seed: S`); `FAULT_SEED=S` replays them. A kill lands after a
//!   drawn number of protocol messages (episode requests, states, actions,
//!   rollouts) seen by the test's own subscriber since `lab` started, or,
//!   for the learner, a drawn delay after a rollout arrived (while it
//!   trains and optimises): never a bare sleep. Each kill is armed once
//!   the previous kill's node was restarted, and lands at once if its
//!   point has passed by then.
//! * Plant, runner, learner: `lab` restarts the node (`--restarts`) and the
//!   run completes by itself. Recorder: the run stops with its error, and
//!   `lab run --resume` completes it. `lab`: `lab run --resume` completes
//!   it.
//! * After each: every transition is in `rollouts.json` exactly once (every
//!   episode once, in order, 15 transitions each) and the results equal the
//!   log's rollouts; in lockstep with `--resume-exact`, the results equal an
//!   undisturbed run's (the rollouts but for their wire episode numbers,
//!   which count re-issued requests, and `policies.json` byte for byte).

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

mod recorder_support;

use bus::zenoh::sample::Sample;
use bus::{declare_alive, NodeName, RolloutMsg, RunKeys};
use e2e_tests::{
    assert_success, children_of, client, drain, finish, free_port, lab_command, lab_run,
    process_gone, read_json, run_dir, temp_dir, unique_run, wait_listening, Finished, EVENT_WAIT,
    RUN_WAIT,
};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use recorder_support::small_valve;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::process::{Child, Command};
use tokio::sync::watch;

/// Episodes of the test's runs: 1 random + `LEARN` learned, 15 steps each.
/// Every kill lands within about the first three episodes (see [`plan`]),
/// so a restarted node always has episodes left to take part in: with
/// fewer, a fast run had issued its last request before a learner kill
/// landed, and lab rightly finished without restarting it.
const LEARN: u32 = 5;
const TOTAL: usize = 1 + LEARN as usize;
const STEPS: usize = 15;
/// The master seed of every run.
const SEED: &str = "4";

/// SplitMix64: the kill points' generator (no dependency, replayable).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `lo..=hi`.
    fn range(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next() % (hi - lo + 1)
    }
}

/// The test's seed (`FAULT_SEED`, else the clock), printed so a failure can
/// be replayed; `salt` gives each test its own stream.
fn rng(test: &str, salt: u64) -> Rng {
    let seed = match std::env::var("FAULT_SEED") {
        Ok(s) => s.parse().expect("FAULT_SEED is a u64"),
        Err(_) => std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(1, |d| d.as_nanos() as u64),
    };
    eprintln!("{test}: fault injection seed: {seed} (replay with FAULT_SEED={seed})");
    Rng(seed ^ salt)
}

/// What the test's own subscriber counted.
#[derive(Debug, Clone, Default)]
struct Counts {
    /// Episode requests, states, actions and rollouts.
    protocol: u64,
    /// Episode requests.
    requests: u64,
    /// When each rollout was seen, in order.
    rollouts: Vec<tokio::time::Instant>,
}

/// A node of the run to kill.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Victim {
    Plant,
    Runner,
    Learner,
}

impl Victim {
    fn node(self) -> &'static str {
        match self {
            Victim::Plant => "sim-valve",
            Victim::Runner => "policy-runner",
            Victim::Learner => "learner",
        }
    }
}

/// When a kill lands, counted from the start of the `lab` process (at
/// once if that point has passed when the kill is armed).
#[derive(Debug, Clone, Copy)]
enum Trigger {
    /// Once this many protocol messages were seen.
    Messages(u64),
    /// This long after the rollout of this number was seen (1: the first).
    AfterRollout(u64, Duration),
}

/// One `lab` process of a run, its output drained, and the test's
/// subscriber (and `tap` token, which `lab --wait-for tap` waits for) on
/// its router.
struct Lab {
    child: Child,
    pid: u32,
    counts: watch::Receiver<Counts>,
    stdout: tokio::task::JoinHandle<String>,
    stderr: tokio::task::JoinHandle<String>,
    _subscriber: bus::zenoh::pubsub::Subscriber<()>,
    _token: bus::zenoh::liveliness::LivelinessToken,
    _session: bus::zenoh::Session,
}

impl Lab {
    /// Spawns the `lab run` that `command` makes for a fresh namespace
    /// (from `name`) and loopback port (it must listen there and `--wait-for
    /// tap`), and puts the test's subscriber on its router.
    async fn start(name: &str, command: impl FnOnce(&str, u16) -> Command) -> Lab {
        let port = free_port();
        let run = unique_run(name);
        let mut cmd = command(&run, port);
        let run = run.as_str();
        let mut child = cmd.spawn().expect("spawn lab");
        let pid = child.id().expect("lab's pid");
        let stdout = drain(child.stdout.take().expect("lab's stdout"));
        let stderr = drain(child.stderr.take().expect("lab's stderr"));
        wait_listening(port).await;
        let session = client(port, run).await;
        let keys = RunKeys::for_run(run).unwrap();
        let (tx, counts) = watch::channel(Counts::default());
        let prefix = format!("pilco/{run}/");
        let subscriber = session
            .declare_subscriber(keys.all())
            .callback(move |sample: Sample| {
                let key = sample.key_expr().as_str();
                let channel = key.strip_prefix(&prefix).unwrap_or(key);
                let rollout = channel == "rollout";
                if matches!(channel, "episode" | "state" | "action") || rollout {
                    let now = tokio::time::Instant::now();
                    tx.send_modify(|c| {
                        c.protocol += 1;
                        c.requests += u64::from(channel == "episode");
                        if rollout {
                            c.rollouts.push(now);
                        }
                    });
                }
            })
            .await
            .unwrap();
        let token = declare_alive(&session, &keys, &NodeName::new("tap").unwrap())
            .await
            .unwrap();
        Lab {
            child,
            pid,
            counts,
            stdout,
            stderr,
            _subscriber: subscriber,
            _token: token,
            _session: session,
        }
    }

    /// Waits for `trigger` (bounded); panics naming `what` if lab ends
    /// first.
    async fn wait(&mut self, trigger: Trigger, what: &str) {
        let reached = tokio::time::timeout(EVENT_WAIT, async {
            match trigger {
                Trigger::Messages(n) => self.counts.wait_for(|c| c.protocol >= n).await.is_ok(),
                Trigger::AfterRollout(k, delay) => {
                    let k = k as usize;
                    let seen = self
                        .counts
                        .wait_for(|c| c.rollouts.len() >= k)
                        .await
                        .map(|c| c.rollouts[k - 1]);
                    // From the rollout's arrival: at once if that has passed.
                    if let Ok(at) = seen {
                        tokio::time::sleep_until(at + delay).await;
                    }
                    seen.is_ok()
                }
            }
        })
        .await;
        let ended = self.child.try_wait().expect("lab's status");
        assert!(
            reached == Ok(true) && ended.is_none(),
            "{what}: the kill point was not reached ({reached:?}, lab {ended:?}); \
             the run went differently than planned"
        );
    }

    /// The pid of lab's child `node`, waiting (bounded) until there is one
    /// other than `not`.
    async fn child_pid(&mut self, node: &str, not: Option<i32>) -> i32 {
        let pid = self.pid;
        let find = async {
            loop {
                let found = children_of(pid)
                    .into_iter()
                    .find(|(pid, name)| name == node && Some(*pid) != not);
                if let Some((pid, _)) = found {
                    return pid;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        };
        match tokio::time::timeout(EVENT_WAIT, find).await {
            Ok(pid) => pid,
            Err(_) => {
                let output = self.stop_for_report().await;
                panic!("no (new) {node} child of lab within {EVENT_WAIT:?}; {output}")
            }
        }
    }

    /// Stops lab (SIGTERM, then SIGKILL) and returns its children at that
    /// moment and what it printed, for a failure message.
    async fn stop_for_report(&mut self) -> String {
        let children = children_of(self.pid);
        let _ = kill(Pid::from_raw(self.pid as i32), Signal::SIGTERM);
        if tokio::time::timeout(Duration::from_secs(20), self.child.wait())
            .await
            .is_err()
        {
            let _ = self.child.kill().await;
        }
        let stdout = (&mut self.stdout).await.unwrap_or_default();
        let stderr = (&mut self.stderr).await.unwrap_or_default();
        format!(
            "lab's children then: {children:?}\n--- lab's stdout\n{stdout}\n--- lab's stderr\n{stderr}"
        )
    }

    /// Waits for lab to end: its status and output.
    async fn finish(self, what: &str) -> Finished {
        let mut done = finish(self.child, what, RUN_WAIT).await;
        done.stdout = self.stdout.await.expect("lab's stdout");
        done.stderr = self.stderr.await.expect("lab's stderr");
        done
    }

    /// SIGKILLs lab; returns once it and every child of it are gone.
    async fn kill(mut self) -> Finished {
        let children = children_of(self.pid);
        assert_eq!(children.len(), 4, "lab's children: {children:?}");
        kill(Pid::from_raw(self.pid as i32), Signal::SIGKILL).expect("kill lab");
        let _ = self.child.wait().await;
        let gone = async {
            while children.iter().any(|(pid, _)| !process_gone(*pid)) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        };
        tokio::time::timeout(EVENT_WAIT, gone)
            .await
            .expect("lab's children to stop after it was killed");
        self.finish("killed lab").await
    }
}

/// `lab run` of `experiment` under `out` with the test's flags.
fn lab_cmd(experiment: &Path, out: &Path, run: &str, port: u16, extra: &[&str]) -> Command {
    let mut cmd = lab_run(experiment, out, run, port);
    cmd.args(["--seed", SEED, "--wait-for", "tap"]).args(extra);
    cmd
}

/// `lab run --resume <dir> --resume-exact` on `port`, namespace `run`,
/// with `extra` (e.g. `--realtime`).
fn resume_cmd(dir: &Path, run: &str, port: u16, extra: &[&str]) -> Command {
    let mut cmd = lab_command();
    cmd.arg("run")
        .arg("--resume")
        .arg(dir)
        .args(["--resume-exact", "--run", run, "--wait-for", "tap"])
        .arg("--listen")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .args(extra);
    cmd
}

/// A kill plan: each child once, in a drawn order, at drawn points within
/// the run's first two episodes (64 protocol messages without re-issues),
/// so that episodes are left for every restarted node. The learner is
/// killed either mid-episode or a drawn delay (under 300 ms) after the
/// first or second rollout arrived (while it trains and optimises, or
/// waits for the next rollout): at most about one episode later.
fn plan(rng: &mut Rng) -> Vec<(Victim, Trigger)> {
    let mut victims = vec![Victim::Plant, Victim::Runner, Victim::Learner];
    for i in (1..victims.len()).rev() {
        victims.swap(i, rng.range(0, i as u64) as usize);
    }
    let mut at: Vec<u64> = victims.iter().map(|_| rng.range(3, 64)).collect();
    at.sort_unstable();
    victims
        .into_iter()
        .zip(at)
        .map(|(v, n)| {
            let trigger = if v == Victim::Learner && rng.range(0, 1) == 0 {
                let delay = Duration::from_millis(rng.range(0, 300));
                Trigger::AfterRollout(rng.range(1, 2), delay)
            } else {
                Trigger::Messages(n)
            };
            (v, trigger)
        })
        .collect()
}

/// Runs a valve run (`extra` flags) killing its children by a [`plan`]
/// drawn from `rng`, each after the previous one was restarted; the run
/// must complete by itself. Returns its run directory.
async fn run_with_kills(
    name: &str,
    experiment: &Path,
    out: &Path,
    extra: &[&str],
    rng: &mut Rng,
) -> PathBuf {
    let plan = &plan(rng);
    eprintln!("{name}: kills {plan:?}");
    let mut lab = Lab::start(name, |run, port| lab_cmd(experiment, out, run, port, extra)).await;
    for (i, &(victim, trigger)) in plan.iter().enumerate() {
        let what = format!("{name}: kill {i} ({victim:?}, {trigger:?})");
        lab.wait(trigger, &what).await;
        let pid = lab.child_pid(victim.node(), None).await;
        kill(Pid::from_raw(pid), Signal::SIGKILL).expect("kill the child");
        eprintln!("{what}: killed pid {pid}");
        // The learner's last request follows the last but one rollout: a
        // kill after it leaves lab nothing to restart it for.
        let rollouts = lab.counts.borrow().rollouts.len();
        assert!(
            victim != Victim::Learner || rollouts + 1 < TOTAL,
            "{what}: the learner was killed after {rollouts} of {TOTAL} rollouts, with no \
             request left to make; the run went differently than planned"
        );
        // Restarted by lab (the learner once the log holds the run so far).
        let new = lab.child_pid(victim.node(), Some(pid)).await;
        eprintln!("{what}: restarted as pid {new}");
    }
    let done = lab.finish(name).await;
    assert_success(&done, name);
    for (victim, _) in plan {
        let said = format!(
            "{} died (signal: 9 (SIGKILL)); restarting it",
            victim.node()
        );
        assert!(
            done.stdout.contains(&said),
            "{said:?} not in:\n{}",
            done.stdout
        );
    }
    let dir = run_dir(out);
    // summary.json lists the restarts, in order.
    let summary = read_json(&dir.join("summary.json"));
    let restarted: Vec<&str> = summary["restarts"]
        .as_array()
        .unwrap_or_else(|| panic!("no restarts in {summary}"))
        .iter()
        .map(|r| r["node"].as_str().unwrap())
        .collect();
    let planned: Vec<&str> = plan.iter().map(|(v, _)| v.node()).collect();
    assert_eq!(restarted, planned, "{summary}");
    dir
}

/// Every transition of the run in `dir` is in its results exactly once:
/// `TOTAL` episodes, in order, `STEPS` transitions each, no wire episode
/// twice, and `rollouts.json` is the log's (chain's) rollouts. Returns them.
fn assert_each_transition_once(dir: &Path) -> Vec<RolloutMsg> {
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), TOTAL, "{summary}");
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(e["index"], i, "{summary}");
        assert_eq!(e["transitions"], STEPS, "{summary}");
        assert_eq!(e["total_transitions"], STEPS * (i + 1), "{summary}");
    }
    let rollouts: Vec<RolloutMsg> =
        serde_json::from_value(read_json(&dir.join("rollouts.json"))).unwrap();
    assert_eq!(rollouts.len(), TOTAL);
    let mut wires: Vec<u64> = rollouts.iter().map(|r| r.episode).collect();
    eprintln!("{}: wire episodes {wires:?}", dir.display());
    wires.dedup();
    assert_eq!(wires.len(), TOTAL, "a wire episode twice: {wires:?}");
    for r in &rollouts {
        assert_eq!(r.actions_applied.len(), STEPS);
        assert_eq!(r.states.len(), STEPS + 1);
    }
    let logged = learner::offline::read_run(&dir.join("log.mcap"), false)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()));
    assert!(
        logged.rollouts() == rollouts,
        "rollouts.json differs from the log's rollouts"
    );
    rollouts
}

/// `rollouts` equal `reference`'s but for their wire episode numbers, and
/// `policies.json` of `dir` is `reference_dir`'s byte for byte.
fn assert_same_results(what: &str, dir: &Path, rollouts: &[RolloutMsg], reference_dir: &Path) {
    let reference: Vec<RolloutMsg> =
        serde_json::from_value(read_json(&reference_dir.join("rollouts.json"))).unwrap();
    let unnumbered = |r: &RolloutMsg| RolloutMsg {
        episode: 0,
        ..r.clone()
    };
    for (i, (a, b)) in rollouts.iter().zip(&reference).enumerate() {
        assert!(
            unnumbered(a) == unnumbered(b),
            "{what}: episode {i} differs from the undisturbed run's"
        );
    }
    let a = std::fs::read(dir.join("policies.json")).unwrap();
    let b = std::fs::read(reference_dir.join("policies.json")).unwrap();
    assert!(
        a == b,
        "{what}: policies.json differs from the undisturbed run's"
    );
}

/// The recorder killed at a drawn point (the run stops with its error, its
/// results what the log holds); the run resumed and `lab` itself killed at
/// a drawn point; resumed again, the run completes: its directory. `extra`
/// goes to every `lab run` (e.g. `--realtime`).
async fn recorder_then_lab_kills(
    prefix: &str,
    experiment: &Path,
    out: &Path,
    extra: &[&str],
    rng: &mut Rng,
) -> PathBuf {
    let mut lab = Lab::start(&format!("{prefix}-recorder"), |run, port| {
        lab_cmd(experiment, out, run, port, extra)
    })
    .await;
    // Within the first two episodes, so the resumed run has two left.
    let at = Trigger::Messages(rng.range(10, 60));
    lab.wait(at, &format!("recorder kill ({at:?})")).await;
    let pid = lab.child_pid("recorder", None).await;
    kill(Pid::from_raw(pid), Signal::SIGKILL).unwrap();
    eprintln!("recorder killed at {at:?}");
    let done = lab.finish("recorder-killed run").await;
    assert!(!done.status.success(), "{}", done.stdout);
    assert!(
        done.stderr.contains("the recorder ended mid-run"),
        "{}",
        done.stderr
    );
    let dir = run_dir(out);
    // The results hold what the log holds.
    let held = learner::offline::read_run(&dir.join("log.mcap"), true)
        .unwrap()
        .episodes
        .len();
    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(summary["episodes"].as_array().unwrap().len(), held);

    let mut lab = Lab::start(&format!("{prefix}-lab"), |run, port| {
        resume_cmd(&dir, run, port, extra)
    })
    .await;
    let at = Trigger::Messages(rng.range(5, 30));
    lab.wait(at, &format!("lab kill ({at:?})")).await;
    eprintln!("lab killed at {at:?} (the run resumed after {held} episodes)");
    let killed = lab.kill().await;
    assert!(!killed.status.success());

    let lab = Lab::start(&format!("{prefix}-resumed"), |run, port| {
        resume_cmd(&dir, run, port, extra)
    })
    .await;
    assert_success(&lab.finish("the last resume").await, "the last resume");
    dir
}

#[tokio::test(flavor = "multi_thread")]
async fn lockstep_kills_of_every_process_end_in_the_undisturbed_result() {
    let mut rng = rng("lockstep", 1);
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "faults", LEARN);

    // The undisturbed run.
    let reference_out = temp_dir();
    let lab = Lab::start("faults-ref", |run, port| {
        lab_cmd(&experiment, reference_out.path(), run, port, &[])
    })
    .await;
    assert_success(&lab.finish("reference run").await, "reference run");
    let reference = run_dir(reference_out.path());
    assert_each_transition_once(&reference);

    // Plant, runner and learner killed; lab restarts each, the learner
    // re-learning its warm start from the log (--resume-exact).
    let out = temp_dir();
    let dir = run_with_kills(
        "faults-children",
        &experiment,
        out.path(),
        &["--resume-exact"],
        &mut rng,
    )
    .await;
    let rollouts = assert_each_transition_once(&dir);
    assert_same_results("child kills", &dir, &rollouts, &reference);

    let out = temp_dir();
    let dir = recorder_then_lab_kills("faults", &experiment, out.path(), &[], &mut rng).await;
    let rollouts = assert_each_transition_once(&dir);
    assert_same_results("recorder and lab kills", &dir, &rollouts, &reference);
}

#[tokio::test(flavor = "multi_thread")]
async fn realtime_kills_of_every_process_leave_each_transition_once() {
    let mut rng = rng("realtime", 2);
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "faults-rt", LEARN);
    let out = temp_dir();
    let dir = run_with_kills(
        "faults-realtime",
        &experiment,
        out.path(),
        &["--realtime"],
        &mut rng,
    )
    .await;
    assert_each_transition_once(&dir);

    // The recorder, then lab itself, killed in real time; resumed, the run
    // completes with every transition once.
    let out = temp_dir();
    let dir = recorder_then_lab_kills(
        "faults-rt",
        &experiment,
        out.path(),
        &["--realtime"],
        &mut rng,
    )
    .await;
    assert_each_transition_once(&dir);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_node_that_keeps_dying_stops_the_run_naming_its_restarts() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "faults-limit", LEARN);
    let out = temp_dir();
    let mut lab = Lab::start("faults-limit", |run, port| {
        lab_cmd(&experiment, out.path(), run, port, &["--restarts", "1"])
    })
    .await;
    lab.wait(Trigger::Messages(4), "first runner kill").await;
    // Killed, restarted, killed again: the limit (1) was reached.
    let pid = lab.child_pid("policy-runner", None).await;
    kill(Pid::from_raw(pid), Signal::SIGKILL).unwrap();
    let pid = lab.child_pid("policy-runner", Some(pid)).await;
    kill(Pid::from_raw(pid), Signal::SIGKILL).unwrap();
    let done = lab.finish("run with a runner killed twice").await;
    assert!(!done.status.success(), "{}", done.stdout);
    assert!(
        done.stderr.contains(
            "policy-runner exited early (signal: 9 (SIGKILL)) and was not restarted: it was \
             restarted 1 times already (the limit, --restarts 1)"
        ),
        "{}",
        done.stderr
    );
    let summary = read_json(&run_dir(out.path()).join("summary.json"));
    assert_eq!(
        summary["restarts"].as_array().unwrap().len(),
        1,
        "{summary}"
    );
}

/// The learner killed once its last request is out (in real time, 3 s
/// before the episode's rollout): nothing is left to learn, so `lab` does
/// not restart it; the episode in flight ends and the run completes with
/// every transition once, the death listed.
#[tokio::test(flavor = "multi_thread")]
async fn a_learner_killed_after_its_last_request_ends_the_run_without_a_restart() {
    let tmp = temp_dir();
    let experiment = small_valve(tmp.path(), "faults-last", 1);
    let out = temp_dir();
    let mut lab = Lab::start("faults-last", |run, port| {
        lab_cmd(&experiment, out.path(), run, port, &["--realtime"])
    })
    .await;
    // 1 random + 1 learned episode: the second request is the last.
    let last = tokio::time::timeout(EVENT_WAIT, lab.counts.wait_for(|c| c.requests >= 2))
        .await
        .map(|seen| seen.is_ok());
    assert_eq!(last, Ok(true), "the last request in time");
    let pid = lab.child_pid("learner", None).await;
    kill(Pid::from_raw(pid), Signal::SIGKILL).expect("kill the learner");
    assert_eq!(
        lab.counts.borrow().rollouts.len(),
        1,
        "the last episode ended before the kill; the test went differently than planned"
    );
    let done = lab.finish("run with its learner killed").await;
    assert_success(&done, "run with its learner killed");
    for said in [
        "learner died (signal: 9 (SIGKILL)); restarting it",
        "the run's last episode is in; nothing is left to learn",
    ] {
        assert!(
            done.stdout.contains(said),
            "{said:?} not in:\n{}",
            done.stdout
        );
    }
    let dir = run_dir(out.path());
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 2, "{summary}");
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(e["index"], i, "{summary}");
        assert_eq!(e["transitions"], STEPS, "{summary}");
    }
    let restarts = summary["restarts"].as_array().expect("restarts");
    assert_eq!(restarts.len(), 1, "{summary}");
    assert_eq!(restarts[0]["node"], "learner", "{summary}");
    // No second learner was started.
    assert!(
        !dir.join("logs").join("learner.1.log").exists(),
        "a learner was restarted"
    );
}
