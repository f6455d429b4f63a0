//! Secure mode end to end (`lab keys`, `lab run --secure`): what is
//! missing or not TLS is refused with a message naming it.

#![allow(clippy::expect_used, clippy::unwrap_used)] // test code: panics are the assertions

use e2e_tests::{
    bin, finish, free_port, lab_run, lab_run_on, temp_dir, unique_run, valve_experiment, EVENT_WAIT,
};
use std::path::Path;

fn lab_keys(dir: &Path, extra: &[&str]) {
    let out = std::process::Command::new(bin("lab"))
        .arg("keys")
        .arg(dir)
        .args(extra)
        .output()
        .expect("run lab keys");
    assert!(
        out.status.success(),
        "lab keys failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("wrote a development CA"));
}

#[tokio::test(flavor = "multi_thread")]
async fn secure_mode_names_what_is_missing() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "secure-bad", &[("learn_episodes", "1")]);
    // No keys at all: lab names the missing file and exits non-zero.
    let child = lab_run_on(
        &experiment,
        tmp.path(),
        &unique_run("secure-nokeys"),
        &format!("tls/127.0.0.1:{}", free_port()),
    )
    .args(["--secure"])
    .arg(tmp.path().join("nokeys"))
    .spawn()
    .expect("spawn lab");
    let done = finish(child, "lab run --secure <empty dir>", EVENT_WAIT).await;
    assert!(!done.status.success());
    assert!(
        done.stderr.contains("lab.pem") && done.stderr.contains("lab keys"),
        "{}",
        done.stderr
    );
    // A plain endpoint in secure mode is refused, naming it.
    let keys_dir = tmp.path().join("keys");
    lab_keys(&keys_dir, &[]);
    let child = lab_run(
        &experiment,
        tmp.path(),
        &unique_run("secure-tcp"),
        free_port(),
    )
    .arg("--secure")
    .arg(&keys_dir)
    .spawn()
    .expect("spawn lab");
    let done = finish(child, "lab run --secure --listen tcp/...", EVENT_WAIT).await;
    assert!(!done.status.success());
    assert!(done.stderr.contains("only tls/"), "{}", done.stderr);
    // lab keys refuses to overwrite.
    let out = std::process::Command::new(bin("lab"))
        .arg("keys")
        .arg(&keys_dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--force"));
}
