//! Scale modes and units (`--scale median|gt|camera-height:H|none`, issue 20;
//! docs/protocols.md §7 "Scale and units"): what each mode means for a depth map and for a
//! trajectory, and the camera-height scale — a ground plane fitted to the lower part of a
//! predicted depth map (seeded RANSAC, then least squares), whose distance d from the camera
//! gives s = H / d.

use std::fmt;

use nalgebra::{Matrix3, Vector3};
use serde::{Serialize, Serializer};
use vo_data::DepthMap;
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::rng::Pcg32;
use vo_geometry::Se3;
use vo_metrics::{
    ate, depth_errors, resize_bilinear, Alignment, Associated, DepthEvalOptions, MetricsError,
    ScaleNote,
};

use crate::error::{EvalError, Result as EvalResult};

/// Errors of parsing a scale mode and of recovering a scale.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScaleError {
    /// The `--scale` text is not a mode.
    #[error(
        "--scale '{text}': {why} (expected median, gt, camera-height:H with H in metres, e.g. \
         camera-height:1.65, or none)"
    )]
    BadMode {
        /// The text given.
        text: String,
        /// What is wrong with it.
        why: String,
    },
    /// The mode needs ground truth that this command does not have.
    #[error("--scale {mode} needs ground truth, which {command} does not have (use {instead})")]
    NeedsGroundTruth {
        /// The mode asked for.
        mode: String,
        /// The command.
        command: String,
        /// The modes that work here.
        instead: String,
    },
    /// No ground plane could be fitted.
    #[error("camera-height scale: {what}: {why}")]
    NoGroundPlane {
        /// The depth map (frame name).
        what: String,
        /// Why the fit failed.
        why: String,
    },
}

/// How predictions are brought to a scale (docs/protocols.md §7 "Scale and units").
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScaleMode {
    /// Each depth map by its own median ratio to the GT (the Eigen protocol); a trajectory by
    /// the median ratio of GT to predicted frame-to-frame step lengths.
    Median,
    /// One factor from the ground truth: for depth, the median of the per-image median ratios
    /// over the split; for trajectories, the scale the protocol itself fits (per-window least
    /// squares for the snippet ATE, the alignment's Sim(3)/scale fit otherwise).
    Gt,
    /// The camera is this many metres above a ground plane fitted to the predicted depth.
    CameraHeight(f64),
    /// The network's own units.
    None,
}

impl ScaleMode {
    /// Parses `median`, `gt`, `camera-height:H` (H a positive finite number of metres) or `none`.
    pub fn parse(text: &str) -> Result<Self, ScaleError> {
        let bad = |why: &str| ScaleError::BadMode {
            text: text.to_string(),
            why: why.to_string(),
        };
        match text.trim() {
            "median" => Ok(ScaleMode::Median),
            "gt" => Ok(ScaleMode::Gt),
            "none" => Ok(ScaleMode::None),
            t => match t.strip_prefix("camera-height") {
                Some(rest) => {
                    let h = rest
                        .strip_prefix(':')
                        .ok_or_else(|| bad("camera-height needs a height, camera-height:H"))?;
                    let h: f64 = h
                        .trim()
                        .parse()
                        .map_err(|_| bad(&format!("height '{h}' is not a number")))?;
                    if !(h.is_finite() && h > 0.0) {
                        return Err(bad(&format!(
                            "height {h} must be a positive number of metres"
                        )));
                    }
                    Ok(ScaleMode::CameraHeight(h))
                }
                None => Err(bad("unknown mode")),
            },
        }
    }

    /// Whether the mode needs ground truth.
    pub fn needs_gt(self) -> bool {
        matches!(self, ScaleMode::Median | ScaleMode::Gt)
    }

    /// Refuses a mode that needs ground truth on a command without it.
    pub fn require_no_gt(self, command: &str, instead: &str) -> Result<Self, ScaleError> {
        if self.needs_gt() {
            return Err(ScaleError::NeedsGroundTruth {
                mode: self.to_string(),
                command: command.to_string(),
                instead: instead.to_string(),
            });
        }
        Ok(self)
    }

    /// The units of scaled output, as reports and file headers name them.
    pub fn units(self) -> String {
        match self {
            ScaleMode::CameraHeight(h) => format!("metres (camera-height {h} m)"),
            ScaleMode::Median => "metres (median-scaled to ground truth)".to_string(),
            ScaleMode::Gt => "metres (scale fitted to ground truth)".to_string(),
            ScaleMode::None => "model units".to_string(),
        }
    }
}

