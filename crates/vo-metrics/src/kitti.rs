//! KITTI odometry devkit drift (docs/protocols.md §7): translation (%) and rotation (deg/100 m)
//! errors over 100..800 m segments starting every 10th frame, averaged over all segments.
//! Implements eq. (15) of docs/protocols.md; an estimate that covers only part of the sequence
//! follows kitti-odom-eval's segment rule ([`kitti_drift_partial`], issue 20).

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use vo_geometry::Se3;

use crate::error::{MetricsError, Result};

/// The devkit's segment lengths in metres.
pub const KITTI_LENGTHS: [f64; 8] = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0];
/// The devkit's step between first frames.
pub const KITTI_STEP: usize = 10;

/// One segment's errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Segment {
    /// First frame: its position in the ground-truth sequence (for a full trajectory, also its
    /// position in the paired list).
    pub first: usize,
    /// Last frame (same numbering as `first`).
    pub last: usize,
    /// Segment length (metres).
    pub length_m: f64,
    /// Translation error per metre.
    pub t_err: f64,
    /// Rotation error in radians per metre.
    pub r_err: f64,
}

/// Mean drift over the segments of one length.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LengthDrift {
    /// Segment length (metres).
    pub length_m: f64,
    /// Number of segments of this length.
    pub segments: usize,
    /// Mean translation error (%); None without segments.
    pub t_err_pct: Option<f64>,
    /// Mean rotation error (deg/100 m); None without segments.
    pub r_err_deg_per_100m: Option<f64>,
}

/// Devkit drift over all segments, with the per-length table.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiDrift {
    /// Every evaluated segment.
    pub segments: Vec<Segment>,
    /// Mean translation error over all segments (%); None without segments.
    pub t_err_pct: Option<f64>,
    /// Mean rotation error over all segments (deg/100 m); None without segments.
    pub r_err_deg_per_100m: Option<f64>,
    /// One row per segment length.
    pub per_length: Vec<LengthDrift>,
}

fn to_pct(t_err: f64) -> f64 {
    t_err * 100.0
}

fn to_deg_per_100m(r_err: f64) -> f64 {
    r_err.to_degrees() * 100.0
}

fn means(segs: &[&Segment]) -> (Option<f64>, Option<f64>) {
    if segs.is_empty() {
        return (None, None);
    }
    let n = segs.len() as f64;
    let t = segs.iter().map(|s| s.t_err).sum::<f64>() / n;
    let r = segs.iter().map(|s| s.r_err).sum::<f64>() / n;
    (Some(to_pct(t)), Some(to_deg_per_100m(r)))
}

/// General 4×4 inverse, as the devkit uses: files store rotations that are orthonormal only to
/// ~1e-6, and near-identity segment errors (1 − cos θ ≈ 1e-5) are sensitive to that difference.
fn inverse(m: &Matrix4<f64>) -> Result<Matrix4<f64>> {
    m.try_inverse()
        .ok_or_else(|| MetricsError::input("KITTI drift: a pose matrix is singular"))
}

/// The devkit's drift of paired poses (the devkit itself does no alignment: align beforehand to
/// get the kitti-odom-eval variants).
pub fn kitti_drift(t_world_cam_gt: &[Se3], t_world_cam_pred: &[Se3]) -> Result<KittiDrift> {
    if t_world_cam_gt.len() != t_world_cam_pred.len() {
        return Err(MetricsError::input(format!(
            "KITTI drift needs paired poses ({} and {})",
            t_world_cam_gt.len(),
            t_world_cam_pred.len()
        )));
    }
    let pred_at: Vec<Option<Se3>> = t_world_cam_pred.iter().copied().map(Some).collect();
    kitti_drift_partial(t_world_cam_gt, &pred_at)
}

