//! Figures for people (issue 19): line charts (trajectories top-down and side, training curves,
//! KITTI drift against segment length and speed — docs/protocols.md §7) and a path coloured by
//! per-frame error with a colour bar. Each figure renders to PNG bytes or an SVG string in memory,
//! so the CLI writes it as a file (through `write_atomic`) and `html` inlines it.
//!
//! - `lines`: `LineChart` (any number of series, optional equal axes and log-scale y) and the
//!   trajectory views.
//! - `error_path`: `ErrorPath`, the top-down path coloured by ATE.
//! - `drift`: the devkit's figures from `vo_metrics::kitti` segment data.
//! - `pose_set`: every figure of one evaluated trajectory, and its saved trajectories.

pub mod drift;
pub mod error_path;
pub mod lines;
pub mod pose_set;

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

pub use drift::{drift_figures, DriftFigures, DriftInput};
pub use error_path::ErrorPath;
pub use lines::{side_view, topdown_view, LineChart, Series};
pub use pose_set::{Figure, PoseFigures, PoseSet};

/// Why a figure could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The figure has no finite point to draw.
    #[error("{title}: nothing to plot (no finite points)")]
    Empty {
        /// The figure's title.
        title: String,
    },
    /// plotters failed while drawing (its message, not its Debug form).
    #[error("drawing '{title}': {message}")]
    Draw {
        /// The figure's title.
        title: String,
        /// plotters' Display message.
        message: String,
    },
    /// The output file's extension is neither .png nor .svg.
    #[error("{}: plot file must end in .png or .svg", path.display())]
    Extension {
        /// The file.
        path: PathBuf,
    },
    /// A figure could not be drawn for this output file.
    #[error("{}: {source}", path.display())]
    ForFile {
        /// The output file.
        path: PathBuf,
        /// What failed.
        source: Box<PlotError>,
    },
    /// Writing the file failed.
    #[error(transparent)]
    Write(#[from] vo_geometry::io::AtomicWriteError),
    /// The output folder could not be created.
    #[error("cannot create folder {}: {source}", path.display())]
    CreateDir {
        /// The folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Result alias of the plots.
pub type Result<T> = std::result::Result<T, PlotError>;

/// An image format a figure renders to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// PNG bytes.
    Png,
    /// SVG text.
    Svg,
}

impl Format {
    /// The format a file name asks for (.png or .svg, any case).
    pub fn of_path(path: &Path) -> Result<Format> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            _ => Err(PlotError::Extension {
                path: path.to_path_buf(),
            }),
        }
    }
}

/// Colours of the recurring series, so every figure reads the same way.
pub mod colors {
    use plotters::style::RGBColor;
    /// Ground truth.
    pub const GT: RGBColor = RGBColor(20, 20, 20);
    /// The model.
    pub const MODEL: RGBColor = RGBColor(214, 39, 40);
    /// The constant-velocity baseline.
    pub const BASELINE: RGBColor = RGBColor(31, 119, 180);
    /// A cycle for other series (loss terms).
    pub const CYCLE: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
}

static FONT: Once = Once::new();

/// plotters draws no text without a registered font; DejaVu ships inside a crate, so no system
/// font is needed.
pub(crate) fn register_font() {
    FONT.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

/// A plotters error as its readable Display message.
pub(crate) fn draw_err<E: std::fmt::Display>(title: &str) -> impl Fn(E) -> PlotError + '_ {
    move |e| PlotError::Draw {
        title: title.to_string(),
        message: e.to_string(),
    }
}

/// Renders with `draw` onto a `size` canvas of `format`: PNG bytes or SVG text bytes.
pub(crate) fn render_with(
    format: Format,
    size: (u32, u32),
    title: &str,
    draw_png: impl FnOnce(DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<()>,
    draw_svg: impl FnOnce(DrawingArea<SVGBackend, plotters::coord::Shift>) -> Result<()>,
) -> Result<Vec<u8>> {
    register_font();
    match format {
        Format::Png => {
            let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
            draw_png(BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area())?;
            encode_png(rgb, size).map_err(draw_err(title))
        }
        Format::Svg => {
            let mut svg = String::new();
            draw_svg(SVGBackend::with_string(&mut svg, size).into_drawing_area())?;
            Ok(svg.into_bytes())
        }
    }
}

/// An RGB buffer as PNG bytes.
fn encode_png(rgb: Vec<u8>, (w, h): (u32, u32)) -> std::result::Result<Vec<u8>, String> {
    let img = image::RgbImage::from_raw(w, h, rgb)
        .ok_or_else(|| format!("buffer does not hold {w}×{h} RGB pixels"))?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok(out.into_inner())
}

/// Writes a figure to `path` (format by extension), drawn in memory first so that a failed
/// figure never leaves half a file; errors name the path.
pub fn write_figure(path: &Path, render: impl FnOnce(Format) -> Result<Vec<u8>>) -> Result<()> {
    let format = Format::of_path(path)?;
    let bytes = render(format).map_err(|e| PlotError::ForFile {
        path: path.to_path_buf(),
        source: Box::new(e),
    })?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDir {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    vo_geometry::io::write_atomic(path, &bytes)?;
    Ok(())
}

/// Finite bounds of points, padded by 5 %, optionally square (equal scale on both axes).
pub(crate) fn bounds(
    points: impl Iterator<Item = (f64, f64)>,
    equal: bool,
) -> Option<((f64, f64), (f64, f64))> {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let mut any = false;
    for (x, y) in points.filter(|p| p.0.is_finite() && p.1.is_finite()) {
        any = true;
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !any {
        return None;
    }
    // A constant series (a flat learning rate) gets a range of ±10 % of its value, not ±1e-6.
    let flat = |lo: f64, hi: f64| {
        let span = hi - lo;
        if span > 1e-9 * lo.abs().max(hi.abs()) {
            span
        } else {
            (0.2 * lo.abs()).max(1e-6)
        }
    };
    let (mut w, mut h) = (flat(x0, x1), flat(y0, y1));
    (x0, x1) = ((x0 + x1 - w) / 2.0, (x0 + x1 + w) / 2.0);
    (y0, y1) = ((y0 + y1 - h) / 2.0, (y0 + y1 + h) / 2.0);
    if equal {
        let m = w.max(h);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        (w, h) = (m, m);
        (x0, x1, y0, y1) = (cx - m / 2.0, cx + m / 2.0, cy - m / 2.0, cy + m / 2.0);
    }
    let (px, py) = (0.05 * w, 0.05 * h);
    Some(((x0 - px, x1 + px), (y0 - py, y1 + py)))
}

#[cfg(test)]
mod tests;
