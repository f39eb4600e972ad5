//! Issue 21 on the output side: no command overwrites one of its own inputs, and a failed write
//! names its path once and leaves no temporary file.

use std::path::Path;

use crate::common::{run_vo, stderr};

/// A KITTI trajectory of `n` poses on a planar curve (identity rotations), scaled by `scale`.
fn write_curve(path: &Path, n: usize, scale: f64) {
    let mut text = String::new();
    for i in 0..n {
        let t = i as f64 * 0.3;
        let (x, z) = (scale * t.sin() * 3.0, scale * t * 2.0);
        text.push_str(&format!("1 0 0 {x} 0 1 0 0 0 0 1 {z}\n"));
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn eval_pose_refuses_json_naming_its_ground_truth_or_estimate() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    let pred = dir.path().join("pred.txt");
    write_curve(&gt, 30, 1.0);
    write_curve(&pred, 30, 1.1);
    let before = std::fs::read(&gt).unwrap();
    let (g, p) = (gt.to_str().unwrap(), pred.to_str().unwrap());
    let out = run_vo(&["eval-pose", "--gt", g, "--pred", p, "--json", g]);
    assert!(!out.status.success());
    let msg = stderr(&out);
    assert!(
        msg.contains("--json") && msg.contains("ground truth (--gt)"),
        "{msg}"
    );
    assert_eq!(
        std::fs::read(&gt).unwrap(),
        before,
        "the ground truth was overwritten"
    );

    // The same file spelled another way is still the estimate.
    let spelled = dir.path().join(".").join("pred.txt");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        g,
        "--pred",
        p,
        "--json",
        spelled.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let msg = stderr(&out);
    assert!(
        msg.contains("--json") && msg.contains("estimate (--pred)"),
        "{msg}"
    );

    // A fresh report file is fine.
    let json = dir.path().join("report.json");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        g,
        "--pred",
        p,
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
}

#[test]
fn report_refuses_json_naming_a_report_it_reads() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    let pred = dir.path().join("pred.txt");
    write_curve(&gt, 30, 1.0);
    write_curve(&pred, 30, 1.1);
    let json = dir.path().join("pose.json");
    let j = json.to_str().unwrap();
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--json",
        j,
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let before = std::fs::read(&json).unwrap();
    let out = run_vo(&["report", j, "--json", j]);
    assert!(!out.status.success());
    let msg = stderr(&out);
    assert!(
        msg.contains("--json") && msg.contains("report being read"),
        "{msg}"
    );
    assert_eq!(std::fs::read(&json).unwrap(), before);
}

#[test]
fn failed_report_write_names_the_path_once_and_leaves_no_temp_file() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    let pred = dir.path().join("pred.txt");
    write_curve(&gt, 30, 1.0);
    write_curve(&pred, 30, 1.1);
    // A directory where the report should go: the rename over it fails.
    let json = dir.path().join("report.json");
    std::fs::create_dir(&json).unwrap();
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let msg = stderr(&out);
    assert_eq!(msg.matches("report.json").count(), 1, "{msg}");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    assert!(json.is_dir());
}

#[test]
fn overflowing_trajectory_is_an_error_naming_the_inputs_not_a_null_report() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    let pred = dir.path().join("huge.txt");
    write_curve(&gt, 30, 1.0);
    write_curve(&pred, 30, 1e160);
    let json = dir.path().join("report.json");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(!out.status.success(), "exit 0 on 1e160 positions");
    let msg = stderr(&out);
    assert!(msg.contains("huge.txt") && msg.contains("gt.txt"), "{msg}");
    assert!(msg.contains("rescale"), "{msg}");
    assert!(!json.exists(), "a report was written");
}

#[test]
fn straight_line_alignment_is_flagged_degenerate_in_json_and_text() {
    let dir = tempfile::tempdir().unwrap();
    let line = |path: &Path, s: f64| {
        let text: String = (0..20)
            .map(|i| format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", s * i as f64))
            .collect();
        std::fs::write(path, text).unwrap();
    };
    let gt = dir.path().join("gt.txt");
    let pred = dir.path().join("pred.txt");
    line(&gt, 1.0);
    line(&pred, 0.5);
    let json = dir.path().join("report.json");
    let out = run_vo(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        pred.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("warning: degenerate sim3 alignment"),
        "{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["ate"]["degenerate"], true);
    assert!(v["ate"]["degenerate_reason"]
        .as_str()
        .unwrap()
        .contains("straight line"));
}
