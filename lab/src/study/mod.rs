//! What `lab study` computes and draws from a finished study: the numbers of
//! every run, their statistics, the figures and `report.md`.
//!
//! A study compares prior means of the GP dynamics model (the paper's
//! `linear` against PILCO's usual `identity` and the naive `zero`) over many
//! independent seeds, because one run per mean says nothing: PILCO's
//! learning curve varies from seed to seed as much as between means. The
//! evidence is therefore statistical, and this module is the part of it
//! that does not depend on how the runs were carried out:
//!
//! * [`StudyRuns`], [`RunRecord`], [`EpisodeRecord`]: the per-episode
//!   numbers of every (mean, seed) run, plain serde data, the core of
//!   `study.json` (the runner fills them; `lab report` will read them back
//!   from the logs).
//! * [`stats`]: box-plot statistics (numpy/matplotlib quantiles, 1.5 IQR
//!   whiskers) and the paired Wilcoxon signed-rank test, each definition
//!   stated, because "the median" and "a Wilcoxon test" name several
//!   computations.
//! * [`figures`]: the box plots of real cost per episode (the paper's Fig. 2
//!   look), the success rate and predicted `J` against real cost, SVG and
//!   PNG, the means told apart by shape and pattern as well as colour so
//!   that a print in grey still reads.
//! * [`report`]: `report.md`, the table of medians, quartiles, success
//!   counts and wall times, and the one comparison declared before looking
//!   at the data: a paired Wilcoxon signed-rank test of the final episode's
//!   real cost, the baseline mean (`linear`) against each other mean, over
//!   the seeds both finished.
//! * [`distributed`]: a study spread over machines through Zenoh (`lab
//!   study --workers`, `lab worker`).

pub mod distributed;
pub mod figures;
pub mod rebuild;
pub mod report;
pub mod runner;
pub mod stats;

use serde::{Deserialize, Serialize};

/// One episode of one run: what the study compares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Episode index.
    pub index: u32,
    /// Whether the episode ran random actions (the experiment's
    /// `random_episodes` first ones; none in a run `--from` another).
    #[serde(default)]
    pub random: bool,
    /// Real cost of the episode, `Σₜ c(xₜ)` (unitless: each step's
    /// saturating cost is in `[0, 1]`).
    pub cost: f64,
    /// Whether the episode met the experiment's `[task.success]`, if the
    /// experiment declares one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<bool>,
    /// The expected cost `J` the learner predicted for the policy it ran
    /// (none for the random episode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_j: Option<f64>,
    /// Wall time from the end of the previous episode to the end of this
    /// one (learning and rollout), seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_secs: Option<f64>,
}

/// One (mean, seed) run of a study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// The prior mean's name, one of [`StudyRuns::means`].
    pub mean: String,
    /// The run's seed.
    pub seed: u64,
    /// Its episodes, in order (a failed run has those it finished).
    pub episodes: Vec<EpisodeRecord>,
    /// Why the run failed, if it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Every run of a study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyRuns {
    /// The experiment studied (for titles).
    pub experiment: String,
    /// The prior means compared, in the order they are drawn and tabled.
    pub means: Vec<String>,
    /// The runs, in any order.
    pub runs: Vec<RunRecord>,
}

impl RunRecord {
    /// The study's record of a run from its `summary.json` (its mean, seed
    /// and episodes; an episode's wall time is its learning wall time plus
    /// its rollout's).
    pub fn from_summary(s: &crate::results::Summary, error: Option<String>) -> Self {
        RunRecord {
            mean: s.mean.clone(),
            seed: s.seed,
            episodes: s
                .episodes
                .iter()
                .map(|e| EpisodeRecord {
                    index: e.index,
                    random: e.mode == bus::EpisodeMode::Random,
                    cost: e.cost,
                    success: e.success,
                    predicted_j: e.learn.as_ref().and_then(|l| l.predicted_j),
                    wall_secs: Some(
                        e.rollout_secs + e.learn.as_ref().and_then(|l| l.wall_secs).unwrap_or(0.0),
                    ),
                })
                .collect(),
            error,
        }
    }
}

impl StudyRuns {
    /// The episode indices present in any run, ascending.
    pub fn episode_indices(&self) -> Vec<u32> {
        let mut indices: Vec<u32> = self
            .runs
            .iter()
            .flat_map(|r| r.episodes.iter().map(|e| e.index))
            .collect();
        indices.sort_unstable();
        indices.dedup();
        indices
    }

    /// The x-axis title of a per-episode figure, saying which episodes
    /// ran random actions: `episode (0-3: random policy)` for Robotino's
    /// four, `episode (0: random policy)` for the valve's one, and `episode
    /// (every one a learned policy)` for a study `--then`, whose runs
    /// start from another run's data.
    pub fn episode_axis_label(&self) -> String {
        let mut random: Vec<u32> = self
            .runs
            .iter()
            .flat_map(|r| r.episodes.iter().filter(|e| e.random).map(|e| e.index))
            .collect();
        random.sort_unstable();
        random.dedup();
        match (random.first(), random.last()) {
            (None, _) | (_, None) => "episode (every one a learned policy)".to_owned(),
            (Some(a), Some(b)) if a == b => format!("episode ({a}: random policy)"),
            (Some(a), Some(b)) if (b - a) as usize + 1 == random.len() => {
                format!("episode ({a}-{b}: random policy)")
            }
            _ => {
                let list: Vec<String> = random.iter().map(u32::to_string).collect();
                format!("episode ({}: random policy)", list.join(", "))
            }
        }
    }

