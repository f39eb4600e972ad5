//! Tests of the results table: reading every kind of report, grouping, targets, tables and
//! errors that name the file and the field.
use super::*;

#[test]
fn a_run_report_reads_back_unchanged() {
    let run = RunReport {
        label: "run".into(),
        train: None,
        poses: vec![PoseSummary {
            file: "p.json".into(),
            sequence: "09".into(),
            snippet_len: 5,
            snippet_source: "x".into(),
            windows: 3,
            snippet_mean: Some(0.1),
            snippet_std: None,
            per_step_mean: vec![Some(0.2), None],
            ate_align: "sim3".into(),
            ate_rmse: 1.0,
            kitti_align: "sim3".into(),
            t_err_pct: None,
            r_err_deg_per_100m: Some(2.0),
            baseline_snippet_mean: Some(0.3),
            baseline_snippet_std: Some(0.01),
            baseline_ate_rmse: Some(3.0),
            ratio_to_baseline: Some(0.33),
        }],
        depth: Some(DepthSummary {
            file: "d.json".into(),
            split: "eigen".into(),
            count: 7,
            median_scaling: true,
            abs_rel: 0.1,
            sq_rel: 0.5,
            rmse: 2.0,
            rmse_log: 0.2,
            a1: 0.8,
            a2: 0.9,
            a3: 0.95,
        }),
        targets: vec![TargetCheck {
            what: "t".into(),
            value: 0.1,
            bound: 0.2,
            met: true,
        }],
    };
    let text = serde_json::to_string(&run).unwrap();
    assert_eq!(serde_json::from_str::<RunReport>(&text).unwrap(), run);
}

use crate::depth::DepthReport;
use crate::report::ModelPoseReport;
use serde_json::json;

fn fixture_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name)
}

