//! Trajectory alignment (docs/protocols.md §7): none, origin, least-squares scale, and Umeyama
//! SE(3) / Sim(3). Every alignment is a similarity `x ↦ s·R·x + t` applied to the estimated poses.

use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use vo_geometry::Se3;

use crate::error::{MetricsError, Result};

/// How an estimate is aligned to the ground truth before errors are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Alignment {
    /// Poses compared as they are.
    None,
    /// The first estimated pose is moved onto the first ground-truth pose (evo `--align_origin`).
    Origin,
    /// Origin alignment, then the least-squares scale `s = Σg·p / Σp²` of the positions relative
    /// to the first frame (kitti-odom-eval `scale`).
    Scale,
    /// Umeyama rotation and translation of the positions.
    Se3,
    /// Umeyama rotation, translation and scale of the positions (monocular default; evo `-as`).
    Sim3,
}

impl Alignment {
    /// The lowercase name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Alignment::None => "none",
            Alignment::Origin => "origin",
            Alignment::Scale => "scale",
            Alignment::Se3 => "se3",
            Alignment::Sim3 => "sim3",
        }
    }
}

impl fmt::Display for Alignment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Alignment {
    type Err = MetricsError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "none" => Ok(Alignment::None),
            "origin" => Ok(Alignment::Origin),
            "scale" => Ok(Alignment::Scale),
            "se3" => Ok(Alignment::Se3),
            "sim3" => Ok(Alignment::Sim3),
            other => Err(MetricsError::input(format!(
                "unknown alignment `{other}` (none, origin, scale, se3, sim3)"
            ))),
        }
    }
}

/// A similarity transform `x ↦ scale·rotation·x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Rotation.
    pub rotation: Matrix3<f64>,
    /// Translation.
    pub translation: Vector3<f64>,
    /// Scale factor.
    pub scale: f64,
}

impl Sim3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Sim3 {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
            scale: 1.0,
        }
    }

    /// Maps a point.
    pub fn apply_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// Maps a camera pose `T_{world←cam}`: the position moves as a point, the orientation rotates.
    pub fn apply_pose(&self, t_world_cam: &Se3) -> Se3 {
        Se3::new(
            self.rotation * t_world_cam.rotation,
            self.apply_point(&t_world_cam.translation),
        )
    }

    /// Maps every pose of a trajectory.
    pub fn apply_poses(&self, t_world_cam: &[Se3]) -> Vec<Se3> {
        t_world_cam.iter().map(|m| self.apply_pose(m)).collect()
    }
}

/// Means, source variance and cross-covariance `Σ (y − ȳ)(x − x̄)ᵀ / n` of paired point sets.
struct Moments {
    mean_x: Vector3<f64>,
    mean_y: Vector3<f64>,
    sigma_x: f64,
    cov: Matrix3<f64>,
}