    /// The runs of one mean, by ascending seed.
    pub fn runs_of<'a>(&'a self, mean: &str) -> Vec<&'a RunRecord> {
        let mut runs: Vec<&RunRecord> = self.runs.iter().filter(|r| r.mean == mean).collect();
        runs.sort_by_key(|r| r.seed);
        runs
    }

    /// Episode `index` of every run of `mean` that has it, by ascending seed.
    pub fn episodes_of<'a>(&'a self, mean: &str, index: u32) -> Vec<(u64, &'a EpisodeRecord)> {
        self.runs_of(mean)
            .into_iter()
            .filter_map(|r| {
                r.episodes
                    .iter()
                    .find(|e| e.index == index)
                    .map(|e| (r.seed, e))
            })
            .collect()
    }

    /// The finite real costs of episode `index` over the runs of `mean`.
    pub fn costs(&self, mean: &str, index: u32) -> Vec<f64> {
        self.episodes_of(mean, index)
            .into_iter()
            .map(|(_, e)| e.cost)
            .filter(|c| c.is_finite())
            .collect()
    }
}

#[cfg(test)]
pub(crate) mod fixture {
    //! A small synthetic study shared by the tests of the submodules.
    use super::*;

    /// Three means, four seeds, three episodes; `linear` lowest. Seed 4 of
    /// `zero` failed after episode 1; `identity` has an outlier.
    pub fn study() -> StudyRuns {
        let mut runs = Vec::new();
        let table: [(&str, [[f64; 3]; 4]); 3] = [
            (
                "linear",
                [
                    [30.0, 10.0, 4.0],
                    [31.0, 12.0, 5.0],
                    [29.0, 9.0, 3.0],
                    [32.0, 11.0, 6.0],
                ],
            ),
            (
                "identity",
                [
                    [30.0, 18.0, 9.0],
                    [31.0, 20.0, 10.0],
                    [29.0, 17.0, 8.0],
                    [32.0, 19.0, 30.0],
                ],
            ),
            (
                "zero",
                [
                    [30.0, 25.0, 20.0],
                    [31.0, 26.0, 21.0],
                    [29.0, 24.0, 19.0],
                    [32.0, 27.0, f64::NAN],
                ],
            ),
        ];
        for (mean, seeds) in table {
            for (s, costs) in seeds.iter().enumerate() {
                let failed = costs[2].is_nan();
                let episodes = costs
                    .iter()
                    .enumerate()
                    .filter(|(_, c)| c.is_finite())
                    .map(|(i, &c)| EpisodeRecord {
                        index: i as u32,
                        random: i == 0,
                        cost: c,
                        success: Some(c < 7.0),
                        predicted_j: (i > 0).then_some(c * 0.75),
                        wall_secs: Some(1.0 + i as f64),
                    })
                    .collect();
                runs.push(RunRecord {
                    mean: mean.to_string(),
                    seed: s as u64 + 1,
                    episodes,
                    error: failed.then(|| "learner exited".to_string()),
                });
            }
        }
        StudyRuns {
            experiment: "valve".to_string(),
            means: vec!["linear".into(), "identity".into(), "zero".into()],
            runs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accessors_and_json_round_trip() {
        let s = fixture::study();
        assert_eq!(s.episode_indices(), vec![0, 1, 2]);
        assert_eq!(s.costs("zero", 2), vec![20.0, 21.0, 19.0]);
        assert_eq!(s.episodes_of("linear", 1).len(), 4);
        let text = serde_json::to_string(&s).unwrap();
        let back: StudyRuns = serde_json::from_str(&text).unwrap();
        assert_eq!(back, s);
        // The random episode carries no prediction, and it is left out.
        assert!(!text.contains("\"predicted_j\":null"));
    }

    #[test]
    fn the_episode_axis_names_the_random_episodes() {
        let mut s = fixture::study();
        assert_eq!(s.episode_axis_label(), "episode (0: random policy)");
        // Robotino: four random episodes, then learned ones.
        for r in &mut s.runs {
            for e in &mut r.episodes {
                e.random = e.index < 2;
            }
        }
        assert_eq!(s.episode_axis_label(), "episode (0-1: random policy)");
        s.runs[0].episodes[2].random = true;
        s.runs[0].episodes[1].random = false;
        s.runs[1].episodes[1].random = false;
        for r in &mut s.runs[2..] {
            r.episodes[1].random = false;
        }
        assert_eq!(s.episode_axis_label(), "episode (0, 2: random policy)");
        // A study --then: every run starts from another run's data.
        for r in &mut s.runs {
            for e in &mut r.episodes {
                e.random = false;
            }
        }
        assert_eq!(
            s.episode_axis_label(),
            "episode (every one a learned policy)"
        );
    }
}
