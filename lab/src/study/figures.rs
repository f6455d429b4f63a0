//! The figures of a study, each as SVG (for the paper) and PNG (for
//! `report.md` on GitHub):
//!
//! * `cost-boxplot`: real episode cost per episode, one box per mean side by
//!   side in each episode's group (median line, quartile box, whiskers at
//!   the most extreme data within 1.5 IQR, outliers as crosses; the
//!   definitions of [`super::stats::box_stats`]). The paper's Fig. 2 look.
//! * `success-rate`: the share of runs meeting `[task.success]` per episode,
//!   one line per mean.
//! * `predicted-vs-real`: the learner's predicted `J` against the real cost
//!   of the same episode, one point per run and episode, with the diagonal
//!   `y = x` on which an honest model's points would lie.
//!
//! A mean is told apart by its colour (the Okabe–Ito palette, safe for
//! colour-blind readers) *and* by something that survives a grey print: a
//! fill pattern in the box plot (solid, horizontal, vertical, cross
//! hatching, empty) and a marker shape in the other two (circle, triangle,
//! square, diamond, inverted triangle), in the order of
//! [`StudyRuns::means`], the same everywhere.

use super::stats::box_stats;
use super::StudyRuns;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// File stem of the box plots of real cost.
pub const COST_BOXPLOT: &str = "cost-boxplot";
/// File stem of the success rate per episode.
pub const SUCCESS_RATE: &str = "success-rate";
/// File stem of predicted `J` against real cost.
pub const PREDICTED_VS_REAL: &str = "predicted-vs-real";

const SIZE: (u32, u32) = (1000, 600);

