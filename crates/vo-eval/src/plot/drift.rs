//! The KITTI devkit's figures (docs/protocols.md §7, eq. 15): translation error (%) and
//! rotation error (deg/100 m) against segment length and against speed, for the model and
//! the constant-velocity baseline. The numbers come from `vo_metrics::kitti`; with the devkit's
//! 100..800 m lengths they are the report's `kitti.per_length` rows.

use plotters::style::RGBColor;
use serde::Serialize;
use vo_geometry::Se3;
use vo_metrics::kitti::{
    drift_segments, mean_by_length, mean_by_speed, path_length_m, short_sequence_lengths,
    LengthDrift, SpeedDrift, KITTI_LENGTHS,
};

use super::lines::{LineChart, Series};
use crate::error::Result;

/// One trajectory to draw: a label, its colour, and its poses paired with the ground truth.
pub struct DriftInput<'a> {
    /// Legend label.
    pub label: &'a str,
    /// Line colour.
    pub color: RGBColor,
    /// Aligned estimate `t_world_cam`, one per GT pose.
    pub t_world_cam_pred: &'a [Se3],
}

/// The numbers behind one trajectory's drift figures.
#[derive(Debug, Clone, Serialize)]
pub struct DriftCurves {
    /// Legend label.
    pub label: String,
    /// Mean drift per segment length.
    pub per_length: Vec<LengthDrift>,
    /// Mean drift per devkit speed bin.
    pub per_speed: Vec<SpeedDrift>,
}

/// The four devkit figures and the data drawn in them.
#[derive(Debug, Clone)]
pub struct DriftFigures {
    /// Translation error (%) against segment length.
    pub t_vs_length: LineChart,
    /// Rotation error (deg/100 m) against segment length.
    pub r_vs_length: LineChart,
    /// Translation error (%) against speed.
    pub t_vs_speed: LineChart,
    /// Rotation error (deg/100 m) against speed.
    pub r_vs_speed: LineChart,
    /// The segment lengths used (metres).
    pub lengths: Vec<f64>,
    /// Whether the lengths are the devkit's 100..800 m (else tenths of a short sequence).
    pub devkit_lengths: bool,
    /// One entry per input, in order.
    pub curves: Vec<DriftCurves>,
}

/// The devkit's drift figures of `inputs` against `t_world_cam_gt`; speeds assume
/// `frame_dt_s` seconds per frame. Sequences shorter than 100 m use tenths of their path.
pub fn drift_figures(
    t_world_cam_gt: &[Se3],
    inputs: &[DriftInput],
    frame_dt_s: f64,
    what: &str,
) -> Result<DriftFigures> {
    let total = path_length_m(t_world_cam_gt);
    let devkit_lengths = total > KITTI_LENGTHS[0];
    let lengths = if devkit_lengths {
        KITTI_LENGTHS.to_vec()
    } else {
        short_sequence_lengths(total)
    };
    let mut curves = Vec::with_capacity(inputs.len());
    for i in inputs {
        let segs = drift_segments(t_world_cam_gt, i.t_world_cam_pred, &lengths)?;
        curves.push(DriftCurves {
            label: i.label.to_string(),
            per_length: mean_by_length(&segs, &lengths),
            per_speed: mean_by_speed(&segs, frame_dt_s),
        });
    }
    let lengths_note = if devkit_lengths {
        "devkit 100..800 m segments".to_string()
    } else {
        format!("path {total:.1} m < 100 m: segments of 0.1..0.8 × path")
    };
    let chart = |kind: &str, x: &str, y: &str| {
        LineChart::new(format!("{what}: {kind} ({lengths_note})"), x, y)
    };
    let mut f = DriftFigures {
        t_vs_length: chart(
            "translation error",
            "segment length [m]",
            "translation error [%]",
        ),
        r_vs_length: chart(
            "rotation error",
            "segment length [m]",
            "rotation error [deg/100 m]",
        ),
        t_vs_speed: chart("translation error", "speed [km/h]", "translation error [%]"),
        r_vs_speed: chart(
            "rotation error",
            "speed [km/h]",
            "rotation error [deg/100 m]",
        ),
        lengths,
        devkit_lengths,
        curves: Vec::new(),
    };
    for (c, i) in curves.iter().zip(inputs) {
        let by_len = |g: fn(&LengthDrift) -> Option<f64>| -> Vec<(f64, f64)> {
            c.per_length
                .iter()
                .filter_map(|d| Some((d.length_m, g(d)?)))
                .collect()
        };
        let by_speed = |g: fn(&SpeedDrift) -> f64| -> Vec<(f64, f64)> {
            // The devkit's figure is in km/h.
            c.per_speed
                .iter()
                .map(|d| (d.speed_mps * 3.6, g(d)))
                .collect()
        };
        let s = |pts| Series::marked(i.label, pts, i.color);
        f.t_vs_length.series.push(s(by_len(|d| d.t_err_pct)));
        f.r_vs_length
            .series
            .push(s(by_len(|d| d.r_err_deg_per_100m)));
        f.t_vs_speed.series.push(s(by_speed(|d| d.t_err_pct)));
        f.r_vs_speed
            .series
            .push(s(by_speed(|d| d.r_err_deg_per_100m)));
    }
    f.curves = curves;
    Ok(f)
}
