//! Support for the end-to-end tests in `tests/tests/`, which spawn the real
//! binaries (`lab`, `sim-valve`, `policy-runner`, `learner`, `recorder`,
//! `stub-robot`).
//!
//! # Finding the binaries
//!
//! `CARGO_BIN_EXE_<name>` only exists for a package's own binaries, and
//! these live in other packages. So [`bin_dir`] takes the directory the test
//! executable was built into (`<target>/<profile>/deps/..`, the directory
//! cargo puts every binary of that profile in) and, once per test process,
//! runs `cargo build -p lab -p sim-valve -p policy-runner -p learner -p recorder
//! -p sim-robotino -p bridge-template` (the last for `stub-robot`, the Rust bridge template) with
//! the same cargo, profile and target directory, so the binaries are never
//! stale. Set `E2E_NO_BUILD=1` to skip the build (binaries already built);
//! `E2E_CARGO_ARGS` adds arguments to it (e.g. `--locked`).
//!
//! # Isolation
//!
//! Every test runs its own `lab` with its embedded router listening on a
//! fresh loopback port ([`free_port`]), its own run namespace
//! ([`unique_run`]) and its own output directory; sessions of the tests
//! are clients of that router with multicast scouting off. Every wait has a
//! timeout.

// Test support: a failed expectation is a failed test.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use bus::zenoh::Session;
use bus::{open_session, RunName, ZenohArgs, ZenohMode};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::OnceLock;
use std::time::Duration;
use tokio::process::{Child, Command};

/// Bound on waiting for a whole (short) lab run.
pub const RUN_WAIT: Duration = Duration::from_secs(600);
/// Bound on waiting for one event on the bus.
pub const EVENT_WAIT: Duration = Duration::from_secs(120);

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // <target>/<profile>/deps/<test exe>
    exe.parent().and_then(Path::parent).map_or_else(
        || workspace().join("target").join("debug"),
        Path::to_path_buf,
    )
}

fn build() -> Result<PathBuf, String> {
    let dir = profile_dir();
    if std::env::var_os("E2E_NO_BUILD").is_some() {
        return Ok(dir);
    }
    let profile = match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") | None => "dev".to_owned(),
        Some(other) => other.to_owned(),
    };
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = std::process::Command::new(cargo);
    cmd.current_dir(workspace())
        .args(["build", "--profile", &profile])
        .args([
            "-p",
            "lab",
            "-p",
            "sim-valve",
            "-p",
            "policy-runner",
            "-p",
            "learner",
            "-p",
            "recorder",
            "-p",
            "sim-robotino",
            "-p",
            "bridge-template",
        ]);
    // `cargo test` gives this process the package's own variables
    // (CARGO_MANIFEST_DIR, CARGO_PKG_*, ...). Build scripts that watch one
    // of them (ring's watches CARGO_MANIFEST_DIR) would see it change from
    // the outer build's unset, rerun, and rebuild everything above them
    // (zenoh's TLS stack: ~45 s in debug) on every test run.
    for (key, _) in std::env::vars_os() {
        let Some(key) = key.to_str() else { continue };
        if key.starts_with("CARGO_MANIFEST_")
            || key.starts_with("CARGO_PKG_")
            || key.starts_with("CARGO_BIN_")
            || matches!(
                key,
                "CARGO_CRATE_NAME" | "CARGO_PRIMARY_PACKAGE" | "CARGO_TARGET_TMPDIR" | "OUT_DIR"
            )
        {
            cmd.env_remove(key);
        }
    }
    if let Ok(extra) = std::env::var("E2E_CARGO_ARGS") {
        cmd.args(extra.split_whitespace());
    }
    let out = cmd
        .output()
        .map_err(|e| format!("running cargo build: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "cargo build of the binaries failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(dir)
}

/// The directory holding the binaries, built once per test process.
pub fn bin_dir() -> &'static Path {
    static DIR: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match DIR.get_or_init(build) {
        Ok(dir) => dir,
        Err(e) => panic!("{e}"),
    }
}

/// The path of binary `name`.
pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a loopback port");
    listener.local_addr().expect("local address").port()
}

/// A run namespace unique to this process and test.
pub fn unique_run(test: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    format!("e2e-{test}-{}-{nanos}", std::process::id())
}

