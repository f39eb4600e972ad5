//! The reading side of the reports `vo report` summarises (docs/protocols.md §7): the fields of
//! `ModelPoseReport` / vo-metrics' `PoseReport` and of `DepthReport` that the results table
//! shows, with their keys. One shape reads both pose modes: the model-mode sections (sequence,
//! per-step, baseline) are optional, and so is every field the string-path reader before these
//! structs did not require (window source, alignments, split, median scaling), so any file that
//! reader took still reads. Why not the writers' structs themselves: they require every field
//! (rotation matrices, RPE, per-length drift) the table never shows, and `ModelPoseReport`'s
//! `#[serde(flatten)]` hides the JSON path of a bad field from `serde_path_to_error`.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Deserialize;
use serde_json::Value;

use super::{DepthSummary, PoseSummary, ReportError};

/// The `snippet_ate` section of a pose report.
#[derive(Debug, Clone, Deserialize)]
pub struct SnippetAteIn {
    /// Window length (frames).
    pub len: u64,
    /// Number of windows.
    pub count: u64,
    /// Mean over the windows (null when undefined).
    #[serde(default)]
    pub mean: Option<f64>,
    /// Population std over the windows.
    #[serde(default)]
    pub std: Option<f64>,
    /// How the windows were formed.
    #[serde(default)]
    pub source: Option<String>,
}

/// The `ate` section of a pose report.
#[derive(Debug, Clone, Deserialize)]
pub struct AteIn {
    /// Alignment used.
    #[serde(default)]
    pub align: Option<String>,
    /// RMSE (m).
    pub rmse: f64,
}

/// The `kitti` section of a pose report.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct KittiIn {
    /// Pre-alignment.
    #[serde(default)]
    pub align: Option<String>,
    /// Translation drift (%).
    #[serde(default)]
    pub t_err_pct: Option<f64>,
    /// Rotation drift (deg/100 m).
    #[serde(default)]
    pub r_err_deg_per_100m: Option<f64>,
}

/// One entry of a model-mode report's `per_step`.
#[derive(Debug, Clone, Deserialize)]
pub struct StepIn {
    /// Snippet ATE mean after this step.
    #[serde(default)]
    pub snippet_ate_mean: Option<f64>,
}

/// The snippet ATE of the constant-velocity baseline.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct BaselineSnippetIn {
    /// Mean.
    #[serde(default)]
    pub mean: Option<f64>,
    /// Population std.
    #[serde(default)]
    pub std: Option<f64>,
}

/// The full-trajectory ATE of the constant-velocity baseline.
#[derive(Debug, Clone, Deserialize)]
pub struct BaselineAteIn {
    /// RMSE (m).
    pub rmse: f64,
}

/// A model-mode report's `baseline`.
#[derive(Debug, Clone, Deserialize)]
pub struct BaselineIn {
    /// Snippet ATE.
    #[serde(default)]
    pub snippet_ate: BaselineSnippetIn,
    /// Full-trajectory ATE.
    pub ate: BaselineAteIn,
}

/// A `vo eval-pose --json` report, file mode or model mode.
#[derive(Debug, Clone, Deserialize)]
pub struct PoseReportIn {
    /// What the ground truth was (file mode: its path).
    #[serde(default)]
    pub gt: Option<String>,
    /// The sequence (model mode only).
    #[serde(default)]
    pub sequence: Option<String>,
    /// Snippet ATE.
    pub snippet_ate: SnippetAteIn,
    /// Full-trajectory ATE.
    pub ate: AteIn,
    /// KITTI drift.
    #[serde(default)]
    pub kitti: KittiIn,
    /// Snippet ATE after each re-estimation step (model mode only).
    #[serde(default)]
    pub per_step: Option<Vec<StepIn>>,
    /// The constant-velocity baseline (model mode only).
    #[serde(default)]
    pub baseline: Option<BaselineIn>,
}

