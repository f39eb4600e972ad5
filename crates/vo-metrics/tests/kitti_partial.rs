//! kitti-odom-eval's segment rule for a partial 13-column estimate (issue 20): the golden numbers
//! come from tools/kitti_partial_drift.py, a pure-Python implementation of the rule written
//! apart from vo's code (`python3 tools/kitti_partial_drift.py GT EST [EVERY]`).

use std::path::{Path, PathBuf};

use vo_metrics::traj::TUM_MAX_DT;
use vo_metrics::{
    associate, evaluate, kitti_drift, read_trajectory, Alignment, EvalOptions, FormatHint,
    FrameKeys, Trajectory,
};

fn shared(rel: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data")
        .join(rel);
    if p.exists() {
        Some(p)
    } else {
        eprintln!("SKIPPED: {} not found (../shared/data absent)", p.display());
        None
    }
}

/// The estimate without every `every`-th line (0: all lines), as the Python script drops them.
fn subset(est: &Trajectory, every: usize) -> Trajectory {
    let FrameKeys::Indexed(ix) = &est.keys else {
        panic!("not a 13-column trajectory")
    };
    let keep: Vec<usize> = (0..est.len())
        .filter(|p| every == 0 || p % every != every - 1)
        .collect();
    Trajectory {
        t_world_cam: keep.iter().map(|&p| est.t_world_cam[p]).collect(),
        keys: FrameKeys::Indexed(keep.iter().map(|&p| ix[p]).collect()),
    }
}

#[test]
fn partial_estimate_follows_the_kitti_odom_eval_segment_rule() {
    let (Some(g), Some(p)) = (
        shared("kitti_odometry_poses/09.txt"),
        shared("kitti_odometry_results/example_0/09.txt"),
    ) else {
        return;
    };
    let gt = read_trajectory(&g, FormatHint::Auto).unwrap();
    let est = read_trajectory(&p, FormatHint::Auto).unwrap();
    let opts = EvalOptions {
        alignment: Alignment::None,
        ..EvalOptions::default()
    };
    // (drop every n-th line, t_err %, r_err deg/100 m, segments) from the Python script.
    for (every, t_want, r_want, n_want) in [
        (0, 72.109181857, 0.249056187, 950),
        (7, 72.401609507, 0.245700030, 694),
    ] {
        let part = subset(&est, every);
        let assoc = associate(&gt, &part, TUM_MAX_DT).unwrap();
        let k = evaluate(&assoc, &opts).unwrap().kitti;
        let (t, r) = (k.t_err_pct.unwrap(), k.r_err_deg_per_100m.unwrap());
        println!(
            "every {every}: t_err {t:.9} %, r_err {r:.9}, {} segments",
            k.segments
        );
        assert_eq!(k.segments, n_want, "every {every}");
        assert!((t - t_want).abs() < 1e-6, "every {every}: {t}");
        assert!((r - r_want).abs() < 1e-6, "every {every}: {r}");
        // The paired rule (first frames counted along the estimate) differs: that was the bug.
        let paired = kitti_drift(&assoc.t_world_cam_gt, &assoc.t_world_cam_pred).unwrap();
        assert_ne!(paired.segments.len(), n_want, "every {every}");
        // Segment frames are ground-truth frame numbers, multiples of 10 for the first.
    }
}

#[test]
fn full_trajectory_drift_is_unchanged_by_the_partial_rule() {
    let (Some(g), Some(p)) = (
        shared("kitti_odometry_poses/09.txt"),
        shared("kitti_odometry_results/example_1/09.txt"),
    ) else {
        return;
    };
    let gt = read_trajectory(&g, FormatHint::Auto).unwrap();
    let est = read_trajectory(&p, FormatHint::Auto).unwrap();
    assert_eq!(est.len(), gt.len());
    let assoc = associate(&gt, &est, TUM_MAX_DT).unwrap();
    assert!(assoc.gt_sequence.is_some());
    let opts = EvalOptions {
        alignment: Alignment::None,
        ..EvalOptions::default()
    };
    let k = evaluate(&assoc, &opts).unwrap().kitti;
    let paired = kitti_drift(&assoc.t_world_cam_gt, &assoc.t_world_cam_pred).unwrap();
    assert_eq!(k.segments, paired.segments.len());
    assert_eq!(k.t_err_pct, paired.t_err_pct);
    assert_eq!(k.r_err_deg_per_100m, paired.r_err_deg_per_100m);
}
