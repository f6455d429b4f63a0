//! `lab study`: one experiment run for every (prior mean, seed), each a full
//! `lab run` (its own router, plant, runner, learner and recorder as
//! separate processes, its own run namespace and run folder), `jobs` at a
//! time; with `--then`, a second experiment run `--from` each finished run
//! (the paper's Fig. 5).
//!
//! The study folder `studies/<experiment>-<UTC time>/` holds:
//! * `study.toml`: what was asked (experiment files, seeds, means, jobs),
//!   all `lab study --resume <dir>` needs;
//! * `runs/<mean>-seed<k>/`: each a run folder as `lab run` writes it
//!   (`then-<mean>-seed<k>/` for `--then`), and `runs/<name>.log`, that
//!   `lab run`'s own output (and `runs/<name>.error`, a failed run's error
//!   as `study.json` gives it, which `lab report` reads back);
//! * `study.json`, rewritten after every run: every run's summary, or its
//!   error, and the study's resolved configuration and project version.
//!
//! A failed run is recorded with its error and the study goes on. Ctrl-C
//! stops every child cleanly (each `lab run` stops its own processes, the
//! recorder last) and `lab study --resume <dir>` runs only what is missing:
//! a run counts as done when its folder has a complete `summary.json`.
//!
//! Runs share nothing but the machine: a run's numbers depend only on its
//! experiment, mean and seed (the seed contract of `bus::seed`), never on
//! the job slot or the order it ran in.

use super::{RunRecord, StudyRuns};
use crate::children::{describe, ChildSpec, Children};
use crate::results::Summary;
use indicatif::{ProgressBar, ProgressStyle};
use learner::{Experiment, MeanChoice};
use serde::{Deserialize, Serialize};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use thiserror::Error;

/// The study's request file in its folder.
pub const STUDY_TOML: &str = "study.toml";
/// The study's results in its folder.
pub const STUDY_JSON: &str = "study.json";
/// Where the runs go in the study folder.
pub const RUNS_DIR: &str = "runs";

/// Why a study could not run (a single run's failure is not one of these:
/// it is recorded in `study.json`).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum StudyError {
    /// A command-line value is wrong.
    #[error("{flag}: {reason}")]
    Flag {
        /// The flag.
        flag: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The experiment cannot be read.
    #[error(transparent)]
    Resolve(#[from] crate::resolve::ResolveError),
    /// The experiment is invalid.
    #[error(transparent)]
    Experiment(#[from] learner::ExperimentError),
    /// A file could not be read or written.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// A `lab run` could not be started.
    #[error(transparent)]
    Spawn(#[from] crate::children::SpawnError),
    /// Stopped by Ctrl-C or SIGTERM.
    #[error("interrupted; `lab study --resume {0}` runs what is missing")]
    Interrupted(String),
    /// The study's Zenoh network failed (`--workers`).
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    /// The coordinator's part of one run failed (`--workers`: its recorder).
    #[error("run {run}: {reason}")]
    Run {
        /// The run.
        run: String,
        /// What failed.
        reason: String,
    },
}

pub(crate) fn file_err(path: &Path, reason: impl std::fmt::Display) -> StudyError {
    StudyError::File {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

/// Parses seeds as `lab study --seeds` takes them: comma-separated seeds
/// and inclusive ranges, e.g. `1-20` or `1,3,5-7`; no repeats.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>, StudyError> {
    let bad = |reason: String| StudyError::Flag {
        flag: "--seeds",
        reason,
    };
    let number = |s: &str| {
        s.trim()
            .parse::<u64>()
            .map_err(|_| bad(format!("{s:?} is not a seed (a non-negative integer)")))
    };
    let mut seeds = Vec::new();
    for part in text.split(',') {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (number(a)?, number(b)?);
                if a > b {
                    return Err(bad(format!("range {part:?} is empty (start after end)")));
                }
                if b - a >= 10_000 {
                    return Err(bad(format!("range {part:?} has more than 10000 seeds")));
                }
                seeds.extend(a..=b);
            }
            None => seeds.push(number(part)?),
        }
    }
    let mut sorted = seeds.clone();
    sorted.sort_unstable();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        return Err(bad(format!("seed {} is given twice", w[0])));
    }
    Ok(seeds)
}

/// Parses `--means`: comma-separated prior means (`linear`, `identity`,
/// `zero`), no repeats.
pub fn parse_means(text: &str) -> Result<Vec<MeanChoice>, StudyError> {
    use clap::ValueEnum;
    let mut means: Vec<MeanChoice> = Vec::new();
    for part in text.split(',') {
        let m = MeanChoice::from_str(part.trim(), true).map_err(|_| StudyError::Flag {
            flag: "--means",
            reason: format!("{part:?} is not a prior mean (linear, identity or zero)"),
        })?;
        if means.contains(&m) {
            return Err(StudyError::Flag {
                flag: "--means",
                reason: format!("{m} is given twice"),
            });
        }
        means.push(m);
    }
    Ok(means)
}

/// What a study is asked to do (`study.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyRequest {
    /// The experiment file (resolved path).
    pub experiment: PathBuf,
    /// The second experiment run `--from` each finished run, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub then: Option<PathBuf>,
    /// The seeds.
    pub seeds: Vec<u64>,
    /// The prior means.
    pub means: Vec<MeanChoice>,
    /// Runs at a time.
    pub jobs: usize,
}

