//! `lab report <folder>`: every summary, figure and report of a run or a
//! study rebuilt from the `log.mcap` files alone. A study's `study.json`
//! comes back byte for byte, and so does each run's `summary.json` (every
//! duration in them is the log's); every figure is drawn again; a folder
//! that is neither is named.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_success, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run,
    valve_experiment, RUN_WAIT,
};
use std::path::{Path, PathBuf};
use tokio::process::Command;

/// `lab` with `args` ([`e2e_tests::lab_command`]).
fn lab(args: &[&std::ffi::OsStr]) -> Command {
    let mut cmd = e2e_tests::lab_command();
    cmd.args(args);
    cmd
}

async fn lab_report(folder: &Path) -> e2e_tests::Finished {
    let child = lab(&["report".as_ref(), folder.as_os_str()])
        .spawn()
        .expect("spawn lab report");
    finish(child, "lab report", RUN_WAIT).await
}

/// 1 random + 2 learned valve episodes with a short optimisation (8 line
/// searches, 1 restart), so that a run takes seconds.
const SHORT: &[(&str, &str)] = &[
    ("learn_episodes", "2"),
    ("max_line_searches", "8"),
    ("restarts", "1"),
];

/// `LAB_REPORT_KEEP=<dir>`: the rebuilt figures are copied there, for
/// looking at them.
fn keep(dir: &Path, name: &str) {
    if let Some(to) = std::env::var_os("LAB_REPORT_KEEP") {
        let to = PathBuf::from(to).join(name);
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.extension()
                .is_some_and(|x| x == "png" || x == "svg" || x == "md")
            {
                std::fs::copy(&p, to.join(e.file_name())).unwrap();
            }
        }
    }
}

/// What a run folder's results are (everything `lab report` rewrites).
const RUN_RESULTS: [&str; 10] = [
    "summary.json",
    "rollouts.json",
    "policies.json",
    "predictions.json",
    "learning-curve.svg",
    "learning-curve.png",
    "predicted-vs-real.svg",
    "predicted-vs-real.png",
    "predicted-trajectory.svg",
    "predicted-trajectory.png",
];

/// Removes the results of a run folder; returns the JSON ones as they were.
fn remove_run_results(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut kept = Vec::new();
    for f in RUN_RESULTS {
        let p = dir.join(f);
        assert!(
            std::fs::metadata(&p)
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
                .len()
                > 100,
            "{} is (nearly) empty",
            p.display()
        );
        if f.ends_with(".json") {
            kept.push((p.clone(), std::fs::read(&p).unwrap()));
        }
        std::fs::remove_file(&p).unwrap();
    }
    kept
}

fn assert_same_again(kept: &[(PathBuf, Vec<u8>)]) {
    for (p, before) in kept {
        let after = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(
            after == *before,
            "{} differs after lab report:\n--- before\n{}\n--- after\n{}",
            p.display(),
            String::from_utf8_lossy(before),
            String::from_utf8_lossy(&after)
        );
    }
}

