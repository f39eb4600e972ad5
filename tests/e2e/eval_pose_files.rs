//! `vo eval-pose --gt … --pred …` on the shared real trajectories (evo / devkit parity values
//! from shared/data/README.md) and on malformed files.

use crate::common::{run_vo, shared_data};

#[test]
fn eval_pose_kitti_00_orb_writes_documented_json() {
    let Some(data) = shared_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("report.json");
    let gt = data.join("evo_reference/KITTI_00_gt.txt");
    let pred = data.join("evo_reference/KITTI_00_ORB.txt");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for name in [
        "snippet ATE",
        "ATE, full trajectory",
        "KITTI drift",
        "RPE",
        "sim3 (scale",
    ] {
        assert!(stdout.contains(name), "table lacks `{name}`");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for (section, keys) in [
        ("snippet_ate", &["len", "count", "mean", "std"][..]),
        (
            "ate",
            &[
                "align", "rmse", "mean", "median", "std", "min", "max", "scale",
            ][..],
        ),
        (
            "kitti",
            &["align", "t_err_pct", "r_err_deg_per_100m", "segments"][..],
        ),
        ("rpe", &["delta", "unit", "trans_rmse", "rot_rmse_deg"][..]),
    ] {
        for k in keys {
            assert!(!v[section][k].is_null(), "missing {section}.{k} in {v}");
        }
    }
    let rmse = v["ate"]["rmse"].as_f64().unwrap();
    assert!((rmse - 0.937709).abs() < 1e-6, "{rmse}");
    assert_eq!(v["ate"]["align"], "sim3");
    assert_eq!(v["kitti"]["align"], "sim3");
    assert_eq!(v["snippet_ate"]["len"], 5);
    assert_eq!(v["snippet_ate"]["count"], 4541 - 4);
    assert_eq!(v["rpe"]["delta"], 1);
    assert_eq!(v["rpe"]["unit"], "frames");
    let rpe = v["rpe"]["trans_rmse"].as_f64().unwrap();
    assert!((rpe - 0.027822).abs() < 1e-6, "{rpe}");
}

#[test]
fn eval_pose_devkit_drift_without_alignment() {
    let Some(data) = shared_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("r.json");
    let gt = data.join("kitti_odometry_poses/00.txt");
    let pred = data.join("evo_reference/KITTI_00_ORB.txt");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--align",
        "none",
        "--format",
        "kitti",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["kitti"]["align"], "none");
    assert_eq!(v["kitti"]["segments"], 3283);
    let t = v["kitti"]["t_err_pct"].as_f64().unwrap();
    let r = v["kitti"]["r_err_deg_per_100m"].as_f64().unwrap();
    assert!(
        (t - 0.6997).abs() < 5e-5 && (r - 0.2533).abs() < 5e-5,
        "{t} {r}"
    );
}

#[test]
fn eval_pose_tum_files_with_metric_rpe() {
    let Some(data) = shared_data() else { return };
    let gt = data.join("evo_reference/freiburg1_xyz-groundtruth.txt");
    let pred = data.join("evo_reference/freiburg1_xyz-rgbdslam.txt");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--rpe-delta",
        "0.5",
        "--rpe-unit",
        "metres",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("RPE, delta 0.5 metres"), "{stdout}");
}

#[test]
fn eval_pose_malformed_file_is_a_one_line_error() {
    let Some(data) = shared_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.txt");
    std::fs::write(
        &bad,
        "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 oops\n",
    )
    .unwrap();
    let gt = data.join("evo_reference/KITTI_00_gt.txt");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        bad.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    let want = format!("error: {}:2:23: `oops` is not a number", bad.display());
    assert_eq!(lines[0], want);
}

#[test]
fn eval_pose_without_files_says_what_to_give() {
    let out = run_vo(&["eval-pose", "--gt", "x.txt"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("give --gt and --pred"), "{stderr}");
}

/// Regression: an error whose message already embeds its cause printed the cause twice.
#[test]
fn missing_file_error_names_it_once() {
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        "/nonexistent/gt.txt",
        "--pred",
        "/nonexistent/p.txt",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(stderr.contains("/nonexistent/"), "{stderr}");
    assert_eq!(stderr.matches("No such file").count(), 1, "{stderr}");
}