fn moments(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Moments {
    let n = src.len() as f64;
    let mean_x = src.iter().sum::<Vector3<f64>>() / n;
    let mean_y = dst.iter().sum::<Vector3<f64>>() / n;
    let sigma_x = src.iter().map(|x| (x - mean_x).norm_squared()).sum::<f64>() / n;
    let mut cov = Matrix3::zeros();
    for (x, y) in src.iter().zip(dst) {
        cov += (y - mean_y) * (x - mean_x).transpose();
    }
    cov /= n;
    Moments {
        mean_x,
        mean_y,
        sigma_x,
        cov,
    }
}

/// Relative size below which a singular value of the cross-covariance counts as zero.
const RANK_TOL: f64 = 1e-9;

/// Why an SE(3) / Sim(3) fit of `pred` onto `gt` is not unique, or `None` when it is.
///
/// Umeyama determines the rotation only when the cross-covariance has rank ≥ 2; with two poses,
/// or positions on one straight line, any rotation about that line fits equally well, so the
/// fitted rotation (and every orientation error measured after it) is arbitrary.
pub fn alignment_degeneracy(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred: &[Se3],
    alignment: Alignment,
) -> Option<String> {
    if !matches!(alignment, Alignment::Se3 | Alignment::Sim3)
        || t_world_cam_gt.len() != t_world_cam_pred.len()
        || t_world_cam_gt.is_empty()
    {
        return None;
    }
    let src: Vec<_> = t_world_cam_pred.iter().map(|p| p.translation).collect();
    let dst: Vec<_> = t_world_cam_gt.iter().map(|g| g.translation).collect();
    let mut d: Vec<f64> = moments(&src, &dst)
        .cov
        .singular_values()
        .iter()
        .copied()
        .collect();
    d.sort_by(|a, b| b.total_cmp(a));
    let rank = d.iter().filter(|&&v| v > RANK_TOL * d[0]).count();
    if rank >= 2 {
        return None;
    }
    let shape = if src.len() <= 2 {
        format!("{} poses", src.len())
    } else {
        "positions on a straight line".to_string()
    };
    Some(format!(
        "{shape}: the cross-covariance has rank {rank} < 2, so the {alignment} rotation about \
         the line is arbitrary and the orientation errors after it are not meaningful"
    ))
}

/// Umeyama's least-squares similarity mapping `src` onto `dst` (scale fixed to 1 unless
/// `with_scale`).
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], with_scale: bool) -> Result<Sim3> {
    if src.len() != dst.len() || src.is_empty() {
        return Err(MetricsError::input(format!(
            "Umeyama alignment needs two equally long, non-empty point sets ({} and {})",
            src.len(),
            dst.len()
        )));
    }
    let Moments {
        mean_x,
        mean_y,
        sigma_x,
        cov,
    } = moments(src, dst);
    if !sigma_x.is_finite() || cov.iter().any(|v| !v.is_finite()) {
        // An SVD of infinities yields NaN; refuse before it.
        return Err(MetricsError::NonFinite(
            "cannot align: the positions' squares overflow double precision (magnitudes near \
             1e154 or more) — rescale the trajectories"
                .into(),
        ));
    }
    if sigma_x <= f64::MIN_POSITIVE {
        return Err(MetricsError::input(
            "cannot align: the estimated positions are all identical",
        ));
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(MetricsError::input("SVD of the cross-covariance failed"));
    };
    let d = svd.singular_values;
    let mut s = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        // Flip the weakest direction so that the result is a rotation, not a reflection.
        let weakest = d.imin();
        s[weakest] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&s) * v_t;
    let scale = if with_scale {
        d.component_mul(&s).sum() / sigma_x
    } else {
        1.0
    };
    checked_sim3(Sim3 {
        rotation: r,
        translation: mean_y - scale * (r * mean_x),
        scale,
    })
}

/// Refuses a fit holding NaN or an infinity, or a scale that underflowed to 0 (positions near
/// 1e160 overflow their squares; positions near 1e-160 underflow them).
fn checked_sim3(fit: Sim3) -> Result<Sim3> {
    let finite = fit.rotation.iter().all(|v| v.is_finite())
        && fit.translation.iter().all(|v| v.is_finite())
        && fit.scale.is_finite();
    if !finite || fit.scale == 0.0 {
        return Err(MetricsError::NonFinite(format!(
            "cannot align: the fitted similarity is not finite (scale {:e}); the positions are \
             too large or too small for double precision — rescale the trajectories",
            fit.scale
        )));
    }
    Ok(fit)
}

