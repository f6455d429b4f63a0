//! A plant unplugged in the middle of an episode (issue 17) and a silent
//! node named (issue 18): the plant and the runner run outside `lab`
//! (`--no-spawn`), started by the test with the arguments `lab` would give
//! them, so the test can stop, kill and restart the plant.
//!
//! * SIGSTOP mid-episode: `lab` names the silent plant within 2 s; after
//!   SIGCONT it says the plant is back and the run completes, every
//!   episode once.
//! * SIGKILL mid-episode, then the plant restarted under the same node
//!   name: `lab` names it within 2 s, the learner re-issues the interrupted
//!   episode under the next wire number (the half-run one is never
//!   answered, so never counted), and the run completes, every episode
//!   once.
//! * The runner SIGSTOPped mid-episode: `lab` names the runner, not the
//!   plant, and the run completes after SIGCONT.
//! * SIGKILL and no plant ever again: `lab` exits non-zero within its
//!   `--silent-limit-secs`, naming the plant.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use bus::{RolloutMsg, StateMsg, TypedSubscriber};
use e2e_tests::{
    assert_success, bin, client, finish, free_port, lab_run, read_json, run_dir, run_secret,
    spawn_runner, temp_dir, unique_run, valve_experiment, valve_states, wait_listening, Finished,
    EVENT_WAIT, RUN_WAIT,
};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use runlog::LogFile;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tokio::sync::mpsc;

/// How soon `lab` must name an unplugged plant.
const NOTICE_WITHIN: Duration = Duration::from_secs(2);

/// One `lab run` with an outside plant and runner, in the middle of its
/// episode 1.
struct Unplug {
    lab: Child,
    lines: mpsc::UnboundedReceiver<String>,
    stderr: tokio::task::JoinHandle<String>,
    /// Everything lab printed on stdout so far.
    printed: Vec<String>,
    port: u16,
    run: String,
    /// The plant's `--config`: the run directory's `plant.toml`.
    config: PathBuf,
    /// The plant's and the runner's `--run-secret-file`.
    secret: PathBuf,
    plant: Child,
    runner: Child,
    out: tempfile::TempDir,
    _tmp: tempfile::TempDir,
    _session: bus::zenoh::Session,
}

