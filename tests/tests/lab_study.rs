//! `lab study`: every (mean, seed) run as its own `lab run`, two at a time;
//! `study.json`, `report.md` and the figures; `--resume` reruns only what
//! is missing, and a rerun gives the same numbers (lockstep runs depend
//! only on experiment, mean and seed).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use e2e_tests::{assert_success, finish, read_json, temp_dir, valve_experiment, RUN_WAIT};
use std::path::{Path, PathBuf};
use tokio::process::Command;

/// `lab study` with `args` ([`e2e_tests::lab_command`]).
fn lab_study(args: &[&std::ffi::OsStr]) -> Command {
    let mut cmd = e2e_tests::lab_command();
    cmd.arg("study").args(args);
    cmd
}

fn study_dir(out: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    dirs[0].clone()
}

/// (mean, seed, status, per-episode costs) of every run in `study.json`.
fn runs(study: &serde_json::Value) -> Vec<(String, u64, String, Vec<f64>)> {
    study["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let costs = r["summary"]["episodes"]
                .as_array()
                .map(|e| e.iter().map(|e| e["cost"].as_f64().unwrap()).collect())
                .unwrap_or_default();
            (
                r["mean"].as_str().unwrap().to_owned(),
                r["seed"].as_u64().unwrap(),
                r["status"].as_str().unwrap().to_owned(),
                costs,
            )
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn a_study_runs_every_mean_and_seed_and_resumes_what_is_missing() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "study", &[("learn_episodes", "1")]);
    let out = temp_dir();
    let child = lab_study(&[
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
    let dir = study_dir(out.path());
    let first = read_json(&dir.join("study.json"));
    let got = runs(&first);
    let keys: Vec<(String, u64)> = got.iter().map(|(m, s, _, _)| (m.clone(), *s)).collect();
    assert_eq!(
        keys,
        [
            ("linear".to_owned(), 1),
            ("linear".to_owned(), 2),
            ("zero".to_owned(), 1),
            ("zero".to_owned(), 2)
        ]
    );
    for (mean, seed, status, costs) in &got {
        assert_eq!(status, "done", "{mean} seed {seed}");
        assert_eq!(costs.len(), 2, "{mean} seed {seed}: 1 random + 1 learned");
        assert!(dir
            .join(format!("runs/{mean}-seed{seed}/log.mcap"))
            .is_file());
    }
    // Different seeds, different random episodes.
    assert_ne!(got[0].3[0].to_bits(), got[1].3[0].to_bits());
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(
        report.contains("Wilcoxon") && report.contains("| linear | 1 | 2 |"),
        "{report}"
    );
    for f in ["cost-boxplot", "success-rate", "predicted-vs-real"] {
        for ext in ["svg", "png"] {
            let p = dir.join(format!("figures/{f}.{ext}"));
            assert!(
                std::fs::metadata(&p).unwrap().len() > 1000,
                "{}",
                p.display()
            );
        }
    }

    // One run lost: --resume reruns it alone, with the same numbers.
    let lost = dir.join("runs/zero-seed2");
    std::fs::remove_file(lost.join("summary.json")).unwrap();
    let kept_log = dir.join("runs/linear-seed1/log.mcap");
    let kept_before = std::fs::metadata(&kept_log).unwrap().modified().unwrap();
    let child = lab_study(&["--resume".as_ref(), dir.as_os_str()])
        .spawn()
        .expect("spawn lab study --resume");
    let done = finish(child, "lab study --resume", RUN_WAIT).await;
    assert_success(&done, "lab study --resume");
    let again = read_json(&dir.join("study.json"));
    let got_again = runs(&again);
    for (a, b) in got.iter().zip(&got_again) {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!((&a.0, a.1, &a.2), (&b.0, b.1, &b.2));
        assert_eq!(bits(&a.3), bits(&b.3), "{} seed {}", a.0, a.1);
    }
    assert!(
        dir.join("runs/zero-seed2.attempt-1").is_dir(),
        "the lost run was kept aside"
    );
    let kept_after = std::fs::metadata(&kept_log).unwrap().modified().unwrap();
    assert_eq!(kept_before, kept_after, "a finished run was rerun");
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_study_flags_are_named() {
    let tmp = temp_dir();
    let experiment = valve_experiment(tmp.path(), "study-flags", &[]);
    for (args, says) in [
        (vec!["--seeds", "3-1"], "--seeds"),
        (vec!["--means", "linear,lin"], "--means"),
        (vec!["--jobs", "0"], "--jobs"),
    ] {
        let out = temp_dir();
        let mut all: Vec<&std::ffi::OsStr> = vec![experiment.as_os_str()];
        all.extend(args.iter().map(|a| std::ffi::OsStr::new(*a)));
        all.extend(["--out".as_ref(), out.path().as_os_str()]);
        let child = lab_study(&all).spawn().expect("spawn lab study");
        let done = finish(child, "lab study", RUN_WAIT).await;
        assert!(!done.status.success(), "{args:?} succeeded");
        assert!(done.stderr.contains(says), "{args:?}: {}", done.stderr);
        assert_eq!(
            std::fs::read_dir(out.path()).unwrap().count(),
            0,
            "{args:?} created a study"
        );
    }
}