/// The default number of runs at a time: the cores, divided by the cores
/// one run's policy search uses (`[policy] threads`), at least 1. Each run
/// also has four light processes besides the learner, which mostly wait.
pub fn default_jobs(exp: &Experiment) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    (cores / exp.policy.threads.max(1)).max(1)
}

/// One run of the study.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunKey {
    /// `false`: the study's experiment; `true`: the `--then` experiment.
    pub then: bool,
    /// Prior mean.
    pub mean: MeanChoice,
    /// Master seed.
    pub seed: u64,
}

impl RunKey {
    /// Its folder's name under `runs/`.
    pub fn dir_name(&self) -> String {
        let prefix = if self.then { "then-" } else { "" };
        format!("{prefix}{}-seed{}", self.mean, self.seed)
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// Finished; its summary.
    Done,
    /// `lab run` failed: its exit and last lines.
    Failed,
    /// Not run: the run it starts from (`--then`) failed.
    Skipped,
}

/// One run in `study.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyRun {
    /// Which run.
    #[serde(flatten)]
    pub key: RunKey,
    /// How it ended.
    pub status: RunStatus,
    /// Its folder, relative to the study folder.
    pub dir: String,
    /// Why it failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Its `summary.json` (every episode's real cost, success, final
    /// error, predicted J, nlml, phase times).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub summary: Option<Summary>,
}

/// `study.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyFile {
    /// The project version that ran it.
    pub version: String,
    /// What was asked.
    pub request: StudyRequest,
    /// The resolved experiment (TOML).
    pub experiment: String,
    /// The resolved `--then` experiment (TOML).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub then_experiment: Option<String>,
    /// Every run, ordered by phase, mean (as requested) and seed.
    pub runs: Vec<StudyRun>,
}

impl StudyFile {
    /// The runs of one phase (`then`: the `--then` experiment's) as the
    /// statistics and figures take them.
    pub fn runs(&self, then: bool) -> StudyRuns {
        let name = |toml_text: Option<&str>| {
            toml_text
                .and_then(|t| toml::from_str::<toml::Table>(t).ok())
                .and_then(|t| t.get("name").and_then(|n| n.as_str()).map(str::to_owned))
                .unwrap_or_default()
        };
        let experiment = if then {
            name(self.then_experiment.as_deref())
        } else {
            name(Some(&self.experiment))
        };
        let runs = self
            .runs
            .iter()
            .filter(|r| r.key.then == then)
            .map(|r| RunRecord {
                mean: r.key.mean.to_string(),
                seed: r.key.seed,
                episodes: r
                    .summary
                    .as_ref()
                    .map(|s| RunRecord::from_summary(s, None).episodes)
                    .unwrap_or_default(),
                error: r.error.clone(),
            })
            .collect();
        StudyRuns {
            experiment,
            means: self.request.means.iter().map(ToString::to_string).collect(),
            runs,
        }
    }
}

