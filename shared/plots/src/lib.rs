//! PNG charts: a few stacked panels of lines, markers and shaded intervals.
//!
//! Text is drawn with DejaVu Sans from Debian's `fonts-dejavu-core` (the
//! set-up script installs it), loaded once at run time, so no system font
//! machinery (fontconfig, freetype) is linked.
#![deny(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

/// Where the font is looked for.
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// Why a chart could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The font file is missing or unreadable.
    #[error("cannot read the chart font {path}: {reason} (install Debian's fonts-dejavu-core)")]
    Font {
        /// The font path.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// Drawing or encoding failed.
    #[error("cannot draw {path}: {reason}")]
    Draw {
        /// The PNG being written.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A panel has no finite data to scale its axes by.
    #[error("chart {path}: panel '{panel}' has no finite data")]
    Empty {
        /// The PNG being written.
        path: PathBuf,
        /// The panel title.
        panel: String,
    },
}

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// A polyline.
    Line,
    /// Small filled squares (fixes, events).
    Squares,
}

/// One series of a panel.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// `(x, y)` points; non-finite ones are skipped.
    pub points: Vec<(f64, f64)>,
    /// Colour as RGB.
    pub color: (u8, u8, u8),
    /// Line or markers.
    pub style: Style,
}

/// One panel: axes, series, and x intervals to shade (observation areas).
#[derive(Clone, Debug, Default)]
pub struct Panel {
    /// Title above the panel.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// The series.
    pub series: Vec<Series>,
    /// X intervals drawn as a light background band.
    pub bands: Vec<(f64, f64)>,
}

fn register_font() -> Result<(), PlotError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let bytes = std::fs::read(FONT_PATH).map_err(|e| e.to_string())?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| "not a TrueType font".to_string())
    })
    .clone()
    .map_err(|reason| PlotError::Font {
        path: PathBuf::from(FONT_PATH),
        reason,
    })
}

fn bounds(panel: &Panel) -> Option<((f64, f64), (f64, f64))> {
    let finite = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in finite {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return None;
    }
    let pad = |lo: f64, hi: f64| {
        let span = (hi - lo).abs().max(1e-9);
        (lo - 0.05 * span, hi + 0.05 * span)
    };
    Some((pad(x0, x1), pad(y0, y1)))
}

/// Writes `panels` stacked vertically into a `width` x (`panel_height` x n) PNG.
pub fn write_png(
    path: &Path,
    panels: &[Panel],
    width: u32,
    panel_height: u32,
) -> Result<(), PlotError> {
    register_font()?;
    let draw_err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let height = panel_height * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(&e))?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let ((x0, x1), (y0, y1)) = bounds(panel).ok_or_else(|| PlotError::Empty {
            path: path.to_path_buf(),
            panel: panel.title.clone(),
        })?;
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| draw_err(&e))?;
        chart
            .configure_mesh()
            .x_desc(&panel.x_label)
            .y_desc(&panel.y_label)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| draw_err(&e))?;
        for &(a, b) in &panel.bands {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(a.max(x0), y0), (b.min(x1), y1)],
                    RGBColor(225, 235, 250).filled(),
                )))
                .map_err(|e| draw_err(&e))?;
        }
        for s in &panel.series {
            let color = RGBColor(s.color.0, s.color.1, s.color.2);
            let points: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            let drawn = match s.style {
                Style::Line => chart.draw_series(LineSeries::new(points, color.stroke_width(2))),
                Style::Squares => chart.draw_series(points.into_iter().map(|p| {
                    EmptyElement::at(p) + Rectangle::new([(-2, -2), (2, 2)], color.filled())
                })),
            }
            .map_err(|e| draw_err(&e))?;
            let legend_color = color;
            drawn.label(&s.label).legend(move |(x, y)| {
                Rectangle::new([(x, y - 4), (x + 14, y + 4)], legend_color.filled())
            });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| draw_err(&e))?;
    }
    root.present().map_err(|e| draw_err(&e))?;
    Ok(())
}

/// Writes an 8-bit gray image (`width * height` bytes, row-major) as PNG.
pub fn write_gray_png(path: &Path, width: u32, height: u32, data: &[u8]) -> Result<(), PlotError> {
    image::save_buffer(path, data, width, height, image::ColorType::L8).map_err(|e| {
        PlotError::Draw {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    })
}

/// Gray images of equal height placed left to right with a white gap of `gap` px.
pub fn side_by_side(images: &[(u32, u32, &[u8])], gap: u32) -> (u32, u32, Vec<u8>) {
    let height = images.iter().map(|i| i.1).max().unwrap_or(0);
    let width =
        images.iter().map(|i| i.0).sum::<u32>() + gap * images.len().saturating_sub(1) as u32;
    let mut out = vec![255u8; (width * height) as usize];
    let mut x0 = 0;
    for &(w, h, data) in images {
        for r in 0..h {
            let src = &data[(r * w) as usize..((r + 1) * w) as usize];
            let dst = (r * width + x0) as usize;
            out[dst..dst + w as usize].copy_from_slice(src);
        }
        x0 += w + gap;
    }
    (width, height, out)
}
