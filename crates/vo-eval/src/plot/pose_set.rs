//! Every figure of one evaluated trajectory (issue 19, `vo eval-pose --plot DIR`): top-down and
//! side views of ground truth, model and constant-velocity baseline (aligned as the report
//! aligns them, docs/protocols.md §7), the per-frame ATE along each path, and the devkit's drift
//! figures. The trajectories are saved beside the figures (KITTI format, unaligned) so that
//! `vo report --html` can draw them again without the model.

use std::path::{Path, PathBuf};

use serde::Serialize;
use vo_geometry::Se3;
use vo_metrics::{ate, read_trajectory, write_kitti, Alignment, Associated, FormatHint};

use super::drift::{drift_figures, DriftCurves, DriftFigures, DriftInput};
use super::error_path::ErrorPath;
use super::lines::{side_view, topdown_view, LineChart};
use super::{colors, write_figure, Format, PlotError};
use crate::error::{EvalError, Result};

/// Ground truth, as saved beside the figures.
pub const GT_FILE: &str = "gt.txt";
/// The model's chained trajectory, as saved beside the figures.
pub const MODEL_FILE: &str = "model.txt";
/// The constant-velocity baseline's trajectory, as saved beside the figures.
pub const BASELINE_FILE: &str = "baseline.txt";
/// The numbers behind the drift figures.
pub const DRIFT_JSON: &str = "drift.json";
/// Pixel size of every figure file.
pub const FIGURE_SIZE: (u32, u32) = (900, 700);

/// One evaluated sequence's trajectories (`t_world_cam`, one per GT pose, unaligned).
#[derive(Debug, Clone)]
pub struct PoseSet {
    /// What is evaluated, for the titles (e.g. "sequence 09").
    pub what: String,
    /// Ground truth.
    pub gt: Vec<Se3>,
    /// The model's (or the estimate file's) trajectory.
    pub model: Vec<Se3>,
    /// The constant-velocity baseline, where computed.
    pub baseline: Option<Vec<Se3>>,
    /// Alignment of each estimate before drawing, the ATE and the drift.
    pub alignment: Alignment,
    /// Seconds per frame, for the speeds (KITTI: 0.1).
    pub frame_dt_s: f64,
}

/// The figures of a `PoseSet`.
#[derive(Debug, Clone)]
pub struct PoseFigures {
    /// Top-down view of every trajectory.
    pub topdown: LineChart,
    /// Side view of every trajectory.
    pub side: LineChart,
    /// Per-frame ATE along the model's path.
    pub ate_model: ErrorPath,
    /// Per-frame ATE along the baseline's path.
    pub ate_baseline: Option<ErrorPath>,
    /// The devkit's drift figures.
    pub drift: DriftFigures,
}

/// What `drift.json` holds: how the curves were computed, and the curves.
#[derive(Debug, Clone, Serialize)]
pub struct DriftData<'a> {
    /// The alignment applied before the drift.
    pub alignment: Alignment,
    /// The segment lengths (metres).
    pub lengths: &'a [f64],
    /// Whether they are the devkit's 100..800 m.
    pub devkit_lengths: bool,
    /// Seconds per frame behind the speeds.
    pub frame_dt_s: f64,
    /// Rotation unit of every `r_err` value.
    pub rotation_unit: &'static str,
    /// One entry per trajectory.
    pub curves: &'a [DriftCurves],
}

fn xz(p: &[[f64; 3]]) -> Vec<(f64, f64)> {
    p.iter().map(|q| (q[0], q[2])).collect()
}

fn positions(t_world_cam: &[Se3]) -> Vec<[f64; 3]> {
    t_world_cam.iter().map(|m| m.translation.into()).collect()
}

impl PoseSet {
    /// Aligns an estimate to the ground truth: its aligned poses and per-frame ATE.
    fn aligned(&self, est: &[Se3]) -> Result<(Vec<Se3>, Vec<f64>, f64)> {
        let assoc = Associated::from_poses(self.gt.clone(), est.to_vec())?;
        let a = ate(&assoc, self.alignment)?;
        Ok((a.sim3.apply_poses(est), a.errors, a.stats.rmse))
    }

    /// Builds every figure.
    pub fn figures(&self) -> Result<PoseFigures> {
        let align = self.alignment;
        let (model, model_err, model_rmse) = self.aligned(&self.model)?;
        let base = match &self.baseline {
            Some(b) => Some(self.aligned(b)?),
            None => None,
        };
        let (gt_p, model_p) = (positions(&self.gt), positions(&model));
        let base_p = base.as_ref().map(|b| positions(&b.0));
        let model_label = format!("model ({align}-aligned, ATE {model_rmse:.3} m)");
        let base_label = base
            .as_ref()
            .map(|b| format!("constant velocity ({align}-aligned, ATE {:.3} m)", b.2));
        let mut paths = vec![
            ("ground truth", gt_p.as_slice(), colors::GT),
            (model_label.as_str(), model_p.as_slice(), colors::MODEL),
        ];
        if let (Some(p), Some(l)) = (&base_p, &base_label) {
            paths.push((l.as_str(), p.as_slice(), colors::BASELINE));
        }
        let ate_path = |who: &str, pts: &[[f64; 3]], err: Vec<f64>| ErrorPath {
            title: format!(
                "{}: per-frame ATE of the {who} ({align}-aligned)",
                self.what
            ),
            points: xz(pts),
            errors: err,
            reference: xz(&gt_p),
            error_label: "ATE [m]".into(),
        };
        let mut inputs = vec![DriftInput {
            label: "model",
            color: colors::MODEL,
            t_world_cam_pred: &model,
        }];
        if let Some(b) = &base {
            inputs.push(DriftInput {
                label: "constant velocity",
                color: colors::BASELINE,
                t_world_cam_pred: &b.0,
            });
        }
        let drift = drift_figures(&self.gt, &inputs, self.frame_dt_s, &self.what)?;
        Ok(PoseFigures {
            topdown: topdown_view(format!("{}: top-down", self.what), &paths),
            side: side_view(format!("{}: side", self.what), &paths),
            ate_baseline: base
                .as_ref()
                .zip(base_p.as_ref())
                .map(|(b, p)| ate_path("constant-velocity baseline", p, b.1.clone())),
            ate_model: ate_path("model", &model_p, model_err),
            drift,
        })
    }