impl fmt::Display for ScaleMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScaleMode::Median => write!(f, "median"),
            ScaleMode::Gt => write!(f, "gt"),
            ScaleMode::CameraHeight(h) => write!(f, "camera-height:{h}"),
            ScaleMode::None => write!(f, "none"),
        }
    }
}

impl Serialize for ScaleMode {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

/// A plane `n·x = d` (unit normal n pointing down, away from the camera; d > 0 the camera's
/// distance to it) and how well the points support it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneFit {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Distance of the camera centre from the plane.
    pub distance: f64,
    /// Points within the inlier band.
    pub inliers: usize,
    /// Points offered.
    pub points: usize,
}

/// Ground-plane fit settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneFitOptions {
    /// RANSAC hypotheses.
    pub iterations: usize,
    /// Inlier band as a fraction of the hypothesis' own distance (scale-free: depth maps come in
    /// any unit).
    pub rel_threshold: f64,
    /// Largest angle (degrees) between the normal and the camera's down axis (+y): keeps walls
    /// and car sides out.
    pub max_tilt_deg: f64,
    /// Fewest inliers, as a fraction of the points, for a fit to count.
    pub min_inlier_frac: f64,
    /// RANSAC seed.
    pub seed: u64,
}

impl Default for PlaneFitOptions {
    fn default() -> Self {
        PlaneFitOptions {
            iterations: 300,
            rel_threshold: 0.03,
            max_tilt_deg: 25.0,
            min_inlier_frac: 0.2,
            seed: 0,
        }
    }
}

/// The fraction of image rows, from the top, above which no ground is looked for.
pub const GROUND_ROWS_FROM: f64 = 0.6;
/// Columns used for the ground, as a centred fraction of the width (parked cars and walls sit
/// at the sides).
pub const GROUND_COLUMNS: f64 = 0.6;
/// At most this many back-projected points feed one fit (an even sub-grid).
pub const MAX_GROUND_POINTS: usize = 4000;

/// The least-squares plane through `pts` (the centroid and the smallest-eigenvalue direction),
/// oriented to point down (+y).
fn least_squares_plane(pts: &[Vector3<f64>]) -> Option<(Vector3<f64>, f64)> {
    if pts.len() < 3 {
        return None;
    }
    let c = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = p - c;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    if n.y < 0.0 {
        n = -n;
    }
    let d = n.dot(&c);
    (n.norm() > 0.5 && d.is_finite()).then_some((n.normalize(), d))
}

fn inliers_of(pts: &[Vector3<f64>], n: &Vector3<f64>, d: f64, band: f64) -> Vec<Vector3<f64>> {
    pts.iter()
        .filter(|p| (n.dot(p) - d).abs() <= band)
        .copied()
        .collect()
}

/// Fits the ground plane to camera-frame points: RANSAC over 3-point hypotheses whose normal is
/// within `max_tilt_deg` of the down axis and which lie below the camera, then two rounds of
/// least squares on the inliers.
pub fn fit_ground_plane(pts: &[Vector3<f64>], opts: &PlaneFitOptions) -> Result<PlaneFit, String> {
    if pts.len() < 3 {
        return Err(format!("{} valid points, need at least 3", pts.len()));
    }
    let cos_tilt = opts.max_tilt_deg.to_radians().cos();
    let mut rng = Pcg32::new(opts.seed, 0x6772_6f75_6e64);
    let mut best: Option<(usize, Vector3<f64>, f64)> = None;
    for _ in 0..opts.iterations {
        let pick = |rng: &mut Pcg32| pts[rng.below(pts.len() as u64) as usize];
        let (a, b, c) = (pick(&mut rng), pick(&mut rng), pick(&mut rng));
        let cross = (b - a).cross(&(c - a));
        let norm = cross.norm();
        if !(norm.is_finite() && norm > 1e-12) {
            continue;
        }
        let mut n = cross / norm;
        if n.y < 0.0 {
            n = -n;
        }
        let d = n.dot(&a);
        if n.y < cos_tilt || d <= 0.0 {
            continue;
        }
        let band = opts.rel_threshold * d;
        let count = pts.iter().filter(|p| (n.dot(p) - d).abs() <= band).count();
        if best.is_none_or(|(c, _, _)| count > c) {
            best = Some((count, n, d));
        }
    }
    let (_, mut n, mut d) =
        best.ok_or("no near-horizontal plane below the camera among the samples")?;
    for _ in 0..2 {
        let inl = inliers_of(pts, &n, d, opts.rel_threshold * d);
        let Some((n2, d2)) = least_squares_plane(&inl) else {
            break;
        };
        if d2 <= 0.0 || n2.y < cos_tilt {
            break;
        }
        (n, d) = (n2, d2);
    }
    let inliers = inliers_of(pts, &n, d, opts.rel_threshold * d).len();
    if (inliers as f64) < opts.min_inlier_frac * pts.len() as f64 {
        return Err(format!(
            "the best plane holds {inliers} of {} points (< {:.0} %): no clear ground in the \
             lower image",
            pts.len(),
            opts.min_inlier_frac * 100.0
        ));
    }
    Ok(PlaneFit {
        normal: n,
        distance: d,
        inliers,
        points: pts.len(),
    })
}

