//! The `recorder` binary: SIGTERM finishes the file, SIGKILL leaves a file
//! that `recorder recover` repairs, bad input exits non-zero with a message.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code

mod common;

use common::*;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use recorder::LogFile;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_recorder");

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().unwrap()
}

/// Waits (bounded) for the child to exit.
fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let deadline = Instant::now() + TIMEOUT;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(Instant::now() < deadline, "the recorder did not exit");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits (bounded) until the file being written shows `n` messages.
async fn wait_on_disk(path: &Path, n: usize) {
    let deadline = Instant::now() + TIMEOUT;
    loop {
        let seen = LogFile::open(path)
            .ok()
            .and_then(|log| {
                log.messages()
                    .ok()
                    .map(|m| m.take_while(Result::is_ok).count())
            })
            .unwrap_or(0);
        if seen >= n {
            assert_eq!(seen, n);
            return;
        }
        assert!(
            Instant::now() < deadline,
            "only {seen} of {n} messages reached the disk"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Starts `recorder record` listening on a fresh port, connects a
/// publisher, waits for the recorder's token and publishes `samples`.
async fn record_with_binary(
    out: &Path,
    samples_for: impl FnOnce(&bus::RunKeys) -> Vec<Sent>,
) -> (Child, zenoh::Session, Vec<Sent>) {
    let run = unique_run("cli");
    let keys = bus::RunKeys::new(run.clone()).unwrap();
    let port = free_port();
    let config = out.with_extension("toml");
    std::fs::write(&config, "seed = 7\n").unwrap();
    let child = Command::new(BIN)
        .args([
            "record",
            "--run",
            run.as_str(),
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
            "--out",
            out.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let session = open_peer(&run, None, Some(port)).await;
    wait_alive(&session, &keys, "recorder").await;
    let samples = samples_for(&keys);
    publish(&session, &samples).await;
    (child, session, samples)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_finishes_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("log.mcap");
    let (mut child, session, samples) = record_with_binary(&out, |k| mixed_traffic(k, 20)).await;
    wait_on_disk(&out, samples.len()).await;
    kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM).unwrap();
    let status = wait_exit(&mut child);
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    assert!(
        stderr.contains(&format!("recorded {} messages", samples.len())),
        "{stderr}"
    );
    assert!(stderr.contains("dropped 0"), "{stderr}");
    let log = LogFile::open(&out).unwrap();
    assert!(log.unfinished().is_none());
    assert_eq!(by_channel(&read_all(&out)), sent_by_channel(&samples));
    let end = log
        .metadata_named(recorder::record::META_RECORDING_END)
        .unwrap()
        .unwrap();
    assert_eq!(end["stop_reason"], "stopped: SIGTERM");
    let exp = log
        .metadata_named(recorder::record::META_EXPERIMENT)
        .unwrap()
        .unwrap();
    assert_eq!(exp["content"], "seed = 7\n");
    session.close().await.unwrap();
}

/// Started by lab, the recorder logs to a pipe that lab reads; when lab is
/// SIGKILLed its SIGTERM (PR_SET_PDEATHSIG) comes with that pipe's reader
/// gone. Logging "stopping" to it must neither panic the main thread (the
/// tracing subscriber's default reports a failed write with `eprintln!`)
/// nor cut the file: the stop is as clean as with a terminal, exit 0.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_with_stderr_gone_still_finishes_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("log.mcap");
    let (mut child, session, samples) = record_with_binary(&out, |k| mixed_traffic(k, 20)).await;
    wait_on_disk(&out, samples.len()).await;
    // The reader of the recorder's stderr goes away, as lab's does.
    drop(child.stderr.take());
    kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM).unwrap();
    let status = wait_exit(&mut child);
    assert!(status.success(), "{status}");
    let log = LogFile::open(&out).unwrap();
    assert_eq!(log.unfinished(), None);
    assert_eq!(by_channel(&read_all(&out)), sent_by_channel(&samples));
    session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_recorder_leaves_a_recoverable_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("log.mcap");
    let (mut child, session, samples) = record_with_binary(&out, |k| mixed_traffic(k, 30)).await;
    // Everything reaches the disk through the flush timer; then a crash.
    wait_on_disk(&out, samples.len()).await;
    kill(Pid::from_raw(child.id() as i32), Signal::SIGKILL).unwrap();
    wait_exit(&mut child);
    session.close().await.unwrap();
    let out_str = out.to_str().unwrap();

    // The unfinished file is refused by export with a hint, ...
    let csv = dir.path().join("csv");
    let o = run(&[
        "export",
        out_str,
        "--format",
        "csv",
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("not a finished MCAP file") && stderr.contains("recorder recover"),
        "{stderr}"
    );

    // ... and recover keeps every message.
    let fixed = dir.path().join("fixed.mcap");
    let o = run(&["recover", out_str, fixed.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains(&format!("kept {} messages", samples.len())),
        "{stderr}"
    );
    assert_eq!(by_channel(&read_all(&fixed)), sent_by_channel(&samples));

    // The recovered file exports and shows in `info`.
    let o = run(&[
        "export",
        fixed.to_str().unwrap(),
        "--format",
        "csv",
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["info", fixed.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success());
    assert!(
        stdout.contains("state: finished") && stdout.contains("pilco.StateMsg.v1"),
        "{stdout}"
    );

    // `recorder info | head -1`: a reader gone before the output ends (its
    // end of the pipe closed before the recorder starts, so every write
    // fails) ends it quietly, exit 0, instead of a panic on the failed
    // write.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let o = Command::new(BIN)
        .args(["info", fixed.to_str().unwrap()])
        .stdout(writer)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{}: {stderr}", o.status);
    assert!(stderr.is_empty(), "{stderr}");
}

#[test]
fn bad_input_exits_non_zero_with_a_readable_message() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, b"hello, world\n").unwrap();
    let out = dir.path().join("out");
    let out = out.to_str().unwrap();
    for (args, needle) in [
        (
            vec![
                "export",
                empty.to_str().unwrap(),
                "--format",
                "csv",
                "--out",
                out,
            ],
            "is empty",
        ),
        (vec!["info", text.to_str().unwrap()], "is not an MCAP file"),
        (
            vec!["recover", text.to_str().unwrap(), out],
            "is not an MCAP file",
        ),
        (
            vec!["replay", empty.to_str().unwrap(), "--fast"],
            "is empty",
        ),
        (
            vec!["replay", text.to_str().unwrap(), "--speed", "0"],
            "is not an MCAP file",
        ),
        (
            vec!["info", dir.path().join("nope.mcap").to_str().unwrap()],
            "nope.mcap",
        ),
    ] {
        let o = run(&args);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(
            stderr.starts_with("error: ") && stderr.contains(needle),
            "{args:?}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn every_subcommand_documents_an_example() {
    for sub in ["record", "recover", "replay", "export", "info"] {
        let o = run(&[sub, "--help"]);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success());
        assert!(
            stdout.contains("Example") && stdout.contains(&format!("recorder {sub}")),
            "{sub}: {stdout}"
        );
    }
    let o = run(&["--help"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("Examples:"));
}
