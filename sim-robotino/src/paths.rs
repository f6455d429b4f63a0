//! Path plots for people: where the TCP and the base went in an episode.
//!
//! [`plot_episode_paths`] draws one figure with two panels, the top view
//! (world x–y) and the side view (world x–z), each with the TCP path (blue,
//! a dot per step) and the base path (grey; on the floor, z = 0, in the side
//! view), the start of both (green), the TCP's last position (black) and the
//! goal (red cross). Both axes of a panel span the same length, so distances
//! read the same in every direction. It writes `<name>.svg` and `<name>.png`.

use crate::robotino::STATE_DIM;
use crate::state_index::{X, X_B, Y, Y_B, Z};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Pixel size of the whole figure (both panels).
pub const FIGURE_SIZE: (u32, u32) = (1200, 560);

/// The files one call wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PathPlots {
    /// `<out_dir>/<name>.svg`.
    pub svg: PathBuf,
    /// `<out_dir>/<name>.png`.
    pub png: PathBuf,
}

/// Why a path plot was not written.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PathPlotError {
    /// No states to draw.
    #[error("no states to plot")]
    Empty,
    /// A state without the 9 entries of the Robotino's.
    #[error("state {index} has {got} entries, the Robotino's have 9")]
    Dimension {
        /// Index of the state in its rollout.
        index: usize,
        /// Its length.
        got: usize,
    },
    /// A state or the goal has a non-finite entry.
    #[error("{what} is not finite")]
    NonFinite {
        /// Which value, e.g. `state 3` or `goal`.
        what: String,
    },
    /// The output folder could not be created.
    #[error("creating {path}: {source}")]
    Io {
        /// The folder.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// Drawing or writing a file failed.
    #[error("drawing {path}: {message}")]
    Draw {
        /// The file.
        path: PathBuf,
        /// The backend's message.
        message: String,
    },
}