/// Back-projects the lower, central region of `depth` (`k` at the depth map's own size) to
/// camera-frame points, skipping pixels without a positive finite depth.
pub fn ground_points(depth: &DepthMap, k: &Intrinsics) -> Vec<Vector3<f64>> {
    let (w, h) = (depth.width, depth.height);
    let r0 = (GROUND_ROWS_FROM * h as f64) as usize;
    let margin = (0.5 * (1.0 - GROUND_COLUMNS) * w as f64) as usize;
    let (c0, c1) = (margin, w.saturating_sub(margin));
    let region = (h.saturating_sub(r0)) * c1.saturating_sub(c0);
    let stride = ((region as f64 / MAX_GROUND_POINTS as f64).sqrt().ceil() as usize).max(1);
    let mut pts = Vec::new();
    for r in (r0..h).step_by(stride) {
        for c in (c0..c1).step_by(stride) {
            let z = depth.data[r * w + c] as f64;
            if z.is_finite() && z > 0.0 {
                pts.push(Vector3::new(
                    (c as f64 - k.cx) / k.fx * z,
                    (r as f64 - k.cy) / k.fy * z,
                    z,
                ));
            }
        }
    }
    pts
}

/// The camera-height scale of one depth map: s = H / d for the fitted ground plane at distance
/// d. `k` is at the depth map's own size; `what` names the map in errors.
pub fn camera_height_scale(
    depth: &DepthMap,
    k: &Intrinsics,
    height_m: f64,
    what: &str,
) -> Result<(f64, PlaneFit), ScaleError> {
    let pts = ground_points(depth, k);
    let fit = fit_ground_plane(&pts, &PlaneFitOptions::default()).map_err(|why| {
        ScaleError::NoGroundPlane {
            what: what.to_string(),
            why,
        }
    })?;
    Ok((height_m / fit.distance, fit))
}

/// The camera-height scale of a sequence: the median of the per-frame scales over the frames
/// where a ground plane was found (a frame without one is skipped; none at all is an error).
/// Returns the scale and how many frames gave one.
pub fn sequence_camera_height_scale(
    depths: &[DepthMap],
    k: &Intrinsics,
    height_m: f64,
) -> Result<(f64, usize), ScaleError> {
    let mut scales = Vec::new();
    let mut last_err = None;
    for (i, d) in depths.iter().enumerate() {
        match camera_height_scale(d, k, height_m, &format!("frame {i}")) {
            Ok((s, _)) => scales.push(s),
            Err(e) => last_err = Some(e),
        }
    }
    if scales.is_empty() {
        return Err(last_err.unwrap_or(ScaleError::NoGroundPlane {
            what: "the sequence".into(),
            why: "no depth maps".into(),
        }));
    }
    Ok((median(&mut scales), scales.len()))
}

