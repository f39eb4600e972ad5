//! Absolute trajectory error (docs/protocols.md §7): the SfMLearner snippet ATE (sqrt(SSE)/n after
//! a least-squares scale, per window) and the full-trajectory ATE after an [`Alignment`].
//! Implements eq. (13) (snippet ATE) of docs/protocols.md.

use nalgebra::{Matrix3, Vector3};
use vo_geometry::Se3;

use crate::align::{alignment_degeneracy, fit_alignment, Alignment, Sim3};
use crate::error::{MetricsError, Result};
use crate::stats::{mean_std, summarize, Summary};
use crate::traj::Associated;

/// SfMLearner's ATE of one window: offset `pred` so its first position equals `gt`'s, fit
/// `s = Σ gt·pred / Σ pred²`, return `sqrt(Σ‖s·pred_k − gt_k‖²) / n`.
///
/// When every offset prediction is zero, any scale gives the same error and `s = 0` is used.
pub fn snippet_ate_window(gt: &[Vector3<f64>], pred: &[Vector3<f64>]) -> Result<f64> {
    if gt.len() != pred.len() || gt.is_empty() {
        return Err(MetricsError::input(format!(
            "snippet ATE needs two equally long, non-empty windows ({} and {} positions)",
            gt.len(),
            pred.len()
        )));
    }
    let offset = gt[0] - pred[0];
    let shifted: Vec<Vector3<f64>> = pred.iter().map(|p| p + offset).collect();
    let num: f64 = gt.iter().zip(&shifted).map(|(g, p)| g.dot(p)).sum();
    let den: f64 = shifted.iter().map(|p| p.norm_squared()).sum();
    let scale = if den > 0.0 { num / den } else { 0.0 };
    let sse: f64 = gt
        .iter()
        .zip(&shifted)
        .map(|(g, p)| (scale * p - g).norm_squared())
        .sum();
    Ok(sse.sqrt() / gt.len() as f64)
}

/// Positions of a window's frames in its first frame: translations of `inv(G_first)·G_k`.
pub fn window_positions(t_world_cam: &[Se3]) -> Vec<Vector3<f64>> {
    let Some(first) = t_world_cam.first() else {
        return Vec::new();
    };
    let inv_first = first.inverse();
    t_world_cam
        .iter()
        .map(|g| inv_first.compose(g).translation)
        .collect()
}

/// Positions of a network snippet's frames in its first frame, from the pose network's
/// `pose_tgt_to_src[k] = T_{t→k}` for every frame k of the window (identity at the target):
/// `P_k = T_{t→first} · inv(T_{t→k})`.
pub fn window_positions_from_pose_tgt_to_src(pose_tgt_to_src: &[Se3]) -> Vec<Vector3<f64>> {
    let Some(t_tgt_first) = pose_tgt_to_src.first() else {
        return Vec::new();
    };
    pose_tgt_to_src
        .iter()
        .map(|t_tgt_k| t_tgt_first.compose(&t_tgt_k.inverse()).translation)
        .collect()
}

/// Snippet ATE over many windows: mean and population std of the per-window errors.
#[derive(Debug, Clone, PartialEq)]
pub struct SnippetAte {
    /// Window length in frames.
    pub len: usize,
    /// Error of each window, in window order.
    pub per_window: Vec<f64>,
    /// Mean over windows (None when there are none).
    pub mean: Option<f64>,
    /// Population std over windows (None when there are none).
    pub std: Option<f64>,
}

impl SnippetAte {
    /// Summarises per-window errors computed elsewhere (e.g. directly from network snippets).
    pub fn from_window_errors(len: usize, per_window: Vec<f64>) -> Self {
        let (mean, std) = mean_std(&per_window);
        let some = !per_window.is_empty();
        SnippetAte {
            len,
            mean: some.then_some(mean),
            std: some.then_some(std),
            per_window,
        }
    }

    /// Number of windows.
    pub fn count(&self) -> usize {
        self.per_window.len()
    }
}

