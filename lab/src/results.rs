//! What a run leaves in its directory: `summary.json`, `rollouts.json`,
//! `policies.json`, `predictions.json` (the learner's predicted state
//! distribution for each policy), the learning curve as
//! `learning-curve.svg` and `.png`, predicted `J` against real cost
//! (`predicted-vs-real`, the study's Fig. 3 for one run) and the predicted
//! trajectories against the real rollouts (`predicted-trajectory`, Fig. 4).

use crate::study::figures::{self, TrajectoryColumn, TrajectoryFigure, PREDICTED_TRAJECTORY};
use crate::study::{RunRecord, StudyRuns};
use bus::{EpisodeMode, PolicyMsg, PredictionMsg, RolloutMsg};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// Writing or reading results failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ResultsError {
    /// A results file could not be read or parsed.
    #[error("reading {path}: {reason}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// A file could not be written.
    #[error("writing {path}: {reason}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

fn write_err(path: &Path, reason: impl ToString) -> ResultsError {
    ResultsError::Write {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

/// Learning timings of the iteration before an episode, from the learner's status.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnTimings {
    /// GP training, seconds.
    pub train_secs: Option<f64>,
    /// Policy optimisation, seconds.
    pub optimise_secs: Option<f64>,
    /// Predicted `J` of the policy.
    pub predicted_j: Option<f64>,
    /// nlml of the model.
    pub nlml: Option<f64>,
    /// The dynamics model the iteration trained (`"full GP"` or `"sparse
    /// GP (FITC, M = …)"`), from the learner's prediction; none for an
    /// iteration that failed (or a log from before predictions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// From the previous rollout to this episode's request, as `lab` saw it.
    pub wall_secs: Option<f64>,
}

/// One episode in `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Episode index.
    pub index: u32,
    /// Random or policy.
    pub mode: EpisodeMode,
    /// Policy version used.
    pub policy_version: u64,
    /// Episode number on the wire (differs from the index after a re-issue).
    pub wire_episode: u64,
    /// The real cost `Σ_t c(x_t)` the plant reported.
    pub cost: f64,
    /// The experiment's success criterion (`[task.success]`) holds.
    pub success: Option<bool>,
    /// Its score (valve: mean |α − 90°| over the last states, deg;
    /// Robotino: final TCP distance from the goal, cm), in the summary's
    /// `success_unit`.
    pub success_score: Option<f64>,
    /// Transitions in this episode.
    pub transitions: usize,
    /// Transitions so far, this episode included.
    pub total_transitions: usize,
    /// Steps whose action came late (real-time mode).
    pub late_steps: u32,
    /// From the request to the rollout, seconds.
    pub rollout_secs: f64,
    /// The learning iteration before it (policy episodes).
    pub learn: Option<LearnTimings>,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Experiment name.
    pub experiment: String,
    /// Run namespace.
    pub run: String,
    /// Master seed.
    pub seed: u64,
    /// GP prior mean.
    pub mean: String,
    /// Whether the plant stepped in real time.
    pub realtime: bool,
    /// Start time (UTC, RFC 3339).
    pub started: String,
    /// Wall time of the whole run, seconds.
    pub wall_secs: f64,
    /// Every episode.
    pub episodes: Vec<EpisodeSummary>,
    /// Cost of the last episode.
    pub final_cost: Option<f64>,
    /// Success of the last episode.
    pub final_success: Option<bool>,
    /// The unit of the episodes' `success_score` (`[task.success].unit`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_unit: Option<String>,
    /// All transitions (with `--from`: this run's own).
    pub total_transitions: usize,
    /// The run directory this run started from (`lab run --from`), whose
    /// transitions and last policy it reused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from_run: Option<String>,
    /// The nodes `lab` restarted after they died (`lab run --restarts`), in
    /// order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub restarts: Vec<Restart>,
}

/// A node that died mid-run and was started again (`summary.json`'s
/// `restarts`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Restart {
    /// Its node name.
    pub node: String,
    /// Which restart of this node it was (1 for the first).
    pub attempt: u32,
    /// How it ended (`signal: 9 (SIGKILL)`, `exit status: 1`).
    pub ended: String,
    /// Episodes complete when it died.
    pub after_episodes: usize,
    /// Its last stderr lines (its panic message first if a backtrace
    /// pushed that out of them); its whole log is `logs/<node>.log` for
    /// the first start, `logs/<node>.<attempt - 1>.log` for later ones.
    #[serde(default)]
    pub last_lines: Vec<String>,
}

/// The summary's file name in the run directory.
pub const SUMMARY_FILE: &str = "summary.json";

/// The run directory's `summary.json`, if it has one.
pub fn read_summary(dir: &Path) -> Result<Option<Summary>, ResultsError> {
    let path = dir.join(SUMMARY_FILE);
    let read_err = |reason: String| ResultsError::Read {
        path: path.display().to_string(),
        reason,
    };
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(read_err(e.to_string())),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| read_err(e.to_string()))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), ResultsError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| write_err(path, e))?;
    std::fs::write(path, text + "\n").map_err(|e| write_err(path, e))
}

/// The predictions' file name in the run directory.
pub const PREDICTIONS_FILE: &str = "predictions.json";
/// The rollouts' file name in the run directory.
pub const ROLLOUTS_FILE: &str = "rollouts.json";

