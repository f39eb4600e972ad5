//! The pose-evaluation report shared by `vo eval-pose` on files and on a model: one struct tree
//! that serialises to the documented JSON and prints as one readable table (docs/protocols.md §7).

use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize, Serializer};

use crate::align::Alignment;
use crate::ate::{ate, snippet_ate, SnippetAte};
use crate::error::{MetricsError, Result};
use crate::kitti::{kitti_drift, kitti_drift_partial, KittiDrift, LengthDrift, KITTI_LENGTHS};
use crate::rpe::{rpe, RpeUnit};
use crate::traj::Associated;

/// What [`evaluate`] computes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalOptions {
    /// Alignment of the full-trajectory ATE, the KITTI drift and the RPE.
    pub alignment: Alignment,
    /// Window length of the snippet ATE (frames).
    pub snippet_len: usize,
    /// RPE delta.
    pub rpe_delta: f64,
    /// Unit of the RPE delta.
    pub rpe_unit: RpeUnit,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            alignment: Alignment::Sim3,
            snippet_len: 5,
            rpe_delta: 1.0,
            rpe_unit: RpeUnit::Frames,
        }
    }
}

/// Snippet ATE section (`"snippet_ate"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SnippetAteReport {
    /// Window length in frames.
    pub len: usize,
    /// Number of windows.
    pub count: usize,
    /// Mean over windows (null without windows).
    pub mean: Option<f64>,
    /// Population std over windows (null without windows).
    pub std: Option<f64>,
    /// Where the windows come from (trajectory windows, a 5-frame model, chained 3-frame poses…).
    pub source: String,
}

impl SnippetAteReport {
    /// Builds the section from computed windows and a description of their source.
    pub fn new(s: &SnippetAte, source: impl Into<String>) -> Self {
        SnippetAteReport {
            len: s.len,
            count: s.count(),
            mean: s.mean,
            std: s.std,
            source: source.into(),
        }
    }
}

/// Full-trajectory ATE section (`"ate"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AteReport {
    /// Alignment used.
    pub align: Alignment,
    /// True RMSE of the position errors (metres).
    pub rmse: f64,
    /// Mean position error.
    pub mean: f64,
    /// Median position error.
    pub median: f64,
    /// Population std of the position errors.
    pub std: f64,
    /// Smallest position error.
    pub min: f64,
    /// Largest position error.
    pub max: f64,
    /// Fitted scale (1 for none, origin, se3).
    pub scale: f64,
    /// Fitted rotation, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Fitted translation.
    pub translation: [f64; 3],
    /// RMSE of the orientation error after alignment (degrees).
    pub rot_rmse_deg: f64,
    /// Number of poses.
    pub count: usize,
    /// True when the fitted rotation is not unique (two poses, or a straight line); absent
    /// otherwise, so the reports of well-posed fits are unchanged.
    #[serde(default, skip_serializing_if = "is_false")]
    pub degenerate: bool,
    /// Why the alignment is degenerate (present only with `degenerate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub degenerate_reason: Option<String>,
}

/// Refuses a report holding NaN or an infinity where a number belongs (absent values, such as
/// a drift with no segment, stay `None`): a report that exits 0 never prints `null` for a number.
fn check_finite(report: &PoseReport) -> Result<()> {
    let a = &report.ate;
    let s = &report.snippet_ate;
    let k = &report.kitti;
    let r = &report.rpe;
    let mut named: Vec<(&str, f64)> = vec![
        ("ate.rmse", a.rmse),
        ("ate.mean", a.mean),
        ("ate.median", a.median),
        ("ate.std", a.std),
        ("ate.min", a.min),
        ("ate.max", a.max),
        ("ate.scale", a.scale),
        ("ate.rot_rmse_deg", a.rot_rmse_deg),
    ];
    named.extend(a.rotation.iter().flatten().map(|&v| ("ate.rotation", v)));
    named.extend(a.translation.iter().map(|&v| ("ate.translation", v)));
    for (name, v) in [
        ("snippet_ate.mean", s.mean),
        ("snippet_ate.std", s.std),
        ("kitti.t_err_pct", k.t_err_pct),
        ("kitti.r_err_deg_per_100m", k.r_err_deg_per_100m),
        ("rpe.trans_rmse", r.trans_rmse),
        ("rpe.rot_rmse_deg", r.rot_rmse_deg),
        ("rpe.trans_mean", r.trans_mean),
        ("rpe.rot_mean_deg", r.rot_mean_deg),
    ] {
        named.extend(v.map(|v| (name, v)));
    }
    match named.into_iter().find(|(_, v)| !v.is_finite()) {
        Some((name, v)) => Err(MetricsError::NonFinite(format!(
            "{name} came out {v}: the trajectories' numbers are too large or too small for \
             double precision — rescale them"
        ))),
        None => Ok(()),
    }
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// KITTI devkit drift section (`"kitti"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KittiReport {
    /// Alignment applied before the devkit metric (`none` is the devkit itself).
    pub align: Alignment,
    /// Mean translation drift (%); null without segments.
    pub t_err_pct: Option<f64>,
    /// Mean rotation drift (deg/100 m); null without segments.
    pub r_err_deg_per_100m: Option<f64>,
    /// Number of (first frame, length) segments.
    pub segments: usize,
    /// One row per segment length 100..800 m.
    pub per_length: Vec<LengthDrift>,
}

