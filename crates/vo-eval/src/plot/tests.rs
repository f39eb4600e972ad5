use super::*;
use crate::plot::lines::Series;

fn png_size(bytes: &[u8]) -> (u32, u32) {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png).unwrap();
    (img.width(), img.height())
}

fn wiggle() -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let gt: Vec<[f64; 3]> = (0..50)
        .map(|i| [(i as f64 * 0.2).sin(), 0.01 * i as f64, i as f64 * 0.1])
        .collect();
    let pred = gt.iter().map(|p| [p[0] * 1.05, p[1], p[2] + 0.1]).collect();
    (gt, pred)
}

#[test]
fn line_charts_write_png_and_svg_and_reject_other_extensions() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, pred) = wiggle();
    let chart = topdown_view(
        "ATE 0.1 m",
        &[("gt", &gt, colors::GT), ("pred", &pred, colors::MODEL)],
    );
    for name in ["t.png", "t.svg"] {
        let p = dir.path().join(name);
        write_figure(&p, |f| chart.render(f, (900, 800))).unwrap();
    }
    assert_eq!(
        png_size(&std::fs::read(dir.path().join("t.png")).unwrap()),
        (900, 800)
    );
    let svg = std::fs::read_to_string(dir.path().join("t.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("ATE 0.1 m") && svg.contains("width=\"900\""));
    let bad = dir.path().join("t.jpg");
    let err = write_figure(&bad, |f| chart.render(f, (900, 800))).unwrap_err();
    assert!(matches!(err, PlotError::Extension { .. }));
    assert!(err
        .to_string()
        .contains("t.jpg: plot file must end in .png or .svg"));
    assert!(!bad.exists());
}

#[test]
fn empty_or_mismatched_figures_are_readable_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("e.png");
    let chart = topdown_view("nothing", &[("gt", &[], colors::GT)]);
    let err = write_figure(&p, |f| chart.render(f, (300, 200))).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("e.png") && msg.contains("nothing to plot"),
        "{msg}"
    );
    assert!(!msg.contains("Error("), "Debug formatting leaked: {msg}");
    let path = ErrorPath {
        title: "bad".into(),
        points: vec![(0.0, 0.0), (1.0, 1.0)],
        errors: vec![0.1],
        reference: vec![],
        error_label: "ATE [m]".into(),
    };
    let msg = write_figure(&p, |f| path.render(f, (300, 200)))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("e.png") && msg.contains("2 points but 1 errors"),
        "{msg}"
    );
    assert!(!p.exists());
}

#[test]
fn log_scale_drops_non_positive_values_and_labels_powers() {
    let mut c = LineChart::new("loss", "step", "loss");
    c.series.push(Series::line(
        "total",
        vec![(0.0, 1.0), (1.0, 0.1), (2.0, 0.0), (3.0, 0.01)],
        colors::MODEL,
    ));
    let log = c.log_scale();
    assert_eq!(log.drawn()[0].len(), 3);
    let svg = String::from_utf8(log.render(Format::Svg, (400, 300)).unwrap()).unwrap();
    assert!(
        svg.contains("e-1") || svg.contains("e-2"),
        "no power labels"
    );
}

#[test]
fn error_path_colours_follow_the_error_and_the_bar_spans_it() {
    assert_eq!(error_path::colormap(0.0), RGBColor(0x44, 0x01, 0x54));
    assert_eq!(error_path::colormap(1.0), RGBColor(0xfd, 0xe7, 0x25));
    assert_eq!(error_path::colormap(f64::NAN), error_path::colormap(0.0));
    let (gt, _) = wiggle();
    let p = ErrorPath {
        title: "per-frame ATE".into(),
        points: gt.iter().map(|q| (q[0], q[2])).collect(),
        errors: (0..gt.len()).map(|i| i as f64 * 0.01).collect(),
        reference: gt.iter().map(|q| (q[0] + 0.05, q[2])).collect(),
        error_label: "ATE [m]".into(),
    };
    assert_eq!(p.range(), (0.0, 0.49));
    let png = p.render(Format::Png, (640, 480)).unwrap();
    assert_eq!(png_size(&png), (640, 480));
    let img = image::load_from_memory(&png).unwrap().to_rgb8();
    // Near the brightest viridis colour (the largest error) appears on the path and the bar.
    let near_top = |px: &image::Rgb<u8>| {
        px.0.iter()
            .zip([0xfd, 0xe7, 0x25])
            .all(|(&a, b): (&u8, u8)| (a as i32 - b as i32).abs() <= 12)
    };
    assert!(img.pixels().any(near_top));
}

