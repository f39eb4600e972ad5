//! Evaluation and export with a trained model, end to end: a tiny world at the built-in
//! location, `vo train --preset tiny` for 2 steps, then `eval-pose --seq`, `eval-depth` (model
//! and a hand-made .npy), `export-trajectory` and `infer` with their defaults, and clear errors
//! for a missing checkpoint, a wrong .npy shape, an unknown sequence and bad --intrinsics.

use std::path::Path;
use std::process::{Command, Output};

use crate::common::{json, text, vo_bin};
use vo_metrics::{read_trajectory, FormatHint};

/// Runs `vo` in `cwd` (the defaults are relative to the working directory).
fn vo_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(vo_bin())
        .current_dir(cwd)
        .args(args)
        .output()
        .expect("failed to start the vo binary")
}

fn ok(cwd: &Path, args: &[&str]) -> Output {
    let o = vo_in(cwd, args);
    assert!(o.status.success(), "vo {args:?} failed:\n{}", text(&o));
    o
}

/// The `error:` message of a failing run.
fn fails(cwd: &Path, args: &[&str]) -> String {
    let o = vo_in(cwd, args);
    assert!(
        !o.status.success(),
        "vo {args:?} should fail:\n{}",
        text(&o)
    );
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(err.contains("error:"), "{err}");
    err
}