/// Why a `--then` run was not run (its `study.json` error).
pub const SKIPPED_REASON: &str = "the run it starts from failed";

/// Where a failed run's error is kept for `lab report`:
/// `runs/<name>.error`, beside its `runs/<name>.log`.
pub fn error_file(runs_dir: &Path, key: &RunKey) -> PathBuf {
    runs_dir.join(format!("{}.error", key.dir_name()))
}

/// Writes the study's figures (`figures/`, and `then-figures/` for
/// `--then`) and `report.md` (and `then-report.md`) from `study.json`.
pub fn write_report(dir: &Path, file: &StudyFile) -> Result<Vec<PathBuf>, StudyError> {
    let mut written = Vec::new();
    let phases: &[bool] = if file.request.then.is_some() {
        &[false, true]
    } else {
        &[false]
    };
    for &then in phases {
        let (figs, report) = if then {
            ("then-figures", "then-report.md")
        } else {
            ("figures", "report.md")
        };
        let runs = file.runs(then);
        let fig_dir = dir.join(figs);
        std::fs::create_dir_all(&fig_dir).map_err(|e| file_err(&fig_dir, e))?;
        written
            .extend(super::figures::write_all(&runs, &fig_dir).map_err(|e| file_err(&fig_dir, e))?);
        written.extend(super::rebuild::write_study_trajectories(
            dir, file, then, &fig_dir,
        )?);
        let path = dir.join(report);
        super::report::write(&runs, &path, figs).map_err(|e| file_err(&path, e))?;
        written.push(path);
    }
    Ok(written)
}

fn read_text(path: &Path) -> Result<String, StudyError> {
    std::fs::read_to_string(path).map_err(|e| file_err(path, e))
}

/// Writes `text` to `path` through a temporary file and a rename, so a
/// reader (or a crash) never sees half a file.
fn write_atomic(path: &Path, text: &str) -> Result<(), StudyError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, e))
}

/// The summary of a finished run folder, if it has a complete one: every
/// episode of `exp` (a `--then` run, started `--from` another, has only
/// the learned ones).
pub(crate) fn finished(dir: &Path, exp: &Experiment, then: bool) -> Option<Summary> {
    let s = crate::results::read_summary(dir).ok()??;
    let want = if then {
        exp.protocol.learn_episodes
    } else {
        exp.total_episodes()
    } as usize;
    (want > 0 && s.episodes.len() >= want).then_some(s)
}

/// A study in its folder.
#[derive(Debug)]
pub struct Study {
    /// The folder.
    pub dir: PathBuf,
    /// What was asked.
    pub request: StudyRequest,
    experiment: Experiment,
    then: Option<Experiment>,
}

impl Study {
    /// A new study folder under `out` for `request`.
    pub fn create(out: &Path, request: StudyRequest) -> Result<Self, StudyError> {
        let (experiment, then) = load(&request)?;
        let base = format!(
            "{}-{}",
            experiment.name,
            chrono::Utc::now().format("%Y%m%d-%H%M%S")
        );
        std::fs::create_dir_all(out).map_err(|e| file_err(out, e))?;
        let dir = (1..)
            .map(|n| {
                if n == 1 {
                    out.join(&base)
                } else {
                    out.join(format!("{base}-{n}"))
                }
            })
            .find(|d| std::fs::create_dir(d).is_ok())
            .ok_or_else(|| file_err(out, "no free study folder name"))?;
        let text = toml::to_string(&request).map_err(|e| file_err(&dir.join(STUDY_TOML), e))?;
        write_atomic(&dir.join(STUDY_TOML), &text)?;
        Ok(Study {
            dir,
            request,
            experiment,
            then,
        })
    }

    /// The study in `dir`, as its `study.toml` asked.
    pub fn open(dir: &Path) -> Result<Self, StudyError> {
        let path = dir.join(STUDY_TOML);
        let request: StudyRequest = toml::from_str(&read_text(&path)?)
            .map_err(|e| file_err(&path, format!("not a study request: {e}")))?;
        let (experiment, then) = load(&request)?;
        Ok(Study {
            dir: dir.to_owned(),
            request,
            experiment,
            then,
        })
    }