fn arc(n: usize, step: f64, yaw_per_frame: f64) -> Vec<vo_geometry::Se3> {
    use nalgebra::{Rotation3, Vector3};
    let (mut x, mut z, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
    (0..n)
        .map(|_| {
            let m = vo_geometry::Se3::new(
                *Rotation3::from_axis_angle(&Vector3::y_axis(), yaw).matrix(),
                Vector3::new(x, 0.0, z),
            );
            x += step * yaw.sin();
            z += step * yaw.cos();
            yaw += yaw_per_frame;
            m
        })
        .collect()
}

#[test]
fn drift_figures_carry_the_reports_per_length_numbers() {
    // 1.2 m per frame over 400 frames (~480 m): devkit lengths 100..400 m have segments.
    let gt = arc(400, 1.2, 0.004);
    let pred = arc(400, 1.25, 0.0042);
    let assoc = vo_metrics::Associated::from_poses(gt.clone(), pred.clone()).unwrap();
    let opts = vo_metrics::EvalOptions {
        alignment: vo_metrics::Alignment::None,
        snippet_len: 5,
        rpe_delta: 1.0,
        rpe_unit: vo_metrics::RpeUnit::Frames,
    };
    let report = vo_metrics::evaluate(&assoc, &opts).unwrap();
    let set = PoseSet {
        what: "arc".into(),
        gt,
        model: pred,
        baseline: None,
        alignment: vo_metrics::Alignment::None,
        frame_dt_s: 0.1,
    };
    let figs = set.figures().unwrap();
    assert!(figs.drift.devkit_lengths);
    assert_eq!(figs.drift.curves[0].per_length, report.kitti.per_length);
    // The drawn points are those numbers (lengths with segments only), in %.
    let drawn: Vec<(f64, f64)> = figs.drift.t_vs_length.series[0].points.clone();
    let want: Vec<(f64, f64)> = report
        .kitti
        .per_length
        .iter()
        .filter_map(|d| Some((d.length_m, d.t_err_pct?)))
        .collect();
    assert_eq!(drawn, want);
    // 1.2 m/frame at 10 Hz ≈ 12 m/s = 43.2 km/h: the speed figure's points sit there.
    let speeds: Vec<f64> = figs.drift.t_vs_speed.series[0]
        .points
        .iter()
        .map(|p| p.0)
        .collect();
    assert!(
        !speeds.is_empty() && speeds.iter().all(|s| (s - 43.2).abs() <= 7.3),
        "{speeds:?}"
    );
    let dir = tempfile::tempdir().unwrap();
    let (wrote, skipped) = figs
        .write_dir(dir.path(), set.alignment, set.frame_dt_s)
        .unwrap();
    assert!(skipped.is_empty(), "{skipped:?}");
    assert_eq!(wrote.len(), 8, "7 figures (no baseline) and drift.json");
    for p in wrote
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
    {
        assert_eq!(png_size(&std::fs::read(p).unwrap()), pose_set::FIGURE_SIZE);
    }
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("drift.json")).unwrap()).unwrap();
    assert_eq!(j["rotation_unit"], "deg/100 m");
    // JSON keeps the numbers to the last digit or so: equal within 1e-12.
    let rows = j["curves"][0]["per_length"].as_array().unwrap();
    assert_eq!(rows.len(), report.kitti.per_length.len());
    for (r, want) in rows.iter().zip(&report.kitti.per_length) {
        assert_eq!(r["length_m"].as_f64(), Some(want.length_m));
        assert_eq!(r["segments"].as_u64(), Some(want.segments as u64));
        let close = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => (a - b).abs() <= 1e-12,
            (None, None) => true,
            _ => false,
        };
        assert!(close(r["t_err_pct"].as_f64(), want.t_err_pct), "{r}");
        assert!(
            close(r["r_err_deg_per_100m"].as_f64(), want.r_err_deg_per_100m),
            "{r}"
        );
    }
}
