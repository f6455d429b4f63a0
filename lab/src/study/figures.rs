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

fn create_dir(dir: &Path) -> Result<(), FigureError> {
    std::fs::create_dir_all(dir).map_err(|source| FigureError::CreateDir {
        path: dir.display().to_string(),
        source,
    })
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
    create_dir(dir)?;
    let mut files = Vec::new();
    save!(files, dir, COST_BOXPLOT, study, cost_boxplot);
    save!(files, dir, SUCCESS_RATE, study, success_rate);
    save!(files, dir, PREDICTED_VS_REAL, study, predicted_vs_real);
    Ok(files)
}

/// Writes only predicted `J` against real cost (`predicted-vs-real`, SVG
/// and PNG) into `dir`: a single run's Fig. 3.
pub fn write_predicted_vs_real(study: &StudyRuns, dir: &Path) -> Result<Vec<PathBuf>, FigureError> {
    create_dir(dir)?;
    let mut files = Vec::new();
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
        .x_desc(study.episode_axis_label())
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
        .x_desc(study.episode_axis_label())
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

// ---------------------------------------------------------------------------
// Fig. 4: the predicted trajectory against the real rollout.

/// File stem of the predicted trajectory against the real rollout.
pub const PREDICTED_TRAJECTORY: &str = "predicted-trajectory";

/// One controlled state coordinate drawn in the trajectory figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Coordinate {
    /// The state index.
    pub state: usize,
    /// Its target (drawn as a line), if any.
    pub target: Option<f64>,
    /// Values are drawn `scale ×` the state (e.g. 100: metres in cm).
    pub scale: f64,
    /// The unit of the drawn values (e.g. `°`, `cm`); empty if unknown.
    pub unit: String,
}

/// The controlled quantity of an experiment, coordinate by coordinate:
/// the states its `[task.success]` compares with their targets, in the
/// criterion's unit and scale (the valve: the angle in °; the Robotino:
/// the TCP's x, y and z in cm). Per coordinate, because each coordinate's
/// predicted marginal is exactly the Gaussian `N(m_t[i], S_t[i][i])` of
/// the moment-matched prediction, while a nonlinear function of several
/// (the TCP's distance to the goal) would need a further approximation.
/// Without a `[task.success]`: every state the cost weighs, in the state's
/// own units.
pub fn controlled_coordinates(exp: &learner::Experiment) -> Vec<Coordinate> {
    if let Some(s) = &exp.task.success {
        return s
            .states
            .iter()
            .zip(&s.target)
            .map(|(&state, &target)| Coordinate {
                state,
                target: Some(target),
                scale: s.scale,
                unit: s.unit.clone(),
            })
            .collect();
    }
    let terms = exp.cost.weights.terms();
    (0..exp.cost.target.len())
        .filter(|&i| terms.iter().any(|w| w.get(i).is_some_and(|&v| v > 0.0)))
        .map(|i| Coordinate {
            state: i,
            target: exp.cost.target.get(i).copied(),
            scale: 1.0,
            unit: String::new(),
        })
        .collect()
}

/// One column of the trajectory figure: a real rollout and the prediction
/// of the policy it ran.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryColumn {
    /// The column's title (e.g. `linear, seed 3, episode 4`).
    pub title: String,
    /// The real states `x_0 .. x_H`.
    pub real: Vec<Vec<f64>>,
    /// The learner's prediction for the policy.
    pub prediction: bus::PredictionMsg,
}

/// The trajectory figure: one row per coordinate, one column per run.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryFigure {
    /// The figure's title.
    pub title: String,
    /// The coordinates drawn.
    pub coordinates: Vec<Coordinate>,
    /// The columns.
    pub columns: Vec<TrajectoryColumn>,
}

/// What one panel draws, in drawn units: the real values, the predicted
/// means and the ±2σ band, by time step.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// `scale · x_t[i]`.
    pub real: Vec<(f64, f64)>,
    /// `scale · m_t[i]`.
    pub mean: Vec<(f64, f64)>,
    /// `scale · (m_t[i] − 2σ_t)`, `scale · (m_t[i] + 2σ_t)` with
    /// `σ_t = √S_t[i][i]`.
    pub band: Vec<(f64, f64, f64)>,
}