/// Snippet ATE of a full trajectory: every window of `len` consecutive frames (present in both
/// trajectories), each re-based to its first frame.
pub fn snippet_ate(assoc: &Associated, len: usize) -> Result<SnippetAte> {
    if len < 2 {
        return Err(MetricsError::input(format!(
            "snippet length must be at least 2 frames, got {len}"
        )));
    }
    let mut errors = Vec::new();
    if assoc.len() >= len {
        for i in 0..=assoc.len() - len {
            if !assoc.is_contiguous(i, len) {
                continue;
            }
            let g = window_positions(&assoc.t_world_cam_gt[i..i + len]);
            let p = window_positions(&assoc.t_world_cam_pred[i..i + len]);
            errors.push(snippet_ate_window(&g, &p)?);
        }
    }
    Ok(SnippetAte::from_window_errors(len, errors))
}

/// Full-trajectory ATE after an alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct Ate {
    /// The alignment that was fitted.
    pub alignment: Alignment,
    /// The fitted similarity (identity for `none`).
    pub sim3: Sim3,
    /// Position error of each pose after alignment (metres).
    pub errors: Vec<f64>,
    /// Statistics of `errors` (RMSE is a true RMSE).
    pub stats: Summary,
    /// RMSE of the rotation angle of `inv(G_k)·P_k` (degrees; evo's rotation APE).
    pub rot_rmse_deg: f64,
    /// Why the fitted alignment is not unique (see [`alignment_degeneracy`]), if it is not.
    pub degenerate: Option<String>,
}

/// Rotation angle of a rotation matrix in radians, accurate for small angles (atan2 form).
pub fn rotation_angle(r: &Matrix3<f64>) -> f64 {
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    (0.5 * v.norm()).atan2(0.5 * (r.trace() - 1.0))
}

/// ATE of already paired (and, if wanted, already aligned) poses.
pub fn ate_of_poses(t_world_cam_gt: &[Se3], t_world_cam_pred: &[Se3]) -> Result<(Summary, f64)> {
    if t_world_cam_gt.len() != t_world_cam_pred.len() {
        return Err(MetricsError::input(format!(
            "ATE needs paired poses ({} and {})",
            t_world_cam_gt.len(),
            t_world_cam_pred.len()
        )));
    }
    let errors: Vec<f64> = t_world_cam_gt
        .iter()
        .zip(t_world_cam_pred)
        .map(|(g, p)| (g.translation - p.translation).norm())
        .collect();
    let rot_sq: f64 = t_world_cam_gt
        .iter()
        .zip(t_world_cam_pred)
        .map(|(g, p)| {
            rotation_angle(&(g.rotation.transpose() * p.rotation))
                .to_degrees()
                .powi(2)
        })
        .sum();
    let stats = summarize(&errors)?;
    Ok((stats, (rot_sq / errors.len() as f64).sqrt()))
}