    /// Saves the trajectories to `dir` (`gt.txt`, `model.txt`, `baseline.txt`; KITTI format).
    pub fn save(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let mut out = vec![
            (dir.join(GT_FILE), &self.gt),
            (dir.join(MODEL_FILE), &self.model),
        ];
        if let Some(b) = &self.baseline {
            out.push((dir.join(BASELINE_FILE), b));
        }
        std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDir {
            path: dir.to_path_buf(),
            source,
        })?;
        for (p, t) in &out {
            write_kitti(p, t)?;
        }
        Ok(out.into_iter().map(|(p, _)| p).collect())
    }

    /// Reads the trajectories `save` wrote (the baseline when present).
    pub fn load(dir: &Path, what: &str, alignment: Alignment, frame_dt_s: f64) -> Result<Self> {
        let read = |f: &str| -> Result<Vec<Se3>> {
            Ok(read_trajectory(&dir.join(f), FormatHint::Kitti)?.t_world_cam)
        };
        let b = dir.join(BASELINE_FILE);
        Ok(PoseSet {
            what: what.to_string(),
            gt: read(GT_FILE)?,
            model: read(MODEL_FILE)?,
            baseline: if b.exists() {
                Some(read(BASELINE_FILE)?)
            } else {
                None
            },
            alignment,
            frame_dt_s,
        })
    }
}

impl PoseFigures {
    /// Every figure with its file stem, in page order.
    pub fn named(&self) -> Vec<(&'static str, Figure<'_>)> {
        let d = &self.drift;
        let mut v = vec![
            ("topdown", Figure::Lines(&self.topdown)),
            ("side", Figure::Lines(&self.side)),
            ("ate_path_model", Figure::Path(&self.ate_model)),
        ];
        if let Some(b) = &self.ate_baseline {
            v.push(("ate_path_baseline", Figure::Path(b)));
        }
        v.extend([
            ("drift_t_vs_length", Figure::Lines(&d.t_vs_length)),
            ("drift_r_vs_length", Figure::Lines(&d.r_vs_length)),
            ("drift_t_vs_speed", Figure::Lines(&d.t_vs_speed)),
            ("drift_r_vs_speed", Figure::Lines(&d.r_vs_speed)),
        ]);
        v
    }

    /// The drift data as pretty JSON (how computed, then the curves).
    pub fn drift_json(&self, alignment: Alignment, frame_dt_s: f64) -> String {
        let data = DriftData {
            alignment,
            lengths: &self.drift.lengths,
            devkit_lengths: self.drift.devkit_lengths,
            frame_dt_s,
            rotation_unit: "deg/100 m",
            curves: &self.drift.curves,
        };
        serde_json::to_string_pretty(&data).unwrap_or_default() + "\n"
    }

    /// Writes every figure as `dir/STEM.png` and the drift data as `drift.json`. A figure with
    /// nothing to draw (a speed bin needs three segments) is skipped and named in the result.
    pub fn write_dir(
        &self,
        dir: &Path,
        alignment: Alignment,
        frame_dt_s: f64,
    ) -> Result<(Vec<PathBuf>, Vec<String>)> {
        let (mut wrote, mut skipped) = (Vec::new(), Vec::new());
        for (stem, fig) in self.named() {
            let p = dir.join(format!("{stem}.png"));
            match write_figure(&p, |f| fig.render(f, FIGURE_SIZE)) {
                Ok(()) => wrote.push(p),
                Err(PlotError::ForFile { source, .. })
                    if matches!(*source, PlotError::Empty { .. }) =>
                {
                    skipped.push(format!("{stem} ({source})"))
                }
                Err(e) => return Err(EvalError::Plot(e)),
            }
        }
        let j = dir.join(DRIFT_JSON);
        vo_geometry::io::write_atomic(&j, self.drift_json(alignment, frame_dt_s).as_bytes())
            .map_err(|e| EvalError::Plot(e.into()))?;
        wrote.push(j);
        Ok((wrote, skipped))
    }
}

/// Either kind of figure.
#[derive(Debug, Clone, Copy)]
pub enum Figure<'a> {
    /// A line chart.
    Lines(&'a LineChart),
    /// An error-coloured path.
    Path(&'a ErrorPath),
}

impl Figure<'_> {
    /// Renders the figure.
    pub fn render(&self, format: Format, size: (u32, u32)) -> super::Result<Vec<u8>> {
        match self {
            Figure::Lines(c) => c.render(format, size),
            Figure::Path(p) => p.render(format, size),
        }
    }

    /// The figure's title.
    pub fn title(&self) -> &str {
        match self {
            Figure::Lines(c) => &c.title,
            Figure::Path(p) => &p.title,
        }
    }
}