/// What `sim-robotino plot` does: the path plot of every rollout,
/// `rollouts[i]` as `<out_dir>/episode-<first_index + i>.svg` and `.png`,
/// aimed at `config`'s goal.
pub fn plot_rollouts(
    config: &crate::RobotinoConfig,
    rollouts: &[plant_spec::PlotRollout],
    out_dir: &Path,
    first_index: u32,
) -> Result<Vec<PathPlots>, PathPlotError> {
    let mut written = Vec::with_capacity(rollouts.len());
    for (i, r) in rollouts.iter().enumerate() {
        let states = r
            .states
            .iter()
            .enumerate()
            .map(|(index, s)| {
                <[f64; STATE_DIM]>::try_from(s.as_slice()).map_err(|_| PathPlotError::Dimension {
                    index,
                    got: s.len(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let index = u64::from(first_index) + i as u64;
        let name = format!("episode-{index}");
        written.push(plot_episode_paths(
            &states,
            &config.goal().tcp_pose,
            out_dir,
            &name,
        )?);
    }
    Ok(written)
}

/// One panel's data: the TCP and base paths and the goal, projected.
struct Panel<'a> {
    title: &'a str,
    x_desc: &'a str,
    y_desc: &'a str,
    tcp: Vec<(f64, f64)>,
    base: Vec<(f64, f64)>,
    goal: (f64, f64),
    base_label: &'a str,
}

/// Plots the TCP and base paths of one episode, `states` the 9-D
/// observations (or true states) `x_0 … x_H`, `goal_tcp` the TCP goal pose
/// `(x, y, z, roll, pitch, yaw)` (only the position is drawn). Writes
/// `<out_dir>/<name>.svg` and `<out_dir>/<name>.png`, creating `out_dir` if
/// needed.
pub fn plot_episode_paths(
    states: &[[f64; STATE_DIM]],
    goal_tcp: &[f64; 6],
    out_dir: &Path,
    name: &str,
) -> Result<PathPlots, PathPlotError> {
    if states.is_empty() {
        return Err(PathPlotError::Empty);
    }
    if let Some(t) = states.iter().position(|s| s.iter().any(|v| !v.is_finite())) {
        return Err(PathPlotError::NonFinite {
            what: format!("state {t}"),
        });
    }
    if goal_tcp[..3].iter().any(|v| !v.is_finite()) {
        return Err(PathPlotError::NonFinite {
            what: "goal".into(),
        });
    }
    std::fs::create_dir_all(out_dir).map_err(|source| PathPlotError::Io {
        path: out_dir.to_owned(),
        source,
    })?;
    let title = format!("{name}: TCP and base paths ({} steps)", states.len() - 1);
    let top = Panel {
        title: "top view",
        x_desc: "world x (m)",
        y_desc: "world y (m)",
        tcp: states.iter().map(|s| (s[X], s[Y])).collect(),
        base: states.iter().map(|s| (s[X_B], s[Y_B])).collect(),
        goal: (goal_tcp[0], goal_tcp[1]),
        base_label: "base centre",
    };
    let side = Panel {
        title: "side view",
        x_desc: "world x (m)",
        y_desc: "world z (m)",
        tcp: states.iter().map(|s| (s[X], s[Z])).collect(),
        base: states.iter().map(|s| (s[X_B], 0.0)).collect(),
        goal: (goal_tcp[0], goal_tcp[2]),
        base_label: "base centre (floor, z = 0)",
    };
    let svg = out_dir.join(format!("{name}.svg"));
    draw(
        SVGBackend::new(&svg, FIGURE_SIZE).into_drawing_area(),
        &title,
        &top,
        &side,
    )
    .map_err(|message| PathPlotError::Draw {
        path: svg.clone(),
        message,
    })?;
    let png = out_dir.join(format!("{name}.png"));
    draw(
        BitMapBackend::new(&png, FIGURE_SIZE).into_drawing_area(),
        &title,
        &top,
        &side,
    )
    .map_err(|message| PathPlotError::Draw {
        path: png.clone(),
        message,
    })?;
    Ok(PathPlots { svg, png })
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    top: &Panel<'_>,
    side: &Panel<'_>,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Display| e.to_string();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|e| err(&e))?;
    let (left, right) = root.split_horizontally(FIGURE_SIZE.0 / 2);
    draw_panel(&left, top, false)?;
    draw_panel(&right, side, true)?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// `(lo, hi)` of both axes: the data and goal with a margin, both axes the
/// same span (at least 0.2 m). With `floor`, the vertical axis starts at or
/// below z = 0.
fn ranges(panel: &Panel<'_>, floor: bool) -> ((f64, f64), (f64, f64)) {
    let points = panel
        .tcp
        .iter()
        .chain(&panel.base)
        .chain(std::iter::once(&panel.goal));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in points {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if floor {
        y0 = y0.min(0.0);
    }
    let span = ((x1 - x0).max(y1 - y0) * 1.15).max(0.2);
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let mut y_lo = cy - 0.5 * span;
    if floor && y_lo > -0.05 * span {
        // Keep the floor line just inside the panel.
        y_lo = -0.05 * span;
    }
    ((cx - 0.5 * span, cx + 0.5 * span), (y_lo, y_lo + span))
}

/// A tick label in metres, without a "-0.00".
fn tick(v: &f64) -> String {
    let v = if v.abs() < 0.005 { 0.0 } else { *v };
    format!("{v:.2}")
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel<'_>,
    floor: bool,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let ((x0, x1), (y0, y1)) = ranges(panel, floor);
    let mut chart = ChartBuilder::on(area)
        .caption(panel.title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(65)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(panel.x_desc)
        .y_desc(panel.y_desc)
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    if floor {
        chart
            .draw_series(LineSeries::new(
                [(x0, 0.0), (x1, 0.0)],
                RGBColor(120, 80, 40).stroke_width(1),
            ))
            .map_err(|e| err(&e))?
            .label("floor")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(120, 80, 40)));
    }
    let grey = RGBColor(130, 130, 130);
    chart
        .draw_series(LineSeries::new(
            panel.base.iter().copied(),
            grey.stroke_width(3),
        ))
        .map_err(|e| err(&e))?
        .label(panel.base_label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], grey.stroke_width(3)));
    chart
        .draw_series(LineSeries::new(
            panel.tcp.iter().copied(),
            BLUE.stroke_width(2),
        ))
        .map_err(|e| err(&e))?
        .label("TCP")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(panel.tcp.iter().map(|&p| Circle::new(p, 2, BLUE.filled())))
        .map_err(|e| err(&e))?;
    let green = RGBColor(0, 150, 0);
    let starts = [panel.tcp.first(), panel.base.first()];
    chart
        .draw_series(
            starts
                .into_iter()
                .flatten()
                .map(|&p| Circle::new(p, 7, green.filled())),
        )
        .map_err(|e| err(&e))?
        .label("start")
        .legend(move |(x, y)| Circle::new((x + 10, y), 6, green.filled()));
    if let Some(&end) = panel.tcp.last() {
        chart
            .draw_series(std::iter::once(TriangleMarker::new(end, 8, BLACK.filled())))
            .map_err(|e| err(&e))?
            .label("TCP at the end")
            .legend(|(x, y)| TriangleMarker::new((x + 10, y), 6, BLACK.filled()));
    }
    chart
        .draw_series(std::iter::once(Cross::new(
            panel.goal,
            10,
            RED.stroke_width(3),
        )))
        .map_err(|e| err(&e))?
        .label("goal (TCP)")
        .legend(|(x, y)| Cross::new((x + 10, y), 6, RED.stroke_width(3)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // test code: panics are the assertions
    use super::*;
    use crate::{Robotino, RobotinoConfig, Target};
    use rand::{Rng, SeedableRng};

    fn random_episode(steps: usize, seed: u64) -> Vec<[f64; STATE_DIM]> {
        let mut robot = Robotino::new(RobotinoConfig::default(), seed).unwrap();
        let bounds = robot.action_bounds();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut states = vec![robot.reset(seed).unwrap()];
        for _ in 0..steps {
            let u: Vec<f64> = bounds
                .iter()
                .map(|&(lo, hi)| rng.gen_range(lo..=hi))
                .collect();
            states.push(robot.step(&u).unwrap().observation);
        }
        states
    }

    #[test]
    fn renders_an_svg_and_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let states = random_episode(30, 3);
        let out = plot_episode_paths(
            &states,
            &Target::mug().tcp_pose,
            &dir.path().join("plots"),
            "episode-000",
        )
        .unwrap();
        assert_eq!(out.svg, dir.path().join("plots/episode-000.svg"));
        let svg = std::fs::read_to_string(&out.svg).unwrap();
        assert!(svg.len() > 5_000, "{} bytes", svg.len());
        for label in ["world x (m)", "world y (m)", "world z (m)", "goal (TCP)"] {
            assert!(svg.contains(label), "{label} missing");
        }
        let png = std::fs::read(&out.png).unwrap();
        assert!(png.len() > 10_000, "{} bytes", png.len());
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn refuses_empty_and_non_finite_input() {
        let dir = tempfile::tempdir().unwrap();
        let goal = Target::mug().tcp_pose;
        assert!(matches!(
            plot_episode_paths(&[], &goal, dir.path(), "e"),
            Err(PathPlotError::Empty)
        ));
        let mut states = random_episode(2, 1);
        states[1][X] = f64::NAN;
        let err = plot_episode_paths(&states, &goal, dir.path(), "e").unwrap_err();
        assert!(err.to_string().contains("state 1"), "{err}");
    }

    /// Renders `target/robotino-paths/random-episode.png` for a person to
    /// look at: `cargo test -p sim-robotino -- --ignored render_for_review`.
    #[test]
    #[ignore = "writes into target/ for manual review"]
    fn render_for_review() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/robotino-paths");
        let out = plot_episode_paths(
            &random_episode(30, 11),
            &Target::mug().tcp_pose,
            &dir,
            "random-episode",
        )
        .unwrap();
        println!("{}", out.png.display());
    }
}