fn fixture(name: &str) -> Value {
    let p = fixture_path(name);
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn pose_json(seq: &str, mean: f64, base: f64) -> Value {
    json!({
        "gt": "sequence ground truth", "pred": "model", "pairs": 20,
        "snippet_ate": {"len": 5, "count": 16, "mean": mean, "std": mean / 2.0,
                        "source": "chained 3-frame"},
        "ate": {"align": "sim3", "rmse": 1.5, "mean": 1.0, "median": 1.0, "std": 0.5,
                "min": 0.0, "max": 2.0, "scale": 1.0, "count": 20},
        "kitti": {"align": "sim3", "t_err_pct": 12.5, "r_err_deg_per_100m": null,
                  "segments": 3, "per_length": []},
        "rpe": {},
        "sequence": seq, "checkpoint": "ck", "model_frames": 3, "steps": 2,
        "per_step": [{"step": 1, "snippet_ate_mean": mean * 1.5, "snippet_ate_std": 0.1,
                      "count": 16},
                     {"step": 2, "snippet_ate_mean": mean, "snippet_ate_std": 0.1,
                      "count": 16}],
        "baseline": {"method": "cv", "forward_step_m": 1.0,
                     "snippet_ate": {"len": 5, "count": 16, "mean": base, "std": 0.01,
                                     "source": "x"},
                     "ate": {"rmse": 3.0}}
    })
}

fn depth_json(abs_rel: f64) -> Value {
    json!({"split": "eigen", "split_file": "s", "prediction": "p", "count": 7, "skipped": 0,
           "abs_rel": abs_rel, "sq_rel": 0.5, "rmse": 2.0, "rmse_log": 0.2, "a1": 0.8,
           "a2": 0.9, "a3": 0.95, "median_scaling": true, "mean_scale": 3.0,
           "pixels": 100})
}

fn write(dir: &Path, name: &str, v: &Value) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

fn run_dir(dir: &Path, rows: &[(u64, f64, f64)]) -> PathBuf {
    let d = dir.join("train");
    std::fs::create_dir_all(&d).unwrap();
    let cfg = json!({"preset": "tiny", "seed": 4,
                     "model": {"steps": 2},
                     "loader": {"num_frames": 3, "height": 32, "width": 104, "batch_size": 4},
                     "optimizer": {"lr": 2e-4}});
    std::fs::write(d.join("config.json"), cfg.to_string()).unwrap();
    let mut m = String::from(
        "step,total,photometric,ssim,smoothness,mask,lr,step_time_s,data_wait_s,skipped\n",
    );
    for (s, total, t) in rows {
        m.push_str(&format!("{s},{total},0,0,0,0,0.0002,{t},0,0\n"));
    }
    std::fs::write(d.join("metrics.csv"), m).unwrap();
    d
}

/// A stand-in for the paper preset (the real one lives in vo-train, above this crate).
fn paper() -> Value {
    json!({"preset": "paper", "seed": 0, "model": {"steps": 2},
           "loader": {"num_frames": 3, "height": 32, "width": 104, "batch_size": 4},
           "optimizer": {"lr": 2e-4}})
}

/// Every input under the label `run`.
fn one_label(paths: &[PathBuf]) -> Result<Vec<RunReport>, ReportError> {
    let inputs: Vec<(String, PathBuf)> = paths.iter().map(|p| ("run".into(), p.clone())).collect();
    collect(&inputs, &paper())
}

#[test]
fn one_run_groups_reports_and_checks_targets() {
    let tmp = tempfile::tempdir().unwrap();
    let rows: Vec<(u64, f64, f64)> = (1..=12).map(|s| (s, 2.0 - s as f64 * 0.1, 0.5)).collect();
    let inputs = vec![
        run_dir(tmp.path(), &rows),
        write(tmp.path(), "p09.json", &pose_json("09", 0.01, 0.04)),
        write(tmp.path(), "p10.json", &pose_json("10", 0.03, 0.04)),
        write(tmp.path(), "d.json", &depth_json(0.15)),
    ];
    let runs = one_label(&inputs).unwrap();
    assert_eq!(runs.len(), 1);
    let r = &runs[0];
    let t = r.train.as_ref().unwrap();
    assert_eq!((t.steps_done, t.reest_steps, t.size), (12, 2, [32, 104]));
    let first: f64 = rows[..10].iter().map(|r| r.1).sum::<f64>() / 10.0;
    let last: f64 = rows[2..].iter().map(|r| r.1).sum::<f64>() / 10.0;
    assert!((t.first_loss - first).abs() < 1e-12 && (t.final_loss - last).abs() < 1e-12);
    assert!((t.train_time_s - 6.0).abs() < 1e-12);
    // Only bookkeeping (preset, seed) differs from the stand-in paper setup.
    assert!(
        t.differs_from_paper.is_empty(),
        "{:?}",
        t.differs_from_paper
    );
    assert_eq!(r.poses.len(), 2);
    assert_eq!(r.poses[0].per_step_mean, vec![Some(0.01 * 1.5), Some(0.01)]);
    assert!((r.poses[0].ratio_to_baseline.unwrap() - 0.25).abs() < 1e-12);
    assert_eq!(r.poses[0].r_err_deg_per_100m, None);
    let met: Vec<bool> = r.targets.iter().map(|t| t.met).collect();
    assert_eq!(met, vec![true, false, true]);
    let table = detailed_table(r);
    assert!(
        table.contains("seq 09") && table.contains("seq 10"),
        "{table}"
    );
    assert!(
        table.contains("0.0100 ± 0.0050") && table.contains("MISSED"),
        "{table}"
    );
    assert!(table.contains("after re-estimation step 2"), "{table}");
    assert!(
        table.contains("0.1500") && table.contains("12.50"),
        "{table}"
    );
}

#[test]
fn several_labels_print_one_row_each() {
    let tmp = tempfile::tempdir().unwrap();
    let a = write(tmp.path(), "a.json", &pose_json("09", 0.02, 0.04));
    let b = write(tmp.path(), "b.json", &pose_json("09", 0.01, 0.04));
    let d = write(tmp.path(), "d.json", &depth_json(0.3));
    let inputs = vec![
        ("r1".to_string(), a),
        ("r2".to_string(), b),
        ("r2".to_string(), d),
    ];
    let runs = collect(&inputs, &paper()).unwrap();
    let labels: Vec<&str> = runs.iter().map(|r| r.label.as_str()).collect();
    assert_eq!(labels, vec!["r1", "r2"]);
    assert!(runs[0].depth.is_none() && runs[1].depth.is_some());
    let table = comparison_table(&runs);
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 4, "{table}");
    assert!(lines[1].trim_start().starts_with("r1") && lines[1].contains("0.0200 ± 0.0100"));
    assert!(
        lines[2].contains("0.3000") && lines[1].contains("n/a"),
        "{table}"
    );
    assert!(lines[3].trim_start().starts_with("const-vel") && lines[3].contains("0.0400"));
    let targets = target_lines(&runs);
    assert_eq!(targets.lines().count(), 3, "{targets}");
    assert!(
        targets.starts_with(
            "  r1: seq 09: snippet ATE / constant-velocity baseline 0.500 ≤ 0.50: met\n"
        ),
        "{targets}"
    );
}

