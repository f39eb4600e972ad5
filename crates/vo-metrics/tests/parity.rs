//! Parity with published tools on the real files in /work/shared/data (values in its README):
//! evo 1.38.1 (APE / RPE), the KITTI devkit (drift), kitti-odom-eval's partial result files,
//! TUM association, and the Eigen depth metrics.

use std::path::{Path, PathBuf};

use vo_geometry::npy::read_npy;
use vo_metrics::traj::TUM_MAX_DT;
use vo_metrics::{
    associate, ate, depth_errors, evaluate, kitti_drift, read_trajectory, rpe, snippet_ate,
    write_trajectory, Alignment, DepthEvalOptions, EvalOptions, FormatHint, FrameKeys, RpeUnit,
    TrajFormat,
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

fn kitti00_orb() -> Option<vo_metrics::Associated> {
    let gt = read_trajectory(&shared("evo_reference/KITTI_00_gt.txt")?, FormatHint::Auto).unwrap();
    let est =
        read_trajectory(&shared("evo_reference/KITTI_00_ORB.txt")?, FormatHint::Auto).unwrap();
    assert_eq!((gt.len(), est.len()), (4541, 4541));
    Some(associate(&gt, &est, TUM_MAX_DT).unwrap())
}

#[test]
fn evo_ape_on_kitti_00_orb() {
    let Some(assoc) = kitti00_orb() else { return };
    for (align, want) in [
        (Alignment::None, 7.790289),
        (Alignment::Se3, 1.303450),
        (Alignment::Sim3, 0.937709),
    ] {
        let a = ate(&assoc, align).unwrap();
        println!("APE {align}: rmse {:.9} (evo {want})", a.stats.rmse);
        assert!(
            ((a.stats.rmse - want) / want).abs() <= 1e-6,
            "{align}: {} vs {want}",
            a.stats.rmse
        );
    }
    let a = ate(&assoc, Alignment::Sim3).unwrap();
    println!("sim3 {:?} rot rmse {:.6}", a.stats, a.rot_rmse_deg);
    for (got, want) in [
        (a.stats.mean, 0.872693),
        (a.stats.median, 0.844691),
        (a.stats.std, 0.343083),
    ] {
        assert!(((got - want) / want).abs() <= 1e-6, "{got} vs {want}");
    }
    assert!(
        ((a.rot_rmse_deg - 0.756301) / 0.756301).abs() <= 1e-6,
        "{}",
        a.rot_rmse_deg
    );
}

#[test]
fn evo_rpe_on_kitti_00_orb_after_sim3() {
    let Some(assoc) = kitti00_orb() else { return };
    let a = ate(&assoc, Alignment::Sim3).unwrap();
    let aligned = a.sim3.apply_poses(&assoc.t_world_cam_pred);
    let r = rpe(&assoc.t_world_cam_gt, &aligned, 1.0, RpeUnit::Frames).unwrap();
    let t = r.trans.unwrap();
    println!(
        "RPE 1 frame: trans rmse {:.9} over {} pairs",
        t.rmse, t.count
    );
    assert_eq!(t.count, 4540);
    // evo prints 6 decimals: agreement to the printed precision.
    assert!((t.rmse - 0.027822).abs() <= 5e-7, "{}", t.rmse);
    // A metric delta gives fewer, longer pairs; just check it is sane.
    let r = rpe(&assoc.t_world_cam_gt, &aligned, 100.0, RpeUnit::Metres).unwrap();
    println!("RPE 100 m: {:?}", r.trans);
    assert!(r.pairs.len() > 30 && r.trans.unwrap().rmse.is_finite());
}

#[test]
fn kitti_devkit_drift_of_orb_on_sequence_00() {
    let (Some(g), Some(p)) = (
        shared("kitti_odometry_poses/00.txt"),
        shared("evo_reference/KITTI_00_ORB.txt"),
    ) else {
        return;
    };
    let gt = read_trajectory(&g, FormatHint::Auto).unwrap();
    let est = read_trajectory(&p, FormatHint::Auto).unwrap();
    let assoc = associate(&gt, &est, TUM_MAX_DT).unwrap();
    let d = kitti_drift(&assoc.t_world_cam_gt, &assoc.t_world_cam_pred).unwrap();
    let (t, r) = (d.t_err_pct.unwrap(), d.r_err_deg_per_100m.unwrap());
    println!(
        "devkit: t_err {t:.6} %, r_err {r:.6} deg/100m, {} segments",
        d.segments.len()
    );
    assert_eq!(d.segments.len(), 3283);
    assert!((t - 0.6997).abs() < 5e-5, "{t}");
    assert!((r - 0.2533).abs() < 5e-5, "{r}");
    let per_len: usize = d.per_length.iter().map(|l| l.segments).sum();
    assert_eq!(per_len, 3283);
    // The same numbers through the report with --align none.
    let opts = EvalOptions {
        alignment: Alignment::None,
        ..EvalOptions::default()
    };
    let rep = evaluate(&assoc, &opts).unwrap();
    assert_eq!(rep.kitti.segments, 3283);
    assert_eq!(rep.kitti.t_err_pct, Some(t));
}

#[test]
fn partial_kitti_odom_eval_result_matches_gt_by_index() {
    let (Some(g), Some(p)) = (
        shared("kitti_odometry_poses/09.txt"),
        shared("kitti_odometry_results/example_0/09.txt"),
    ) else {
        return;
    };
    let gt = read_trajectory(&g, FormatHint::Auto).unwrap();
    let est = read_trajectory(&p, FormatHint::Auto).unwrap();
    let FrameKeys::Indexed(ix) = &est.keys else {
        panic!("13-column file not read as indexed")
    };
    assert_eq!(gt.len(), 1591);
    assert!(ix[0] > 0 && est.len() < gt.len());
    let assoc = associate(&gt, &est, TUM_MAX_DT).unwrap();
    assert_eq!(assoc.len(), est.len());
    let first = ix[0];
    assert_eq!(assoc.t_world_cam_gt[0], gt.t_world_cam[first]);
    let rep = evaluate(&assoc, &EvalOptions::default()).unwrap();
    println!("{}", rep.table());
    assert!(rep.ate.rmse.is_finite() && rep.ate.rmse < 100.0);
    assert!(rep.kitti.segments > 500);
    let snip = snippet_ate(&assoc, 5).unwrap();
    assert!(snip.count() > 1500 && snip.mean.unwrap() < 1.0);
}

fn tum_case(gt: &str, est: &str, min_pairs: usize) {
    let (Some(g), Some(p)) = (shared(gt), shared(est)) else {
        return;
    };
    let gt = read_trajectory(&g, FormatHint::Auto).unwrap();
    let est = read_trajectory(&p, FormatHint::Auto).unwrap();
    let assoc = associate(&gt, &est, TUM_MAX_DT).unwrap();
    let a = ate(&assoc, Alignment::Sim3).unwrap();
    println!(
        "{}: {} GT, {} estimated, {} associated; sim3 ATE rmse {:.6} m (scale {:.4})",
        p.display(),
        gt.len(),
        est.len(),
        assoc.len(),
        a.stats.rmse,
        a.sim3.scale
    );
    assert!(assoc.len() >= min_pairs && assoc.len() <= est.len());
    assert!(
        a.stats.rmse.is_finite() && a.stats.rmse < 0.5,
        "{}",
        a.stats.rmse
    );
    let rep = evaluate(&assoc, &EvalOptions::default()).unwrap();
    assert!(rep.rpe.trans_rmse.unwrap().is_finite());
}

#[test]
fn tum_fr2_desk_associates() {
    tum_case(
        "evo_reference/fr2_desk_groundtruth.txt",
        "evo_reference/fr2_desk_ORB.txt",
        2000,
    );
}

#[test]
fn tum_fr1_xyz_associates() {
    tum_case(
        "evo_reference/freiburg1_xyz-groundtruth.txt",
        "evo_reference/freiburg1_xyz-rgbdslam.txt",
        700,
    );
}

#[test]
fn writers_round_trip_real_files() {
    let (Some(k), Some(t)) = (
        shared("evo_reference/KITTI_00_ORB.txt"),
        shared("evo_reference/fr2_desk_ORB.txt"),
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for (src, fmt) in [(k, TrajFormat::Kitti), (t, TrajFormat::Tum)] {
        let traj = read_trajectory(&src, FormatHint::Auto).unwrap();
        let out = dir.path().join("out.txt");
        write_trajectory(&out, &traj, fmt).unwrap();
        let back = read_trajectory(&out, FormatHint::Auto).unwrap();
        assert_eq!(back.len(), traj.len());
        // Written rotations are re-orthonormalised (docs/protocols.md §8, "What vo writes, vo
        // reads"): they move by the input's own deviation from SO(3), which the reader bounds by
        // ORTHONORMAL_TOL; translations are written as they are.
        for (a, b) in traj.t_world_cam.iter().zip(&back.t_world_cam) {
            assert!(a.max_abs_diff(b) < vo_geometry::validate::ORTHONORMAL_TOL);
            assert!((a.translation - b.translation).norm() < 1e-9);
            let r = b.rotation;
            assert!(
                (r.transpose() * r - nalgebra::Matrix3::identity())
                    .abs()
                    .max()
                    < 1e-12
            );
        }
    }
}

#[test]
fn eigen_metrics_on_middlebury_prediction() {
    let (Some(g), Some(p)) = (
        shared("middlebury_motorcycle/motorcycle_depth_m.npy"),
        shared("middlebury_motorcycle/motorcycle_pred_sgbm_depth_m.npy"),
    ) else {
        return;
    };
    let gt = read_npy(&g).unwrap();
    let pred = read_npy(&p).unwrap();
    assert_eq!(gt.shape, pred.shape);
    let (h, w) = (gt.shape[0], gt.shape[1]);
    let opts = DepthEvalOptions {
        garg_crop: false,
        median_scaling: false,
        ..DepthEvalOptions::default()
    };
    let e = depth_errors(&gt.data, &pred.data, h, w, &opts).unwrap();
    println!("{e:?}");
    assert_eq!(e.pixels, 343_274);
    for (got, want) in [
        (e.abs_rel, 0.242379),
        (e.sq_rel, 1.515995),
        (e.rmse, 2.213533),
        (e.rmse_log, 0.373011),
        (e.a1, 0.853816),
        (e.a2, 0.869807),
        (e.a3, 0.880300),
    ] {
        assert!((got - want).abs() <= 1e-5, "{got} vs {want}");
    }
    // The published defaults (crop + median scaling) run too and improve abs_rel's scale bias.
    let d = depth_errors(&gt.data, &pred.data, h, w, &DepthEvalOptions::default()).unwrap();
    println!("defaults: {d:?}");
    assert!(d.pixels < e.pixels && d.abs_rel.is_finite());
}