fn integral_as_int<S: Serializer>(v: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        s.serialize_i64(*v as i64)
    } else {
        s.serialize_f64(*v)
    }
}

/// Relative pose error section (`"rpe"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RpeReport {
    /// Delta between the poses of a pair (an integer for frames).
    #[serde(serialize_with = "integral_as_int")]
    pub delta: f64,
    /// Unit of `delta`.
    pub unit: RpeUnit,
    /// Alignment applied first (only its scale matters for relative poses).
    pub align: Alignment,
    /// Translation RMSE (metres); null without pairs.
    pub trans_rmse: Option<f64>,
    /// Rotation RMSE (degrees); null without pairs.
    pub rot_rmse_deg: Option<f64>,
    /// Mean translation error (metres); null without pairs.
    pub trans_mean: Option<f64>,
    /// Mean rotation error (degrees); null without pairs.
    pub rot_mean_deg: Option<f64>,
    /// Number of pairs.
    pub pairs: usize,
}

/// How the estimate was brought to a scale before the protocols ran (`--scale`, issue 20;
/// docs/protocols.md §7 "Scale and units").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScaleNote {
    /// The mode: `gt`, `median`, `camera-height:H` or `none`.
    pub mode: String,
    /// The factor applied to the estimated positions (null for `gt`, where each protocol fits
    /// its own).
    pub factor: Option<f64>,
    /// Units of the scaled estimate.
    pub units: String,
    /// How the factor was found and what it changes.
    pub how: String,
}

/// Every pose protocol's result for one trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseReport {
    /// Ground-truth source (a file name, a sequence…).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gt: Option<String>,
    /// Estimate source.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pred: Option<String>,
    /// The device the networks ran on, when a model made the estimate (set by the caller,
    /// issue 23: `cpu`, `cuda:0 (GPU name)`); absent for trajectory files and older reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// Number of associated pose pairs.
    pub pairs: usize,
    /// SfMLearner snippet ATE.
    pub snippet_ate: SnippetAteReport,
    /// Full-trajectory ATE.
    pub ate: AteReport,
    /// KITTI devkit drift.
    pub kitti: KittiReport,
    /// Relative pose error.
    pub rpe: RpeReport,
    /// The scale mode (set by the caller; absent in reports written before issue 20).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<ScaleNote>,
}

/// The KITTI drift of the aligned estimate: over the whole ground-truth sequence when the
/// association kept it (kitti-odom-eval's rule for a partial estimate), else over the pairs.
fn drift_of(assoc: &Associated, aligned: &[vo_geometry::Se3]) -> Result<KittiDrift> {
    match (&assoc.gt_sequence, &assoc.frame_index) {
        (Some(gt_seq), Some(ix)) => {
            let mut pred_at = vec![None; gt_seq.len()];
            for (&i, p) in ix.iter().zip(aligned) {
                let slot = pred_at.get_mut(i).ok_or_else(|| {
                    MetricsError::input(format!(
                        "estimated frame {i} is beyond the {} ground-truth frames",
                        gt_seq.len()
                    ))
                })?;
                *slot = Some(*p);
            }
            kitti_drift_partial(gt_seq, &pred_at)
        }
        _ => kitti_drift(&assoc.t_world_cam_gt, aligned),
    }
}