    /// Every run, in order: the experiment's (mean by mean, seed by seed),
    /// then the `--then` ones.
    pub fn keys(&self) -> Vec<RunKey> {
        let mut keys = Vec::new();
        let phases: &[bool] = if self.then.is_some() {
            &[false, true]
        } else {
            &[false]
        };
        for &then in phases {
            for &mean in &self.request.means {
                for &seed in &self.request.seeds {
                    keys.push(RunKey { then, mean, seed });
                }
            }
        }
        keys
    }

    pub(crate) fn experiment_of(&self, key: &RunKey) -> &Experiment {
        match (&self.then, key.then) {
            (Some(t), true) => t,
            _ => &self.experiment,
        }
    }

    /// The run's folder.
    pub fn run_dir(&self, key: &RunKey) -> PathBuf {
        self.dir.join(RUNS_DIR).join(key.dir_name())
    }

    /// `study.json` for the runs so far.
    pub(crate) fn file(&self, runs: &[StudyRun]) -> Result<StudyFile, StudyError> {
        let mut runs = runs.to_vec();
        let order = |k: &RunKey| {
            let mean = self.request.means.iter().position(|m| *m == k.mean);
            (k.then, mean, k.seed)
        };
        runs.sort_by_key(|r| order(&r.key));
        Ok(StudyFile {
            version: env!("CARGO_PKG_VERSION").to_owned(),
            request: self.request.clone(),
            experiment: self.experiment.to_toml_string()?,
            then_experiment: self
                .then
                .as_ref()
                .map(Experiment::to_toml_string)
                .transpose()?,
            runs,
        })
    }

    /// Writes `study.json` for the runs so far; returns what it holds.
    pub(crate) fn write(&self, runs: &[StudyRun]) -> Result<StudyFile, StudyError> {
        let path = self.dir.join(STUDY_JSON);
        let file = self.file(runs)?;
        let text = serde_json::to_string_pretty(&file).map_err(|e| file_err(&path, e))?;
        write_atomic(&path, &(text + "\n"))?;
        Ok(file)
    }
}

fn load(request: &StudyRequest) -> Result<(Experiment, Option<Experiment>), StudyError> {
    if request.seeds.is_empty() || request.means.is_empty() || request.jobs == 0 {
        return Err(StudyError::Flag {
            flag: "study",
            reason: "needs at least one seed, one mean and one job".into(),
        });
    }
    let experiment = Experiment::load(&request.experiment)?;
    let then = request.then.as_deref().map(Experiment::load).transpose()?;
    Ok((experiment, then))
}

/// How the study's `lab run`s are started.
#[derive(Debug, Clone)]
pub struct Launcher {
    /// The `lab` program.
    pub lab: PathBuf,
    /// Flags given to every `lab run` (e.g. `--bin-dir`).
    pub extra: Vec<OsString>,
}

impl Launcher {
    fn spec(&self, study: &Study, key: &RunKey) -> ChildSpec {
        let exp_path = match (&study.request.then, key.then) {
            (Some(t), true) => t.clone(),
            _ => study.request.experiment.clone(),
        };
        let runs = study.dir.join(RUNS_DIR);
        let mut args: Vec<OsString> = vec![
            "run".into(),
            exp_path.into_os_string(),
            "--seed".into(),
            key.seed.to_string().into(),
            "--mean".into(),
            key.mean.to_string().into(),
            "--out".into(),
            runs.clone().into_os_string(),
            "--dir-name".into(),
            key.dir_name().into(),
        ];
        if key.then {
            let from = RunKey {
                then: false,
                ..key.clone()
            };
            args.extend(["--from".into(), study.run_dir(&from).into_os_string()]);
        }
        args.extend(self.extra.iter().cloned());
        ChildSpec {
            name: key.dir_name(),
            program: self.lab.clone(),
            args,
            env: Vec::new(),
            log: runs.join(format!("{}.log", key.dir_name())),
        }
    }
}