/// `text` with whole lines `key = ...` replaced by `key = value`. Panics
/// if a key is missing, so a test never silently runs the unchanged text.
pub fn set_lines(text: &str, set: &[(&str, &str)]) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    for (key, value) in set {
        let prefix = format!("{key} =");
        let line = lines
            .iter_mut()
            .find(|l| l.starts_with(&prefix))
            .unwrap_or_else(|| panic!("no line `{key} = ...`"));
        *line = format!("{key} = {value}");
    }
    lines.join("\n") + "\n"
}

/// `experiments/<base>.toml` changed by [`set_lines`], written to
/// `dir/name.toml`.
pub fn experiment_with(base: &str, dir: &Path, name: &str, set: &[(&str, &str)]) -> PathBuf {
    let file = workspace().join("experiments").join(format!("{base}.toml"));
    let text = std::fs::read_to_string(&file)
        .unwrap_or_else(|e| panic!("reading {}: {e}", file.display()));
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, set_lines(&text, set)).expect("write the experiment");
    path
}

/// `experiments/valve.toml` changed by [`set_lines`], written to
/// `dir/name.toml`.
pub fn valve_experiment(dir: &Path, name: &str, set: &[(&str, &str)]) -> PathBuf {
    experiment_with("valve", dir, name, set)
}

/// The log's channels of `suffix`: their MCAP and Zenoh encodings.
pub fn encodings(log: &runlog::LogFile, suffix: &str) -> Vec<(String, Option<String>)> {
    log.channels()
        .expect("channels")
        .into_iter()
        .filter(|c| c.topic.ends_with(suffix))
        .map(|c| (c.message_encoding, c.zenoh_encoding))
        .collect()
}

/// Asserts the log's channel of `suffix` holds only JSON samples of
/// `type_name`.
pub fn assert_json_channel(log: &runlog::LogFile, suffix: &str, type_name: &str) {
    let want = format!("application/json;pilco/{type_name}/v1");
    assert_eq!(
        encodings(log, suffix),
        vec![("json".to_owned(), Some(want))],
        "{suffix} holds only JSON samples"
    );
}

/// A `lab run` command: embedded router on `tcp/127.0.0.1:<port>`, run
/// namespace `run`, results under `out`; stdout and stderr piped.
pub fn lab_run(experiment: &Path, out: &Path, run: &str, port: u16) -> Command {
    lab_run_on(experiment, out, run, &format!("tcp/127.0.0.1:{port}"))
}

/// [`lab_run`] with the embedded router listening on `listen` (e.g. a
/// `tls/` endpoint for secure mode).
pub fn lab_run_on(experiment: &Path, out: &Path, run: &str, listen: &str) -> Command {
    let mut cmd = lab_command();
    cmd.arg("run")
        .arg(experiment)
        .arg("--out")
        .arg(out)
        .args(["--run", run])
        .arg("--listen")
        .arg(listen);
    cmd
}

/// `lab` with info-level logs (its own and, through it, every child's),
/// stdin closed, stdout and stderr piped, killed on drop; the subcommand
/// and its arguments are the caller's.
pub fn lab_command() -> Command {
    let mut cmd = Command::new(bin("lab"));
    cmd.env("RUST_LOG", "info,zenoh=warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true);
    cmd
}

/// Reads `reader` to its end in a task (so the process writing it never
/// blocks on a full pipe); the task returns the text, line by line.
pub fn drain<R>(reader: R) -> tokio::task::JoinHandle<String>
where
    R: tokio::io::AsyncRead + Unpin + Send + 'static,
{
    use tokio::io::AsyncBufReadExt;
    tokio::spawn(async move {
        let mut text = String::new();
        let mut lines = tokio::io::BufReader::new(reader).lines();
        while let Ok(Some(line)) = lines.next_line().await {
            text.push_str(&line);
            text.push('\n');
        }
        text
    })
}

/// A finished process's output.
#[derive(Debug)]
pub struct Finished {
    /// Exit status.
    pub status: std::process::ExitStatus,
    /// Standard output.
    pub stdout: String,
    /// Standard error.
    pub stderr: String,
}

/// Waits for `child` (spawned with piped output) for at most `timeout`.
pub async fn finish(child: Child, what: &str, timeout: Duration) -> Finished {
    match tokio::time::timeout(timeout, child.wait_with_output()).await {
        Ok(Ok(out)) => Finished {
            status: out.status,
            stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
            stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        },
        Ok(Err(e)) => panic!("waiting for {what}: {e}"),
        Err(_) => panic!("{what} did not finish within {timeout:?}"),
    }
}

/// Asserts a process exited 0, printing its output otherwise.
pub fn assert_success(f: &Finished, what: &str) {
    assert!(
        f.status.success(),
        "{what} failed ({}):\n--- stdout\n{}\n--- stderr\n{}",
        f.status,
        f.stdout,
        f.stderr
    );
}

/// The one run directory `lab` created under `out`.
pub fn run_dir(out: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .expect("read the output directory")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(
        dirs.len(),
        1,
        "expected one run directory in {}: {dirs:?}",
        out.display()
    );
    dirs.into_iter().next().expect("one directory")
}

/// Parses a JSON file.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {}: {e}", path.display()))
}