#[test]
fn all_four_commands_run_on_a_trained_tiny_model_with_defaults() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    // The built-in world's location, so that every command works without --data.
    ok(
        cwd,
        &[
            "synth",
            "--preset",
            "tiny",
            "--out",
            "data/synth/demo",
            "--quiet",
        ],
    );
    ok(
        cwd,
        &[
            "train",
            "--preset",
            "tiny",
            "--steps",
            "2",
            "--validate-every",
            "0",
            "--quiet",
        ],
    );
    let runs: Vec<_> = std::fs::read_dir(cwd.join("runs"))
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(runs.len(), 1, "one run under runs/");
    let odo = cwd.join("data/synth/demo/odometry");
    let n09 = std::fs::read_to_string(odo.join("sequences/09/times.txt"))
        .unwrap()
        .lines()
        .count();

    // eval-pose, no flags but --json: model mode on sequence 09 with the latest run.
    let o = ok(cwd, &["eval-pose", "--json", "pose.json"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("after each re-estimation step") && out.contains("constant velocity"),
        "{out}"
    );
    let j = json(&cwd.join("pose.json"));
    for key in ["snippet_ate", "ate", "kitti", "rpe", "per_step", "baseline"] {
        assert!(j.get(key).is_some(), "missing {key} in {j}");
    }
    assert_eq!(j["snippet_ate"]["len"], 5);
    assert_eq!(j["snippet_ate"]["count"], n09 - 4);
    assert!(
        j["snippet_ate"]["source"]
            .as_str()
            .unwrap()
            .contains("chained"),
        "{j}"
    );
    assert!(j["snippet_ate"]["mean"].as_f64().unwrap().is_finite());
    assert_eq!(j["ate"]["align"], "sim3");
    assert!(j["ate"]["rmse"].as_f64().unwrap().is_finite());
    assert_eq!(
        j["per_step"].as_array().unwrap().len(),
        2,
        "r = 2 from training"
    );
    assert_eq!(j["per_step"][1]["step"], 2);
    assert_eq!(
        j["per_step"][1]["snippet_ate_mean"],
        j["snippet_ate"]["mean"]
    );
    assert!(j["baseline"]["snippet_ate"]["mean"]
        .as_f64()
        .unwrap()
        .is_finite());
    assert!(j["baseline"]["ate"]["rmse"].as_f64().unwrap().is_finite());

    // More steps than trained, another sequence, another alignment.
    ok(
        cwd,
        &[
            "eval-pose",
            "--seq",
            "10",
            "--steps",
            "3",
            "--align",
            "se3",
            "--json",
            "p10.json",
        ],
    );
    let j = json(&cwd.join("p10.json"));
    assert_eq!(j["per_step"].as_array().unwrap().len(), 3);
    assert_eq!(j["ate"]["align"], "se3");

    // The default chains each pair as the mean of its two snippets; --pairs nearest takes one,
    // and both name their choice.
    ok(
        cwd,
        &["eval-pose", "--pairs", "nearest", "--json", "near.json"],
    );
    let near = json(&cwd.join("near.json"));
    let mean = json(&cwd.join("pose.json"));
    let source = |j: &serde_json::Value| j["snippet_ate"]["source"].as_str().unwrap().to_string();
    assert!(
        source(&mean).contains("mean of every snippet holding it"),
        "{mean}"
    );
    assert!(
        source(&near).contains("centred on its first frame"),
        "{near}"
    );
    assert_ne!(near["snippet_ate"]["mean"], mean["snippet_ate"]["mean"]);
    assert_eq!(near["snippet_ate"]["count"], mean["snippet_ate"]["count"]);
    let e = fails(cwd, &["eval-pose", "--pairs", "both"]);
    assert!(e.contains("expected nearest or mean"), "{e}");

    // export-trajectory: KITTI and TUM, re-read by the metrics reader; a plot.
    ok(
        cwd,
        &["export-trajectory", "--out", "t09.txt", "--plot", "t09.png"],
    );
    let k = read_trajectory(&cwd.join("t09.txt"), FormatHint::Kitti).unwrap();
    assert_eq!(k.len(), n09);
    let png = std::fs::read(cwd.join("t09.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    ok(
        cwd,
        &[
            "export-trajectory",
            "--format",
            "tum",
            "--out",
            "t09.tum",
            "--plot",
            "t09.svg",
        ],
    );
    let t = read_trajectory(&cwd.join("t09.tum"), FormatHint::Tum).unwrap();
    assert_eq!(t.len(), n09);
    assert!(std::fs::read_to_string(cwd.join("t09.svg"))
        .unwrap()
        .contains("ATE"));
    // The exported file is scored by eval-pose's file mode.
    let gt = odo.join("poses/09.txt");
    ok(
        cwd,
        &[
            "eval-pose",
            "--gt",
            gt.to_str().unwrap(),
            "--pred",
            "t09.txt",
            "--json",
            "f.json",
        ],
    );
    assert!(json(&cwd.join("f.json"))["ate"]["rmse"]
        .as_f64()
        .unwrap()
        .is_finite());

    // eval-depth with the model, on the world's split (the default).
    ok(cwd, &["eval-depth", "--json", "depth.json"]);
    let d = json(&cwd.join("depth.json"));
    for key in [
        "split",
        "count",
        "abs_rel",
        "sq_rel",
        "rmse",
        "rmse_log",
        "a1",
        "a2",
        "a3",
        "median_scaling",
    ] {
        assert!(d.get(key).is_some(), "missing {key} in {d}");
    }
    assert_eq!(d["split"], "eigen");
    assert!(d["count"].as_u64().unwrap() > 0);
    assert!(d["abs_rel"].as_f64().unwrap().is_finite());

    // eval-depth on a hand-made prediction: the world's dense GT depth, in split order.
    let raw = cwd.join("data/synth/demo/raw");
    let split =
        std::fs::read_to_string(cwd.join("data/synth/demo/splits/test_files_eigen.txt")).unwrap();
    let lines: Vec<&str> = split.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut data = Vec::new();
    let (mut h, mut w) = (0, 0);
    for l in &lines {
        let dense = raw.join(l.replace("image_02/data", "proj_depth/groundtruth/image_02"));
        let m = vo_data::image_io::read_depth_png(&dense).unwrap();
        (h, w) = (m.height, m.width);
        // Sky (0) gets a far depth, as a network would predict.
        data.extend(m.data.iter().map(|&v| if v > 0.0 { v } else { 80.0 }));
    }
    let n = lines.len();
    let npy = cwd.join("pred.npy");
    vo_geometry::npy::write_npy_f32(&npy, &[n, h, w], &data).unwrap();
    ok(
        cwd,
        &[
            "eval-depth",
            "--pred-depth",
            "pred.npy",
            "--json",
            "npy.json",
        ],
    );
    let d = json(&cwd.join("npy.json"));
    assert_eq!(
        d["count"].as_u64().unwrap() as usize + d["skipped"].as_u64().unwrap() as usize,
        n
    );
    // Not exact: the protocol's round−1 pixel shift of the scan costs a few % at 208×64.
    let dense_abs_rel = d["abs_rel"].as_f64().unwrap();
    assert!(
        d["a1"].as_f64().unwrap() > 0.9,
        "dense GT scored against velodyne GT: {d}"
    );
    assert!(dense_abs_rel < 0.12, "{d}");
    // A constant prediction scores far worse through the same path.
    vo_geometry::npy::write_npy_f32(&npy, &[n, h, w], &vec![10.0; n * h * w]).unwrap();
    ok(
        cwd,
        &[
            "eval-depth",
            "--pred-depth",
            "pred.npy",
            "--json",
            "const.json",
        ],
    );
    let c = json(&cwd.join("const.json"));
    assert!(
        c["abs_rel"].as_f64().unwrap() > 2.0 * dense_abs_rel,
        "{c} vs {d}"
    );
    // Wrong N and a 2-D array are clear errors.
    vo_geometry::npy::write_npy_f32(&npy, &[n - 1, h, w], &data[..(n - 1) * h * w]).unwrap();
    let e = fails(cwd, &["eval-depth", "--pred-depth", "pred.npy"]);
    assert!(
        e.contains("pred.npy") && e.contains(&format!("has {n} images")) && e.contains("N×h×w"),
        "{e}"
    );
    vo_geometry::npy::write_npy_f32(&npy, &[n, h * w], &data).unwrap();
    let e = fails(cwd, &["eval-depth", "--pred-depth", "pred.npy"]);
    assert!(e.contains(&format!("shape [{n}, {}]", h * w)), "{e}");

    // infer on the frames of sequence 09 with its calibration.
    let images = odo.join("sequences/09/image_2");
    let calib = odo.join("sequences/09/calib.txt");
    ok(
        cwd,
        &[
            "infer",
            "--images",
            images.to_str().unwrap(),
            "--calib",
            calib.to_str().unwrap(),
            "--out",
            "inf",
        ],
    );
    let inf = cwd.join("inf");
    let depth_pngs = std::fs::read_dir(inf.join("depth")).unwrap().count();
    assert_eq!(depth_pngs, n09);
    let dm = vo_data::image_io::read_depth_png(&inf.join("depth/000000.png")).unwrap();
    let first = vo_data::image_io::load_rgb(&images.join("000000.png")).unwrap();
    assert_eq!(
        (dm.width, dm.height),
        (first.width, first.height),
        "depth at the frame's size"
    );
    assert!(dm.data.iter().all(|&v| v > 0.0));
    assert_eq!(std::fs::read_dir(inf.join("disp")).unwrap().count(), n09);
    let traj = read_trajectory(&inf.join("trajectory.txt"), FormatHint::Kitti).unwrap();
    assert_eq!(traj.len(), n09);
    let rel = std::fs::read_to_string(inf.join("relative_poses.txt")).unwrap();
    assert_eq!(rel.lines().count(), n09 - 1);
    let summary = json(&inf.join("infer.json"));
    assert_eq!(summary["images"].as_array().unwrap().len(), n09);
    // Every phase's time is there, none negative, and they add up to at most the whole.
    let t = &summary["timing"];
    let phase = |k: &str| t[k].as_f64().unwrap_or_else(|| panic!("timing.{k}: {t}"));
    let phases: f64 = ["load_s", "depth_s", "poses_s", "write_s", "clouds_s"]
        .iter()
        .map(|k| phase(k))
        .inspect(|&v| assert!(v >= 0.0, "{t}"))
        .sum();
    assert!(
        phase("depth_s") > 0.0 && phases <= phase("total_s") + 1e-6,
        "{t}"
    );
    assert!(phase("frames_per_s") > 0.0, "{t}");
    // Explicit intrinsics and another network size work; sizes it cannot take are explained.
    let img_s = images.to_str().unwrap();
    ok(
        cwd,
        &[
            "infer",
            "--images",
            img_s,
            "--intrinsics",
            "121.8,121.8,103.5,31.5",
            "--height",
            "48",
            "--width",
            "160",
            "--out",
            "inf2",
        ],
    );
    let e = fails(
        cwd,
        &["infer", "--images", img_s, "--height", "8", "--out", "inf3"],
    );
    assert!(e.contains("8×104") && e.contains("at least 16"), "{e}");

    // A 5-frame model is scored on native 5-frame snippets.
    ok(
        cwd,
        &[
            "train",
            "--preset",
            "tiny",
            "--frames",
            "5",
            "--steps",
            "1",
            "--validate-every",
            "0",
            "--out",
            "run5",
            "--quiet",
        ],
    );
    ok(
        cwd,
        &[
            "eval-pose",
            "--checkpoint",
            "run5",
            "--steps",
            "1",
            "--json",
            "p5.json",
        ],
    );
    let j = json(&cwd.join("p5.json"));
    assert!(
        j["snippet_ate"]["source"]
            .as_str()
            .unwrap()
            .contains("native 5-frame"),
        "{j}"
    );
    assert_eq!(j["snippet_ate"]["count"], n09 - 4);
    assert_eq!(j["model_frames"], 5);

    // Bad input: unknown sequence, bad --intrinsics.
    let e = fails(cwd, &["eval-pose", "--seq", "42"]);
    assert!(
        e.contains("unknown sequence '42'") && e.contains("09, 10"),
        "{e}"
    );
    let e = fails(cwd, &["export-trajectory", "--seq", "42"]);
    assert!(e.contains("unknown sequence '42'"), "{e}");
    for bad in ["1,2,3", "a,b,c,d", "0,1,2,3"] {
        let e = fails(cwd, &["infer", "--images", img_s, "--intrinsics", bad]);
        assert!(
            e.contains("--intrinsics") && e.contains("fx,fy,cx,cy"),
            "{bad}: {e}"
        );
    }
}

#[test]
fn missing_checkpoints_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    // No runs/ at all.
    let e = fails(cwd, &["eval-pose"]);
    assert!(
        e.contains("no trained run found") && e.contains("--checkpoint"),
        "{e}"
    );
    let e = fails(cwd, &["export-trajectory"]);
    assert!(e.contains("no trained run found"), "{e}");
    // A path that does not exist, for every command.
    for args in [
        vec!["eval-pose", "--seq", "09", "--checkpoint", "nope/run"],
        vec!["export-trajectory", "--checkpoint", "nope/run"],
        vec!["eval-depth", "--checkpoint", "nope/run"],
        vec!["infer", "--images", ".", "--checkpoint", "nope/run"],
    ] {
        if args[0] == "infer" {
            // infer reads its frames before it looks for a model.
            let img = vo_data::RgbImage {
                width: 20,
                height: 16,
                data: vec![0.5; 3 * 20 * 16],
            };
            vo_data::image_io::save_rgb(&cwd.join("f.png"), &img).unwrap();
        }
        let e = fails(cwd, &args);
        assert!(
            e.contains("nope/run") && e.contains("no such checkpoint"),
            "{args:?}: {e}"
        );
    }
    // A folder that is not a run.
    std::fs::create_dir_all(cwd.join("empty")).unwrap();
    let e = fails(cwd, &["eval-pose", "--checkpoint", "empty"]);
    assert!(e.contains("holds no checkpoint"), "{e}");
    // Frames folder with neither PNG nor JPEG frames.
    std::fs::create_dir_all(cwd.join("tifs")).unwrap();
    std::fs::write(cwd.join("tifs/a.tif"), b"").unwrap();
    let e = fails(cwd, &["infer", "--images", "tifs"]);
    assert!(e.contains("tifs") && e.contains("no PNG or JPEG"), "{e}");
}
