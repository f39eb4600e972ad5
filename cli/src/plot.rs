//! Plots for people: top-down trajectories and training curves, as PNG or SVG (by file extension).

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

/// One line on a plot.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points in plot coordinates.
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub color: RGBColor,
}

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // plotters draws no text without a registered font; DejaVu ships inside a crate.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

enum Kind {
    Png,
    Svg,
}

fn kind_of(path: &Path) -> Result<Kind> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .as_deref()
    {
        Some("png") => Ok(Kind::Png),
        Some("svg") => Ok(Kind::Svg),
        _ => bail!("{}: plot file must end in .png or .svg", path.display()),
    }
}

/// Bounds that contain every point, padded, optionally with equal scale on both axes.
fn bounds(series: &[Series], equal: bool) -> Result<((f64, f64), (f64, f64))> {
    let pts = series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let mut any = false;
    for &(x, y) in pts {
        if !x.is_finite() || !y.is_finite() {
            continue;
        }
        any = true;
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !any {
        bail!("nothing to plot: no finite points");
    }
    let (mut w, mut h) = ((x1 - x0).max(1e-6), (y1 - y0).max(1e-6));
    if equal {
        let m = w.max(h);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        w = m;
        h = m;
        x0 = cx - m / 2.0;
        x1 = cx + m / 2.0;
        y0 = cy - m / 2.0;
        y1 = cy + m / 2.0;
    }
    let (px, py) = (0.05 * w, 0.05 * h);
    Ok(((x0 - px, x1 + px), (y0 - py, y1 + py)))
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    series: &[Series],
    title: &str,
    labels: (&str, &str),
    equal: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let ((x0, x1), (y0, y1)) = bounds(series, equal)?;
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .x_desc(labels.0)
        .y_desc(labels.1)
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    for s in series {
        let color = s.color;
        chart
            .draw_series(LineSeries::new(
                s.points
                    .iter()
                    .copied()
                    .filter(|p| p.0.is_finite() && p.1.is_finite()),
                color.stroke_width(2),
            ))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
            .label(s.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

/// Draws line series to `path` (PNG or SVG by extension).
pub fn plot_lines(
    path: &Path,
    series: &[Series],
    title: &str,
    labels: (&str, &str),
    equal_axes: bool,
) -> Result<()> {
    register_font();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let size = (900, 800);
    // Drawn in memory, then written atomically: a failed write never leaves half a plot.
    let bytes = match kind_of(path)? {
        Kind::Png => {
            let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
            draw(
                BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area(),
                series,
                title,
                labels,
                equal_axes,
            )
            .with_context(|| format!("drawing plot {}", path.display()))?;
            encode_png(rgb, size).with_context(|| format!("encoding plot {}", path.display()))?
        }
        Kind::Svg => {
            let mut svg = String::new();
            draw(
                SVGBackend::with_string(&mut svg, size).into_drawing_area(),
                series,
                title,
                labels,
                equal_axes,
            )
            .with_context(|| format!("drawing plot {}", path.display()))?;
            svg.into_bytes()
        }
    };
    vo_geometry::io::write_atomic(path, &bytes)?;
    Ok(())
}

/// An RGB buffer as PNG bytes.
fn encode_png(rgb: Vec<u8>, (w, h): (u32, u32)) -> Result<Vec<u8>> {
    let img = image::RgbImage::from_raw(w, h, rgb)
        .ok_or_else(|| anyhow::anyhow!("buffer does not hold {w}×{h} RGB pixels"))?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// Top-down (x–z) view of trajectories given as camera positions (x, y, z).
pub fn plot_topdown(
    path: &Path,
    paths: &[(&str, &[[f64; 3]], RGBColor)],
    title: &str,
) -> Result<()> {
    let series: Vec<Series> = paths
        .iter()
        .map(|(label, pts, color)| Series {
            label: label.to_string(),
            points: pts.iter().map(|p| (p[0], p[2])).collect(),
            color: *color,
        })
        .collect();
    plot_lines(path, &series, title, ("x [m]", "z [m]"), true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_png_and_svg_and_rejects_other_extensions() {
        let dir = tempfile::tempdir().unwrap();
        let gt: Vec<[f64; 3]> = (0..50)
            .map(|i| [i as f64 * 0.1, 0.0, (i as f64 * 0.2).sin()])
            .collect();
        let pred: Vec<[f64; 3]> = gt.iter().map(|p| [p[0] * 1.05, 0.0, p[2] + 0.1]).collect();
        for name in ["t.png", "t.svg"] {
            let p = dir.path().join(name);
            plot_topdown(&p, &[("gt", &gt, BLACK), ("pred", &pred, RED)], "ATE 0.1 m").unwrap();
            let bytes = std::fs::read(&p).unwrap();
            assert!(bytes.len() > 1000, "{name} too small");
        }
        assert_eq!(
            &std::fs::read(dir.path().join("t.png")).unwrap()[1..4],
            b"PNG"
        );
        let svg = std::fs::read_to_string(dir.path().join("t.svg")).unwrap();
        assert!(svg.contains("<svg") && svg.contains("ATE 0.1 m"));
        let err = plot_topdown(&dir.path().join("t.jpg"), &[("gt", &gt, BLACK)], "x").unwrap_err();
        assert!(err.to_string().contains(".png or .svg"));
        let empty: Vec<[f64; 3]> = vec![];
        assert!(plot_topdown(&dir.path().join("e.png"), &[("gt", &empty, BLACK)], "x").is_err());
    }
}