/// Drawing a figure failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum FigureError {
    /// The output directory could not be created.
    #[error("creating {path}: {source}")]
    CreateDir {
        /// The directory.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A figure could not be drawn or written.
    #[error("drawing {path}: {reason}")]
    Draw {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// The palette (Okabe & Ito, "Color Universal Design").
const COLOURS: [RGBColor; 5] = [
    RGBColor(0, 114, 178),   // blue
    RGBColor(213, 94, 0),    // vermillion
    RGBColor(0, 158, 115),   // bluish green
    RGBColor(204, 121, 167), // reddish purple
    RGBColor(230, 159, 0),   // orange
];

#[derive(Debug, Clone, Copy, PartialEq)]
enum Hatch {
    Solid,
    Horizontal,
    Vertical,
    Cross,
    Empty,
}

const HATCHES: [Hatch; 5] = [
    Hatch::Solid,
    Hatch::Horizontal,
    Hatch::Vertical,
    Hatch::Cross,
    Hatch::Empty,
];

fn colour(j: usize) -> RGBColor {
    COLOURS[j % COLOURS.len()]
}

fn hatch(j: usize) -> Hatch {
    HATCHES[j % HATCHES.len()]
}

/// Mean `j`'s marker as a polygon of pixel offsets around the point.
fn marker(j: usize) -> Vec<(i32, i32)> {
    let r = 6.0f64;
    let pts: Vec<(f64, f64)> = match j % 5 {
        0 => (0..16)
            .map(|k| {
                let a = f64::from(k) * std::f64::consts::TAU / 16.0;
                (r * a.cos(), r * a.sin())
            })
            .collect(),
        1 => vec![(0.0, -1.3 * r), (1.15 * r, 0.7 * r), (-1.15 * r, 0.7 * r)],
        2 => vec![(-r, -r), (r, -r), (r, r), (-r, r)],
        3 => vec![
            (0.0, -1.35 * r),
            (1.1 * r, 0.0),
            (0.0, 1.35 * r),
            (-1.1 * r, 0.0),
        ],
        _ => vec![(0.0, 1.3 * r), (1.15 * r, -0.7 * r), (-1.15 * r, -0.7 * r)],
    };
    pts.into_iter()
        .map(|(x, y)| (x.round() as i32, y.round() as i32))
        .collect()
}

fn closed(mut pts: Vec<(i32, i32)>) -> Vec<(i32, i32)> {
    if let Some(&first) = pts.first() {
        pts.push(first);
    }
    pts
}

/// Hatch lines of a legend swatch `[0, 18] × [−7, 7]` as one path whose
/// connecting segments run along the swatch's border.
fn swatch_hatch(h: Hatch) -> Vec<(i32, i32)> {
    let horizontal = vec![(0, -4), (18, -4), (18, 0), (0, 0), (0, 4), (18, 4)];
    let vertical = vec![(14, 7), (14, -7), (9, -7), (9, 7), (4, 7), (4, -7)];
    match h {
        Hatch::Horizontal => horizontal,
        Hatch::Vertical => vertical,
        Hatch::Cross => {
            let mut p = horizontal;
            p.push((18, 7));
            p.extend(vertical);
            p
        }
        Hatch::Solid | Hatch::Empty => Vec::new(),
    }
}

fn draw_err(path: &Path, reason: impl ToString) -> FigureError {
    FigureError::Draw {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

fn e2s(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Draws `$draw` (generic over the backend) as `<dir>/<stem>.svg` and
/// `.png`, pushing both paths onto `$files`.
macro_rules! save {
    ($files:expr, $dir:expr, $stem:expr, $study:expr, $draw:ident) => {{
        let svg = $dir.join(format!("{}.svg", $stem));
        $draw(SVGBackend::new(&svg, SIZE).into_drawing_area(), $study)
            .map_err(|e| draw_err(&svg, e))?;
        let png = $dir.join(format!("{}.png", $stem));
        $draw(BitMapBackend::new(&png, SIZE).into_drawing_area(), $study)
            .map_err(|e| draw_err(&png, e))?;
        $files.push(svg);
        $files.push(png);
    }};
}

/// Writes the three figures, SVG and PNG, into `dir` (created if missing);
/// returns the files written.
pub fn write_all(study: &StudyRuns, dir: &Path) -> Result<Vec<PathBuf>, FigureError> {
    std::fs::create_dir_all(dir).map_err(|source| FigureError::CreateDir {
        path: dir.display().to_string(),
        source,
    })?;
    let mut files = Vec::new();
    save!(files, dir, COST_BOXPLOT, study, cost_boxplot);
    save!(files, dir, SUCCESS_RATE, study, success_rate);
    save!(files, dir, PREDICTED_VS_REAL, study, predicted_vs_real);
    Ok(files)
}

fn seeds_text(study: &StudyRuns) -> String {
    let mut seeds: Vec<u64> = study.runs.iter().map(|r| r.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    format!("{} seeds per mean", seeds.len())
}

const COST_LABEL: &str = "real episode cost  Σₜ c(xₜ)  (unitless)";

/// Box plots of real cost per episode, the means side by side.
fn cost_boxplot<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    study: &StudyRuns,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(e2s)?;
    let episodes = study.episode_indices();
    let last = episodes.last().copied().unwrap_or(0);
    let k = study.means.len().max(1);
    let top = study
        .runs
        .iter()
        .flat_map(|r| r.episodes.iter().map(|e| e.cost))
        .filter(|c| c.is_finite())
        .fold(1e-9f64, f64::max)
        // Headroom for the legend, above the highest outlier.
        * 1.4;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: real cost per episode by prior mean ({})",
                study.experiment,
                seeds_text(study)
            ),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(50)
        .y_label_area_size(75)
        .build_cartesian_2d(-0.5f64..f64::from(last) + 0.5, 0.0f64..top)
        .map_err(e2s)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(RGBColor(238, 238, 238))
        .x_desc("episode (0 = random policy)")
        .y_desc(COST_LABEL)
        .axis_desc_style(("sans-serif", 20))
        .label_style(("sans-serif", 16))
        .x_labels((last as usize + 2).min(25))
        .x_label_formatter(&|x| {
            if (x - x.round()).abs() < 1e-6 && *x >= 0.0 {
                format!("{x:.0}")
            } else {
                String::new()
            }
        })
        .draw()
        .map_err(e2s)?;
    let group = 0.8;
    let width = group / k as f64;
    let area = chart.plotting_area().clone();
    for (j, mean) in study.means.iter().enumerate() {
        let c = colour(j);
        let h = hatch(j);
        for &index in &episodes {
            let Ok(b) = box_stats(&study.costs(mean, index)) else {
                continue;
            };
            let centre = f64::from(index) - group / 2.0 + width * (j as f64 + 0.5);
            let (l, r) = (centre - 0.4 * width, centre + 0.4 * width);
            let fill = if h == Hatch::Solid {
                c.mix(0.45).filled()
            } else {
                WHITE.filled()
            };
            area.draw(&Rectangle::new([(l, b.q3), (r, b.q1)], fill))
                .map_err(e2s)?;
            if matches!(h, Hatch::Horizontal | Hatch::Cross) {
                let step = top / 45.0;
                let mut y = b.q1 + step / 2.0;
                while y < b.q3 {
                    area.draw(&PathElement::new(vec![(l, y), (r, y)], c.stroke_width(1)))
                        .map_err(e2s)?;
                    y += step;
                }
            }
            if matches!(h, Hatch::Vertical | Hatch::Cross) && b.q3 > b.q1 {
                for s in 1..4 {
                    let x = l + (r - l) * f64::from(s) / 4.0;
                    area.draw(&PathElement::new(
                        vec![(x, b.q1), (x, b.q3)],
                        c.stroke_width(1),
                    ))
                    .map_err(e2s)?;
                }
            }
            area.draw(&Rectangle::new([(l, b.q3), (r, b.q1)], c.stroke_width(2)))
                .map_err(e2s)?;
            let whisker = c.stroke_width(2);
            let cap = 0.25 * width;
            for (from, to) in [(b.q3, b.whisker_high), (b.q1, b.whisker_low)] {
                area.draw(&PathElement::new(
                    vec![(centre, from), (centre, to)],
                    whisker,
                ))
                .map_err(e2s)?;
                area.draw(&PathElement::new(
                    vec![(centre - cap, to), (centre + cap, to)],
                    whisker,
                ))
                .map_err(e2s)?;
            }
            area.draw(&PathElement::new(
                vec![(l, b.median), (r, b.median)],
                BLACK.stroke_width(3),
            ))
            .map_err(e2s)?;
            for &o in &b.outliers {
                area.draw(&Cross::new((centre, o), 5, c.stroke_width(2)))
                    .map_err(e2s)?;
            }
        }
        let fill = if h == Hatch::Solid {
            c.mix(0.45).filled()
        } else {
            WHITE.filled()
        };
        let path = swatch_hatch(h);
        chart
            .draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())
            .map_err(e2s)?
            .label(mean.as_str())
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + Rectangle::new([(0, -7), (18, 7)], fill)
                    + PathElement::new(path.clone(), c.stroke_width(1))
                    + Rectangle::new([(0, -7), (18, 7)], c.stroke_width(2))
            });
    }
    chart
        .draw_series(std::iter::empty::<Cross<(f64, f64), i32>>())
        .map_err(e2s)?
        .label("outlier (beyond 1.5 IQR)")
        .legend(|(x, y)| Cross::new((x + 9, y), 5, BLACK.stroke_width(2)));
    legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    root.present().map_err(e2s)?;
    Ok(())
}

fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    position: SeriesLabelPosition,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .label_font(("sans-serif", 18))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(e2s)
}

