//! `lab report <run-or-study-folder>`: every summary, figure and report of
//! a run or a study rebuilt from the runs' `log.mcap` files alone, nothing
//! rerun.
//!
//! * A run folder (it has a `log.mcap`): its results are rebuilt by the
//!   same function `lab run` writes them with
//!   ([`crate::run::rebuild_from_log`]) and written by the same writer
//!   ([`crate::results::write_all`]): `summary.json`, `rollouts.json`,
//!   `policies.json`, `predictions.json`, the learning curve, predicted `J`
//!   against real cost and the predicted trajectories.
//! * A study folder (it has a `study.toml`): every run folder's results as
//!   above, then `study.json` as `lab study` writes it (its request from
//!   `study.toml`, the experiments read again from the files it names, the
//!   project version of this `lab`, every run's summary as rebuilt, a
//!   failed run's error from the `runs/<name>.error` its study wrote), then
//!   the figures and `report.md`. A run with neither a complete log nor an
//!   error file was never finished (`lab study --resume` runs it) and is
//!   left out, as `lab study` leaves it out.
//!
//! Wall times come from the logs' receive times, never from the clock, so
//! a study's `study.json` rebuilt from the logs is byte for byte the one
//! `lab study` wrote (with the same `lab` version and experiment files).

use super::figures::{self, TrajectoryColumn, TrajectoryFigure, PREDICTED_TRAJECTORY};
use super::report::representatives;
use super::runner::{
    error_file, file_err, finished, write_report, RunKey, RunStatus, Study, StudyError, StudyFile,
    StudyRun, RUNS_DIR, STUDY_TOML,
};
use crate::results::{self, ROLLOUTS_FILE, SUMMARY_FILE};
use crate::run::{rebuild_from_log, LOG_FILE};
use bus::{PredictionMsg, RolloutMsg};
use std::path::{Path, PathBuf};

/// The Fig. 4 of one phase of a study (`then`: the `--then` runs): one
/// column per mean, its [`representatives`] run's final episode against
/// the prediction of the policy it ran, read from the run folders'
/// `rollouts.json` and `predictions.json`. A run whose files lack them (a
/// run from before predictions were published) is left out with a warning.
pub fn study_trajectories(
    dir: &Path,
    file: &StudyFile,
    then: bool,
) -> Result<TrajectoryFigure, StudyError> {
    let runs = file.runs(then);
    let text = if then {
        file.then_experiment.as_deref()
    } else {
        Some(file.experiment.as_str())
    };
    let experiment = text
        .map(|t| learner::Experiment::from_toml_str(t, "the study's experiment"))
        .transpose()?;
    let mut columns = Vec::new();
    for rep in representatives(&runs) {
        let Some(run) = file.runs.iter().find(|r| {
            r.key.then == then && r.key.mean.to_string() == rep.mean && r.key.seed == rep.seed
        }) else {
            continue;
        };
        match column(&dir.join(&run.dir), run, rep.episode) {
            Ok(Some(mut c)) => {
                c.title = format!("{}: seed {}, {}", rep.mean, rep.seed, c.title);
                columns.push(c);
            }
            Ok(None) => tracing::warn!(
                run = %run.dir,
                episode = rep.episode,
                "no prediction for the representative episode; not drawn"
            ),
            Err(e) => tracing::warn!(run = %run.dir, reason = %e, "not drawn"),
        }
    }
    Ok(TrajectoryFigure {
        title: format!(
            "{}: real rollout against the predicted state distribution (median run per mean)",
            runs.experiment
        ),
        coordinates: experiment
            .as_ref()
            .map(figures::controlled_coordinates)
            .unwrap_or_default(),
        columns,
    })
}

/// Episode `episode` of the run in `run_dir` against its prediction.
fn column(
    run_dir: &Path,
    run: &StudyRun,
    episode: u32,
) -> Result<Option<TrajectoryColumn>, StudyError> {
    let Some(summary) = &run.summary else {
        return Ok(None);
    };
    let Some(at) = summary.episodes.iter().position(|e| e.index == episode) else {
        return Ok(None);
    };
    let rollouts: Vec<RolloutMsg> = read_json(&run_dir.join(ROLLOUTS_FILE))?;
    let predictions: Vec<PredictionMsg> = read_json(&run_dir.join(results::PREDICTIONS_FILE))?;
    let e = &summary.episodes[at];
    let (Some(rollout), Some(prediction)) = (
        rollouts.get(at),
        predictions
            .iter()
            .find(|p| p.policy_version == e.policy_version),
    ) else {
        return Ok(None);
    };
    Ok(Some(TrajectoryColumn {
        title: format!("episode {} (policy v{})", e.index, e.policy_version),
        real: rollout.states.clone(),
        prediction: prediction.clone(),
    }))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, StudyError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| file_err(path, e))
}