/// The drift of an estimate that may cover only some frames of the sequence, by
/// kitti-odom-eval's rule (docs/protocols.md §7): first frames are the ground-truth frames 0, 10,
/// 20, … of the whole sequence, distances run along the whole ground truth, and a segment counts
/// only when the estimate holds both its first and its last frame. `t_world_cam_pred_at[i]` is
/// the estimate at ground-truth frame i, if any. With every frame present this is exactly
/// [`kitti_drift`].
pub fn kitti_drift_partial(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred_at: &[Option<Se3>],
) -> Result<KittiDrift> {
    if t_world_cam_gt.len() != t_world_cam_pred_at.len() {
        return Err(MetricsError::input(format!(
            "KITTI drift needs one estimate slot per ground-truth frame ({} and {})",
            t_world_cam_gt.len(),
            t_world_cam_pred_at.len()
        )));
    }
    let segments = segments_at(t_world_cam_gt, t_world_cam_pred_at, &KITTI_LENGTHS)?;
    let all: Vec<&Segment> = segments.iter().collect();
    let (t_err_pct, r_err_deg_per_100m) = means(&all);
    let per_length = mean_by_length(&segments, &KITTI_LENGTHS);
    Ok(KittiDrift {
        segments,
        t_err_pct,
        r_err_deg_per_100m,
        per_length,
    })
}

/// The devkit's speed bins for its error-against-speed figure: centres 2, 4, … 24 m/s, each
/// averaging the segments within ±2 m/s of it.
pub const KITTI_SPEED_CENTRES_MPS: [f64; 12] = [
    2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0, 22.0, 24.0,
];
/// Half-width of a speed bin (m/s).
pub const KITTI_SPEED_HALF_WIDTH_MPS: f64 = 2.0;
/// The devkit draws a speed bin only with more than this many segments.
pub const KITTI_SPEED_MIN_SEGMENTS: usize = 2;
/// KITTI's frame interval (10 Hz), which the devkit assumes for speeds.
pub const KITTI_FRAME_DT_S: f64 = 0.1;

impl Segment {
    /// Frames the segment spans, both ends included (the devkit's `num_frames`).
    pub fn frames(&self) -> usize {
        self.last - self.first + 1
    }

    /// The devkit's segment speed: length over `frames · frame_dt_s` (m/s).
    pub fn speed_mps(&self, frame_dt_s: f64) -> f64 {
        self.length_m / (self.frames() as f64 * frame_dt_s)
    }
}

/// Mean drift over the segments within one speed bin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SpeedDrift {
    /// Bin centre (m/s).
    pub speed_mps: f64,
    /// Segments in the bin.
    pub segments: usize,
    /// Mean translation error (%).
    pub t_err_pct: f64,
    /// Mean rotation error (deg/100 m).
    pub r_err_deg_per_100m: f64,
}

/// Total ground-truth path length (metres), as the segments measure it.
pub fn path_length_m(t_world_cam_gt: &[Se3]) -> f64 {
    t_world_cam_gt
        .windows(2)
        .map(|w| (w[1].translation - w[0].translation).norm())
        .sum()
}

/// Segment lengths for a sequence too short for the devkit's 100 m: a tenth, two tenths … eight
/// tenths of its path (rounded to 0.1 m), so its drift can still be drawn (the figures say so).
pub fn short_sequence_lengths(path_length_m: f64) -> Vec<f64> {
    (1..=8)
        .map(|k| (path_length_m * k as f64 / 10.0 * 10.0).round() / 10.0)
        .filter(|&l| l > 0.0)
        .collect()
}

/// Every segment of the given lengths starting every `KITTI_STEP`-th frame, with the devkit's
/// arithmetic (`kitti_drift` with `KITTI_LENGTHS` evaluates the same segments).
pub fn drift_segments(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred: &[Se3],
    lengths: &[f64],
) -> Result<Vec<Segment>> {
    if t_world_cam_gt.len() != t_world_cam_pred.len() {
        return Err(MetricsError::input(format!(
            "KITTI drift needs paired poses ({} and {})",
            t_world_cam_gt.len(),
            t_world_cam_pred.len()
        )));
    }
    let pred_at: Vec<Option<Se3>> = t_world_cam_pred.iter().copied().map(Some).collect();
    segments_at(t_world_cam_gt, &pred_at, lengths)
}