/// The numbers of the panel of `column` at `coordinate` (empty parts where
/// the state index is out of range).
pub fn panel(column: &TrajectoryColumn, c: &Coordinate) -> Panel {
    let real = column
        .real
        .iter()
        .enumerate()
        .filter_map(|(t, x)| x.get(c.state).map(|v| (t as f64, c.scale * v)))
        .collect();
    let p = &column.prediction;
    let vars = p.variances(c.state).unwrap_or_default();
    let mean: Vec<(f64, f64)> = p
        .means
        .iter()
        .enumerate()
        .filter_map(|(t, m)| m.get(c.state).map(|v| (t as f64, c.scale * v)))
        .collect();
    let band = mean
        .iter()
        .zip(&vars)
        .map(|(&(t, m), &v)| {
            let two_sigma = 2.0 * c.scale.abs() * v.max(0.0).sqrt();
            (t, m - two_sigma, m + two_sigma)
        })
        .collect();
    Panel { real, mean, band }
}

/// Writes the trajectory figure as `<dir>/<stem>.svg` and `.png`.
pub fn write_trajectories(
    figure: &TrajectoryFigure,
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>, FigureError> {
    create_dir(dir)?;
    let cols = figure.columns.len().max(1) as u32;
    let rows = figure.coordinates.len().max(1) as u32;
    let size = ((560 * cols).max(900), 340 * rows + 70);
    let mut files = Vec::new();
    let svg = dir.join(format!("{stem}.svg"));
    trajectories(SVGBackend::new(&svg, size).into_drawing_area(), figure)
        .map_err(|e| draw_err(&svg, e))?;
    let png = dir.join(format!("{stem}.png"));
    trajectories(BitMapBackend::new(&png, size).into_drawing_area(), figure)
        .map_err(|e| draw_err(&png, e))?;
    files.push(svg);
    files.push(png);
    Ok(files)
}

fn trajectories<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    figure: &TrajectoryFigure,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(e2s)?;
    let root = root
        .titled(&figure.title, ("sans-serif", 24))
        .map_err(e2s)?;
    if figure.columns.is_empty() || figure.coordinates.is_empty() {
        root.draw(&Text::new(
            "no learned episode with a prediction to draw",
            (40, 40),
            ("sans-serif", 20),
        ))
        .map_err(e2s)?;
        root.present().map_err(e2s)?;
        return Ok(());
    }
    let areas = root.split_evenly((figure.coordinates.len(), figure.columns.len()));
    let band_colour = RGBColor(0, 114, 178);
    let grey = RGBColor(110, 110, 110);
    for (r, c) in figure.coordinates.iter().enumerate() {
        for (k, column) in figure.columns.iter().enumerate() {
            let area = &areas[r * figure.columns.len() + k];
            let p = panel(column, c);
            let horizon = p.real.len().max(p.mean.len()).saturating_sub(1).max(1) as f64;
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            let values = p
                .real
                .iter()
                .map(|v| v.1)
                .chain(p.band.iter().flat_map(|b| [b.1, b.2]))
                .chain(c.target);
            for v in values.filter(|v| v.is_finite()) {
                lo = lo.min(v);
                hi = hi.max(v);
            }
            if !lo.is_finite() {
                (lo, hi) = (0.0, 1.0);
            }
            let pad = ((hi - lo) * 0.06).max(1e-9);
            // Headroom above the data for the legend (drawn in the first
            // panel, kept in every panel for one look).
            let headroom = (hi - lo).max(1e-9) * 0.5;
            let unit = if c.unit.is_empty() {
                "state units".to_string()
            } else {
                c.unit.clone()
            };
            let scaled = if (c.scale - 1.0).abs() > 0.0 {
                format!(" × {}", c.scale)
            } else {
                String::new()
            };
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!("{}: state {}", column.title, c.state),
                    ("sans-serif", 18),
                )
                .margin(10)
                .x_label_area_size(42)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0f64..horizon, (lo - pad)..(hi + headroom))
                .map_err(e2s)?;
            chart
                .configure_mesh()
                .x_desc("time step t (control steps)")
                .x_labels((horizon as usize + 1).min(16))
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_desc(format!("state {}{scaled} ({unit})", c.state))
                .axis_desc_style(("sans-serif", 16))
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(e2s)?;
            // The ±2σ band: a filled polygon and dotted edges (for grey prints).
            let mut polygon: Vec<(f64, f64)> = p.band.iter().map(|b| (b.0, b.2)).collect();
            polygon.extend(p.band.iter().rev().map(|b| (b.0, b.1)));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    polygon,
                    band_colour.mix(0.18).filled(),
                )))
                .map_err(e2s)?
                .label("predicted mean ± 2σ")
                .legend(move |(x, y)| {
                    Rectangle::new(
                        [(x - 2, y - 6), (x + 22, y + 6)],
                        band_colour.mix(0.18).filled(),
                    )
                });
            for edge in [1usize, 2] {
                chart
                    .draw_series(DashedLineSeries::new(
                        p.band
                            .iter()
                            .map(|b| (b.0, if edge == 1 { b.1 } else { b.2 }))
                            .collect::<Vec<_>>(),
                        2,
                        4,
                        band_colour.stroke_width(1),
                    ))
                    .map_err(e2s)?;
            }
            chart
                .draw_series(DashedLineSeries::new(
                    p.mean.clone(),
                    10,
                    6,
                    band_colour.stroke_width(3),
                ))
                .map_err(e2s)?
                .label("predicted mean")
                .legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(-2, 0), (8, 0)], band_colour.stroke_width(3))
                        + PathElement::new(vec![(13, 0), (22, 0)], band_colour.stroke_width(3))
                });
            if let Some(target) = c.target {
                let t = c.scale * target;
                chart
                    .draw_series(DashedLineSeries::new(
                        vec![(0.0, t), (horizon, t)],
                        3,
                        5,
                        grey.stroke_width(2),
                    ))
                    .map_err(e2s)?
                    .label("target")
                    .legend(move |(x, y)| {
                        EmptyElement::at((x, y))
                            + PathElement::new(vec![(-2, 0), (2, 0)], grey.stroke_width(2))
                            + PathElement::new(vec![(8, 0), (12, 0)], grey.stroke_width(2))
                            + PathElement::new(vec![(18, 0), (22, 0)], grey.stroke_width(2))
                    });
            }
            chart
                .draw_series(LineSeries::new(p.real.clone(), BLACK.stroke_width(2)))
                .map_err(e2s)?;
            chart
                .draw_series(p.real.iter().map(|&pt| Circle::new(pt, 4, BLACK.filled())))
                .map_err(e2s)?
                .label("real rollout")
                .legend(|(x, y)| {
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(-2, 0), (22, 0)], BLACK.stroke_width(2))
                        + Circle::new((10, 0), 4, BLACK.filled())
                });
            if r == 0 && k == 0 {
                legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
            }
        }
    }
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
        assert!(svg.contains("episode (0: random policy)"));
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

    fn experiment(name: &str) -> learner::Experiment {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../experiments")
            .join(format!("{name}.toml"));
        learner::Experiment::load(&path).unwrap()
    }

    fn column() -> TrajectoryColumn {
        TrajectoryColumn {
            title: "episode 1 (policy v1)".into(),
            real: vec![vec![10.0, 0.0], vec![40.0, 5.0], vec![85.0, 1.0]],
            prediction: bus::PredictionMsg {
                policy_version: 1,
                episode: 1,
                model: bus::ModelKind::Full,
                inducing: None,
                transitions: 15,
                predicted_j: 1.5,
                nlml: -3.0,
                means: vec![vec![10.0, 0.0], vec![35.0, 4.0], vec![88.0, 0.5]],
                covariances: vec![
                    vec![0.04, 0.0, 0.0, 1.0],
                    vec![4.0, 0.1, 0.1, 2.0],
                    vec![9.0, 0.0, 0.0, 1.0],
                ],
            },
        }
    }

    #[test]
    fn the_controlled_quantity_is_what_success_compares() {
        // Valve: the angle (state 0) in degrees, target 90°.
        let valve = controlled_coordinates(&experiment("valve"));
        assert_eq!(
            valve,
            [Coordinate {
                state: 0,
                target: Some(90.0),
                scale: 1.0,
                unit: "°".into()
            }]
        );
        // Robotino: the TCP's x, y, z (states 3, 4, 5), drawn in cm.
        let robotino = controlled_coordinates(&experiment("robotino-mug"));
        let states: Vec<usize> = robotino.iter().map(|c| c.state).collect();
        assert_eq!(states, [3, 4, 5]);
        assert!(robotino.iter().all(|c| c.scale == 100.0 && c.unit == "cm"));
        assert_eq!(robotino[0].target, Some(0.640));
        // Without [task.success]: the costed states, in their own units.
        let mut exp = experiment("valve");
        exp.task.success = None;
        let costed = controlled_coordinates(&exp);
        assert_eq!(costed.len(), 1);
        assert_eq!((costed[0].state, costed[0].target), (0, Some(90.0)));
        assert!(costed[0].unit.is_empty());
    }

    #[test]
    fn a_panel_is_the_mean_plus_minus_two_sigma() {
        let c = Coordinate {
            state: 0,
            target: Some(90.0),
            scale: 1.0,
            unit: "°".into(),
        };
        let p = panel(&column(), &c);
        assert_eq!(p.real, [(0.0, 10.0), (1.0, 40.0), (2.0, 85.0)]);
        assert_eq!(p.mean, [(0.0, 10.0), (1.0, 35.0), (2.0, 88.0)]);
        // σ = √S[0][0]: 0.2, 2, 3.
        assert_eq!(p.band[1], (1.0, 31.0, 39.0));
        assert_eq!(p.band[2], (2.0, 82.0, 94.0));
        assert!((p.band[0].1 - 9.6).abs() < 1e-12 && (p.band[0].2 - 10.4).abs() < 1e-12);
        // Scaled (metres drawn in cm): the band scales with the values.
        let cm = Coordinate {
            state: 1,
            target: None,
            scale: 100.0,
            unit: "cm".into(),
        };
        let p = panel(&column(), &cm);
        assert_eq!(p.mean[1], (1.0, 400.0));
        let half = 2.0 * 100.0 * 2f64.sqrt();
        assert!((p.band[1].2 - (400.0 + half)).abs() < 1e-9);
        // A state the column does not have: nothing.
        let none = panel(&column(), &Coordinate { state: 7, ..cm });
        assert!(none.real.is_empty() && none.mean.is_empty() && none.band.is_empty());
    }

    #[test]
    fn the_trajectory_figure_renders() {
        // LAB_STUDY_FIGURES=<dir> keeps it for looking at it.
        let tmp = tempfile::tempdir().unwrap();
        let dir = std::env::var_os("LAB_STUDY_FIGURES")
            .map(PathBuf::from)
            .unwrap_or_else(|| tmp.path().join("figures"));
        let mut other = column();
        other.title = "zero: seed 2, episode 1 (policy v1)".into();
        let figure = TrajectoryFigure {
            title: "valve: real rollout against the predicted state distribution".into(),
            coordinates: controlled_coordinates(&experiment("valve")),
            columns: vec![column(), other],
        };
        let files = write_trajectories(&figure, &dir, PREDICTED_TRAJECTORY).unwrap();
        assert_eq!(files.len(), 2);
        for f in &files {
            assert!(
                std::fs::metadata(f).unwrap().len() > 1000,
                "{}",
                f.display()
            );
        }
        let svg = std::fs::read_to_string(dir.join(format!("{PREDICTED_TRAJECTORY}.svg"))).unwrap();
        for text in [
            "predicted mean ± 2σ",
            "real rollout",
            "target",
            "time step t",
            "state 0 (°)",
            "zero: seed 2",
        ] {
            assert!(svg.contains(text), "no {text:?} in the SVG");
        }
        // Nothing to draw still draws (and says so).
        let empty = TrajectoryFigure {
            columns: Vec::new(),
            ..figure
        };
        write_trajectories(&empty, tmp.path(), "empty").unwrap();
        let svg = std::fs::read_to_string(tmp.path().join("empty.svg")).unwrap();
        assert!(svg.contains("no learned episode"));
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