/// The median of `v` (the mean of the middle two for an even count); `v` is reordered.
pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The median ratio of GT to predicted frame-to-frame step lengths (steps where either moves
/// less than 1e-9 are left out): the `median` scale of a trajectory.
pub fn trajectory_median_scale(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred: &[Se3],
) -> Result<f64, ScaleError> {
    let mut ratios: Vec<f64> = t_world_cam_gt
        .windows(2)
        .zip(t_world_cam_pred.windows(2))
        .filter_map(|(g, p)| {
            let (dg, dp) = (
                (g[1].translation - g[0].translation).norm(),
                (p[1].translation - p[0].translation).norm(),
            );
            (dg > 1e-9 && dp > 1e-9).then_some(dg / dp)
        })
        .collect();
    if ratios.is_empty() {
        return Err(ScaleError::NoGroundPlane {
            what: "median trajectory scale".into(),
            why: "neither trajectory moves between any two frames".into(),
        });
    }
    Ok(median(&mut ratios))
}

/// The trajectory with every camera position multiplied by `s` (a similarity about the first
/// camera's world origin; rotations unchanged).
pub fn scale_positions(t_world_cam: &[Se3], s: f64) -> Vec<Se3> {
    t_world_cam
        .iter()
        .map(|t| Se3::new(t.rotation, t.translation * s))
        .collect()
}

/// Without the alignment's own scale fit, for an estimate already brought to a scale: `sim3` →
/// `se3`, `scale` → `origin`; the others fit no scale anyway.
pub fn scale_free(a: Alignment) -> Alignment {
    match a {
        Alignment::Sim3 => Alignment::Se3,
        Alignment::Scale => Alignment::Origin,
        other => other,
    }
}

/// What a trajectory-scale computation may use: the ground truth (one pose per estimated pose)
/// and predicted depth maps with the intrinsics at their size.
#[derive(Debug, Clone, Copy, Default)]
pub struct ScaleInputs<'a> {
    /// GT `t_world_cam`, paired with the estimate.
    pub t_world_cam_gt: Option<&'a [Se3]>,
    /// Predicted depth maps of (some of) the sequence's frames.
    pub depths: Option<&'a [DepthMap]>,
    /// Intrinsics at the depth maps' size.
    pub k_depth: Option<Intrinsics>,
}

/// The factor that brings the estimated positions to the mode's scale, and how it was found
/// (docs/protocols.md §7 "Scale and units"): `gt` the Sim(3) scale fitted to the GT, `median`
/// the median GT/estimate step-length ratio, `camera-height:H` the median per-frame ground-plane
/// scale, `none` 1. `command` names the caller in errors.
pub fn trajectory_factor(
    mode: ScaleMode,
    t_world_cam_pred: &[Se3],
    inputs: &ScaleInputs<'_>,
    command: &str,
) -> EvalResult<(f64, String)> {
    let need_gt = || {
        inputs
            .t_world_cam_gt
            .ok_or_else(|| ScaleError::NeedsGroundTruth {
                mode: mode.to_string(),
                command: command.to_string(),
                instead: "none or camera-height:H".to_string(),
            })
    };
    Ok(match mode {
        ScaleMode::None => (1.0, "no scaling: the network's own units".to_string()),
        ScaleMode::Gt => {
            let gt = need_gt()?;
            let assoc = Associated::from_poses(gt.to_vec(), t_world_cam_pred.to_vec())?;
            let a = ate(&assoc, Alignment::Sim3)?;
            (
                a.sim3.scale,
                "the Sim(3) (Umeyama) scale fitted to the ground truth".into(),
            )
        }
        ScaleMode::Median => {
            let gt = need_gt()?;
            (
                trajectory_median_scale(gt, t_world_cam_pred)?,
                "the median ratio of GT to estimated frame-to-frame step lengths".into(),
            )
        }
        ScaleMode::CameraHeight(h) => {
            let (Some(depths), Some(k)) = (inputs.depths, inputs.k_depth) else {
                return Err(EvalError::Input(format!(
                    "--scale {mode} needs the model's depth maps, which {command} does not have (run it on a model, or use gt, median or none)"
                )));
            };
            let (s, used) = sequence_camera_height_scale(depths, &k, h)?;
            (
                s,
                format!(
                    "H / d for the ground plane fitted to the predicted depth, median over {used} of {} frames",
                    depths.len()
                ),
            )
        }
    })
}

/// The report note of a mode with the factor it applied (None where each protocol fits its own).
pub fn note(mode: ScaleMode, factor: Option<f64>, how: &str) -> ScaleNote {
    ScaleNote {
        mode: mode.to_string(),
        factor,
        units: mode.units(),
        how: how.to_string(),
    }
}

/// How depth predictions were brought to a scale for the Eigen metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthScaling {
    /// Whether the metrics still median-scale each image (mode `median`).
    pub per_image_median: bool,
    /// The factors applied beforehand, one per prediction (empty for `median` and `none`).
    pub factors: Vec<f64>,
    /// How they were found.
    pub how: String,
}

impl DepthScaling {
    /// The mean applied factor (None when none was applied beforehand).
    pub fn mean_factor(&self) -> Option<f64> {
        (!self.factors.is_empty())
            .then(|| self.factors.iter().sum::<f64>() / self.factors.len() as f64)
    }
}

