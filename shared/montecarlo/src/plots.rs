//! The PNG plots of a Monte Carlo call: run 0's tracking per axis with the
//! fixes marked (the paper's fig. 7-9), its position error against the PKF's
//! 3-sigma band, and `sqrt(Pxx + Pyy + Pzz)` over time averaged over the runs
//! (fig. 10). Observation areas are shaded.

use std::path::{Path, PathBuf};

use lodestar_plots::{write_png, Panel, PlotError, Series, Style};

use crate::simulate::{MonteCarloReport, FILTER_NAMES};

const BLUE: (u8, u8, u8) = (40, 90, 200);
const BLACK: (u8, u8, u8) = (20, 20, 20);
const RED: (u8, u8, u8) = (210, 40, 40);
const COLORS: [(u8, u8, u8); 4] = [(210, 40, 40), (230, 140, 20), (40, 150, 60), (120, 60, 170)];

/// Intervals of consecutive `true` values, in the units of `t`.
fn bands(t: &[f64], flags: &[bool]) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut start = None;
    for (k, &f) in flags.iter().enumerate() {
        match (f, start) {
            (true, None) => start = Some(t[k]),
            (false, Some(s)) => {
                out.push((s, t[k]));
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(s), Some(&last)) = (start, t.last()) {
        out.push((s, last));
    }
    out
}

/// Writes `tracking.png`, `error.png` and `sigma.png` into `dir`; returns their paths.
pub fn write_plots(report: &MonteCarloReport, dir: &Path) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|e| PlotError::Draw {
        path: dir.to_path_buf(),
        reason: e.to_string(),
    })?;
    let tr = &report.trace;
    let observed_bands = bands(&tr.t, &tr.observed);
    let axis_names = ["x", "y", "z"];
    let tracking: Vec<Panel> = (0..3)
        .map(|a| Panel {
            title: format!("{} tracking, run 0 (fixes in red)", axis_names[a]),
            x_label: "t, s".into(),
            y_label: format!("{}, m", axis_names[a]),
            series: vec![
                Series {
                    label: "reference".into(),
                    points: tr
                        .t
                        .iter()
                        .zip(&tr.reference)
                        .map(|(t, p)| (*t, p[a]))
                        .collect(),
                    color: BLUE,
                    style: Style::Line,
                },
                Series {
                    label: "true path".into(),
                    points: tr
                        .t
                        .iter()
                        .zip(&tr.truth)
                        .map(|(t, p)| (*t, p[a]))
                        .collect(),
                    color: BLACK,
                    style: Style::Line,
                },
                Series {
                    label: "fix".into(),
                    points: tr
                        .t
                        .iter()
                        .zip(&tr.truth)
                        .zip(&tr.observed)
                        .filter(|(_, &o)| o)
                        .step_by(5)
                        .map(|((t, p), _)| (*t, p[a]))
                        .collect(),
                    color: RED,
                    style: Style::Squares,
                },
            ],
            bands: observed_bands.clone(),
        })
        .collect();
    let pkf = &tr.estimates[0];
    let error: Vec<Panel> = (0..3)
        .map(|a| Panel {
            title: format!("PKF {} error with its 3-sigma band, run 0", axis_names[a]),
            x_label: "t, s".into(),
            y_label: "m".into(),
            series: vec![
                Series {
                    label: "error".into(),
                    points: tr
                        .t
                        .iter()
                        .zip(pkf)
                        .zip(&tr.truth)
                        .map(|((t, e), p)| (*t, e.x[a] - p[a]))
                        .collect(),
                    color: BLACK,
                    style: Style::Line,
                },
                Series {
                    label: "+3 sigma".into(),
                    points: tr
                        .t
                        .iter()
                        .zip(pkf)
                        .map(|(t, e)| (*t, 3.0 * e.p[(a, a)].sqrt()))
                        .collect(),
                    color: RED,
                    style: Style::Line,
                },
                Series {
                    label: "-3 sigma".into(),
                    points: tr
                        .t
                        .iter()
                        .zip(pkf)
                        .map(|(t, e)| (*t, -3.0 * e.p[(a, a)].sqrt()))
                        .collect(),
                    color: RED,
                    style: Style::Line,
                },
            ],
            bands: observed_bands.clone(),
        })
        .collect();
    let sigma = Panel {
        title: format!(
            "sqrt(Pxx+Pyy+Pzz), mean over {} runs (solid) and mean error norm (PKF, black)",
            report.runs
        ),
        x_label: "t, s".into(),
        y_label: "m".into(),
        series: report
            .filters
            .iter()
            .zip(COLORS)
            .map(|((name, stats), color)| Series {
                label: format!("{name} sigma"),
                points: tr
                    .t
                    .iter()
                    .zip(&stats.sigma_profile)
                    .map(|(t, s)| (*t, *s))
                    .collect(),
                color,
                style: Style::Line,
            })
            .chain(std::iter::once(Series {
                label: format!("{} |error|", FILTER_NAMES[0]),
                points: tr
                    .t
                    .iter()
                    .zip(&report.filters[0].1.error_profile)
                    .map(|(t, s)| (*t, *s))
                    .collect(),
                color: BLACK,
                style: Style::Line,
            }))
            .collect(),
        bands: bands(&tr.t, &report.reference_observed),
    };
    let paths = [
        dir.join("tracking.png"),
        dir.join("error.png"),
        dir.join("sigma.png"),
    ];
    write_png(&paths[0], &tracking, 1200, 330)?;
    write_png(&paths[1], &error, 1200, 330)?;
    write_png(&paths[2], &[sigma], 1200, 450)?;
    Ok(paths.to_vec())
}
