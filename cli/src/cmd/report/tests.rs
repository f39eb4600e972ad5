//! Tests of `vo report`: grouping, tables, targets and error messages.

use super::*;
use serde_json::Value;
use vo_eval::summary::differs_from_paper;

#[test]
fn variants_are_named_against_the_paper_setup() {
    let cfg =
        |name: &str| serde_json::to_value(vo_train::TrainConfig::preset(name).unwrap()).unwrap();
    let paper = cfg("paper");
    assert!(differs_from_paper(&paper, &paper).is_empty());
    let mut tiny = cfg("tiny");
    tiny["seed"] = 7.into();
    tiny["model"]["warp_padding"] = "border".into();
    let d = differs_from_paper(&tiny, &paper);
    for want in [
        "loss.scales=2",
        "model.pose.width_mult=0.5",
        "loader.height=32",
        "model.warp_padding=\"border\"",
        "model.depth.activation=\"elu\"",
        "loader.principal_point=\"pixel_centres\"",
    ] {
        assert!(d.iter().any(|x| x == want), "{want} missing from {d:?}");
    }
    // Bookkeeping is not a variant.
    assert!(
        !d.iter().any(|x| x.starts_with("seed")
            || x.starts_with("steps")
            || x.starts_with("validation")),
        "{d:?}"
    );
    // A config.json from before a field existed takes the paper's value for it.
    let mut old = cfg("paper");
    old["model"].as_object_mut().unwrap().remove("warp_padding");
    old["model"]["depth"]
        .as_object_mut()
        .unwrap()
        .remove("activation");
    old.as_object_mut().unwrap().remove("lr_schedule");
    assert!(differs_from_paper(&old, &paper).is_empty());
}
use serde_json::json;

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

fn write(dir: &Path, name: &str, v: &Value) -> String {
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p.to_str().unwrap().to_string()
}

fn run_dir(dir: &Path, rows: &[(u64, f64, f64)]) -> String {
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
    d.to_str().unwrap().to_string()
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
    let runs = collect(&inputs).unwrap();
    assert_eq!(runs.len(), 1);
    let r = &runs[0];
    let t = r.train.as_ref().unwrap();
    assert_eq!((t.steps_done, t.reest_steps, t.size), (12, 2, [32, 104]));
    let first: f64 = rows[..10].iter().map(|r| r.1).sum::<f64>() / 10.0;
    let last: f64 = rows[2..].iter().map(|r| r.1).sum::<f64>() / 10.0;
    assert!((t.first_loss - first).abs() < 1e-12 && (t.final_loss - last).abs() < 1e-12);
    assert!((t.train_time_s - 6.0).abs() < 1e-12);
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
    let inputs = vec![format!("r1={a}"), format!("r2={b}"), format!("r2={d}")];
    let runs = collect(&inputs).unwrap();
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
}

#[test]
fn bad_inputs_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope.json");
    let err = collect(&[missing.to_str().unwrap().into()]).unwrap_err();
    assert!(
        format!("{err:#}").contains("nope.json: no such file"),
        "{err:#}"
    );

    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, "{\n \"abs_rel\": ,\n}").unwrap();
    let err = format!(
        "{:#}",
        collect(&[bad.to_str().unwrap().into()]).unwrap_err()
    );
    assert!(
        err.contains("bad.json: not valid JSON") && err.contains("line 2"),
        "{err}"
    );

    let other = write(tmp.path(), "other.json", &json!({"x": 1}));
    let err = format!("{:#}", collect(&[other]).unwrap_err());
    assert!(err.contains("other.json: neither a pose report"), "{err}");

    let mut p = pose_json("09", 0.01, 0.02);
    p["ate"].as_object_mut().unwrap().remove("rmse");
    let p = write(tmp.path(), "p.json", &p);
    let err = format!("{:#}", collect(&[p]).unwrap_err());
    assert!(
        err.contains("p.json at `ate`: missing field `rmse`"),
        "{err}"
    );

    let mut d = depth_json(0.1);
    d["a1"] = json!("high");
    let d = write(tmp.path(), "d.json", &d);
    let err = format!("{:#}", collect(&[d]).unwrap_err());
    assert!(
        err.contains("d.json at `a1`: invalid type: string \"high\""),
        "{err}"
    );

    let dir = run_dir(tmp.path(), &[(1, 1.0, 0.1)]);
    std::fs::write(
        Path::new(&dir).join("metrics.csv"),
        "step,total,step_time_s\n1,abc,0.1\n",
    )
    .unwrap();
    let err = format!("{:#}", collect(std::slice::from_ref(&dir)).unwrap_err());
    assert!(
        err.contains("metrics.csv line 2, column 2: not a number"),
        "{err}"
    );
    std::fs::write(Path::new(&dir).join("metrics.csv"), "step,total\n").unwrap();
    let err = format!("{:#}", collect(&[dir]).unwrap_err());
    assert!(err.contains("no `step_time_s` column"), "{err}");
}

#[test]
fn labels_split_only_on_a_plain_prefix() {
    assert_eq!(
        split_input("r=1=a/b.json"),
        ("r".into(), PathBuf::from("1=a/b.json"))
    );
    assert_eq!(
        split_input("a/b=c.json"),
        ("run".into(), PathBuf::from("a/b=c.json"))
    );
    assert_eq!(
        split_input("x.json"),
        ("run".into(), PathBuf::from("x.json"))
    );
}
