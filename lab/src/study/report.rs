//! `report.md`: the table of a study and its declared comparison, in
//! Markdown that reads on GitHub as it is, with links to the figures.
//!
//! The table gives, per mean and episode, the number of runs `n` with that
//! episode, the median and quartiles of the real cost (type 7, as the box
//! plots), the success count and the median wall time. The comparison is
//! the one declared before looking at the data, so that the report cannot
//! pick its test after the fact: the paired, two-sided Wilcoxon
//! signed-rank test of the final episode's real cost, the baseline mean
//! (`linear`, the paper's) against each other mean, over the seeds both
//! runs reached that episode in. It is stated in words with `n`, `W⁺`,
//! `W⁻`, `p`, how `p` was computed, and the median paired difference.

use super::figures::{COST_BOXPLOT, PREDICTED_TRAJECTORY, PREDICTED_VS_REAL, SUCCESS_RATE};
use super::stats::{self, PValueMethod, StatsError, Wilcoxon};
use super::StudyRuns;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;
use thiserror::Error;

/// The mean the declared comparison holds the others against.
pub const BASELINE_MEAN: &str = "linear";

/// The significance level the report's words use.
pub const ALPHA: f64 = 0.05;

/// Writing the report failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ReportError {
    /// The file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// One declared comparison: `baseline` against `other` on one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// The baseline mean.
    pub baseline: String,
    /// The mean compared with it.
    pub other: String,
    /// The episode compared (the study's final one).
    pub episode: u32,
    /// The seeds both runs reached the episode in, ascending.
    pub seeds: Vec<u64>,
    /// Median of the paired differences `baseline − other` (none without
    /// pairs).
    pub median_difference: Option<f64>,
    /// The test, if it could be computed.
    pub test: Option<Wilcoxon>,
    /// Why there is no test, if there is none.
    pub no_test: Option<String>,
}

/// The declared comparisons of a study: [`BASELINE_MEAN`] against each
/// other mean on the final episode (none if the study has no episodes or
/// no baseline).
pub fn declared_comparisons(study: &StudyRuns, baseline: &str) -> Vec<Comparison> {
    let Some(&episode) = study.episode_indices().last() else {
        return Vec::new();
    };
    if !study.means.iter().any(|m| m == baseline) {
        return Vec::new();
    }
    let base = finite_costs_by_seed(study, baseline, episode);
    study
        .means
        .iter()
        .filter(|m| m.as_str() != baseline)
        .map(|other| {
            let theirs = finite_costs_by_seed(study, other, episode);
            let mut seeds = Vec::new();
            let (mut x, mut y) = (Vec::new(), Vec::new());
            for &(seed, cost) in &base {
                if let Some(&(_, c)) = theirs.iter().find(|(s, _)| *s == seed) {
                    seeds.push(seed);
                    x.push(cost);
                    y.push(c);
                }
            }
            let (test, no_test) = match stats::wilcoxon_signed_rank(&x, &y) {
                Ok(w) => (Some(w), None),
                Err(StatsError::Empty) => (None, Some("no seed has both runs".to_string())),
                Err(e) => (None, Some(e.to_string())),
            };
            Comparison {
                baseline: baseline.to_string(),
                other: other.clone(),
                episode,
                seeds,
                median_difference: stats::median_difference(&x, &y).ok(),
                test,
                no_test,
            }
        })
        .collect()
}

fn finite_costs_by_seed(study: &StudyRuns, mean: &str, episode: u32) -> Vec<(u64, f64)> {
    study
        .episodes_of(mean, episode)
        .into_iter()
        .filter(|(_, e)| e.cost.is_finite())
        .map(|(s, e)| (s, e.cost))
        .collect()
}

/// The run a mean is represented by in the trajectory figure (Fig. 4).
#[derive(Debug, Clone, PartialEq)]
pub struct Representative {
    /// The mean.
    pub mean: String,
    /// The run's seed.
    pub seed: u64,
    /// The episode drawn: the study's final one.
    pub episode: u32,
    /// Its real cost.
    pub cost: f64,
    /// Runs of the mean that reached the final episode.
    pub of: usize,
}

