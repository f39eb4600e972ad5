//! Line charts: any number of labelled series on linear axes, optionally square (trajectories)
//! or with a log-scale y axis (loss curves), and the top-down and side trajectory views.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{bounds, draw_err, render_with, Format, PlotError, Result};

/// One line on a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points in chart coordinates (non-finite points are skipped).
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub color: RGBColor,
    /// Also mark each point with a dot (sparse data such as drift per segment length).
    pub markers: bool,
}

impl Series {
    /// A plain line.
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>, color: RGBColor) -> Self {
        Series {
            label: label.into(),
            points,
            color,
            markers: false,
        }
    }

    /// A line with a dot on each point.
    pub fn marked(label: impl Into<String>, points: Vec<(f64, f64)>, color: RGBColor) -> Self {
        Series {
            markers: true,
            ..Series::line(label, points, color)
        }
    }
}

/// A chart of line series.
#[derive(Debug, Clone)]
pub struct LineChart {
    /// Caption above the chart.
    pub title: String,
    /// X axis description.
    pub x_label: String,
    /// Y axis description.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// Equal scale on both axes (a map view).
    pub equal_axes: bool,
    /// Logarithmic y axis: values ≤ 0 are not drawn.
    pub log_y: bool,
}

impl LineChart {
    /// A linear chart with no series yet.
    pub fn new(title: impl Into<String>, x_label: &str, y_label: &str) -> Self {
        LineChart {
            title: title.into(),
            x_label: x_label.to_string(),
            y_label: y_label.to_string(),
            series: Vec::new(),
            equal_axes: false,
            log_y: false,
        }
    }

    /// The same chart with a log-scale y axis.
    pub fn log_scale(&self) -> Self {
        LineChart {
            log_y: true,
            ..self.clone()
        }
    }

    /// The series' points as drawn: log10(y) on a log axis (so the axis stays linear inside).
    pub(crate) fn drawn(&self) -> Vec<Vec<(f64, f64)>> {
        self.series
            .iter()
            .map(|s| {
                s.points
                    .iter()
                    .filter(|p| p.0.is_finite() && p.1.is_finite() && (!self.log_y || p.1 > 0.0))
                    .map(|&(x, y)| (x, if self.log_y { y.log10() } else { y }))
                    .collect()
            })
            .collect()
    }

    /// Renders the chart as PNG bytes or SVG text of `size` pixels.
    pub fn render(&self, format: Format, size: (u32, u32)) -> Result<Vec<u8>> {
        render_with(
            format,
            size,
            &self.title,
            |root| self.draw(root),
            |root| self.draw(root),
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        let pts = self.drawn();
        let ((x0, x1), (y0, y1)) = bounds(pts.iter().flatten().copied(), self.equal_axes)
            .ok_or_else(|| PlotError::Empty {
                title: self.title.clone(),
            })?;
        let e = draw_err(&self.title);
        root.fill(&WHITE).map_err(&e)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(&self.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(&e)?;
        let log_y = self.log_y;
        let decimals = tick_decimals(y0, y1);
        let y_fmt = move |v: &f64| {
            if log_y {
                format!("{:.1e}", 10f64.powf(*v))
            } else if *v != 0.0 && v.abs() < 1e-2 {
                // Learning rates and small losses: three decimals would all read 0.000.
                format!("{v:.2e}")
            } else {
                format!("{v:.decimals$}")
            }
        };
        chart
            .configure_mesh()
            .x_desc(self.x_label.as_str())
            .y_desc(self.y_label.as_str())
            .y_label_formatter(&y_fmt)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(&e)?;
        for (s, p) in self.series.iter().zip(&pts) {
            let color = s.color;
            chart
                .draw_series(LineSeries::new(p.iter().copied(), color.stroke_width(2)))
                .map_err(&e)?
                .label(s.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            if s.markers {
                chart
                    .draw_series(p.iter().map(|&q| Circle::new(q, 4, color.filled())))
                    .map_err(&e)?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(&e)?;
        root.present().map_err(&e)?;
        Ok(())
    }
}

/// Camera positions (x, y, z) as a labelled path.
pub type Path3<'a> = (&'a str, &'a [[f64; 3]], RGBColor);

/// Top-down (x–z) view of trajectories given as camera positions, equal axes.
pub fn topdown_view(title: impl Into<String>, paths: &[Path3]) -> LineChart {
    view(title, paths, 0, "x [m]", 2, "z [m] (forward)")
}

/// Side (z–y) view: height against forward distance, y pointing down as in the camera frame.
pub fn side_view(title: impl Into<String>, paths: &[Path3]) -> LineChart {
    let mut c = view(title, paths, 2, "z [m] (forward)", 1, "y [m] (down)");
    c.equal_axes = false;
    c
}

fn view(
    title: impl Into<String>,
    paths: &[Path3],
    ix: usize,
    x_label: &str,
    iy: usize,
    y_label: &str,
) -> LineChart {
    let mut c = LineChart::new(title, x_label, y_label);
    c.equal_axes = true;
    c.series = paths
        .iter()
        .map(|(label, pts, color)| {
            Series::line(*label, pts.iter().map(|p| (p[ix], p[iy])).collect(), *color)
        })
        .collect();
    c
}

/// Decimals for the y labels of `y0..y1`: enough that the ~10 ticks of a narrow range read
/// apart (0.0458..0.0477 with three decimals printed 0.046, 0.047, 0.047, …), at least 3.
fn tick_decimals(y0: f64, y1: f64) -> usize {
    let span = (y1 - y0).abs();
    if span > 0.0 && span.is_finite() {
        ((-(span / 10.0).log10()).ceil() as i64 + 1).clamp(3, 8) as usize
    } else {
        3
    }
}

#[cfg(test)]
mod tests {
    use super::tick_decimals;

    #[test]
    fn narrow_ranges_get_ticks_that_read_apart() {
        assert_eq!(tick_decimals(0.0, 10.0), 3);
        assert_eq!(tick_decimals(1.0, 1.0), 3);
        let d = tick_decimals(0.0458, 0.0477);
        assert_eq!(d, 5);
        let ticks: Vec<String> = (0..10)
            .map(|i| format!("{:.d$}", 0.0458 + 0.0002 * i as f64))
            .collect();
        let mut unique = ticks.clone();
        unique.dedup();
        assert_eq!(unique.len(), ticks.len(), "{ticks:?}");
    }
}
