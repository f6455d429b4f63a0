//! The processes of a run: spawned in their own process groups, stderr
//! captured (to a log file and the last lines in memory), exits reported on
//! a channel, and never left behind.
//!
//! * Each child leads its own process group, so a Ctrl-C in the terminal
//!   reaches `lab` only, which then stops the children in order
//!   ([`Children::shutdown`]: SIGTERM to each group, a grace period, then
//!   SIGKILL).
//! * A child's report ([`Children::tail`]) is its last stderr lines, and
//!   its panic message even when a backtrace has pushed it out of them.
//! * Dropping [`Children`] SIGKILLs every group still running (and tokio's
//!   `kill_on_drop` covers the process itself), so an error or a panic in
//!   `lab` leaves no orphans.

use nix::sys::signal::{killpg, Signal};
use nix::unistd::Pid;
use std::collections::{BTreeMap, VecDeque};
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{ExitStatus, Stdio};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;
use thiserror::Error;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::sync::mpsc;

/// Lines of stderr kept per child for error reports.
pub const TAIL_LINES: usize = 30;

/// A child could not be started.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum SpawnError {
    /// The binary is missing.
    #[error("{name}: no binary at {} (build it with `cargo build -p {name}`, or pass --bin-dir)", path.display())]
    Missing {
        /// Node name.
        name: String,
        /// Expected path.
        path: PathBuf,
    },
    /// Starting it failed.
    #[error("starting {name} ({}): {source}", path.display())]
    Spawn {
        /// Node name.
        name: String,
        /// The binary.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The log file could not be created.
    #[error("creating the log file {}: {source}", path.display())]
    Log {
        /// The log file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// What to start.
#[derive(Debug, Clone)]
pub struct ChildSpec {
    /// Name used in reports (the node name).
    pub name: String,
    /// The binary.
    pub program: PathBuf,
    /// Its arguments.
    pub args: Vec<OsString>,
    /// Environment variables to set.
    pub env: Vec<(String, String)>,
    /// Where its stderr and stdout go.
    pub log: PathBuf,
}

/// A child that ended.
#[derive(Debug, Clone)]
pub struct Exit {
    /// Its name.
    pub name: String,
    /// How it ended (`None` if waiting for it failed).
    pub status: Option<ExitStatus>,
}

/// Lines of a panic message kept (the `panicked at` line and the message).
const PANIC_LINES: usize = 8;

/// The last stderr lines of a child, and its first panic message.
#[derive(Debug, Default)]
struct Tail {
    lines: VecDeque<String>,
    /// The `thread '...' panicked at ...` line and the message after it.
    panic: Vec<String>,
    /// Still reading the panic message (until the backtrace or a note).
    in_panic: bool,
}

impl Tail {
    fn push(&mut self, line: String) {
        if self.in_panic {
            let end = line.starts_with("stack backtrace:")
                || line.starts_with("note: ")
                || self.panic.len() == PANIC_LINES;
            if end {
                self.in_panic = false;
            } else {
                self.panic.push(line.clone());
            }
        } else if self.panic.is_empty() && line.contains("panicked at") {
            self.panic.push(line.clone());
            self.in_panic = true;
        }
        if self.lines.len() == TAIL_LINES {
            self.lines.pop_front();
        }
        self.lines.push_back(line);
    }

    /// The last lines, after the panic message if it is no longer among them.
    fn report(&self) -> Vec<String> {
        let shown = self
            .panic
            .first()
            .is_none_or(|first| self.lines.contains(first));
        let mut out = Vec::new();
        if !shown {
            out.extend(self.panic.iter().cloned());
            out.push("...".to_owned());
        }
        out.extend(self.lines.iter().cloned());
        out
    }
}

#[derive(Debug)]
struct Running {
    /// How it was started (what a restart starts again).
    spec: ChildSpec,
    pid: i32,
    tail: Arc<Mutex<Tail>>,
    exited: Option<Option<ExitStatus>>,
}

/// The children of a run.
#[derive(Debug)]
pub struct Children {
    running: BTreeMap<String, Running>,
    exits_tx: mpsc::Sender<Exit>,
    exits: mpsc::Receiver<Exit>,
}

impl Default for Children {
    fn default() -> Self {
        Self::new()
    }
}

async fn copy_lines<R: tokio::io::AsyncRead + Unpin>(
    reader: R,
    mut log: tokio::fs::File,
    tail: Option<Arc<Mutex<Tail>>>,
) {
    let mut lines = BufReader::new(reader).lines();
    while let Ok(Some(line)) = lines.next_line().await {
        let _ = log.write_all(line.as_bytes()).await;
        let _ = log.write_all(b"\n").await;
        if let Some(tail) = &tail {
            tail.lock()
                .unwrap_or_else(PoisonError::into_inner)
                .push(line);
        }
    }
    let _ = log.flush().await;
}

impl Children {
    /// No children yet.
    pub fn new() -> Self {
        let (exits_tx, exits) = mpsc::channel(16);
        Children {
            running: BTreeMap::new(),
            exits_tx,
            exits,
        }
    }

    /// Starts `spec` in its own process group (replacing the record of an
    /// ended child of the same name: a restart).
    pub async fn spawn(&mut self, spec: ChildSpec) -> Result<(), SpawnError> {
        if !spec.program.is_file() {
            return Err(SpawnError::Missing {
                name: spec.name,
                path: spec.program,
            });
        }
        let log_err = |source| SpawnError::Log {
            path: spec.log.clone(),
            source,
        };
        let err_log = tokio::fs::File::create(&spec.log).await.map_err(log_err)?;
        let out_log = err_log.try_clone().await.map_err(log_err)?;
        let mut cmd = tokio::process::Command::new(&spec.program);
        cmd.args(&spec.args)
            .envs(spec.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .process_group(0)
            .kill_on_drop(true);
        let mut child = cmd.spawn().map_err(|source| SpawnError::Spawn {
            name: spec.name.clone(),
            path: spec.program.clone(),
            source,
        })?;
        let pid = child
            .id()
            .and_then(|id| i32::try_from(id).ok())
            .unwrap_or(0);
        let tail = Arc::new(Mutex::new(Tail::default()));
        if let Some(stderr) = child.stderr.take() {
            tokio::spawn(copy_lines(stderr, err_log, Some(Arc::clone(&tail))));
        }
        if let Some(stdout) = child.stdout.take() {
            tokio::spawn(copy_lines(stdout, out_log, None));
        }
        let tx = self.exits_tx.clone();
        let name = spec.name.clone();
        tokio::spawn(async move {
            let status = child.wait().await.ok();
            let _ = tx.send(Exit { name, status }).await;
        });
        tracing::info!(name = %spec.name, pid, "started");
        self.running.insert(
            spec.name.clone(),
            Running {
                spec,
                pid,
                tail,
                exited: None,
            },
        );
        Ok(())
    }

    /// The next child to exit (cancel-safe); `None` if none is left running.
    pub async fn next_exit(&mut self) -> Option<Exit> {
        if self.running.values().all(|r| r.exited.is_some()) {
            return None;
        }
        let exit = self.exits.recv().await?;
        if let Some(r) = self.running.get_mut(&exit.name) {
            r.exited = Some(exit.status);
        }
        Some(exit)
    }

    /// The last lines a child wrote to stderr, after its panic message if
    /// a backtrace pushed that out of them.
    pub fn tail(&self, name: &str) -> Vec<String> {
        self.running
            .get(name)
            .map(|r| {
                r.tail
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .report()
            })
            .unwrap_or_default()
    }

    /// How the child `name` was last started (a restart starts it again,
    /// [`Children::spawn`] with the same name replacing the ended one).
    pub fn spec(&self, name: &str) -> Option<&ChildSpec> {
        self.running.get(name).map(|r| &r.spec)
    }

    /// Whether a child is still running (as far as `lab` has heard).
    pub fn is_running(&self, name: &str) -> bool {
        self.running.get(name).is_some_and(|r| r.exited.is_none())
    }

    fn signal(&self, name: &str, signal: Signal) {
        if let Some(r) = self.running.get(name) {
            if r.exited.is_none() && r.pid > 0 {
                if let Err(err) = killpg(Pid::from_raw(r.pid), signal) {
                    tracing::debug!(name, %err, "signal not delivered");
                }
            }
        }
    }

    /// Stops the children in `order` (then any other): SIGTERM to each
    /// process group in turn, waiting up to `grace` for it to exit, then
    /// SIGKILL. Returns how each one ended.
    pub async fn shutdown(&mut self, order: &[&str], grace: Duration) -> Vec<Exit> {
        let mut names: Vec<String> = order.iter().map(|s| s.to_string()).collect();
        for name in self.running.keys() {
            if !names.contains(name) {
                names.push(name.clone());
            }
        }
        let mut ended = Vec::new();
        for name in names {
            if !self.is_running(&name) {
                continue;
            }
            self.signal(&name, Signal::SIGTERM);
            let deadline = tokio::time::Instant::now() + grace;
            let mut killed = false;
            while self.is_running(&name) {
                match tokio::time::timeout_at(deadline, self.next_exit()).await {
                    Ok(Some(exit)) => ended.push(exit),
                    Ok(None) => break,
                    Err(_) if !killed => {
                        tracing::warn!(name, "did not stop after SIGTERM; killing");
                        self.signal(&name, Signal::SIGKILL);
                        killed = true;
                        // Give the kill a moment to be reported.
                        let again = tokio::time::Instant::now() + Duration::from_secs(2);
                        if let Ok(Some(exit)) =
                            tokio::time::timeout_at(again, self.next_exit()).await
                        {
                            ended.push(exit);
                        }
                    }
                    Err(_) => break,
                }
            }
        }
        ended
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (name, r) in &self.running {
            if r.exited.is_none() && r.pid > 0 {
                let _ = killpg(Pid::from_raw(r.pid), Signal::SIGKILL);
                tracing::debug!(name, "killed on drop");
            }
        }
    }
}

/// `exit status: 1`, `signal: 9 (SIGKILL)` or `unknown`.
pub fn describe(status: Option<ExitStatus>) -> String {
    match status {
        Some(s) => s.to_string(),
        None => "unknown exit status".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_message_survives_a_long_backtrace() {
        let mut tail = Tail::default();
        tail.push("INFO learner: training".into());
        tail.push("thread 'main' panicked at learner/src/x.rs:1:2:".into());
        tail.push("memory allocation of 16000000000 bytes failed".into());
        tail.push("stack backtrace:".into());
        for i in 0..100 {
            tail.push(format!("  {i}: frame"));
        }
        let report = tail.report();
        assert_eq!(
            report[..2],
            [
                "thread 'main' panicked at learner/src/x.rs:1:2:".to_owned(),
                "memory allocation of 16000000000 bytes failed".to_owned(),
            ]
        );
        assert_eq!(report.len(), 3 + TAIL_LINES);
        assert_eq!(report.last().map(String::as_str), Some("  99: frame"));
    }

    #[test]
    fn a_short_report_is_not_repeated() {
        let mut tail = Tail::default();
        tail.push("thread 'main' panicked at a.rs:1:2:".into());
        tail.push("boom".into());
        tail.push("note: run with `RUST_BACKTRACE=1`".into());
        assert_eq!(tail.report().len(), 3);
    }
}