#[test]
fn reports_of_every_version_read() {
    // Today's model-mode report, as ModelPoseReport writes it.
    let pose = fixture("run_tiny_v0.eval_pose.json");
    let typed: ModelPoseReport = serde_json::from_value(pose.clone()).unwrap();
    let path = fixture_path("run_tiny_v0.eval_pose.json");
    let ReportIn::Pose(r) = read_report(&path).unwrap() else {
        panic!("not read as a pose report")
    };
    let s = PoseSummary::from_report(&r, &path);
    assert_eq!(s.sequence, typed.sequence);
    assert_eq!(s.snippet_mean, typed.report.snippet_ate.mean);
    assert_eq!(s.windows as usize, typed.report.snippet_ate.count);
    assert_eq!(s.ate_rmse, typed.report.ate.rmse);
    assert_eq!(s.baseline_ate_rmse, Some(typed.baseline.ate.rmse));
    assert_eq!(s.per_step_mean.len(), typed.per_step.len());
    assert_eq!(s.ate_align, "sim3");

    // File mode: no sequence, per-step or baseline; the sequence column shows the GT.
    let mut file_mode = pose.clone();
    for k in [
        "sequence",
        "checkpoint",
        "model_frames",
        "steps",
        "per_step",
        "baseline",
    ] {
        file_mode.as_object_mut().unwrap().remove(k);
    }
    let tmp = tempfile::tempdir().unwrap();
    let fm = write(tmp.path(), "file_mode.json", &file_mode);
    let runs = one_label(std::slice::from_ref(&fm)).unwrap();
    let p = &runs[0].poses[0];
    assert_eq!(p.sequence, "sequence 09 ground-truth poses");
    assert!(p.per_step_mean.is_empty() && p.baseline_ate_rmse.is_none());
    assert!(p.ratio_to_baseline.is_none() && runs[0].targets.is_empty());

    // Older reports lack the window source, the alignments, the split, median_scaling and the
    // device.
    let mut old = file_mode.clone();
    old["snippet_ate"].as_object_mut().unwrap().remove("source");
    old["ate"].as_object_mut().unwrap().remove("align");
    old.as_object_mut().unwrap().remove("kitti");
    old.as_object_mut().unwrap().remove("device");
    let mut old_depth = fixture("run_tiny_v0.eval_depth.json");
    old_depth.as_object_mut().unwrap().remove("median_scaling");
    old_depth.as_object_mut().unwrap().remove("split");
    old_depth.as_object_mut().unwrap().remove("device");
    let inputs = [
        write(tmp.path(), "old.json", &old),
        write(tmp.path(), "old_depth.json", &old_depth),
    ];
    let runs = one_label(&inputs).unwrap();
    let (p, d) = (&runs[0].poses[0], runs[0].depth.as_ref().unwrap());
    assert_eq!((p.snippet_source.as_str(), p.ate_align.as_str()), ("", ""));
    assert_eq!((p.t_err_pct, p.kitti_align.as_str()), (None, ""));
    assert!(d.median_scaling && d.split.is_empty());

    // Today's depth report.
    let depth = fixture("run_tiny_v0.eval_depth.json");
    let typed: DepthReport = serde_json::from_value(depth).unwrap();
    let path = fixture_path("run_tiny_v0.eval_depth.json");
    let ReportIn::Depth(r) = read_report(&path).unwrap() else {
        panic!("not read as a depth report")
    };
    let d = DepthSummary::from_report(&r, &path);
    assert_eq!(
        (d.count as usize, d.abs_rel, d.a3),
        (typed.count, typed.abs_rel, typed.a3)
    );
}