/// The study's progress bar: runs done, running and failed, with the ETA.
pub(super) fn progress(total: usize) -> ProgressBar {
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] runs {pos}/{len} {wide_msg} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

pub(super) async fn shutdown_signal() {
    if bus::cli::shutdown_signal().await.is_err() {
        // No handler could be installed: never resolve (the study runs on).
        std::future::pending::<()>().await;
    }
}

/// Sets aside the folder of an interrupted or failed attempt of `key`
/// (`<name>.attempt-<k>`), so that it is run again from scratch and the
/// failed attempt stays there to look at.
pub(super) fn set_aside(study: &Study, key: &RunKey) -> Result<(), StudyError> {
    let runs_dir = study.dir.join(RUNS_DIR);
    let dir = study.run_dir(key);
    if dir.exists() {
        let aside = (1..)
            .map(|k| runs_dir.join(format!("{}.attempt-{k}", key.dir_name())))
            .find(|p| !p.exists())
            .unwrap_or_else(|| runs_dir.join(format!("{}.old", key.dir_name())));
        std::fs::rename(&dir, &aside).map_err(|e| file_err(&dir, e))?;
    }
    // A failure of an earlier attempt no longer holds.
    let _ = std::fs::remove_file(error_file(&runs_dir, key));
    Ok(())
}

/// The study's runs already done (their entries) and those to run, in
/// order; earlier attempts of the latter set aside; `study.json` written.
pub(super) fn plan(study: &Study) -> Result<(Vec<StudyRun>, Vec<RunKey>), StudyError> {
    let runs_dir = study.dir.join(RUNS_DIR);
    std::fs::create_dir_all(&runs_dir).map_err(|e| file_err(&runs_dir, e))?;
    let mut results: Vec<StudyRun> = Vec::new();
    let mut todo: Vec<RunKey> = Vec::new();
    for key in study.keys() {
        match finished(&study.run_dir(&key), study.experiment_of(&key), key.then) {
            Some(summary) => results.push(StudyRun::done(key, summary)),
            None => {
                set_aside(study, &key)?;
                todo.push(key);
            }
        }
    }
    study.write(&results)?;
    Ok((results, todo))
}

impl StudyRun {
    /// A finished run's entry.
    pub fn done(key: RunKey, summary: Summary) -> Self {
        StudyRun {
            dir: format!("{RUNS_DIR}/{}", key.dir_name()),
            key,
            status: RunStatus::Done,
            error: None,
            summary: Some(summary),
        }
    }

    /// A failed run's entry.
    pub fn failed(key: RunKey, error: String) -> Self {
        StudyRun {
            dir: format!("{RUNS_DIR}/{}", key.dir_name()),
            key,
            status: RunStatus::Failed,
            error: Some(error),
            summary: None,
        }
    }

    /// [`StudyRun::failed`], its error also kept in `runs/<run>.error`
    /// (what `lab report` rebuilds a failed run's entry from).
    pub fn failed_kept(runs_dir: &Path, key: RunKey, error: String) -> Self {
        let kept = error_file(runs_dir, &key);
        if let Err(e) = std::fs::write(&kept, &error) {
            tracing::warn!(file = %kept.display(), reason = %e, "run error not kept");
        }
        Self::failed(key, error)
    }
}