/// Full-trajectory ATE: fit `alignment` of the estimate onto the ground truth, then measure.
pub fn ate(assoc: &Associated, alignment: Alignment) -> Result<Ate> {
    let sim3 = fit_alignment(&assoc.t_world_cam_gt, &assoc.t_world_cam_pred, alignment)?;
    let aligned = sim3.apply_poses(&assoc.t_world_cam_pred);
    let errors: Vec<f64> = assoc
        .t_world_cam_gt
        .iter()
        .zip(&aligned)
        .map(|(g, p)| (g.translation - p.translation).norm())
        .collect();
    let (stats, rot_rmse_deg) = ate_of_poses(&assoc.t_world_cam_gt, &aligned)?;
    let degenerate =
        alignment_degeneracy(&assoc.t_world_cam_gt, &assoc.t_world_cam_pred, alignment);
    Ok(Ate {
        alignment,
        sim3,
        errors,
        stats,
        rot_rmse_deg,
        degenerate,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn pose(r: Vector3<f64>, t: Vector3<f64>) -> Se3 {
        let rot = Rotation3::from_axis_angle(&Unit::new_normalize(r), r.norm()).into_inner();
        Se3::new(rot, t)
    }

    #[test]
    fn snippet_window_with_known_scale_and_offset_is_zero() {
        let gt: Vec<_> = (0..5)
            .map(|k| Vector3::new(0.1 * k as f64, -0.02 * k as f64, 1.0 * k as f64))
            .collect();
        // pred = gt / 3 + an offset: the offset removes the first-position difference, scale 3
        // fits.
        let off = Vector3::new(10.0, -4.0, 2.0);
        let pred: Vec<_> = gt.iter().map(|g| g / 3.0 + off).collect();
        assert!(snippet_ate_window(&gt, &pred).unwrap() < 1e-12);
    }

    #[test]
    fn snippet_window_by_hand() {
        // gt = (0,0,0), (1,0,0), (2,0,0); pred = (0,0,0), (1,0,0), (1,0,0).
        // s = (1 + 2) / (1 + 1) = 1.5; residuals 0, 0.5, -0.5 → sqrt(0.5) / 3.
        let gt = [Vector3::zeros(), Vector3::x(), 2.0 * Vector3::x()];
        let pred = [Vector3::zeros(), Vector3::x(), Vector3::x()];
        let e = snippet_ate_window(&gt, &pred).unwrap();
        assert!((e - 0.5f64.sqrt() / 3.0).abs() < 1e-15, "{e}");
        // A zero-motion prediction: scale 0, error = sqrt(Σ|gt|²)/n.
        let still = [Vector3::zeros(); 3];
        let e = snippet_ate_window(&gt, &still).unwrap();
        assert!((e - 5f64.sqrt() / 3.0).abs() < 1e-15, "{e}");
        let err = snippet_ate_window(&gt, &pred[..2]).unwrap_err().to_string();
        assert!(err.contains("3 and 2"), "{err}");
    }

    #[test]
    fn snippet_ate_of_scaled_trajectory_is_zero_and_counts_windows() {
        let gt: Vec<_> = (0..9)
            .map(|k| {
                let k = k as f64;
                pose(
                    Vector3::new(0.01, 0.03 * k + 0.01, 0.0),
                    Vector3::new(0.2 * k, 0.0, k),
                )
            })
            .collect();
        // Another world frame and another scale per trajectory: every window is still exact.
        let world = pose(Vector3::new(0.3, -0.2, 0.1), Vector3::new(4.0, 5.0, 6.0));
        let pred: Vec<_> = gt
            .iter()
            .map(|g| {
                let mut m = world * *g;
                m.translation *= 0.25;
                m
            })
            .collect();
        let assoc = Associated::from_poses(gt, pred).unwrap();
        let s = snippet_ate(&assoc, 5).unwrap();
        assert_eq!(s.count(), 5);
        assert!(s.mean.unwrap() < 1e-12 && s.std.unwrap() < 1e-12);
        let e = snippet_ate(&assoc, 1).unwrap_err().to_string();
        assert!(e.contains("at least 2"), "{e}");
        assert_eq!(snippet_ate(&assoc, 20).unwrap().count(), 0);
    }

    #[test]
    fn snippet_ate_skips_windows_with_missing_frames() {
        let gt: Vec<_> = (0..8)
            .map(|k| {
                pose(
                    Vector3::new(0.0, 0.01, 0.0),
                    Vector3::new(0.0, 0.0, k as f64),
                )
            })
            .collect();
        let mut assoc = Associated::from_poses(gt.clone(), gt).unwrap();
        // Pretend frame 4 was missing: indices 0 1 2 3 5 6 7 8.
        assoc.frame_index = Some(vec![0, 1, 2, 3, 5, 6, 7, 8]);
        // Windows of 3: starts 0,1 (0-2, 1-3) ok; 2 (2,3,5) and 3 (3,5,6) skipped; 4,5 ok.
        assert_eq!(snippet_ate(&assoc, 3).unwrap().count(), 4);
    }

    #[test]
    fn network_snippet_positions_match_trajectory_rebasing() {
        // A world trajectory of 5 cameras; the network's T_{t→k} = inv(G_k)·G_t with t = 2.
        let g: Vec<_> = (0..5)
            .map(|k| {
                let k = k as f64;
                pose(
                    Vector3::new(0.02 * k, 0.05 * k + 0.01, 0.0),
                    Vector3::new(0.1 * k * k, 0.0, k),
                )
            })
            .collect();
        let t_tgt_src: Vec<_> = g.iter().map(|gk| gk.inverse() * g[2]).collect();
        let from_net = window_positions_from_pose_tgt_to_src(&t_tgt_src);
        let from_traj = window_positions(&g);
        for (a, b) in from_net.iter().zip(&from_traj) {
            assert!((a - b).norm() < 1e-12);
        }
        assert!(from_net[0].norm() < 1e-15);
    }

    #[test]
    fn chaining_relative_poses_rebuilds_the_trajectory() {
        let g: Vec<_> = (0..6)
            .map(|k| {
                let k = k as f64;
                pose(
                    Vector3::new(0.1, 0.02 * k + 0.01, -0.03 * k),
                    Vector3::new(k, 0.1 * k, 2.0 * k),
                )
            })
            .collect();
        // T_{k→k+1} maps frame-k points into frame k+1: inv(G_{k+1})·G_k.
        let rel: Vec<_> = g.windows(2).map(|w| w[1].inverse() * w[0]).collect();
        let chained = vo_geometry::chain_t_k_to_next(&rel);
        let g0_inv = g[0].inverse();
        assert_eq!(chained.len(), 6);
        for (c, gk) in chained.iter().zip(&g) {
            assert!(c.max_abs_diff(&(g0_inv * *gk)) < 1e-12);
        }
    }

    #[test]
    fn ate_each_alignment_by_hand() {
        // gt moves along z; pred = gt scaled by 0.5 and shifted by (1, 0, 0), no rotation.
        let gt: Vec<_> = (0..4)
            .map(|k| {
                pose(
                    Vector3::new(0.0, 1e-9, 0.0),
                    Vector3::new(0.0, 0.0, 2.0 * k as f64),
                )
            })
            .collect();
        let pred: Vec<_> = gt
            .iter()
            .map(|g| {
                let mut m = *g;
                m.translation.z *= 0.5;
                m.translation.x += 1.0;
                m
            })
            .collect();
        let assoc = Associated::from_poses(gt, pred).unwrap();
        // none: errors sqrt(1 + k²) for k = 0..3.
        let none = ate(&assoc, Alignment::None).unwrap();
        let want: Vec<f64> = (0..4).map(|k| (1.0 + (k * k) as f64).sqrt()).collect();
        for (e, w) in none.errors.iter().zip(&want) {
            assert!((e - w).abs() < 1e-12);
        }
        assert!((none.stats.median - 0.5 * (want[1] + want[2])).abs() < 1e-12);
        // origin: shift removed, errors k (the scale is still wrong).
        let origin = ate(&assoc, Alignment::Origin).unwrap();
        for (k, e) in origin.errors.iter().enumerate() {
            assert!((e - k as f64).abs() < 1e-9, "{e}");
        }
        // scale, se3 (no: se3 cannot fix scale), sim3: scale and sim3 are exact.
        for a in [Alignment::Scale, Alignment::Sim3] {
            let r = ate(&assoc, a).unwrap();
            assert!(r.stats.max < 1e-9, "{a}: {}", r.stats.max);
            assert!((r.sim3.scale - 2.0).abs() < 1e-9);
        }
        // se3 on collinear points: best rigid fit centres them; errors |k − 1.5| (z spacing 1 vs
        // 2).
        let se3 = ate(&assoc, Alignment::Se3).unwrap();
        for (k, e) in se3.errors.iter().enumerate() {
            assert!((e - (k as f64 - 1.5).abs()).abs() < 1e-9, "{e}");
        }
    }

    #[test]
    fn rotation_angle_small_and_large() {
        for &a in &[1e-9, 1e-4, 0.5, 3.0] {
            let r = Rotation3::from_axis_angle(&Vector3::y_axis(), a).into_inner();
            assert!((rotation_angle(&r) - a).abs() < 1e-15 + 1e-12 * a);
        }
    }
}
