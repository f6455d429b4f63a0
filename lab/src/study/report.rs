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

use super::figures::{COST_BOXPLOT, PREDICTED_VS_REAL, SUCCESS_RATE};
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
    ] {
        let _ = writeln!(
            out,
            "### {title}\n\n![{title}]({figures_dir}/{stem}.png)\n\n[SVG]({figures_dir}/{stem}.svg)\n"
        );
    }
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
    fn no_baseline_no_comparison() {
        let mut s = fixture::study();
        s.means.retain(|m| m != "linear");
        s.runs.retain(|r| r.mean != "linear");
        assert!(declared_comparisons(&s, BASELINE_MEAN).is_empty());
        assert!(render(&s, ".").contains("so there is no comparison"));
    }
}