/// Waits until something listens on `127.0.0.1:port` (lab's router), by
/// connecting every 50 ms, for at most [`EVENT_WAIT`].
pub async fn wait_listening(port: u16) {
    let attempt = async {
        loop {
            if tokio::net::TcpStream::connect(("127.0.0.1", port))
                .await
                .is_ok()
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    if tokio::time::timeout(EVENT_WAIT, attempt).await.is_err() {
        panic!("nothing listened on port {port} within {EVENT_WAIT:?}");
    }
}

/// A client session of the router on `port`, multicast scouting off.
pub async fn client(port: u16, run: &str) -> Session {
    let mut args = ZenohArgs::new(RunName::new(run).expect("valid run name"));
    args.mode = ZenohMode::Client;
    args.connect = vec![format!("tcp/127.0.0.1:{port}")];
    tokio::time::timeout(EVENT_WAIT, open_session(&args))
        .await
        .expect("opening the test session in time")
        .expect("opening the test session")
}

/// A subscriber of run `run`'s valve states (2-D state, 1-D action) in
/// `session`.
pub async fn valve_states(session: &Session, run: &str) -> bus::TypedSubscriber<bus::StateMsg> {
    let keys = bus::RunKeys::for_run(run).expect("run keys");
    bus::TypedSubscriber::declare(session, keys.state(), bus::Dims::new(2, 1))
        .await
        .expect("state subscriber")
}

/// The run secret file (`<run dir>/run-secret`) of the one run `lab`
/// created under `out`: what a node started by hand next to a `lab run`
/// takes as `--run-secret-file`. `lab` writes it before its router
/// listens, so it exists once [`wait_listening`] returned.
pub fn run_secret(out: &Path) -> PathBuf {
    let path = run_dir(out).join(bus::auth::SECRET_FILE);
    assert!(
        path.is_file(),
        "lab wrote no run secret {} (sender checks are on by default)",
        path.display()
    );
    path
}

/// The run secret of `path` (see [`run_secret`]).
pub fn read_secret(path: &Path) -> bus::auth::RunSecret {
    bus::auth::RunSecret::read_file(path).expect("read the run secret")
}

/// Spawns `policy-runner` as a client of the router on `port`, with the
/// run secret file `secret` ([`run_secret`]).
pub fn spawn_runner(port: u16, run: &str, secret: &Path, extra: &[&str]) -> Child {
    Command::new(bin("policy-runner"))
        .args(["--run", run, "--mode", "client", "--connect"])
        .arg(format!("tcp/127.0.0.1:{port}"))
        .args(["--state-dim", "2", "--action-dim", "1"])
        .arg("--run-secret-file")
        .arg(secret)
        .args(extra)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("spawn policy-runner")
}

/// The direct children of `pid`, by name (from /proc: every thread's
/// `children`, each child's `comm`).
pub fn children_of(pid: u32) -> Vec<(i32, String)> {
    let mut out = Vec::new();
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).expect("read /proc tasks");
    for task in tasks.flatten() {
        let text = std::fs::read_to_string(task.path().join("children")).unwrap_or_default();
        for child in text.split_whitespace() {
            let child: i32 = child.parse().expect("pid");
            let name = std::fs::read_to_string(format!("/proc/{child}/comm")).unwrap_or_default();
            out.push((child, name.trim().to_owned()));
        }
    }
    out
}

/// Whether the process `pid` is gone (a zombie waiting for a reaper
/// counts as gone).
pub fn process_gone(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // `pid (comm) S ...`: the state follows the last ')'.
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with(['Z', 'X'])),
        Err(_) => true,
    }
}

/// A temporary directory.
pub fn temp_dir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("pilco-e2e-")
        .tempdir()
        .expect("create a temporary directory")
}