/// One representative run per mean, chosen by a rule fixed before looking
/// at the data: among the mean's runs that reached the study's final
/// episode with a finite cost, the one whose final cost is the median
/// (the lower of the two middle ones for an even count; ties by seed). Its
/// final episode is the one drawn. A mean with no such run, or a study
/// whose final episode is its random one (nothing predicted), has none.
pub fn representatives(study: &StudyRuns) -> Vec<Representative> {
    let Some(&episode) = study.episode_indices().last() else {
        return Vec::new();
    };
    study
        .means
        .iter()
        .filter_map(|mean| {
            let mut runs: Vec<(f64, u64)> = study
                .episodes_of(mean, episode)
                .into_iter()
                .filter(|(_, e)| e.cost.is_finite() && e.predicted_j.is_some())
                .map(|(seed, e)| (e.cost, seed))
                .collect();
            runs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let &(cost, seed) = runs.get(runs.len().checked_sub(1)? / 2)?;
            Some(Representative {
                mean: mean.clone(),
                seed,
                episode,
                cost,
                of: runs.len(),
            })
        })
        .collect()
}

/// A number for the table: three significant-ish decimals.
fn num(v: f64) -> String {
    if v.abs() >= 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

fn p_text(p: f64) -> String {
    if p < 0.001 {
        format!("{p:.2e}")
    } else {
        format!("{p:.4}")
    }
}

/// The table of medians, quartiles, success counts and wall times, one row
/// per mean and episode.
pub fn table(study: &StudyRuns) -> String {
    let mut out = String::from(
        "| mean | episode | n | median cost | Q1 | Q3 | success | median wall time (s) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for mean in &study.means {
        for index in study.episode_indices() {
            let episodes = study.episodes_of(mean, index);
            if episodes.is_empty() {
                continue;
            }
            let costs = study.costs(mean, index);
            let (median, q1, q3) = match stats::box_stats(&costs) {
                Ok(b) => (num(b.median), num(b.q1), num(b.q3)),
                Err(_) => ("–".into(), "–".into(), "–".into()),
            };
            let known: Vec<bool> = episodes.iter().filter_map(|(_, e)| e.success).collect();
            let success = if known.is_empty() {
                "–".to_string()
            } else {
                format!("{} / {}", known.iter().filter(|&&s| s).count(), known.len())
            };
            let walls: Vec<f64> = episodes.iter().filter_map(|(_, e)| e.wall_secs).collect();
            let wall = stats::median(&walls).map_or("–".to_string(), |w| format!("{w:.1}"));
            let _ = writeln!(
                out,
                "| {mean} | {index} | {} | {median} | {q1} | {q3} | {success} | {wall} |",
                costs.len()
            );
        }
    }
    out
}

/// One comparison in words.
pub fn comparison_words(c: &Comparison) -> String {
    let (b, o, e) = (&c.baseline, &c.other, c.episode);
    let Some(w) = &c.test else {
        return format!(
            "`{b}` against `{o}`, episode {e}: no test ({}; {} paired seeds).",
            c.no_test.as_deref().unwrap_or("no data"),
            c.seeds.len()
        );
    };
    let diff = c.median_difference.map_or(String::new(), |d| {
        let side = if d < 0.0 {
            format!("`{b}` lower")
        } else if d > 0.0 {
            format!("`{b}` higher")
        } else {
            "no difference".to_string()
        };
        format!(
            " The median paired difference `{b}` − `{o}` is {} ({side}).",
            num(d)
        )
    });
    let verdict = if w.p_value < ALPHA {
        format!("significant at the {:.0} % level", ALPHA * 100.0)
    } else {
        format!("not significant at the {:.0} % level", ALPHA * 100.0)
    };
    let floor = match w.method {
        PValueMethod::Exact if 2.0 / 2f64.powi(w.n as i32) >= ALPHA => format!(
            " With n = {} the smallest two-sided p attainable is {}, so this test cannot \
             reach the {:.0} % level.",
            w.n,
            p_text(2.0 / 2f64.powi(w.n as i32)),
            ALPHA * 100.0
        ),
        _ => String::new(),
    };
    let zeros = if w.zeros_dropped > 0 {
        format!(", {} zero differences dropped", w.zeros_dropped)
    } else {
        String::new()
    };
    format!(
        "`{b}` against `{o}`, real cost of episode {e}: n = {} paired seeds{zeros}; \
         W⁺ = {}, W⁻ = {}, two-sided p = {} ({}): {verdict}.{diff}{floor}",
        w.n,
        // + 0.0: a rank sum of nothing prints as 0, not -0.
        w.w_plus + 0.0,
        w.w_minus + 0.0,
        p_text(w.p_value),
        w.method.describe(),
    )
}

/// The whole `report.md`, figures linked from `figures_dir` (relative to
/// the report, e.g. `"."` or `"figures"`).
pub fn render(study: &StudyRuns, figures_dir: &str) -> String {
    let mut out = format!("# Study: {}\n\n", study.experiment);
    let seeds: std::collections::BTreeSet<u64> = study.runs.iter().map(|r| r.seed).collect();
    let _ = writeln!(
        out,
        "Prior means {}; {} runs over {} seeds.\n",
        study
            .means
            .iter()
            .map(|m| format!("`{m}`"))
            .collect::<Vec<_>>()
            .join(", "),
        study.runs.len(),
        seeds.len()
    );
    let failed: Vec<String> = study
        .runs
        .iter()
        .filter_map(|r| {
            r.error
                .as_ref()
                .map(|e| format!("- `{}` seed {}: {e}", r.mean, r.seed))
        })
        .collect();
    if !failed.is_empty() {
        let _ = writeln!(
            out,
            "Failed runs (their finished episodes are counted):\n\n{}\n",
            failed.join("\n")
        );
    }
    out.push_str("## Declared comparison\n\n");
    let comparisons = declared_comparisons(study, BASELINE_MEAN);
    if comparisons.is_empty() {
        let _ = writeln!(
            out,
            "Declared before the data: the paired two-sided Wilcoxon signed-rank test of \
             the final episode's real cost, `{BASELINE_MEAN}` against each other mean. \
             This study has no `{BASELINE_MEAN}` runs or no episodes, so there is no \
             comparison.\n"
        );
    } else {
        let _ = writeln!(
            out,
            "Declared before the data: the paired two-sided Wilcoxon signed-rank test of \
             the final episode's real cost (episode {}), `{BASELINE_MEAN}` against each \
             other mean, paired by seed over the seeds both runs reached it in (zero \
             differences dropped, ties given average ranks; exact p for n ≤ {} without \
             ties, otherwise the normal approximation).\n",
            comparisons[0].episode,
            stats::EXACT_MAX_N
        );
        for c in &comparisons {
            let _ = writeln!(out, "- {}", comparison_words(c));
        }
        out.push('\n');
    }
    out.push_str("## Real cost per episode\n\n");
    out.push_str(&table(study));
    out.push_str(
        "\nCost is the episode's summed saturating cost Σₜ c(xₜ) (unitless). Quartiles \
         are numpy's linear (type 7) percentiles, as the box plots. Success counts are \
         successes / runs whose success is known.\n\n## Figures\n\n",
    );
    for (stem, title) in [
        (COST_BOXPLOT, "Real cost per episode"),
        (SUCCESS_RATE, "Success rate per episode"),
        (PREDICTED_VS_REAL, "Predicted J against real cost"),
        (
            PREDICTED_TRAJECTORY,
            "Predicted state distribution against the real rollout",
        ),
    ] {
        let _ = writeln!(
            out,
            "### {title}\n\n![{title}]({figures_dir}/{stem}.png)\n\n[SVG]({figures_dir}/{stem}.svg)\n"
        );
    }
    out.push_str(&trajectory_caption(study));
    out
}

/// What the trajectory figure shows, and which runs.
fn trajectory_caption(study: &StudyRuns) -> String {
    let reps = representatives(study);
    let mut out = String::from(
        "The predicted state distribution is the learner's own (its `PredictionMsg` for the \
         policy the episode ran): the mean `m_t` (dashed) and `m_t ± 2σ_t` (band, dotted \
         edges) of each controlled state coordinate, the states `[task.success]` compares, \
         in its unit; the real rollout is solid with dots, the target dash-dotted. Each \
         coordinate is drawn on its own because its predicted marginal is exactly \
         Gaussian, `N(m_t[i], S_t[i][i])`, under the moment-matched prediction, whereas a \
         nonlinear function of several coordinates (the Robotino's TCP distance to the goal) \
         would need a further approximation. ",
    );
    if reps.is_empty() {
        out.push_str("No run reached a learned final episode, so there is nothing to draw.\n");
        return out;
    }
    out.push_str(
        "One run per mean, chosen before looking at the data: the run whose final-episode \
         real cost is the median of its mean's (the lower middle one for an even count), \
         its final episode:",
    );
    for r in &reps {
        let _ = write!(
            out,
            " `{}` seed {} (episode {}, cost {}, of {} runs);",
            r.mean,
            r.seed,
            r.episode,
            num(r.cost),
            r.of
        );
    }
    out.pop();
    out.push_str(".\n");
    out
}

/// Writes [`render`] to `path`.
pub fn write(study: &StudyRuns, path: &Path, figures_dir: &str) -> Result<(), ReportError> {
    std::fs::write(path, render(study, figures_dir)).map_err(|source| ReportError::Write {
        path: path.display().to_string(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::super::fixture;
    use super::*;

    #[test]
    fn table_rows_by_hand() {
        let t = table(&fixture::study());
        // linear, episode 2: costs 4, 5, 3, 6 → sorted 3 4 5 6: median 4.5,
        // Q1 = x[0.75] = 3.75, Q3 = x[2.25] = 5.25; success (< 7) 4 / 4;
        // wall 3 s.
        assert!(
            t.contains("| linear | 2 | 4 | 4.500 | 3.750 | 5.250 | 4 / 4 | 3.0 |"),
            "{t}"
        );
        // identity, episode 2: 9, 10, 8, 30 → median 9.5, Q1 8.75, Q3 15;
        // no success (all ≥ 7).
        assert!(
            t.contains("| identity | 2 | 4 | 9.500 | 8.750 | 15.000 | 0 / 4 | 3.0 |"),
            "{t}"
        );
        // zero, episode 2: seed 4 failed before it → n = 3: 19 20 21.
        assert!(
            t.contains("| zero | 2 | 3 | 20.000 | 19.500 | 20.500 | 0 / 3 | 3.0 |"),
            "{t}"
        );
        // Random episode row.
        assert!(t.contains("| zero | 0 | 4 | 30.500 |"), "{t}");
        assert_eq!(t.lines().count(), 2 + 9);
    }

    #[test]
    fn declared_comparison_in_words() {
        let cs = declared_comparisons(&fixture::study(), BASELINE_MEAN);
        assert_eq!(cs.len(), 2);
        // linear − identity at episode 2: −5, −5, −5, −24: all negative,
        // |d| ties (5, 5, 5) → normal approximation. W⁺ = 0, W⁻ = 10; ranks
        // 2, 2, 2, 4; var = 4·5·9/24 − (27 − 3)/48 = 7.5 − 0.5 = 7;
        // z = (0 − 5 + 0.5)/√7 = −1.70084; p = erfc(1.70084/√2). scipy
        // 1.17.1: wilcoxon([-5, -5, -5, -24], correction=True,
        // method="approx") → pvalue 0.08897301170181333.
        let c = &cs[0];
        assert_eq!((c.other.as_str(), c.episode), ("identity", 2));
        assert_eq!(c.seeds, vec![1, 2, 3, 4]);
        assert_eq!(c.median_difference, Some(-5.0));
        let w = c.test.as_ref().unwrap();
        assert_eq!((w.n, w.w_plus, w.w_minus), (4, 0.0, 10.0));
        assert!(
            (w.p_value - 0.088_973_011_701_813_33).abs() < 1e-7,
            "{}",
            w.p_value
        );
        let words = comparison_words(c);
        assert!(words.contains("n = 4 paired seeds"), "{words}");
        assert!(words.contains("p = 0.0890"), "{words}");
        assert!(
            words.contains("not significant at the 5 % level"),
            "{words}"
        );
        assert!(words.contains("`linear` lower"), "{words}");
        assert!(words.contains("normal approximation"), "{words}");
        // linear − zero: seeds 1–3 only (zero's seed 4 failed); d = −16,
        // −16, −16: tied → normal; the failed seed is not paired.
        let c = &cs[1];
        assert_eq!(c.seeds, vec![1, 2, 3]);
        assert!(comparison_words(c).contains("n = 3 paired seeds"));
    }

    #[test]
    fn exact_test_states_its_floor() {
        let mut s = fixture::study();
        // Untie linear's final costs against identity's: d = −5, −5.5, −6, −24.
        for r in s.runs.iter_mut().filter(|r| r.mean == "linear") {
            r.episodes[2].cost += match r.seed {
                2 => -0.5,
                3 => -1.0,
                _ => 0.0,
            };
        }
        let cs = declared_comparisons(&s, BASELINE_MEAN);
        let w = cs[0].test.as_ref().unwrap();
        assert_eq!(w.method, PValueMethod::Exact);
        // n = 4, all negative: p = 2 / 16 = 0.125 (scipy 1.17.1:
        // wilcoxon([-5, -5.5, -6, -24], method="exact") → 0.125).
        assert_eq!(w.p_value, 0.125);
        let words = comparison_words(&cs[0]);
        assert!(
            words.contains("p = 0.1250 (exact null distribution)"),
            "{words}"
        );
        assert!(
            words.contains("smallest two-sided p attainable is 0.1250"),
            "{words}"
        );
    }

    #[test]
    fn report_links_figures_and_lists_failures() {
        let md = render(&fixture::study(), "figures");
        assert!(md.starts_with("# Study: valve\n"));
        assert!(md.contains("12 runs over 4 seeds"));
        assert!(md.contains("- `zero` seed 4: learner exited"));
        assert!(md.contains("![Real cost per episode](figures/cost-boxplot.png)"));
        assert!(md.contains("[SVG](figures/predicted-vs-real.svg)"));
        assert!(md.contains("episode 2), `linear` against each other mean"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("report.md");
        write(&fixture::study(), &path, ".").unwrap();
        assert!(std::fs::read_to_string(&path)
            .unwrap()
            .contains("(./success-rate.png)"));
    }

    #[test]
    fn the_representative_run_is_the_median_one() {
        let reps = representatives(&fixture::study());
        // linear, episode 2: costs by seed 4, 5, 3, 6 → sorted 3 (s3), 4
        // (s1), 5 (s2), 6 (s4): the lower middle one is seed 1.
        assert_eq!(
            reps[0],
            Representative {
                mean: "linear".into(),
                seed: 1,
                episode: 2,
                cost: 4.0,
                of: 4
            }
        );
        // identity: 9, 10, 8, 30 → 8 (s3), 9 (s1), 10 (s2), 30: seed 1.
        assert_eq!((reps[1].seed, reps[1].cost), (1, 9.0));
        // zero: seed 4 failed before episode 2 → 20 (s1), 21 (s2), 19 (s3):
        // the median of three is 20, seed 1; n = 3.
        assert_eq!((reps[2].seed, reps[2].cost, reps[2].of), (1, 20.0, 3));
        let md = render(&fixture::study(), "figures");
        assert!(md.contains("![Predicted state distribution against the real rollout](figures/predicted-trajectory.png)"));
        assert!(
            md.contains("`linear` seed 1 (episode 2, cost 4.000, of 4 runs)"),
            "{md}"
        );
        // Only the random episode: nothing predicted, no representative.
        let mut s = fixture::study();
        for r in &mut s.runs {
            r.episodes.truncate(1);
        }
        assert!(representatives(&s).is_empty());
    }

    #[test]
    fn no_baseline_no_comparison() {
        let mut s = fixture::study();
        s.means.retain(|m| m != "linear");
        s.runs.retain(|r| r.mean != "linear");
        assert!(declared_comparisons(&s, BASELINE_MEAN).is_empty());
        assert!(render(&s, ".").contains("so there is no comparison"));
    }
}