/// Success rate per episode, one line per mean (dodged sideways a little so
/// that equal rates stay visible).
fn success_rate<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    study: &StudyRuns,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(e2s)?;
    let episodes = study.episode_indices();
    let last = episodes.last().copied().unwrap_or(0);
    let k = study.means.len().max(1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: runs meeting [task.success] per episode ({})",
                study.experiment,
                seeds_text(study)
            ),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(50)
        .y_label_area_size(75)
        .build_cartesian_2d(-0.5f64..f64::from(last) + 0.5, 0.0f64..112.0)
        .map_err(e2s)?;
    chart
        .configure_mesh()
        .x_desc("episode (0 = random policy)")
        .y_desc("success rate (% of runs)")
        .axis_desc_style(("sans-serif", 20))
        .label_style(("sans-serif", 16))
        .x_labels((last as usize + 2).min(25))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_labels(6)
        .y_label_formatter(&|y| format!("{y:.0}"))
        .draw()
        .map_err(e2s)?;
    for (j, mean) in study.means.iter().enumerate() {
        let c = colour(j);
        let dodge = (j as f64 - (k - 1.0) / 2.0) * 0.06;
        let points: Vec<(f64, f64)> = episodes
            .iter()
            .filter_map(|&i| {
                let known: Vec<bool> = study
                    .episodes_of(mean, i)
                    .into_iter()
                    .filter_map(|(_, e)| e.success)
                    .collect();
                (!known.is_empty()).then(|| {
                    let hits = known.iter().filter(|&&s| s).count();
                    (
                        f64::from(i) + dodge,
                        100.0 * hits as f64 / known.len() as f64,
                    )
                })
            })
            .collect();
        chart
            .draw_series(LineSeries::new(points.clone(), c.stroke_width(2)))
            .map_err(e2s)?;
        let shape = marker(j);
        let outline = closed(shape.clone());
        let (s2, o2) = (shape.clone(), outline.clone());
        chart
            .draw_series(points.into_iter().map(|p| {
                EmptyElement::at(p)
                    + Polygon::new(shape.clone(), c.filled())
                    + PathElement::new(outline.clone(), BLACK)
            }))
            .map_err(e2s)?
            .label(mean.as_str())
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(-2, 0), (22, 0)], c.stroke_width(2))
                    + Polygon::new(
                        s2.iter().map(|&(a, b)| (a + 10, b)).collect::<Vec<_>>(),
                        c.filled(),
                    )
                    + PathElement::new(
                        o2.iter().map(|&(a, b)| (a + 10, b)).collect::<Vec<_>>(),
                        BLACK,
                    )
            });
    }
    legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    root.present().map_err(e2s)?;
    Ok(())
}