/// Runs every pose protocol on associated poses (snippet windows taken from the trajectory).
pub fn evaluate(assoc: &Associated, opts: &EvalOptions) -> Result<PoseReport> {
    if assoc.len() < 2 {
        return Err(MetricsError::input(format!(
            "only {} associated pose pair(s): need at least 2",
            assoc.len()
        )));
    }
    let snip = snippet_ate(assoc, opts.snippet_len)?;
    let a = ate(assoc, opts.alignment)?;
    let aligned = a.sim3.apply_poses(&assoc.t_world_cam_pred);
    let drift = drift_of(assoc, &aligned)?;
    let r = rpe(
        &assoc.t_world_cam_gt,
        &aligned,
        opts.rpe_delta,
        opts.rpe_unit,
    )?;
    let m = a.sim3.rotation;
    let report = PoseReport {
        gt: None,
        pred: None,
        device: None,
        pairs: assoc.len(),
        snippet_ate: SnippetAteReport::new(
            &snip,
            "trajectory windows, each re-based to its first frame",
        ),
        ate: AteReport {
            align: a.alignment,
            rmse: a.stats.rmse,
            mean: a.stats.mean,
            median: a.stats.median,
            std: a.stats.std,
            min: a.stats.min,
            max: a.stats.max,
            scale: a.sim3.scale,
            rotation: [
                [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
                [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
                [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
            ],
            translation: [
                a.sim3.translation.x,
                a.sim3.translation.y,
                a.sim3.translation.z,
            ],
            rot_rmse_deg: a.rot_rmse_deg,
            count: a.stats.count,
            degenerate: a.degenerate.is_some(),
            degenerate_reason: a.degenerate.clone(),
        },
        kitti: KittiReport {
            align: opts.alignment,
            t_err_pct: drift.t_err_pct,
            r_err_deg_per_100m: drift.r_err_deg_per_100m,
            segments: drift.segments.len(),
            per_length: drift.per_length,
        },
        rpe: RpeReport {
            delta: opts.rpe_delta,
            unit: opts.rpe_unit,
            align: opts.alignment,
            trans_rmse: r.trans.map(|s| s.rmse),
            rot_rmse_deg: r.rot_deg.map(|s| s.rmse),
            trans_mean: r.trans.map(|s| s.mean),
            rot_mean_deg: r.rot_deg.map(|s| s.mean),
            pairs: r.pairs.len(),
        },
        scale: None,
    };
    check_finite(&report)?;
    Ok(report)
}

fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) => format!("{x:.digits$}"),
        None => "n/a".to_string(),
    }
}