/// Runs every missing run of `study`, `jobs` at a time; returns
/// `study.json` as written.
pub async fn run_study(study: &Study, launcher: &Launcher) -> Result<StudyFile, StudyError> {
    let (mut results, mut todo) = plan(study)?;
    let keys = study.keys();
    let bar = progress(keys.len());
    bar.set_position(results.len() as u64);
    let t0 = Instant::now();
    let mut children = Children::new();
    let mut running: Vec<RunKey> = Vec::new();
    let mut failed = 0usize;
    let jobs = study.request.jobs;
    let status = |running: &[RunKey], failed: usize| {
        let names: Vec<String> = running.iter().map(RunKey::dir_name).collect();
        format!(
            "{} running, {failed} failed: {}",
            running.len(),
            names.join(", ")
        )
    };
    loop {
        // Start what may start: a --then run only after its own first run.
        while running.len() < jobs {
            let ready = todo.iter().position(|k| {
                !k.then
                    || results
                        .iter()
                        .any(|r| !r.key.then && r.key.mean == k.mean && r.key.seed == k.seed)
            });
            let Some(at) = ready else { break };
            let key = todo.remove(at);
            let source_failed = key.then
                && results.iter().any(|r| {
                    !r.key.then
                        && r.key.mean == key.mean
                        && r.key.seed == key.seed
                        && r.status != RunStatus::Done
                });
            if source_failed {
                results.push(StudyRun {
                    dir: format!("{RUNS_DIR}/{}", key.dir_name()),
                    key,
                    status: RunStatus::Skipped,
                    error: Some(SKIPPED_REASON.into()),
                    summary: None,
                });
                bar.inc(1);
                study.write(&results)?;
                continue;
            }
            children.spawn(launcher.spec(study, &key)).await?;
            running.push(key);
        }
        bar.set_message(status(&running, failed));
        if running.is_empty() {
            break;
        }
        let exit = tokio::select! {
            exit = children.next_exit() => exit,
            () = shutdown_signal() => {
                bar.abandon_with_message("interrupted: stopping the runs");
                let names: Vec<String> = running.iter().map(RunKey::dir_name).collect();
                let order: Vec<&str> = names.iter().map(String::as_str).collect();
                children.shutdown(&order, Duration::from_secs(20)).await;
                study.write(&results)?;
                return Err(StudyError::Interrupted(study.dir.display().to_string()));
            }
        };
        let Some(exit) = exit else { break };
        let Some(at) = running.iter().position(|k| k.dir_name() == exit.name) else {
            continue;
        };
        let key = running.remove(at);
        let dir = study.run_dir(&key);
        let ok = exit.status.is_some_and(|s| s.success());
        let summary = if ok {
            finished(&dir, study.experiment_of(&key), key.then)
        } else {
            None
        };
        let entry = match summary {
            Some(summary) => StudyRun::done(key, summary),
            None => {
                failed += 1;
                let tail = children.tail(&exit.name).join("\n");
                let error = format!(
                    "lab run {} ({}): {tail}",
                    describe(exit.status),
                    key.dir_name()
                );
                bar.println(format!(
                    "run {} failed: {}",
                    key.dir_name(),
                    describe(exit.status)
                ));
                StudyRun::failed_kept(&study.dir.join(RUNS_DIR), key, error)
            }
        };
        results.push(entry);
        bar.inc(1);
        study.write(&results)?;
    }
    bar.finish_and_clear();
    tracing::info!(
        secs = t0.elapsed().as_secs_f64(),
        runs = results.len(),
        failed,
        "study done"
    );
    study.file(&results)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn seeds_and_means_parse_and_bad_ones_are_named() {
        assert_eq!(parse_seeds("1-3").unwrap(), [1, 2, 3]);
        assert_eq!(parse_seeds("1,3,5-7").unwrap(), [1, 3, 5, 6, 7]);
        for (bad, says) in [
            ("3-1", "empty"),
            ("1,x", "\"x\" is not a seed"),
            ("1-3,2", "seed 2 is given twice"),
            ("", "is not a seed"),
        ] {
            let e = parse_seeds(bad).unwrap_err().to_string();
            assert!(e.starts_with("--seeds") && e.contains(says), "{bad}: {e}");
        }
        assert_eq!(
            parse_means("linear, identity,zero").unwrap(),
            [MeanChoice::Linear, MeanChoice::Identity, MeanChoice::Zero]
        );
        assert!(parse_means("linear,lin")
            .unwrap_err()
            .to_string()
            .contains("\"lin\""));
        assert!(parse_means("zero,zero")
            .unwrap_err()
            .to_string()
            .contains("twice"));
    }

    #[test]
    fn run_folders_are_named_by_mean_and_seed() {
        let k = RunKey {
            then: false,
            mean: MeanChoice::Linear,
            seed: 7,
        };
        assert_eq!(k.dir_name(), "linear-seed7");
        let t = RunKey { then: true, ..k };
        assert_eq!(t.dir_name(), "then-linear-seed7");
    }
}