#[test]
fn the_fixture_run_directory_reads() {
    let t = train_summary(&fixture_path("run_tiny_v0"), &paper()).unwrap();
    assert_eq!(
        (t.preset.as_str(), t.steps_done, t.reest_steps),
        ("tiny", 3, 2)
    );
    assert_eq!(
        (t.size, t.batch_size, t.frames, t.seed),
        ([32, 104], 4, 3, 3)
    );
}

/// The field named by a `Field` error.
fn field_of(e: &ReportError) -> Option<&str> {
    match e {
        ReportError::Field { field, .. } => Some(field),
        _ => None,
    }
}

#[test]
fn bad_inputs_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope.json");
    let err = one_label(std::slice::from_ref(&missing)).unwrap_err();
    assert!(matches!(err, ReportError::NoSuchInput { .. }), "{err}");
    assert!(err.to_string().contains("nope.json: no such file"), "{err}");

    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, "{\n \"abs_rel\": ,\n}").unwrap();
    let err = one_label(&[bad]).unwrap_err();
    assert!(matches!(err, ReportError::NotJson { .. }), "{err}");
    let chain = format!("{err}: {}", std::error::Error::source(&err).unwrap());
    assert!(
        chain.contains("bad.json: not valid JSON") && chain.contains("line 2"),
        "{chain}"
    );

    let other = write(tmp.path(), "other.json", &json!({"x": 1}));
    let err = one_label(&[other]).unwrap_err();
    assert!(matches!(err, ReportError::NotAReport { .. }), "{err}");
    assert!(err
        .to_string()
        .contains("other.json: neither a pose report"));

    // A missing field: the file and the object lacking it are named, then the field.
    let mut p = pose_json("09", 0.01, 0.02);
    p["ate"].as_object_mut().unwrap().remove("rmse");
    let p = write(tmp.path(), "p.json", &p);
    let err = one_label(&[p]).unwrap_err();
    assert_eq!(field_of(&err), Some("ate"), "{err}");
    let chain = format!("{err}: {}", std::error::Error::source(&err).unwrap());
    assert!(
        chain.contains("p.json: cannot read `ate`: missing field `rmse`"),
        "{chain}"
    );

    // A field of the wrong type: the file and its JSON path are named.
    let mut d = depth_json(0.1);
    d["a1"] = json!("high");
    let d = write(tmp.path(), "d.json", &d);
    let err = one_label(&[d]).unwrap_err();
    assert_eq!(field_of(&err), Some("a1"), "{err}");
    let chain = format!("{err}: {}", std::error::Error::source(&err).unwrap());
    assert!(
        chain.contains("d.json: cannot read `a1`: invalid type: string"),
        "{chain}"
    );

    let mut p = pose_json("09", 0.01, 0.02);
    p["snippet_ate"]["len"] = json!(-5);
    let p = write(tmp.path(), "neg.json", &p);
    let err = one_label(&[p]).unwrap_err();
    assert_eq!(field_of(&err), Some("snippet_ate.len"), "{err}");

    let dir = run_dir(tmp.path(), &[(1, 1.0, 0.1)]);
    std::fs::write(
        dir.join("metrics.csv"),
        "step,total,step_time_s\n1,abc,0.1\n",
    )
    .unwrap();
    let err = one_label(std::slice::from_ref(&dir)).unwrap_err();
    assert!(
        matches!(
            err,
            ReportError::NotANumber {
                line: 2,
                column: 2,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("metrics.csv line 2, column 2: not a number"),
        "{err}"
    );
    std::fs::write(dir.join("metrics.csv"), "step,total\n").unwrap();
    let err = one_label(std::slice::from_ref(&dir)).unwrap_err();
    assert!(
        matches!(
            err,
            ReportError::NoColumn {
                name: "step_time_s",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("no `step_time_s` column"), "{err}");

    let cfg = dir.join("config.json");
    std::fs::write(&cfg, json!({"seed": 1, "model": {}}).to_string()).unwrap();
    let err = one_label(&[dir]).unwrap_err();
    assert_eq!(field_of(&err), Some("model"), "{err}");
    assert!(
        err.to_string().contains("config.json: cannot read `model`"),
        "{err}"
    );
}
