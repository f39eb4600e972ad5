//! The top-down path coloured by a per-frame error (the ATE of each aligned position), with a
//! colour bar, over the ground-truth path in grey (issue 19's "per-frame ATE along the
//! trajectory").

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{bounds, draw_err, render_with, Format, PlotError, Result};

/// Viridis at five stops (perceptually uniform, readable in grey): linear in between.
const VIRIDIS: [(u8, u8, u8); 5] = [
    (0x44, 0x01, 0x54),
    (0x3b, 0x52, 0x8b),
    (0x21, 0x91, 0x8c),
    (0x5e, 0xc9, 0x62),
    (0xfd, 0xe7, 0x25),
];

/// The colour of `t` in [0, 1] (clamped).
pub fn colormap(t: f64) -> RGBColor {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |p: u8, q: u8| (p as f64 + f * (q as f64 - p as f64)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// A path (x, z per frame) coloured by a per-frame error.
#[derive(Debug, Clone)]
pub struct ErrorPath {
    /// Caption.
    pub title: String,
    /// The estimate's positions (x, z), one per frame.
    pub points: Vec<(f64, f64)>,
    /// The error at each point (same length as `points`).
    pub errors: Vec<f64>,
    /// The ground-truth path drawn underneath in grey, if any.
    pub reference: Vec<(f64, f64)>,
    /// The colour bar's label (what the error is, with its unit).
    pub error_label: String,
}

impl ErrorPath {
    /// The colour bar's range: 0 to the largest finite error (never an empty range).
    pub fn range(&self) -> (f64, f64) {
        let max = self
            .errors
            .iter()
            .copied()
            .filter(|e| e.is_finite())
            .fold(0.0, f64::max);
        (0.0, max.max(1e-9))
    }

    /// Renders as PNG bytes or SVG text of `size` pixels.
    pub fn render(&self, format: Format, size: (u32, u32)) -> Result<Vec<u8>> {
        if self.points.len() != self.errors.len() {
            return Err(PlotError::Draw {
                title: self.title.clone(),
                message: format!(
                    "{} points but {} errors",
                    self.points.len(),
                    self.errors.len()
                ),
            });
        }
        render_with(
            format,
            size,
            &self.title,
            |root| self.draw(root),
            |root| self.draw(root),
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        let e = draw_err(&self.title);
        let all = self.points.iter().chain(&self.reference).copied();
        let ((x0, x1), (y0, y1)) = bounds(all, true).ok_or_else(|| PlotError::Empty {
            title: self.title.clone(),
        })?;
        root.fill(&WHITE).map_err(&e)?;
        let (w, _) = root.dim_in_pixel();
        let (left, right) = root.split_horizontally(w as i32 - 110);
        let mut chart = ChartBuilder::on(&left)
            .caption(&self.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc("x [m]")
            .y_desc("z [m] (forward)")
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(&e)?;
        let grey = RGBColor(170, 170, 170);
        chart
            .draw_series(LineSeries::new(
                self.reference.iter().copied(),
                grey.stroke_width(3),
            ))
            .map_err(&e)?;
        let (lo, hi) = self.range();
        let norm = |v: f64| (v - lo) / (hi - lo);
        // One short segment per consecutive pair, coloured by their mean error.
        let segs = self.points.windows(2).zip(self.errors.windows(2));
        chart
            .draw_series(
                segs.filter(|(p, _)| p.iter().all(|q| q.0.is_finite() && q.1.is_finite()))
                    .map(|(p, er)| {
                        let c = colormap(norm((er[0] + er[1]) / 2.0));
                        PathElement::new(vec![p[0], p[1]], c.stroke_width(3))
                    }),
            )
            .map_err(&e)?;
        self.draw_colorbar(&right, lo, hi)?;
        root.present().map_err(&e)?;
        Ok(())
    }

    fn draw_colorbar<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        lo: f64,
        hi: f64,
    ) -> Result<()> {
        let e = draw_err(&self.title);
        let mut bar = ChartBuilder::on(area)
            .margin_top(52)
            .margin_bottom(52)
            .margin_right(8)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..1.0, lo..hi)
            .map_err(&e)?;
        bar.configure_mesh()
            .disable_x_mesh()
            .disable_x_axis()
            .disable_y_mesh()
            .y_desc(self.error_label.as_str())
            .y_label_formatter(&|v: &f64| format!("{v:.3}"))
            .draw()
            .map_err(&e)?;
        let n = 64;
        bar.draw_series((0..n).map(|i| {
            let (a, b) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
            let c = colormap((a + b) / 2.0);
            Rectangle::new(
                [(0.0, lo + a * (hi - lo)), (1.0, lo + b * (hi - lo))],
                c.filled(),
            )
        }))
        .map_err(&e)?;
        Ok(())
    }
}