/// Predicted `J` against real cost, one point per run and episode, the
/// diagonal `y = x` for reference.
fn predicted_vs_real<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    study: &StudyRuns,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(e2s)?;
    let points_of = |mean: &str| -> Vec<(f64, f64)> {
        study
            .runs_of(mean)
            .into_iter()
            .flat_map(|r| r.episodes.iter())
            .filter_map(|e| e.predicted_j.map(|j| (j, e.cost)))
            .filter(|(j, c)| j.is_finite() && c.is_finite())
            .collect()
    };
    let top = study
        .means
        .iter()
        .flat_map(|m| points_of(m))
        .fold(1e-9f64, |a, (j, c)| a.max(j).max(c))
        * 1.05;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: predicted J against real cost (one point per run and episode)",
                study.experiment
            ),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(50)
        .y_label_area_size(75)
        .build_cartesian_2d(0.0f64..top, 0.0f64..top)
        .map_err(e2s)?;
    chart
        .configure_mesh()
        .x_desc("predicted J  Σₜ E[c(xₜ)]  (unitless)")
        .y_desc(COST_LABEL)
        .axis_desc_style(("sans-serif", 20))
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(e2s)?;
    let grey = RGBColor(110, 110, 110);
    chart
        .draw_series(DashedLineSeries::new(
            vec![(0.0, 0.0), (top, top)],
            8,
            6,
            grey.stroke_width(2),
        ))
        .map_err(e2s)?
        .label("y = x (prediction = outcome)")
        .legend(move |(x, y)| {
            PathElement::new(vec![(x - 2, y), (x + 22, y)], grey.stroke_width(2))
        });
    for (j, mean) in study.means.iter().enumerate() {
        let c = colour(j);
        let shape = marker(j);
        let outline = closed(shape.clone());
        let (s2, o2) = (shape.clone(), outline.clone());
        chart
            .draw_series(points_of(mean).into_iter().map(|p| {
                EmptyElement::at(p)
                    + Polygon::new(shape.clone(), c.mix(0.8).filled())
                    + PathElement::new(outline.clone(), BLACK)
            }))
            .map_err(e2s)?
            .label(mean.as_str())
            .legend(move |(x, y)| {
                EmptyElement::at((x + 10, y))
                    + Polygon::new(s2.clone(), c.mix(0.8).filled())
                    + PathElement::new(o2.clone(), BLACK)
            });
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    root.present().map_err(e2s)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::fixture;
    use super::*;

    #[test]
    fn renders_every_figure_as_svg_and_png() {
        // LAB_STUDY_FIGURES=<dir> keeps the figures for looking at them.
        let tmp = tempfile::tempdir().unwrap();
        let dir = std::env::var_os("LAB_STUDY_FIGURES")
            .map(PathBuf::from)
            .unwrap_or_else(|| tmp.path().join("figures"));
        let files = write_all(&fixture::study(), &dir).unwrap();
        assert_eq!(files.len(), 6);
        for stem in [COST_BOXPLOT, SUCCESS_RATE, PREDICTED_VS_REAL] {
            for ext in ["svg", "png"] {
                let path = dir.join(format!("{stem}.{ext}"));
                let len = std::fs::metadata(&path).unwrap().len();
                assert!(len > 1000, "{} is {len} bytes", path.display());
            }
            let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
            for mean in ["linear", "identity", "zero"] {
                assert!(svg.contains(mean), "{stem}.svg has no legend entry {mean}");
            }
        }
        let svg = std::fs::read_to_string(dir.join(format!("{COST_BOXPLOT}.svg"))).unwrap();
        assert!(svg.contains("episode (0 = random policy)"));
        assert!(svg.contains("(unitless)"));
    }

    #[test]
    fn an_empty_study_still_draws() {
        let tmp = tempfile::tempdir().unwrap();
        let study = StudyRuns {
            experiment: "valve".into(),
            means: vec!["linear".into()],
            runs: Vec::new(),
        };
        assert_eq!(write_all(&study, tmp.path()).unwrap().len(), 6);
    }

    #[test]
    fn looks_differ_beyond_colour() {
        for a in 0..5 {
            for b in (a + 1)..5 {
                assert_ne!(hatch(a), hatch(b));
                assert_ne!(marker(a), marker(b));
            }
        }
    }
}