/// A `vo eval-depth --json` report.
#[derive(Debug, Clone, Deserialize)]
pub struct DepthReportIn {
    /// Split name.
    #[serde(default)]
    pub split: Option<String>,
    /// Images scored.
    pub count: u64,
    /// Whether the prediction was median-scaled (read as yes when absent).
    #[serde(default)]
    pub median_scaling: Option<bool>,
    /// Mean absolute relative error.
    pub abs_rel: f64,
    /// Mean squared relative error.
    pub sq_rel: f64,
    /// RMSE (m).
    pub rmse: f64,
    /// RMSE of log depth.
    pub rmse_log: f64,
    /// Fraction with ratio < 1.25.
    pub a1: f64,
    /// Fraction with ratio < 1.25².
    pub a2: f64,
    /// Fraction with ratio < 1.25³.
    pub a3: f64,
}

/// One input file, by the kind of report it is.
#[derive(Debug, Clone)]
pub enum ReportIn {
    /// A pose report (it has `snippet_ate`).
    Pose(PoseReportIn),
    /// A depth report (it has `abs_rel`).
    Depth(DepthReportIn),
}

/// Reads and parses a JSON file.
pub(crate) fn read_json(path: &Path) -> Result<Value, ReportError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::ReadReport {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| ReportError::NotJson {
        path: path.to_path_buf(),
        source,
    })
}

/// Deserialises `v` (read from `path`), naming the JSON path of the field that does not fit.
pub(super) fn typed<T: DeserializeOwned>(v: &Value, path: &Path) -> Result<T, ReportError> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let field = e.path().to_string();
        ReportError::Field {
            path: path.to_path_buf(),
            field: if field == "." { String::new() } else { field },
            source: e.into_inner(),
        }
    })
}

/// Reads a pose or depth report, telling them apart by their headline key.
pub fn read_report(path: &Path) -> Result<ReportIn, ReportError> {
    let v = read_json(path)?;
    if v.get("snippet_ate").is_some() {
        Ok(ReportIn::Pose(typed(&v, path)?))
    } else if v.get("abs_rel").is_some() {
        Ok(ReportIn::Depth(typed(&v, path)?))
    } else {
        Err(ReportError::NotAReport {
            path: path.to_path_buf(),
        })
    }
}

impl PoseSummary {
    /// The table's record of pose report `r`, read from `file`.
    pub fn from_report(r: &PoseReportIn, file: &Path) -> Self {
        let baseline = r.baseline.as_ref();
        let baseline_snippet_mean = baseline.and_then(|b| b.snippet_ate.mean);
        let ratio_to_baseline = match (r.snippet_ate.mean, baseline_snippet_mean) {
            (Some(m), Some(b)) if b > 0.0 => Some(m / b),
            _ => None,
        };
        Self {
            file: file.display().to_string(),
            sequence: r
                .sequence
                .clone()
                .or_else(|| r.gt.clone())
                .unwrap_or_default(),
            snippet_len: r.snippet_ate.len,
            snippet_source: r.snippet_ate.source.clone().unwrap_or_default(),
            windows: r.snippet_ate.count,
            snippet_mean: r.snippet_ate.mean,
            snippet_std: r.snippet_ate.std,
            per_step_mean: r
                .per_step
                .iter()
                .flatten()
                .map(|s| s.snippet_ate_mean)
                .collect(),
            ate_align: r.ate.align.clone().unwrap_or_default(),
            ate_rmse: r.ate.rmse,
            kitti_align: r.kitti.align.clone().unwrap_or_default(),
            t_err_pct: r.kitti.t_err_pct,
            r_err_deg_per_100m: r.kitti.r_err_deg_per_100m,
            baseline_snippet_mean,
            baseline_snippet_std: baseline.and_then(|b| b.snippet_ate.std),
            baseline_ate_rmse: baseline.map(|b| b.ate.rmse),
            ratio_to_baseline,
        }
    }
}

impl DepthSummary {
    /// The table's record of depth report `r`, read from `file`.
    pub fn from_report(r: &DepthReportIn, file: &Path) -> Self {
        Self {
            file: file.display().to_string(),
            split: r.split.clone().unwrap_or_default(),
            count: r.count,
            median_scaling: r.median_scaling.unwrap_or(true),
            abs_rel: r.abs_rel,
            sq_rel: r.sq_rel,
            rmse: r.rmse,
            rmse_log: r.rmse_log,
            a1: r.a1,
            a2: r.a2,
            a3: r.a3,
        }
    }
}