fn assert_run_figures(dir: &Path) {
    for f in RUN_RESULTS.iter().filter(|f| !f.ends_with(".json")) {
        let p = dir.join(f);
        let len = std::fs::metadata(&p)
            .unwrap_or_else(|e| panic!("{} not drawn again: {e}", p.display()))
            .len();
        assert!(len > 1000, "{} is {len} bytes", p.display());
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_study_is_rebuilt_from_its_logs_byte_for_byte() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "report", SHORT);
    let out = temp_dir();
    let child = lab(&[
        "study".as_ref(),
        experiment.as_os_str(),
        "--seeds".as_ref(),
        "1-2".as_ref(),
        "--means".as_ref(),
        "linear,zero".as_ref(),
        "--jobs".as_ref(),
        "2".as_ref(),
        "--out".as_ref(),
        out.path().as_os_str(),
    ])
    .spawn()
    .expect("spawn lab study");
    let done = finish(child, "lab study", RUN_WAIT).await;
    assert_success(&done, "lab study");
    let dir = run_dir(out.path());
    let study_json = std::fs::read(dir.join("study.json")).unwrap();
    let report_md = std::fs::read(dir.join("report.md")).unwrap();
    let study = read_json(&dir.join("study.json"));
    // Every learned episode names the model its iteration trained.
    for r in study["runs"].as_array().unwrap() {
        assert_eq!(r["status"], "done", "{r}");
        let episodes = r["summary"]["episodes"].as_array().unwrap();
        assert_eq!(episodes.len(), 3);
        for e in &episodes[1..] {
            assert_eq!(e["learn"]["model"], "full GP", "{e}");
        }
        assert!(episodes[0]["learn"].is_null());
    }
    let figures = [
        "cost-boxplot",
        "success-rate",
        "predicted-vs-real",
        "predicted-trajectory",
    ];
    for f in figures {
        for ext in ["svg", "png"] {
            assert!(
                dir.join(format!("figures/{f}.{ext}")).is_file(),
                "{f}.{ext}"
            );
        }
    }
    let report = String::from_utf8_lossy(&report_md).into_owned();
    assert!(
        report.contains("figures/predicted-trajectory.png") && report.contains("`linear` seed"),
        "{report}"
    );

    // Everything but the logs (and what lab study was asked) goes.
    std::fs::remove_file(dir.join("study.json")).unwrap();
    std::fs::remove_file(dir.join("report.md")).unwrap();
    std::fs::remove_dir_all(dir.join("figures")).unwrap();
    let mut kept = Vec::new();
    for run in ["linear-seed1", "linear-seed2", "zero-seed1", "zero-seed2"] {
        kept.extend(remove_run_results(&dir.join("runs").join(run)));
    }
    let done = lab_report(&dir).await;
    assert_success(&done, "lab report <study>");
    assert!(
        done.stdout.contains("4 runs in study.json"),
        "{}",
        done.stdout
    );
    let again = std::fs::read(dir.join("study.json")).unwrap();
    assert!(
        again == study_json,
        "study.json differs after lab report:\n--- before\n{}\n--- after\n{}",
        String::from_utf8_lossy(&study_json),
        String::from_utf8_lossy(&again)
    );
    assert_eq!(std::fs::read(dir.join("report.md")).unwrap(), report_md);
    assert_same_again(&kept);
    for f in figures {
        for ext in ["svg", "png"] {
            let p = dir.join(format!("figures/{f}.{ext}"));
            assert!(
                std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0) > 1000,
                "{} not drawn again",
                p.display()
            );
        }
    }
    for run in ["linear-seed1", "linear-seed2", "zero-seed1", "zero-seed2"] {
        assert_run_figures(&dir.join("runs").join(run));
    }
    keep(&dir.join("figures"), "study");
    keep(&dir, "study");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_run_is_rebuilt_from_its_log_and_other_folders_are_named() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "report-run", SHORT);
    let out = temp_dir();
    let child = lab_run(
        &experiment,
        out.path(),
        &unique_run("report-run"),
        free_port(),
    )
    .spawn()
    .expect("spawn lab run");
    let done = finish(child, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run");
    // The progress line names the model of each learned episode.
    assert!(
        done.stdout
            .contains("episode 1 (policy, policy v1, full GP)"),
        "{}",
        done.stdout
    );
    let dir = run_dir(out.path());
    // The learner's prediction of each policy: from the start distribution.
    let predictions = read_json(&dir.join("predictions.json"));
    let predictions = predictions.as_array().unwrap();
    assert_eq!(predictions.len(), 2, "one per learned policy");
    let horizon = 15;
    for (k, p) in predictions.iter().enumerate() {
        assert_eq!(p["policy_version"], k as u64 + 1);
        assert_eq!(p["episode"], k as u64 + 1);
        assert_eq!(p["model"], "full");
        let means = p["means"].as_array().unwrap();
        assert_eq!(means.len(), horizon + 1);
        assert_eq!(
            means[0],
            serde_json::json!([10.0, 0.0]),
            "m_0 is start_mean"
        );
        let s0 = p["covariances"][0].as_array().unwrap();
        // S_0 = diag(start_std²) = diag(0.2², 1²).
        assert!((s0[0].as_f64().unwrap() - 0.04).abs() < 1e-12, "{s0:?}");
        assert!((s0[3].as_f64().unwrap() - 1.0).abs() < 1e-12, "{s0:?}");
    }
    let kept = remove_run_results(&dir);
    let done = lab_report(&dir).await;
    assert_success(&done, "lab report <run>");
    assert!(done.stdout.contains("3 episodes"), "{}", done.stdout);
    assert_same_again(&kept);
    assert_run_figures(&dir);
    keep(&dir, "run");

    // Neither a run nor a study.
    let empty = temp_dir();
    let done = lab_report(empty.path()).await;
    assert!(!done.status.success());
    assert!(
        done.stderr
            .contains("neither a run folder (no log.mcap) nor a study folder"),
        "{}",
        done.stderr
    );
    let done = lab_report(&empty.path().join("nowhere")).await;
    assert!(!done.status.success());
    assert!(
        done.stderr.contains("is not a directory"),
        "{}",
        done.stderr
    );
}