/// What a run's results are made of (what `lab` saw, or what its log
/// holds).
#[derive(Debug, Clone, Copy)]
pub struct RunResults<'a> {
    /// `summary.json`.
    pub summary: &'a Summary,
    /// The accepted rollouts, parallel to the summary's episodes.
    pub rollouts: &'a [RolloutMsg],
    /// The policies, by ascending version.
    pub policies: &'a [PolicyMsg],
    /// The learner's predictions, by ascending policy version.
    pub predictions: &'a [PredictionMsg],
    /// The run's experiment (its controlled quantity, for the trajectories).
    pub experiment: &'a learner::Experiment,
}

/// Most learned episodes the run's trajectory figure draws (the last ones).
pub const TRAJECTORY_COLUMNS: usize = 4;

/// The run's trajectory figure: its last (up to [`TRAJECTORY_COLUMNS`])
/// policy episodes that have a prediction, each the real rollout against
/// the prediction of the policy it ran.
pub fn run_trajectories(r: &RunResults<'_>) -> TrajectoryFigure {
    let mut columns: Vec<TrajectoryColumn> = r
        .summary
        .episodes
        .iter()
        .zip(r.rollouts)
        .filter(|(e, _)| e.mode == EpisodeMode::Policy)
        .filter_map(|(e, rollout)| {
            let prediction = r
                .predictions
                .iter()
                .find(|p| p.policy_version == e.policy_version)?;
            Some(TrajectoryColumn {
                title: format!("episode {} (policy v{})", e.index, e.policy_version),
                real: rollout.states.clone(),
                prediction: prediction.clone(),
            })
        })
        .collect();
    let skip = columns.len().saturating_sub(TRAJECTORY_COLUMNS);
    columns.drain(..skip);
    TrajectoryFigure {
        title: format!(
            "{} ({} mean, seed {}): real rollout against the predicted state distribution",
            r.summary.experiment, r.summary.mean, r.summary.seed
        ),
        coordinates: figures::controlled_coordinates(r.experiment),
        columns,
    }
}

/// Writes `summary.json`, `rollouts.json`, `policies.json`,
/// `predictions.json` and the plots into `dir`.
pub fn write_all(dir: &Path, r: &RunResults<'_>) -> Result<(), ResultsError> {
    let RunResults {
        summary,
        rollouts,
        policies,
        predictions,
        ..
    } = *r;
    write_json(&dir.join(SUMMARY_FILE), summary)?;
    write_json(&dir.join(ROLLOUTS_FILE), &rollouts)?;
    write_json(&dir.join("policies.json"), &policies)?;
    write_json(&dir.join(PREDICTIONS_FILE), &predictions)?;
    let one = StudyRuns {
        experiment: summary.experiment.clone(),
        means: vec![summary.mean.clone()],
        runs: vec![RunRecord::from_summary(summary, None)],
    };
    figures::write_predicted_vs_real(&one, dir).map_err(|e| write_err(dir, e))?;
    figures::write_trajectories(&run_trajectories(r), dir, PREDICTED_TRAJECTORY)
        .map_err(|e| write_err(dir, e))?;
    let points: Vec<(u32, f64, bool)> = summary
        .episodes
        .iter()
        .map(|e| (e.index, e.cost, e.mode == EpisodeMode::Random))
        .collect();
    let title = format!(
        "{}: cost per episode ({} mean, seed {})",
        summary.experiment, summary.mean, summary.seed
    );
    // Room above the highest episode (valve: at most 1 per step; Robotino:
    // wide + peaked, at most 2 per step).
    let max_cost = summary
        .episodes
        .iter()
        .map(|e| e.cost)
        .filter(|c| c.is_finite())
        .fold(1.0f64, f64::max)
        * 1.1;
    let svg = dir.join("learning-curve.svg");
    plot(
        SVGBackend::new(&svg, (800, 500)).into_drawing_area(),
        &title,
        &points,
        max_cost,
    )
    .map_err(|e| write_err(&svg, e))?;
    let png = dir.join("learning-curve.png");
    plot(
        BitMapBackend::new(&png, (800, 500)).into_drawing_area(),
        &title,
        &points,
        max_cost,
    )
    .map_err(|e| write_err(&png, e))?;
    Ok(())
}

/// The learning curve: real cost per episode, random episodes in grey.
fn plot<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    points: &[(u32, f64, bool)],
    max_cost: f64,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Display| e.to_string();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let last = points.last().map_or(1, |p| p.0).max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5f64..f64::from(last) + 0.5, 0.0f64..max_cost)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc("cost  Σₜ c(xₜ)")
        .x_labels((last as usize + 2).min(20))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(LineSeries::new(
            points.iter().map(|&(i, c, _)| (f64::from(i), c)),
            BLUE.stroke_width(2),
        ))
        .map_err(|e| err(&e))?
        .label("real cost")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(
            points
                .iter()
                .filter(|p| !p.2)
                .map(|&(i, c, _)| Circle::new((f64::from(i), c), 5, BLUE.filled())),
        )
        .map_err(|e| err(&e))?;
    chart
        .draw_series(
            points.iter().filter(|p| p.2).map(|&(i, c, _)| {
                Circle::new((f64::from(i), c), 5, RGBColor(150, 150, 150).filled())
            }),
        )
        .map_err(|e| err(&e))?
        .label("random episode")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, RGBColor(150, 150, 150).filled()));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