/// Brings `predictions` to the mode's scale before scoring (docs/protocols.md §7): `median`
/// leaves them to the per-image median scaling of the metrics; `gt` multiplies all by one
/// factor, the median over images of the per-image median ratios; `camera-height:H` each by its
/// own ground-plane scale (`k_pred[i]` at prediction i's size); `none` leaves them as they are.
pub fn scale_depth_predictions(
    mode: ScaleMode,
    gt: &[DepthMap],
    predictions: &mut [DepthMap],
    k_pred: Option<&[Intrinsics]>,
    names: &[String],
    opts: &DepthEvalOptions,
) -> EvalResult<DepthScaling> {
    let scaled = |factors: Vec<f64>, preds: &mut [DepthMap], how: String| {
        for (p, &f) in preds.iter_mut().zip(&factors) {
            p.data.iter_mut().for_each(|v| *v = (*v as f64 * f) as f32);
        }
        DepthScaling {
            per_image_median: false,
            factors,
            how,
        }
    };
    Ok(match mode {
        ScaleMode::Median => DepthScaling {
            per_image_median: true,
            factors: Vec::new(),
            how: "each image by median(gt) / median(pred) over its evaluated pixels (Eigen)".into(),
        },
        ScaleMode::None => DepthScaling {
            per_image_median: false,
            factors: Vec::new(),
            how: "no scaling: the predictions' own units".into(),
        },
        ScaleMode::Gt => {
            let with_median = DepthEvalOptions {
                median_scaling: true,
                ..*opts
            };
            let mut ratios = Vec::new();
            for ((g, p), name) in gt.iter().zip(predictions.iter()).zip(names) {
                let resized = resize_bilinear(&p.data, p.height, p.width, g.height, g.width)?;
                match depth_errors(&g.data, &resized, g.height, g.width, &with_median) {
                    Ok(e) => ratios.push(e.scale),
                    Err(MetricsError::NoValidDepth { .. }) => {}
                    Err(cause) => {
                        return Err(EvalError::Scoring {
                            what: name.clone(),
                            cause,
                        })
                    }
                }
            }
            if ratios.is_empty() {
                return Err(EvalError::NoScorableDepth);
            }
            let n = ratios.len();
            let f = median(&mut ratios);
            scaled(
                vec![f; predictions.len()],
                predictions,
                format!("one factor for the split: the median of {n} per-image median ratios"),
            )
        }
        ScaleMode::CameraHeight(h) => {
            let ks = k_pred
                .filter(|k| k.len() == predictions.len())
                .ok_or_else(|| {
                    EvalError::Input(format!(
                        "--scale {mode} needs the intrinsics of every prediction"
                    ))
                })?;
            let mut factors = Vec::with_capacity(predictions.len());
            for ((p, k), name) in predictions.iter().zip(ks).zip(names) {
                factors.push(camera_height_scale(p, k, h, name)?.0);
            }
            scaled(
                factors,
                predictions,
                format!(
                    "each image by H / d for the ground plane fitted to its own depth (H = {h} m)"
                ),
            )
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_print_and_refuse_bad_values() {
        assert_eq!(ScaleMode::parse("median").unwrap(), ScaleMode::Median);
        assert_eq!(ScaleMode::parse("gt").unwrap(), ScaleMode::Gt);
        assert_eq!(ScaleMode::parse("none").unwrap(), ScaleMode::None);
        let m = ScaleMode::parse("camera-height:1.65").unwrap();
        assert_eq!(m, ScaleMode::CameraHeight(1.65));
        assert_eq!(m.to_string(), "camera-height:1.65");
        assert_eq!(m.units(), "metres (camera-height 1.65 m)");
        assert_eq!(ScaleMode::None.units(), "model units");
        for (bad, why) in [
            ("camera-height:-1", "must be a positive number of metres"),
            ("camera-height:x", "height 'x' is not a number"),
            ("camera-height", "needs a height"),
            ("camera-height:inf", "must be a positive"),
            ("metric", "unknown mode"),
        ] {
            let e = ScaleMode::parse(bad).unwrap_err();
            assert!(matches!(e, ScaleError::BadMode { .. }), "{bad}");
            let msg = e.to_string();
            assert!(msg.contains(why) && msg.contains(bad), "{bad}: {msg}");
            assert!(msg.contains("camera-height:1.65"), "{msg}");
        }
        let e = ScaleMode::Gt
            .require_no_gt("vo infer", "none or camera-height:H")
            .unwrap_err();
        assert!(matches!(e, ScaleError::NeedsGroundTruth { .. }));
        assert_eq!(
            e.to_string(),
            "--scale gt needs ground truth, which vo infer does not have (use none or camera-height:H)"
        );
        assert!(ScaleMode::CameraHeight(1.0).require_no_gt("x", "y").is_ok());
    }

    /// Points on the plane `y = h` tilted by `pitch` about x, with Gaussian noise σ·h and a
    /// fraction of outliers (a wall and random clutter).
    fn noisy_ground(h: f64, pitch: f64, sigma: f64, outlier_frac: f64) -> Vec<Vector3<f64>> {
        let mut rng = Pcg32::new(7, 1);
        let (c, s) = (pitch.cos(), pitch.sin());
        (0..3000)
            .map(|_| {
                if rng.uniform() < outlier_frac {
                    if rng.uniform() < 0.5 {
                        // A wall at x = 3 m, above the road.
                        Vector3::new(3.0, rng.range(-2.0, h), rng.range(4.0, 30.0))
                    } else {
                        Vector3::new(
                            rng.range(-8.0, 8.0),
                            rng.range(-3.0, h),
                            rng.range(2.0, 40.0),
                        )
                    }
                } else {
                    let (x, z) = (rng.range(-6.0, 6.0), rng.range(3.0, 40.0));
                    let y = h + sigma * h * rng.normal();
                    // Rotate the level plane by the pitch about the x axis.
                    Vector3::new(x, c * y - s * z, s * y + c * z)
                }
            })
            .collect()
    }

    #[test]
    fn plane_fit_recovers_height_through_noise_and_outliers() {
        for (h, pitch_deg, sigma, out) in [
            (1.65, 0.0, 0.0, 0.0),
            (1.65, 2.0, 0.01, 0.3),
            (0.37, -3.0, 0.02, 0.4),
            (12.0, 1.0, 0.01, 0.45),
        ] {
            let pts = noisy_ground(h, f64::to_radians(pitch_deg), sigma, out);
            let fit = fit_ground_plane(&pts, &PlaneFitOptions::default()).unwrap();
            let err = (fit.distance / h - 1.0).abs();
            assert!(
                err < 0.005,
                "h {h}, pitch {pitch_deg}, σ {sigma}, outliers {out}: {err}"
            );
            let tilt = fit.normal.y.acos().to_degrees();
            assert!((tilt - pitch_deg.abs()).abs() < 0.3, "tilt {tilt}");
        }
        // The same points and seed give the same fit.
        let pts = noisy_ground(1.65, 0.01, 0.01, 0.3);
        let o = PlaneFitOptions::default();
        assert_eq!(fit_ground_plane(&pts, &o), fit_ground_plane(&pts, &o));
    }

    #[test]
    fn plane_fit_refuses_scenes_without_ground() {
        // Only a vertical wall: no near-horizontal plane.
        let wall: Vec<Vector3<f64>> = (0..500)
            .map(|i| Vector3::new(3.0, (i % 20) as f64 * 0.1 - 1.0, 5.0 + (i / 20) as f64))
            .collect();
        let e = fit_ground_plane(&wall, &PlaneFitOptions::default()).unwrap_err();
        assert!(e.contains("no near-horizontal plane"), "{e}");
        assert!(fit_ground_plane(&wall[..2], &PlaneFitOptions::default())
            .unwrap_err()
            .contains("need at least 3"));
        let blank = DepthMap {
            width: 10,
            height: 10,
            data: vec![0.0; 100],
        };
        let k = Intrinsics::new(5.0, 5.0, 4.5, 4.5);
        let e = camera_height_scale(&blank, &k, 1.65, "a.png").unwrap_err();
        assert!(
            e.to_string().starts_with("camera-height scale: a.png:"),
            "{e}"
        );
    }

    #[test]
    fn median_step_scale_and_position_scaling() {
        let line = |step: f64| -> Vec<Se3> {
            (0..6)
                .map(|k| Se3::new(Matrix3::identity(), Vector3::new(0.0, 0.0, step * k as f64)))
                .collect()
        };
        let s = trajectory_median_scale(&line(1.0), &line(0.25)).unwrap();
        assert!((s - 4.0).abs() < 1e-12);
        let scaled = scale_positions(&line(0.25), s);
        assert!((scaled[5].translation.z - 5.0).abs() < 1e-12);
        assert!(trajectory_median_scale(&line(0.0), &line(1.0)).is_err());
    }
}