impl PoseReport {
    /// The report as pretty-printed JSON.
    pub fn to_json(&self) -> String {
        // Serialising plain structs of numbers and strings cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Writes the JSON report to a file.
    pub fn write_json(&self, path: &Path) -> Result<()> {
        let text = self.to_json() + "\n";
        crate::traj::write_file(path, text.as_bytes())
    }

    /// One readable table: every protocol with its name, its alignment and the fitted scale.
    pub fn table(&self) -> String {
        let mut out = String::new();
        if let (Some(g), Some(p)) = (&self.gt, &self.pred) {
            let _ = writeln!(out, "ground truth: {g}");
            let _ = writeln!(out, "estimate:     {p}");
        }
        if let Some(d) = &self.device {
            let _ = writeln!(out, "device:       {d}");
        }
        let _ = writeln!(out, "associated pose pairs: {}", self.pairs);
        if let Some(sc) = &self.scale {
            let factor = sc
                .factor
                .map(|f| format!(", factor {f:.6}"))
                .unwrap_or_default();
            let _ = writeln!(out, "scale: {}{factor}, {}; {}", sc.mode, sc.units, sc.how);
        }
        let rows: Vec<[String; 3]> = {
            let s = &self.snippet_ate;
            let a = &self.ate;
            let k = &self.kitti;
            let r = &self.rpe;
            let delta = if r.delta.fract() == 0.0 {
                format!("{}", r.delta as i64)
            } else {
                format!("{}", r.delta)
            };
            vec![
                [
                    format!("snippet ATE, {} frames (SfMLearner, sqrt(SSE)/n)", s.len),
                    "per-window LS scale".to_string(),
                    format!(
                        "mean {} ± {} m over {} windows ({})",
                        opt(s.mean, 4),
                        opt(s.std, 4),
                        s.count,
                        s.source
                    ),
                ],
                [
                    "ATE, full trajectory (RMSE)".to_string(),
                    format!("{} (scale {:.6})", a.align, a.scale),
                    format!(
                        "rmse {:.6} m, mean {:.6}, median {:.6}, std {:.6}, min {:.6}, max {:.6}; \
                         rotation rmse {}",
                        a.rmse,
                        a.mean,
                        a.median,
                        a.std,
                        a.min,
                        a.max,
                        if a.degenerate {
                            "n/a (degenerate alignment)".to_string()
                        } else {
                            format!("{:.4} deg", a.rot_rmse_deg)
                        }
                    ),
                ],
                [
                    "KITTI drift (devkit, 100..800 m)".to_string(),
                    format!("{} (scale {:.6})", k.align, a.scale),
                    format!(
                        "t_err {} %, r_err {} deg/100 m over {} segments",
                        opt(k.t_err_pct, 4),
                        opt(k.r_err_deg_per_100m, 4),
                        k.segments
                    ),
                ],
                [
                    format!("RPE, delta {delta} {} (evo)", r.unit),
                    format!("{} (scale {:.6})", r.align, a.scale),
                    format!(
                        "trans rmse {} m, rot rmse {} deg over {} pairs",
                        opt(r.trans_rmse, 6),
                        opt(r.rot_rmse_deg, 4),
                        r.pairs
                    ),
                ],
            ]
        };
        let w0 = rows
            .iter()
            .map(|r| r[0].chars().count())
            .max()
            .unwrap_or(0)
            .max(8);
        let w1 = rows
            .iter()
            .map(|r| r[1].chars().count())
            .max()
            .unwrap_or(0)
            .max(9);
        let _ = writeln!(out, "{:<w0$}  {:<w1$}  result", "protocol", "alignment");
        let _ = writeln!(
            out,
            "{}  {}  {}",
            "-".repeat(w0),
            "-".repeat(w1),
            "-".repeat(6)
        );
        for r in &rows {
            let _ = writeln!(out, "{:<w0$}  {:<w1$}  {}", r[0], r[1], r[2]);
        }
        if let Some(why) = &self.ate.degenerate_reason {
            let _ = writeln!(
                out,
                "warning: degenerate {} alignment: {why}",
                self.ate.align
            );
        }
        if self.kitti.segments > 0 {
            let _ = writeln!(out, "KITTI drift per segment length:");
            let _ = writeln!(out, "  length  segments  t_err %  r_err deg/100m");
            for row in &self.kitti.per_length {
                let _ = writeln!(
                    out,
                    "  {:>4} m  {:>8}  {:>7}  {:>14}",
                    row.length_m,
                    row.segments,
                    opt(row.t_err_pct, 4),
                    opt(row.r_err_deg_per_100m, 4)
                );
            }
        } else {
            let _ = writeln!(
                out,
                "KITTI drift: no segment of {}..{} m fits in this trajectory",
                KITTI_LENGTHS[0],
                KITTI_LENGTHS[KITTI_LENGTHS.len() - 1]
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};
    use vo_geometry::Se3;

    fn line(n: usize, scale: f64) -> Vec<Se3> {
        (0..n)
            .map(|k| {
                Se3::new(
                    Matrix3::identity(),
                    Vector3::new(0.0, 0.0, scale * k as f64),
                )
            })
            .collect()
    }

    #[test]
    fn degenerate_alignment_is_reported_in_json_and_text() {
        for n in [2, 12] {
            let assoc = Associated::from_poses(line(n, 1.0), line(n, 0.5)).unwrap();
            let report = evaluate(&assoc, &EvalOptions::default()).unwrap();
            let v: serde_json::Value = serde_json::from_str(&report.to_json()).unwrap();
            assert_eq!(v["ate"]["degenerate"], true, "{v}");
            let why = v["ate"]["degenerate_reason"].as_str().unwrap();
            assert!(why.contains("rank"), "{why}");
            assert!(v["ate"]["rmse"].is_number());
            let table = report.table();
            assert!(
                table.contains("warning: degenerate sim3 alignment"),
                "{table}"
            );
            assert!(table.contains("rotation rmse n/a"), "{table}");
        }
    }

    #[test]
    fn overflowing_positions_are_an_error_not_a_null_in_the_report() {
        let curve = |f: f64| -> Vec<Se3> {
            (0..12)
                .map(|k| {
                    let k = k as f64;
                    Se3::new(
                        Matrix3::identity(),
                        Vector3::new(f * k.sin(), f * 0.1 * k, f * k),
                    )
                })
                .collect()
        };
        let mut refused = 0;
        for a in [
            Alignment::None,
            Alignment::Origin,
            Alignment::Scale,
            Alignment::Se3,
            Alignment::Sim3,
        ] {
            for (gt, pred) in [(curve(1.0), curve(1e160)), (curve(1e160), curve(1.0))] {
                let assoc = Associated::from_poses(gt, pred).unwrap();
                let opts = EvalOptions {
                    alignment: a,
                    ..EvalOptions::default()
                };
                match evaluate(&assoc, &opts) {
                    Err(MetricsError::NonFinite(msg)) => {
                        assert!(msg.contains("rescale"), "{msg}");
                        refused += 1;
                    }
                    Err(e) => panic!("{a}: not a NonFinite error: {e}"),
                    // A finite result computed stably is the other acceptable outcome.
                    Ok(r) => {
                        check_finite(&r).unwrap();
                        assert!(!r.to_json().contains("NaN"));
                    }
                }
            }
        }
        assert!(refused >= 5, "only {refused} of 10 refused");
    }

    #[test]
    fn well_posed_reports_have_no_degenerate_keys() {
        let curve: Vec<Se3> = (0..12)
            .map(|k| {
                let k = k as f64;
                Se3::new(Matrix3::identity(), Vector3::new(k.sin(), 0.1 * k, k))
            })
            .collect();
        let assoc = Associated::from_poses(curve.clone(), curve).unwrap();
        let json = evaluate(&assoc, &EvalOptions::default()).unwrap().to_json();
        assert!(!json.contains("degenerate"), "{json}");
        let back: PoseReport = serde_json::from_str(&json).unwrap();
        assert!(!back.ate.degenerate);
    }
}
