//! Relative pose error with evo's semantics (docs/protocols.md §7): pairs `(i, j)` chosen on the
//! ground truth, every `delta` frames or every `delta` metres of travelled path (non-overlapping,
//! consecutive), error `E = inv(inv(G_i)·G_j) · (inv(P_i)·P_j)`.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use vo_geometry::Se3;

use crate::ate::rotation_angle;
use crate::error::{MetricsError, Result};
use crate::stats::{summarize, Summary};

/// Unit of the RPE delta.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RpeUnit {
    /// `delta` frames apart.
    Frames,
    /// `delta` metres of ground-truth path apart.
    Metres,
}

impl RpeUnit {
    /// The lowercase name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            RpeUnit::Frames => "frames",
            RpeUnit::Metres => "metres",
        }
    }
}

impl fmt::Display for RpeUnit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for RpeUnit {
    type Err = MetricsError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "frames" => Ok(RpeUnit::Frames),
            "metres" | "meters" | "m" => Ok(RpeUnit::Metres),
            other => Err(MetricsError::input(format!(
                "unknown RPE unit `{other}` (frames, metres)"
            ))),
        }
    }
}

/// Relative pose error statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct Rpe {
    /// The delta between the two poses of a pair.
    pub delta: f64,
    /// Unit of `delta`.
    pub unit: RpeUnit,
    /// The `(i, j)` index pairs used.
    pub pairs: Vec<(usize, usize)>,
    /// Translation error of each pair (metres).
    pub trans_errors: Vec<f64>,
    /// Rotation error of each pair (degrees).
    pub rot_errors_deg: Vec<f64>,
    /// Translation error `‖E_t‖` (metres); None when no pair exists.
    pub trans: Option<Summary>,
    /// Rotation error, the angle of `E_R` (degrees); None when no pair exists.
    pub rot_deg: Option<Summary>,
}

/// The `(i, j)` pairs evo uses for `delta` in the given unit, chosen on the ground truth.
pub fn rpe_pairs(t_world_cam_gt: &[Se3], delta: f64, unit: RpeUnit) -> Result<Vec<(usize, usize)>> {
    let ids: Vec<usize> = match unit {
        RpeUnit::Frames => {
            if !(delta >= 1.0 && delta.fract() == 0.0 && delta < 1e9) {
                return Err(MetricsError::input(format!(
                    "an RPE delta in frames must be a positive whole number, got {delta}"
                )));
            }
            (0..t_world_cam_gt.len()).step_by(delta as usize).collect()
        }
        RpeUnit::Metres => {
            if !(delta > 0.0 && delta.is_finite()) {
                return Err(MetricsError::input(format!(
                    "an RPE delta in metres must be positive, got {delta}"
                )));
            }
            // evo's filter_pairs_by_path: a pose is kept when the path since the last kept one
            // reaches delta (the first pose itself is not kept unless delta is reached there).
            let mut ids = Vec::new();
            let mut path = 0.0;
            for i in 0..t_world_cam_gt.len() {
                if i > 0 {
                    path +=
                        (t_world_cam_gt[i].translation - t_world_cam_gt[i - 1].translation).norm();
                }
                if path >= delta {
                    ids.push(i);
                    path = 0.0;
                }
            }
            ids
        }
    };
    Ok(ids.windows(2).map(|w| (w[0], w[1])).collect())
}

/// RPE of paired (and, if wanted, aligned) poses.
pub fn rpe(
    t_world_cam_gt: &[Se3],
    t_world_cam_pred: &[Se3],
    delta: f64,
    unit: RpeUnit,
) -> Result<Rpe> {
    if t_world_cam_gt.len() != t_world_cam_pred.len() {
        return Err(MetricsError::input(format!(
            "RPE needs paired poses ({} and {})",
            t_world_cam_gt.len(),
            t_world_cam_pred.len()
        )));
    }
    let pairs = rpe_pairs(t_world_cam_gt, delta, unit)?;
    let mut trans = Vec::with_capacity(pairs.len());
    let mut rot = Vec::with_capacity(pairs.len());
    for &(i, j) in &pairs {
        let rel_gt = t_world_cam_gt[i].inverse() * t_world_cam_gt[j];
        let rel_pred = t_world_cam_pred[i].inverse() * t_world_cam_pred[j];
        let e = rel_gt.inverse() * rel_pred;
        trans.push(e.translation.norm());
        rot.push(rotation_angle(&e.rotation).to_degrees());
    }
    Ok(Rpe {
        delta,
        unit,
        trans: summarize(&trans).ok(),
        rot_deg: summarize(&rot).ok(),
        pairs,
        trans_errors: trans,
        rot_errors_deg: rot,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    fn straight(n: usize, step: f64) -> Vec<Se3> {
        (0..n)
            .map(|k| {
                Se3::new(
                    nalgebra::Matrix3::identity(),
                    Vector3::new(0.0, 0.0, step * k as f64),
                )
            })
            .collect()
    }

    #[test]
    fn pairs_in_frames_and_metres_follow_evo() {
        let gt = straight(7, 0.5);
        assert_eq!(
            rpe_pairs(&gt, 2.0, RpeUnit::Frames).unwrap(),
            vec![(0, 2), (2, 4), (4, 6)]
        );
        // 1 m of path every 2 frames; the first kept pose is frame 2 (evo's quirk).
        assert_eq!(
            rpe_pairs(&gt, 1.0, RpeUnit::Metres).unwrap(),
            vec![(2, 4), (4, 6)]
        );
        for (d, u, msg) in [
            (0.5, RpeUnit::Frames, "positive whole number"),
            (0.0, RpeUnit::Frames, "positive whole number"),
            (-1.0, RpeUnit::Metres, "must be positive"),
        ] {
            let e = rpe_pairs(&gt, d, u).unwrap_err().to_string();
            assert!(e.contains(msg), "{e}");
        }
        assert_eq!("metres".parse::<RpeUnit>().unwrap(), RpeUnit::Metres);
        assert!("feet"
            .parse::<RpeUnit>()
            .unwrap_err()
            .to_string()
            .contains("`feet`"));
    }

    #[test]
    fn rpe_by_hand() {
        // pred moves 0.6 per frame instead of 0.5 and turns 0.01 rad about y per frame.
        let gt = straight(5, 0.5);
        let pred: Vec<_> = (0..5)
            .map(|k| {
                let r =
                    Rotation3::from_axis_angle(&Vector3::y_axis(), 0.01 * k as f64).into_inner();
                Se3::new(r, Vector3::new(0.0, 0.0, 0.6 * k as f64))
            })
            .collect();
        let r = rpe(&gt, &pred, 1.0, RpeUnit::Frames).unwrap();
        assert_eq!(r.pairs.len(), 4);
        let rot = r.rot_deg.unwrap();
        assert!((rot.rmse - 0.01f64.to_degrees()).abs() < 1e-12);
        // E = inv(rel_gt)·rel_pred: translation R_iᵀ·(0, 0, 0.6) − (0, 0, 0.5).
        for (&(i, _), e) in r.pairs.iter().zip(&r.trans_errors) {
            let ri = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.01 * i as f64).into_inner();
            let want =
                (ri.transpose() * Vector3::new(0.0, 0.0, 0.6) - Vector3::new(0.0, 0.0, 0.5)).norm();
            assert!((e - want).abs() < 1e-12, "{e} vs {want}");
        }
        assert_eq!(r.trans.unwrap().count, 4);
        let r = rpe(&gt, &pred, 10.0, RpeUnit::Frames).unwrap();
        assert!(r.trans.is_none() && r.pairs.is_empty());
    }
}
