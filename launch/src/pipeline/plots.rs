//! The run's PNG plots beside `report.json` (docs/design.md): x, y, z
//! tracking against the reference with the fixes marked, the position error
//! with the filter's 3-sigma band, sqrt(Pxx+Pyy+Pzz) over time, and the
//! per-stage latency distributions. One function per plot; the time plots
//! shade the stretches flown over an observation area.

use std::path::Path;

use anyhow::Result;
use hdrhistogram::Histogram;
use lodestar_messages::FixStatus;
use lodestar_plots::{write_png, Panel, Series, Style};
use lodestar_stage::PipelineConfig;
use nalgebra::Vector3;

use super::evaluator::{TickRecord, Trace};
use super::report::merge;
use super::supervisor::STAGES;

const BLUE: (u8, u8, u8) = (40, 90, 200);
const BLACK: (u8, u8, u8) = (20, 20, 20);
const RED: (u8, u8, u8) = (210, 40, 40);
const GREEN: (u8, u8, u8) = (40, 150, 60);
const STAGE_COLORS: [(u8, u8, u8); 6] = [
    (40, 90, 200),
    (230, 140, 20),
    (40, 150, 60),
    (210, 40, 40),
    (120, 60, 170),
    (20, 20, 20),
];

const AXES: [&str; 3] = ["x", "y", "z"];

/// The trace's ticks with their time, s.
type Rows<'t> = [(f64, &'t TickRecord)];

/// Time spans (start, end), s, flown over an observation area.
type Bands = [(f64, f64)];

/// Writes `tracking.png`, `error.png`, `sigma.png` and `latency.png` into `dir`.
pub fn write_all(config: &PipelineConfig, trace: &Trace, dir: &Path) -> Result<()> {
    let rows: Vec<(f64, &TickRecord)> = trace
        .ticks
        .iter()
        .map(|(k, r)| (*k as f64 * config.dt, r))
        .collect();
    let bands = observed_spans(config, &rows);
    tracking(&rows, &bands, dir)?;
    error(&rows, &bands, dir)?;
    sigma(&rows, &bands, dir)?;
    latency(config, dir)
}

fn line(label: &str, points: Vec<(f64, f64)>, color: (u8, u8, u8)) -> Series {
    Series {
        label: label.into(),
        points,
        color,
        style: Style::Line,
    }
}

/// The spans of time the true position is inside one of the scenario's areas.
fn observed_spans(config: &PipelineConfig, rows: &Rows) -> Vec<(f64, f64)> {
    let inside = |t: &[f64; 6]| {
        config
            .areas
            .iter()
            .any(|a| t[0] >= a[0] && t[0] <= a[2] && t[1] >= a[1] && t[1] <= a[3])
    };
    let mut bands = Vec::new();
    let mut open: Option<f64> = None;
    for (t, r) in rows {
        let seen = r.truth.as_ref().is_some_and(inside);
        match (seen, open) {
            (true, None) => open = Some(*t),
            (false, Some(s)) => {
                bands.push((s, *t));
                open = None;
            }
            _ => {}
        }
    }
    if let (Some(s), Some((t, _))) = (open, rows.last()) {
        bands.push((s, *t));
    }
    bands
}

/// `tracking.png`: per axis the reference, the true and the estimated
/// position, and the accepted fixes.
fn tracking(rows: &Rows, bands: &Bands, dir: &Path) -> Result<()> {
    let panels: Vec<Panel> = (0..3)
        .map(|a| Panel {
            title: format!("{} tracking (fixes in red)", AXES[a]),
            x_label: "t, s".into(),
            y_label: format!("{}, m", AXES[a]),
            series: vec![
                line(
                    "reference",
                    rows.iter()
                        .filter_map(|(t, r)| r.reference.map(|p| (*t, p[a])))
                        .collect(),
                    BLUE,
                ),
                line(
                    "true",
                    rows.iter()
                        .filter_map(|(t, r)| r.truth.map(|p| (*t, p[a])))
                        .collect(),
                    BLACK,
                ),
                line(
                    "estimate",
                    rows.iter()
                        .filter_map(|(t, r)| r.estimate.map(|(x, _)| (*t, x[a])))
                        .collect(),
                    GREEN,
                ),
                Series {
                    label: "fix".into(),
                    points: rows
                        .iter()
                        .filter_map(|(t, r)| {
                            r.fix
                                .filter(|(s, _)| *s == FixStatus::Ok as u32)
                                .map(|(_, c)| (*t, c[a]))
                        })
                        .collect(),
                    color: RED,
                    style: Style::Squares,
                },
            ],
            bands: bands.to_vec(),
        })
        .collect();
    write_png(&dir.join("tracking.png"), &panels, 1200, 300)?;
    Ok(())
}