/// Writes the study's Fig. 4 for one phase into `fig_dir`.
pub fn write_study_trajectories(
    dir: &Path,
    file: &StudyFile,
    then: bool,
    fig_dir: &Path,
) -> Result<Vec<PathBuf>, StudyError> {
    let figure = study_trajectories(dir, file, then)?;
    figures::write_trajectories(&figure, fig_dir, PREDICTED_TRAJECTORY)
        .map_err(|e| file_err(fig_dir, e))
}

/// What `lab report` rewrote.
#[derive(Debug, Clone, PartialEq)]
pub enum Rewritten {
    /// A run folder's results.
    Run {
        /// The folder.
        dir: PathBuf,
        /// Episodes its log holds.
        episodes: usize,
    },
    /// A study's runs, `study.json`, figures and report.
    Study {
        /// The folder.
        dir: PathBuf,
        /// Runs in `study.json`.
        runs: usize,
        /// Runs left out (never finished).
        missing: Vec<String>,
        /// Files written.
        files: Vec<PathBuf>,
    },
}

/// `lab report <folder>`: see the module docs.
pub fn report(folder: &Path) -> Result<Rewritten, StudyError> {
    if !folder.is_dir() {
        return Err(file_err(folder, "is not a directory"));
    }
    if folder.join(STUDY_TOML).is_file() {
        return regenerate(&Study::open(folder)?);
    }
    if folder.join(LOG_FILE).is_file() {
        let episodes = rewrite_run(folder)?;
        return Ok(Rewritten::Run {
            dir: folder.to_owned(),
            episodes,
        });
    }
    Err(file_err(
        folder,
        format!(
            "neither a run folder (no {LOG_FILE}) nor a study folder (no {STUDY_TOML}): \
             nothing to report"
        ),
    ))
}

/// Rewrites a run folder's results from its log; returns its episodes.
fn rewrite_run(dir: &Path) -> Result<usize, StudyError> {
    let rebuilt = rebuild_from_log(dir).map_err(|e| file_err(dir, e))?;
    for (file, why) in &rebuilt.unfinished {
        tracing::warn!(file = %file.display(), "{why}; its results hold its intact part");
    }
    results::write_all(dir, &rebuilt.results()).map_err(|e| file_err(dir, e))?;
    Ok(rebuilt.monitor.done())
}

/// Rebuilds every run of `study` from its log, then `study.json`, the
/// figures and the report.
pub fn regenerate(study: &Study) -> Result<Rewritten, StudyError> {
    let runs_dir = study.dir.join(RUNS_DIR);
    let mut results: Vec<StudyRun> = Vec::new();
    let mut missing = Vec::new();
    let mut files = Vec::new();
    for key in study.keys() {
        let dir = study.run_dir(&key);
        let rel = format!("{RUNS_DIR}/{}", key.dir_name());
        if dir.join(LOG_FILE).is_file() {
            match rewrite_run(&dir) {
                Ok(_) => files.push(dir.join(SUMMARY_FILE)),
                Err(e) => tracing::warn!(run = %rel, reason = %e, "results not rebuilt"),
            }
        }
        let error = std::fs::read_to_string(error_file(&runs_dir, &key)).ok();
        let status = match (&error, finished(&dir, study.experiment_of(&key), key.then)) {
            (Some(_), _) => Some((RunStatus::Failed, None)),
            (None, Some(summary)) => Some((RunStatus::Done, Some(summary))),
            (None, None) if key.then && base_failed(&results, &key) => {
                Some((RunStatus::Skipped, None))
            }
            (None, None) => None,
        };
        let Some((status, summary)) = status else {
            missing.push(rel);
            continue;
        };
        let error = match status {
            RunStatus::Skipped => Some(super::runner::SKIPPED_REASON.to_owned()),
            _ => error,
        };
        results.push(StudyRun {
            key,
            status,
            dir: rel,
            error,
            summary,
        });
    }
    let file = study.write(&results)?;
    files.push(study.dir.join(super::runner::STUDY_JSON));
    files.extend(write_report(&study.dir, &file)?);
    Ok(Rewritten::Study {
        dir: study.dir.clone(),
        runs: results.len(),
        missing,
        files,
    })
}

/// Whether the run a `--then` run starts from failed (or was skipped).
fn base_failed(results: &[StudyRun], key: &RunKey) -> bool {
    results.iter().any(|r| {
        !r.key.then
            && r.key.mean == key.mean
            && r.key.seed == key.seed
            && r.status != RunStatus::Done
    })
}