/// The one segment loop (docs/protocols.md §7): first frames every `KITTI_STEP`-th ground-truth
/// frame, each length measured along the whole ground truth, a segment kept only when the
/// estimate holds both its ends (`t_world_cam_pred_at[i]`: the estimate at GT frame i).
fn segments_at(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred_at: &[Option<Se3>],
    lengths: &[f64],
) -> Result<Vec<Segment>> {
    let n = t_world_cam_gt.len();
    let mut dist = Vec::with_capacity(n);
    let mut acc = 0.0;
    for i in 0..n {
        if i > 0 {
            acc += (t_world_cam_gt[i].translation - t_world_cam_gt[i - 1].translation).norm();
        }
        dist.push(acc);
    }
    let mut segments = Vec::new();
    for first in (0..n).step_by(KITTI_STEP) {
        for &len in lengths {
            // dist is non-decreasing: the first index beyond dist[first] + len.
            let target = dist[first] + len;
            let last = first + dist[first..].partition_point(|&d| d <= target);
            if last >= n {
                continue;
            }
            let (Some(pred_first), Some(pred_last)) =
                (t_world_cam_pred_at[first], t_world_cam_pred_at[last])
            else {
                continue;
            };
            // The devkit's arithmetic is on 4×4 matrices (see `inverse`).
            let (gt_first, gt_last) = (t_world_cam_gt[first], t_world_cam_gt[last]);
            let delta_gt = inverse(&gt_first.to_matrix4())? * gt_last.to_matrix4();
            let delta_pred = inverse(&pred_first.to_matrix4())? * pred_last.to_matrix4();
            let e = Se3::from_matrix4(&(inverse(&delta_pred)? * delta_gt));
            let cos = ((e.rotation.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
            segments.push(Segment {
                first,
                last,
                length_m: len,
                t_err: e.translation.norm() / len,
                r_err: cos.acos() / len,
            });
        }
    }
    Ok(segments)
}

/// Mean drift of `segments` per length in `lengths` (the report's `per_length` rows).
pub fn mean_by_length(segments: &[Segment], lengths: &[f64]) -> Vec<LengthDrift> {
    lengths
        .iter()
        .map(|&len| {
            let of_len: Vec<&Segment> = segments.iter().filter(|s| s.length_m == len).collect();
            let (t, r) = means(&of_len);
            LengthDrift {
                length_m: len,
                segments: of_len.len(),
                t_err_pct: t,
                r_err_deg_per_100m: r,
            }
        })
        .collect()
}

/// Mean drift of `segments` per devkit speed bin holding more than
/// `KITTI_SPEED_MIN_SEGMENTS` segments; speeds use `frame_dt_s` per frame.
pub fn mean_by_speed(segments: &[Segment], frame_dt_s: f64) -> Vec<SpeedDrift> {
    KITTI_SPEED_CENTRES_MPS
        .iter()
        .filter_map(|&c| {
            let near: Vec<&Segment> = segments
                .iter()
                .filter(|s| (s.speed_mps(frame_dt_s) - c).abs() <= KITTI_SPEED_HALF_WIDTH_MPS)
                .collect();
            if near.len() <= KITTI_SPEED_MIN_SEGMENTS {
                return None;
            }
            let (t, r) = means(&near);
            Some(SpeedDrift {
                speed_mps: c,
                segments: near.len(),
                t_err_pct: t?,
                r_err_deg_per_100m: r?,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};

    fn line(n: usize, step: f64) -> Vec<Se3> {
        (0..n)
            .map(|k| Se3::new(Matrix3::identity(), Vector3::new(0.0, 0.0, step * k as f64)))
            .collect()
    }

    #[test]
    fn scaled_straight_line_has_known_drift_and_segments() {
        // 1 m per frame over 251 frames (250 m): 100 m segments need last > first + 100.
        let gt = line(251, 1.0);
        let pred = line(251, 1.1);
        let d = kitti_drift(&gt, &pred).unwrap();
        // 100 m: first 0..=140 step 10 → 15; 200 m: first 0..=40 → 5.
        assert_eq!(d.per_length[0].segments, 15);
        assert_eq!(d.per_length[1].segments, 5);
        assert_eq!(d.segments.len(), 20);
        assert_eq!(d.per_length[2].segments, 0);
        assert!(d.per_length[2].t_err_pct.is_none());
        // Each segment spans len + 1 frames: error 0.1·(len+1)/len.
        let want100 = 0.1 * 101.0 / 100.0 * 100.0;
        assert!((d.per_length[0].t_err_pct.unwrap() - want100).abs() < 1e-9);
        assert!(d.r_err_deg_per_100m.unwrap().abs() < 1e-9);
        let seg = d.segments[0];
        assert_eq!((seg.first, seg.last), (0, 101));
    }

    #[test]
    fn partial_estimate_counts_segments_with_both_ends_present() {
        let gt = line(251, 1.0);
        let mut pred_at: Vec<Option<Se3>> = line(251, 1.1).into_iter().map(Some).collect();
        // Every frame present: exactly the paired drift.
        let full = kitti_drift_partial(&gt, &pred_at).unwrap();
        assert_eq!(full, kitti_drift(&gt, &line(251, 1.1)).unwrap());
        // Without frame 0 the segments starting there go; without frame 111 the 100 m segment
        // from frame 10 (which ends there) goes too; first frames stay 10, 20, … of the GT.
        pred_at[0] = None;
        pred_at[111] = None;
        pred_at[55] = None; // inside segments only: no effect
        let d = kitti_drift_partial(&gt, &pred_at).unwrap();
        assert_eq!(d.per_length[0].segments, 13);
        assert_eq!(d.per_length[1].segments, 4);
        assert!(d.segments.iter().all(|s| s.first % 10 == 0 && s.first > 0));
        assert!(!d.segments.iter().any(|s| s.last == 111));
        let want100 = 0.1 * 101.0 / 100.0 * 100.0;
        assert!((d.per_length[0].t_err_pct.unwrap() - want100).abs() < 1e-9);
        let e = kitti_drift_partial(&gt, &pred_at[1..])
            .unwrap_err()
            .to_string();
        assert!(e.contains("251 and 250"), "{e}");
    }

    #[test]
    fn short_trajectory_has_no_segments_and_mismatch_is_an_error() {
        let d = kitti_drift(&line(20, 1.0), &line(20, 1.0)).unwrap();
        assert!(d.segments.is_empty() && d.t_err_pct.is_none());
        let e = kitti_drift(&line(3, 1.0), &line(2, 1.0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 and 2"), "{e}");
    }
    #[test]
    fn exposed_segments_and_means_equal_the_devkit_drift() {
        let gt = line(251, 1.0);
        let pred = line(251, 1.1);
        let d = kitti_drift(&gt, &pred).unwrap();
        let segs = drift_segments(&gt, &pred, &KITTI_LENGTHS).unwrap();
        assert_eq!(segs, d.segments);
        assert_eq!(mean_by_length(&segs, &KITTI_LENGTHS), d.per_length);
        // 1 m per frame at 10 Hz: a 100 m segment spans 102 frames → 100/10.2 m/s ≈ 9.8 m/s.
        assert!((segs[0].speed_mps(KITTI_FRAME_DT_S) - 100.0 / 10.2).abs() < 1e-12);
        let by_speed = mean_by_speed(&segs, KITTI_FRAME_DT_S);
        // Every segment is at 9.80 (100 m) or 9.90 m/s (200 m): bins 8 and 10 m/s hold all 20,
        // 12 m/s (more than 2 m/s away) none.
        let centres: Vec<f64> = by_speed.iter().map(|b| b.speed_mps).collect();
        assert_eq!(centres, vec![8.0, 10.0]);
        assert!(by_speed.iter().all(|b| b.segments == 20));
        assert!((path_length_m(&gt) - 250.0).abs() < 1e-9);
        assert_eq!(
            short_sequence_lengths(50.0),
            vec![5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0]
        );
        let short = drift_segments(
            &line(51, 1.0),
            &line(51, 1.1),
            &short_sequence_lengths(50.0),
        );
        assert!(!short.unwrap().is_empty());
    }
}