/// `error.png`: per axis the PKF's position error and its 3-sigma band.
fn error(rows: &Rows, bands: &Bands, dir: &Path) -> Result<()> {
    let panels: Vec<Panel> = (0..3)
        .map(|a| {
            let mut err = Vec::new();
            let mut hi = Vec::new();
            let mut lo = Vec::new();
            for (t, r) in rows {
                if let (Some(truth), Some((x, p))) = (r.truth, r.estimate) {
                    err.push((*t, x[a] - truth[a]));
                    let s = 3.0 * p[a][a].max(0.0).sqrt();
                    hi.push((*t, s));
                    lo.push((*t, -s));
                }
            }
            Panel {
                title: format!("{} error of the PKF and its 3-sigma band", AXES[a]),
                x_label: "t, s".into(),
                y_label: "m".into(),
                series: vec![
                    line("error", err, BLACK),
                    line("+3 sigma", hi, RED),
                    line("-3 sigma", lo, RED),
                ],
                bands: bands.to_vec(),
            }
        })
        .collect();
    write_png(&dir.join("error.png"), &panels, 1200, 300)?;
    Ok(())
}

/// `sigma.png`: sqrt(Pxx + Pyy + Pzz) beside the norm of the position error.
fn sigma(rows: &Rows, bands: &Bands, dir: &Path) -> Result<()> {
    let panel = Panel {
        title: "sqrt(Pxx + Pyy + Pzz) and the position error".into(),
        x_label: "t, s".into(),
        y_label: "m".into(),
        series: vec![
            line(
                "sqrt(trace P)",
                rows.iter()
                    .filter_map(|(t, r)| {
                        r.estimate
                            .map(|(_, p)| (*t, (p[0][0] + p[1][1] + p[2][2]).max(0.0).sqrt()))
                    })
                    .collect(),
                BLUE,
            ),
            line(
                "|error|",
                rows.iter()
                    .filter_map(|(t, r)| match (r.truth, r.estimate) {
                        (Some(tr), Some((x, _))) => Some((
                            *t,
                            (Vector3::new(x[0], x[1], x[2]) - Vector3::new(tr[0], tr[1], tr[2]))
                                .norm(),
                        )),
                        _ => None,
                    })
                    .collect(),
                BLACK,
            ),
        ],
        bands: bands.to_vec(),
    };
    write_png(&dir.join("sigma.png"), &[panel], 1200, 360)?;
    Ok(())
}

/// `latency.png`: the quantile function of each stage's service time, and
/// of the end-to-end latency, from the stages' histogram files.
fn latency(config: &PipelineConfig, dir: &Path) -> Result<()> {
    let merged = merge(&config.stages_dir())?;
    let quantiles: Vec<f64> = (0..=200)
        .map(|i| 1.0 - 10f64.powf(-3.0 * i as f64 / 200.0))
        .collect();
    let curve = |h: &Histogram<u64>| -> Vec<(f64, f64)> {
        quantiles
            .iter()
            .map(|q| {
                (
                    -(1.0 - q).max(1e-3).log10(),
                    h.value_at_quantile(*q) as f64 / 1e6,
                )
            })
            .collect()
    };
    let mut series = Vec::new();
    for (i, name) in STAGES.iter().enumerate() {
        if let Some(m) = merged.get(*name) {
            if !m.service.is_empty() {
                series.push(line(
                    &format!("{name} service"),
                    curve(&m.service),
                    STAGE_COLORS[i],
                ));
            }
        }
    }
    if let Some(m) = merged.get("control") {
        if !m.since_capture.is_empty() {
            series.push(line("end to end", curve(&m.since_capture), STAGE_COLORS[5]));
        }
    }
    let panel = Panel {
        title: "latency quantiles (x: 0 = p0, 1 = p90, 2 = p99, 3 = p99.9)".into(),
        x_label: "-log10(1 - q)".into(),
        y_label: "ms".into(),
        series,
        bands: Vec::new(),
    };
    write_png(&dir.join("latency.png"), &[panel], 1200, 420)?;
    Ok(())
}