/// Fits the chosen alignment of `pred` onto `gt` (paired poses, same length).
pub fn fit_alignment(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred: &[Se3],
    alignment: Alignment,
) -> Result<Sim3> {
    if t_world_cam_gt.len() != t_world_cam_pred.len() || t_world_cam_gt.is_empty() {
        return Err(MetricsError::input(format!(
            "alignment needs paired, non-empty trajectories ({} and {} poses)",
            t_world_cam_gt.len(),
            t_world_cam_pred.len()
        )));
    }
    let g0 = &t_world_cam_gt[0];
    let p0 = &t_world_cam_pred[0];
    let r_origin = g0.rotation * p0.rotation.transpose();
    match alignment {
        Alignment::None => Ok(Sim3::identity()),
        Alignment::Origin => Ok(Sim3 {
            rotation: r_origin,
            translation: g0.translation - r_origin * p0.translation,
            scale: 1.0,
        }),
        Alignment::Scale => {
            // Positions relative to the first frame, in the first camera's axes.
            let rg = g0.rotation.transpose();
            let rp = p0.rotation.transpose();
            let (mut gp, mut pp) = (0.0, 0.0);
            for (g, p) in t_world_cam_gt.iter().zip(t_world_cam_pred) {
                let gr = rg * (g.translation - g0.translation);
                let pr = rp * (p.translation - p0.translation);
                gp += gr.dot(&pr);
                pp += pr.norm_squared();
            }
            if pp <= f64::MIN_POSITIVE {
                return Err(MetricsError::input(
                    "cannot fit a scale: the estimated positions never leave the first one",
                ));
            }
            let scale = gp / pp;
            checked_sim3(Sim3 {
                rotation: r_origin,
                translation: g0.translation - scale * (r_origin * p0.translation),
                scale,
            })
        }
        Alignment::Se3 | Alignment::Sim3 => {
            let src: Vec<_> = t_world_cam_pred.iter().map(|p| p.translation).collect();
            let dst: Vec<_> = t_world_cam_gt.iter().map(|g| g.translation).collect();
            umeyama(&src, &dst, alignment == Alignment::Sim3)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn rot(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle).into_inner()
    }

    fn sample_traj() -> Vec<Se3> {
        (0..12)
            .map(|k| {
                let k = k as f64;
                let r = rot(Vector3::new(0.1, 1.0, 0.2), 0.05 * k);
                Se3::new(
                    r,
                    Vector3::new(0.3 * k.sin(), 0.05 * k, 1.2 * k + 0.1 * k * k),
                )
            })
            .collect()
    }

    #[test]
    fn huge_and_tiny_positions_are_errors_not_nan_or_zero_scale() {
        let t = sample_traj();
        let times = |f: f64| -> Vec<Se3> {
            t.iter()
                .map(|m| Se3::new(m.rotation, f * m.translation))
                .collect()
        };
        for (gt, pred) in [(t.clone(), times(1e160)), (times(1e160), t.clone())] {
            for a in [Alignment::Sim3, Alignment::Se3, Alignment::Scale] {
                // Either an error naming the cause, or a fit that is finite throughout (a scale
                // of 1e160 onto a huge ground truth is a true result).
                match fit_alignment(&gt, &pred, a) {
                    Err(err) => {
                        assert!(matches!(err, MetricsError::NonFinite(_)), "{a}: {err}");
                        assert!(err.to_string().contains("rescale"), "{err}");
                    }
                    Ok(fit) => {
                        assert!(fit.scale.is_finite() && fit.scale > 0.0, "{a}: {fit:?}");
                        assert!(fit
                            .rotation
                            .iter()
                            .chain(fit.translation.iter())
                            .all(|v| v.is_finite()));
                    }
                }
            }
        }
        // A scale that underflows to 0 is refused too.
        let err = fit_alignment(&times(1e-200), &t, Alignment::Sim3).unwrap_err();
        assert!(matches!(err, MetricsError::NonFinite(_)), "{err}");
    }

    #[test]
    fn straight_lines_and_two_poses_are_degenerate() {
        let line: Vec<Se3> = (0..10)
            .map(|k| Se3::new(Matrix3::identity(), Vector3::new(0.0, 0.0, k as f64)))
            .collect();
        let scaled: Vec<Se3> = line
            .iter()
            .map(|m| Se3::new(m.rotation, 0.5 * m.translation))
            .collect();
        let why = alignment_degeneracy(&line, &scaled, Alignment::Sim3).unwrap();
        assert!(
            why.contains("straight line") && why.contains("rank 1"),
            "{why}"
        );
        let why = alignment_degeneracy(&line[..2], &scaled[..2], Alignment::Se3).unwrap();
        assert!(why.starts_with("2 poses"), "{why}");
        // Alignments that take the rotation from the first pose are not affected.
        assert!(alignment_degeneracy(&line, &scaled, Alignment::Scale).is_none());
        let t = sample_traj();
        assert!(alignment_degeneracy(&t, &t, Alignment::Sim3).is_none());
    }

    #[test]
    fn names_round_trip_and_unknown_is_an_error() {
        for a in [
            Alignment::None,
            Alignment::Origin,
            Alignment::Scale,
            Alignment::Se3,
            Alignment::Sim3,
        ] {
            assert_eq!(a.name().parse::<Alignment>().unwrap(), a);
        }
        let e = "sim4".parse::<Alignment>().unwrap_err().to_string();
        assert!(e.contains("unknown alignment `sim4`"), "{e}");
    }

    #[test]
    fn umeyama_recovers_a_known_similarity() {
        let truth = Sim3 {
            rotation: rot(Vector3::new(1.0, -2.0, 0.5), 0.7),
            translation: Vector3::new(3.0, -1.0, 2.0),
            scale: 2.5,
        };
        let gt = sample_traj();
        // pred = truth⁻¹ applied to gt, so aligning pred must give truth back.
        let inv = Sim3 {
            rotation: truth.rotation.transpose(),
            translation: -(truth.rotation.transpose() * truth.translation) / truth.scale,
            scale: 1.0 / truth.scale,
        };
        let pred = inv.apply_poses(&gt);
        let fit = fit_alignment(&gt, &pred, Alignment::Sim3).unwrap();
        assert!((fit.scale - truth.scale).abs() < 1e-12);
        let dr = (fit.rotation - truth.rotation).abs().max();
        assert!(dr < 1e-9, "rotation off by {dr}");
        assert!((fit.translation - truth.translation).abs().max() < 1e-9);
        let se3 = fit_alignment(&gt, &pred, Alignment::Se3).unwrap();
        assert_eq!(se3.scale, 1.0);
        assert!((se3.rotation - truth.rotation).abs().max() < 1e-9);
    }

    #[test]
    fn umeyama_handles_a_reflection_case_with_a_proper_rotation() {
        // Planar points mirrored: the best orthogonal map is a reflection; Umeyama must return det
        // +1.
        let src: Vec<_> = [(0.0, 0.0), (1.0, 0.0), (0.0, 2.0), (1.0, 3.0)]
            .iter()
            .map(|&(x, y)| Vector3::new(x, y, 0.0))
            .collect();
        let dst: Vec<_> = src.iter().map(|p| Vector3::new(-p.x, p.y, 0.0)).collect();
        let fit = umeyama(&src, &dst, false).unwrap();
        assert!((fit.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn origin_and_scale_alignment_by_hand() {
        let gt = sample_traj();
        let offset = Sim3 {
            rotation: rot(Vector3::new(0.0, 0.0, 1.0), 0.3),
            translation: Vector3::new(5.0, 6.0, 7.0),
            scale: 0.5,
        };
        let pred = offset.apply_poses(&gt);
        // Origin: the first poses coincide after alignment.
        let o = fit_alignment(&gt, &pred, Alignment::Origin).unwrap();
        assert!(o.apply_pose(&pred[0]).max_abs_diff(&gt[0]) < 1e-12);
        assert_eq!(o.scale, 1.0);
        // Scale: the pred is a similarity of gt with scale 0.5, so the fitted scale is 2 and the
        // aligned trajectory reproduces gt.
        let s = fit_alignment(&gt, &pred, Alignment::Scale).unwrap();
        assert!((s.scale - 2.0).abs() < 1e-12);
        for (p, g) in s.apply_poses(&pred).iter().zip(&gt) {
            assert!(p.max_abs_diff(g) < 1e-10);
        }
        // None is the identity.
        assert_eq!(
            fit_alignment(&gt, &pred, Alignment::None).unwrap(),
            Sim3::identity()
        );
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let still = vec![Se3::identity(); 4];
        let e = fit_alignment(&still, &still, Alignment::Sim3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("all identical"), "{e}");
        let e = fit_alignment(&still, &still, Alignment::Scale)
            .unwrap_err()
            .to_string();
        assert!(e.contains("never leave"), "{e}");
        let e = fit_alignment(&still, &still[..2], Alignment::Se3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("4 and 2"), "{e}");
    }
}