impl Unplug {
    /// Starts `lab run` (plant `sim-valve` and runner outside it, extra
    /// flags `extra`) on a valve run of `learn` learned episodes, then the
    /// plant and a slow runner (100 ms an answer, so an episode lasts
    /// 1.5 s); returns once the plant published step 5 of wire episode 1.
    async fn start(name: &str, learn: u32, extra: &[&str]) -> Unplug {
        let tmp = temp_dir();
        let learn = learn.to_string();
        let experiment = valve_experiment(
            tmp.path(),
            name,
            &[
                ("learn_episodes", learn.as_str()),
                ("max_line_searches", "8"),
                ("restarts", "0"),
            ],
        );
        let out = temp_dir();
        let run = unique_run(name);
        let port = free_port();
        let mut cmd = lab_run(&experiment, out.path(), &run, port);
        cmd.args(["--no-spawn", "sim-valve", "--no-spawn", "policy-runner"])
            .args(extra);
        let mut lab = cmd.spawn().expect("spawn lab");
        let stdout = lab.stdout.take().expect("lab's stdout");
        // Drained all along, so lab never blocks on a full pipe.
        let stderr = e2e_tests::drain(lab.stderr.take().expect("lab's stderr"));
        let (tx, lines) = mpsc::unbounded_channel();
        tokio::spawn(async move {
            let mut reader = BufReader::new(stdout).lines();
            while let Ok(Some(line)) = reader.next_line().await {
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        wait_listening(port).await;
        let session = client(port, &run).await;
        let states = valve_states(&session, &run).await;
        let config = plant_config(out.path()).await;
        let secret = run_secret(out.path());
        let plant = spawn_plant(port, &run, &config, &secret);
        let runner = spawn_runner(port, &run, &secret, &["--slow-ms", "100"]);
        wait_state(&states, 1, 5).await;
        Unplug {
            lab,
            lines,
            stderr,
            printed: Vec::new(),
            port,
            run,
            config,
            secret,
            plant,
            runner,
            out,
            _tmp: tmp,
            _session: session,
        }
    }

    /// Starts the plant again, as [`Unplug::start`] did.
    fn restart_plant(&mut self) {
        self.plant = spawn_plant(self.port, &self.run, &self.config, &self.secret);
    }

    /// Waits (at most `within`) for a line of lab's stdout containing
    /// `text`; returns how long it took.
    async fn expect_line(&mut self, text: &str, within: Duration) -> Duration {
        let t0 = Instant::now();
        let lines = &mut self.lines;
        let printed = &mut self.printed;
        let found = tokio::time::timeout(within, async {
            while let Some(line) = lines.recv().await {
                let hit = line.contains(text);
                printed.push(line);
                if hit {
                    return true;
                }
            }
            false
        })
        .await;
        assert!(
            found == Ok(true),
            "no line with {text:?} from lab within {within:?}; it printed:\n{}",
            self.printed.join("\n")
        );
        t0.elapsed()
    }

    /// Waits for lab to end (at most `within`), then stops the runner and
    /// the plant: lab's output, its stdout lines and the output directory.
    async fn finish(mut self, within: Duration) -> (Finished, Vec<String>, tempfile::TempDir) {
        let mut done = finish(self.lab, "lab run", within).await;
        let _ = self.runner.start_kill();
        let _ = self.runner.wait().await;
        let _ = self.plant.start_kill();
        let _ = self.plant.wait().await;
        done.stderr = self.stderr.await.expect("lab's stderr");
        let mut printed = self.printed;
        let mut lines = self.lines;
        while let Ok(line) = lines.try_recv() {
            printed.push(line);
        }
        done.stdout = printed.join("\n");
        (done, printed, self.out)
    }
}

/// The run directory's `plant.toml` under `out`, once lab wrote it.
async fn plant_config(out: &Path) -> PathBuf {
    let wait = async {
        loop {
            if let Some(dir) = std::fs::read_dir(out)
                .ok()
                .and_then(|mut d| d.next())
                .and_then(Result::ok)
            {
                let path = dir.path().join("plant.toml");
                if path.is_file() {
                    return path;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    tokio::time::timeout(EVENT_WAIT, wait)
        .await
        .expect("lab to write plant.toml")
}

/// The plant, with the arguments lab gives the plant it starts (the run
/// secret as a file: lab gives it in the environment).
fn spawn_plant(port: u16, run: &str, config: &Path, secret: &Path) -> Child {
    Command::new(bin("sim-valve"))
        .args(["--run", run, "--mode", "client", "--connect"])
        .arg(format!("tcp/127.0.0.1:{port}"))
        .args(["--node", "sim-valve", "--config"])
        .arg(config)
        .arg("--run-secret-file")
        .arg(secret)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("spawn sim-valve")
}

/// Waits for the state `(episode, step)` on the bus.
async fn wait_state(states: &TypedSubscriber<StateMsg>, episode: u64, step: u32) {
    let wait = async {
        loop {
            let s = states.recv_valid().await.expect("session open");
            if s.episode == episode && s.step == step {
                return;
            }
        }
    };
    tokio::time::timeout(RUN_WAIT, wait)
        .await
        .expect("the state in time");
}

fn signal(child: &Child, signal: Signal) {
    let pid = child.id().expect("a running child");
    kill(Pid::from_raw(pid as i32), signal).expect("signal the plant");
}

/// The run completed with `total` episodes of 15 steps, each exactly once,
/// and the log's rollouts are the summary's: returns the summary's wire
/// episode numbers.
fn assert_every_episode_once(out: &Path, total: usize) -> Vec<u64> {
    let dir = run_dir(out);
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), total, "{summary}");
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(e["index"], i, "{summary}");
        assert_eq!(e["transitions"], 15, "{summary}");
        assert_eq!(e["total_transitions"], 15 * (i + 1), "{summary}");
    }
    let rollouts = read_json(&dir.join("rollouts.json"));
    assert_eq!(rollouts.as_array().expect("rollouts").len(), total);
    let wires: Vec<u64> = episodes
        .iter()
        .map(|e| e["wire_episode"].as_u64().expect("wire episode"))
        .collect();
    // The log holds the rollouts of these wire episodes and no other.
    let log = LogFile::open(&dir.join("log.mcap")).expect("log.mcap");
    let logged: Vec<u64> = log
        .read_typed::<RolloutMsg>("/rollout")
        .expect("logged rollouts")
        .into_iter()
        .map(|(_, r)| r.episode)
        .collect();
    assert_eq!(logged, wires, "the log's rollouts");
    wires
}

#[tokio::test(flavor = "multi_thread")]
async fn a_stopped_plant_is_named_and_the_run_goes_on_after_sigcont() {
    let mut u = Unplug::start("unplug-stop", 2, &[]).await;
    signal(&u.plant, Signal::SIGSTOP);
    let noticed = u.expect_line("sim-valve silent", EVENT_WAIT).await;
    eprintln!("lab named the silent node after {noticed:?}");
    assert!(noticed <= NOTICE_WITHIN, "noticed after {noticed:?}");
    // Unplugged for a while longer (within Zenoh's lease, so its session
    // survives), then back.
    tokio::time::sleep(Duration::from_secs(1)).await;
    signal(&u.plant, Signal::SIGCONT);
    u.expect_line("sim-valve back", EVENT_WAIT).await;
    let (done, printed, out) = u.finish(RUN_WAIT).await;
    assert_success(&done, "lab run with a stopped plant");
    let silent: Vec<&String> = printed.iter().filter(|l| l.contains("silent")).collect();
    assert!(
        silent.iter().all(|l| l.contains("sim-valve")),
        "{printed:?}"
    );
    // The stopped episode went on: no re-issue.
    assert_eq!(assert_every_episode_once(out.path(), 3), [0, 1, 2]);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_stopped_runner_is_named_not_the_plant() {
    let mut u = Unplug::start("unplug-runner", 1, &[]).await;
    signal(&u.runner, Signal::SIGSTOP);
    let noticed = u.expect_line("policy-runner silent", EVENT_WAIT).await;
    eprintln!("lab named the silent node after {noticed:?}");
    assert!(noticed <= NOTICE_WITHIN, "noticed after {noticed:?}");
    signal(&u.runner, Signal::SIGCONT);
    u.expect_line("policy-runner back", EVENT_WAIT).await;
    let (done, printed, out) = u.finish(RUN_WAIT).await;
    assert_success(&done, "lab run with a stopped runner");
    assert!(
        !printed.iter().any(|l| l.contains("sim-valve silent")),
        "{printed:?}"
    );
    assert_eq!(assert_every_episode_once(out.path(), 2), [0, 1]);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_killed_plant_restarted_under_its_name_reruns_the_episode() {
    let mut u = Unplug::start("unplug-kill", 2, &[]).await;
    signal(&u.plant, Signal::SIGKILL);
    let _ = u.plant.wait().await;
    let noticed = u.expect_line("sim-valve silent", EVENT_WAIT).await;
    eprintln!("lab named the silent node after {noticed:?}");
    assert!(noticed <= NOTICE_WITHIN, "noticed after {noticed:?}");
    // Plugged back in: the same program, arguments and node name.
    u.restart_plant();
    u.expect_line("sim-valve back", EVENT_WAIT).await;
    let (done, _, out) = u.finish(RUN_WAIT).await;
    assert_success(&done, "lab run with a restarted plant");
    // Episode 1 was re-run under wire number 2; wire episode 1 was never
    // answered.
    assert_eq!(assert_every_episode_once(out.path(), 3), [0, 2, 3]);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_plant_that_never_comes_back_stops_the_run_naming_it() {
    const LIMIT_SECS: u64 = 4;
    let limit = LIMIT_SECS.to_string();
    let mut u = Unplug::start("unplug-gone", 1, &["--silent-limit-secs", limit.as_str()]).await;
    signal(&u.plant, Signal::SIGKILL);
    let killed = Instant::now();
    let _ = u.plant.wait().await;
    u.expect_line("sim-valve silent", EVENT_WAIT).await;
    let (done, _, _out) = u.finish(EVENT_WAIT).await;
    let took = killed.elapsed();
    eprintln!("lab stopped {took:?} after the kill");
    assert!(!done.status.success(), "lab must fail: {}", done.stdout);
    assert!(
        done.stderr.contains("sim-valve silent for") && done.stderr.contains("--silent-limit-secs"),
        "{}",
        done.stderr
    );
    // The limit, plus stopping the children (at most 5 s of grace) on a
    // busy machine.
    assert!(
        took >= Duration::from_secs(LIMIT_SECS) && took < Duration::from_secs(LIMIT_SECS + 20),
        "lab stopped after {took:?}"
    );
}
