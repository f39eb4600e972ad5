//! `--scale median|gt|camera-height:H|none` on eval-depth, eval-pose, export-trajectory and
//! infer; TUM stamps from times.txt (or --fps); infer's float32 .npy depth; kitti-odom-eval's
//! segment rule for a partial 13-column estimate through the CLI (issue 20).

use std::path::Path;

use crate::common::{copy_dir, json, run_vo, shared_data, stderr, text, tiny_world};
use vo_metrics::{read_trajectory, FormatHint, FrameKeys};

fn ok_in(cwd: &Path, args: &[&str]) -> std::process::Output {
    let o = std::process::Command::new(crate::common::vo_bin())
        .current_dir(cwd)
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "vo {args:?} failed:\n{}", text(&o));
    o
}

fn fails_in(cwd: &Path, args: &[&str]) -> String {
    let o = std::process::Command::new(crate::common::vo_bin())
        .current_dir(cwd)
        .args(args)
        .output()
        .unwrap();
    assert!(
        !o.status.success(),
        "vo {args:?} should fail:\n{}",
        text(&o)
    );
    let e = stderr(&o);
    assert!(!e.contains("panicked"), "{e}");
    e
}

#[test]
fn bad_scale_values_are_clear_errors_on_every_command() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    for cmd in [
        vec!["eval-depth"],
        vec!["eval-pose"],
        vec!["export-trajectory"],
        vec!["infer", "--images", "."],
    ] {
        for (bad, why) in [
            ("camera-height:-1", "must be a positive number of metres"),
            ("camera-height:x", "height 'x' is not a number"),
            ("metric", "unknown mode"),
        ] {
            let mut args = cmd.clone();
            args.extend(["--scale", bad]);
            let e = fails_in(cwd, &args);
            assert!(
                e.contains(why) && e.contains("camera-height:1.65"),
                "{args:?}: {e}"
            );
        }
    }
    for mode in ["gt", "median"] {
        let e = fails_in(cwd, &["infer", "--images", ".", "--scale", mode]);
        assert!(
            e.contains(&format!(
                "--scale {mode} needs ground truth, which vo infer does not have"
            )),
            "{e}"
        );
    }
}

#[test]
fn eval_pose_files_name_the_scale_mode_and_partial_drift_follows_kitti_odom_eval() {
    let Some(data) = shared_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    let gt = data.join("kitti_odometry_poses/09.txt");
    let full = data.join("kitti_odometry_results/example_1/09.txt");
    let (gt_s, full_s) = (gt.to_str().unwrap(), full.to_str().unwrap());
    for (mode, align) in [("gt", "sim3"), ("median", "se3"), ("none", "se3")] {
        let out = format!("{mode}.json");
        let o = ok_in(
            cwd,
            &[
                "eval-pose",
                "--gt",
                gt_s,
                "--pred",
                full_s,
                "--scale",
                mode,
                "--json",
                &out,
            ],
        );
        let r = json(&cwd.join(&out));
        assert_eq!(r["scale"]["mode"], mode, "{r}");
        assert_eq!(r["ate"]["align"], align, "{mode}");
        let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(stdout.contains(&format!("scale: {mode}")), "{stdout}");
        match mode {
            "gt" => assert!(r["scale"]["factor"].is_null()),
            "none" => assert_eq!(r["scale"]["factor"], 1.0),
            _ => assert!(r["scale"]["factor"].as_f64().unwrap() > 0.0),
        }
    }
    let e = fails_in(
        cwd,
        &[
            "eval-pose",
            "--gt",
            gt_s,
            "--pred",
            full_s,
            "--scale",
            "camera-height:1.65",
        ],
    );
    assert!(e.contains("needs the model's depth maps"), "{e}");
    // A partial 13-column estimate: example_0 without every 7th line; golden numbers from
    // tools/kitti_partial_drift.py (kitti-odom-eval's rule, written apart from vo).
    let part: String =
        std::fs::read_to_string(data.join("kitti_odometry_results/example_0/09.txt"))
            .unwrap()
            .lines()
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .filter(|(p, _)| p % 7 != 6)
            .map(|(_, l)| format!("{l}\n"))
            .collect();
    std::fs::write(cwd.join("part.txt"), part).unwrap();
    ok_in(
        cwd,
        &[
            "eval-pose",
            "--gt",
            gt_s,
            "--pred",
            "part.txt",
            "--align",
            "none",
            "--json",
            "p.json",
        ],
    );
    let k = &json(&cwd.join("p.json"))["kitti"];
    assert_eq!(k["segments"], 694, "{k}");
    assert!(
        (k["t_err_pct"].as_f64().unwrap() - 72.401609507).abs() < 1e-6,
        "{k}"
    );
    assert!(
        (k["r_err_deg_per_100m"].as_f64().unwrap() - 0.245700030).abs() < 1e-6,
        "{k}"
    );
}

/// The fixture run on the tiny world of seed 1 (as tests/fixtures/README.md made it).
fn fixture_setup(cwd: &Path) -> (String, String) {
    let run = cwd.join("run");
    let from = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0");
    copy_dir(&from, &run);
    let world = cwd.join("world");
    let o = run_vo(&[
        "synth",
        "--out",
        world.to_str().unwrap(),
        "--preset",
        "tiny",
        "--seed",
        "1",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    (run.to_str().unwrap().into(), world.to_str().unwrap().into())
}

#[test]
fn eval_depth_scale_modes_recover_a_known_factor() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    let world = tiny_world(cwd);
    let world = Path::new(&world);
    let raw = world.join("raw");
    // The world's dense GT depth times an unknown 0.37, in split order, as a prediction file.
    let split = std::fs::read_to_string(world.join("splits/test_files_eigen.txt")).unwrap();
    let lines: Vec<&str> = split.lines().filter(|l| !l.trim().is_empty()).collect();
    let (mut data, mut h, mut w) = (Vec::new(), 0, 0);
    for l in &lines {
        let dense = raw.join(l.replace("image_02/data", "proj_depth/groundtruth/image_02"));
        let m = vo_data::image_io::read_depth_png(&dense).unwrap();
        (h, w) = (m.height, m.width);
        data.extend(
            m.data
                .iter()
                .map(|&v| 0.37 * if v > 0.0 { v } else { 80.0 }),
        );
    }
    vo_geometry::npy::write_npy_f32(&cwd.join("pred.npy"), &[lines.len(), h, w], &data).unwrap();
    let raw_s = raw.to_str().unwrap();
    for (mode, units) in [
        ("median", "metres (median-scaled to ground truth)"),
        ("gt", "metres (scale fitted to ground truth)"),
        ("camera-height:1.65", "metres (camera-height 1.65 m)"),
        ("none", "model units"),
    ] {
        let out = format!("{}.json", mode.replace(':', "_"));
        let o = ok_in(
            cwd,
            &[
                "eval-depth",
                "--data",
                raw_s,
                "--pred-depth",
                "pred.npy",
                "--scale",
                mode,
                "--json",
                &out,
            ],
        );
        let d = json(&cwd.join(&out));
        assert_eq!(d["scale_mode"], mode, "{d}");
        assert_eq!(d["units"], units, "{d}");
        assert_eq!(d["median_scaling"], mode == "median");
        let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(stdout.contains(&format!("scale: {mode}")), "{stdout}");
        let s = d["mean_scale"].as_f64().unwrap();
        let want = if mode == "none" { 1.0 } else { 1.0 / 0.37 };
        // The ground plane does not see the velodyne GT, so it recovers the factor closely; the
        // median ratios against the scan are a few % off (its round−1 pixel shift at 208×64).
        let tol = if mode.starts_with("camera-height") {
            0.02
        } else {
            0.08
        };
        println!("{mode}: mean scale {s:.4} (want {want:.4})");
        assert!(
            (s / want - 1.0).abs() < tol,
            "{mode}: mean scale {s}, want {want}"
        );
        if mode != "none" {
            assert!(d["a1"].as_f64().unwrap() > 0.9, "{mode}: {d}");
        }
    }
    // The default is the published protocol's median scaling.
    ok_in(
        cwd,
        &[
            "eval-depth",
            "--data",
            raw_s,
            "--pred-depth",
            "pred.npy",
            "--json",
            "def.json",
        ],
    );
    assert_eq!(json(&cwd.join("def.json"))["scale_mode"], "median");
}

#[test]
fn infer_writes_npy_depth_tum_stamps_and_names_units() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    let (run, world) = fixture_setup(cwd);
    let seq = Path::new(&world).join("odometry/sequences/09");
    let images = seq.join("image_2");
    let calib = seq.join("calib.txt");
    let (img_s, calib_s) = (images.to_str().unwrap(), calib.to_str().unwrap());
    ok_in(
        cwd,
        &[
            "infer",
            "--images",
            img_s,
            "--calib",
            calib_s,
            "--checkpoint",
            &run,
            "--out",
            "inf",
        ],
    );
    let inf = cwd.join("inf");
    let summary = json(&inf.join("infer.json"));
    assert_eq!(summary["scale_mode"], "none");
    assert_eq!(summary["units"], "model units");
    assert_eq!(summary["scale_factor"], 1.0);
    assert!(
        summary["timestamps"]
            .as_str()
            .unwrap()
            .ends_with("times.txt"),
        "{summary}"
    );
    // The .npy equals the 16-bit PNG within its 1/256 steps.
    let png = vo_data::image_io::read_depth_png(&inf.join("depth/000000.png")).unwrap();
    let npy = vo_geometry::npy::read_npy(&inf.join("depth_npy/000000.npy")).unwrap();
    assert_eq!(npy.shape, vec![png.height, png.width]);
    let worst = png
        .data
        .iter()
        .zip(&npy.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 0.5 / 256.0 + 1e-4, "npy vs png: {worst}");
    // TUM stamps are the sequence's times.txt, and the file passes eval-pose's TUM reader.
    let times = vo_data::odometry::read_times(&seq.join("times.txt")).unwrap();
    let tum = read_trajectory(&inf.join("trajectory.tum.txt"), FormatHint::Tum).unwrap();
    let FrameKeys::Stamped(stamps) = &tum.keys else {
        panic!("not TUM")
    };
    assert_eq!(stamps.len(), times.len());
    for (s, t) in stamps.iter().zip(&times) {
        assert!((s - t).abs() < 1e-6, "{s} vs {t}");
    }
    let tum_s = inf.join("trajectory.tum.txt");
    ok_in(
        cwd,
        &[
            "eval-pose",
            "--gt",
            tum_s.to_str().unwrap(),
            "--pred",
            tum_s.to_str().unwrap(),
            "--align",
            "none",
        ],
    );
    // --fps: frame k at k / fps.
    ok_in(
        cwd,
        &[
            "infer",
            "--images",
            img_s,
            "--calib",
            calib_s,
            "--checkpoint",
            &run,
            "--out",
            "inf5",
            "--fps",
            "5",
        ],
    );
    let tum = read_trajectory(&cwd.join("inf5/trajectory.tum.txt"), FormatHint::Tum).unwrap();
    let FrameKeys::Stamped(stamps) = &tum.keys else {
        panic!("not TUM")
    };
    assert!((stamps[3] - 0.6).abs() < 1e-9, "{stamps:?}");
    assert_eq!(
        json(&cwd.join("inf5/infer.json"))["timestamps"],
        "frame index / --fps 5"
    );
    // camera-height: either a metric result that names its units, or a clear error when the
    // barely trained fixture's depth holds no ground plane.
    let o = std::process::Command::new(crate::common::vo_bin())
        .current_dir(cwd)
        .args([
            "infer",
            "--images",
            img_s,
            "--calib",
            calib_s,
            "--checkpoint",
            &run,
            "--out",
            "infh",
            "--scale",
            "camera-height:1.65",
        ])
        .output()
        .unwrap();
    if o.status.success() {
        let s = json(&cwd.join("infh/infer.json"));
        assert_eq!(s["scale_mode"], "camera-height:1.65");
        assert_eq!(s["units"], "metres (camera-height 1.65 m)");
        assert!(s["scale_factor"].as_f64().unwrap() > 0.0);
    } else {
        let e = stderr(&o);
        assert!(e.contains("camera-height scale: frame"), "{e}");
    }
}

#[test]
fn export_trajectory_and_model_eval_pose_apply_and_name_the_scale() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    let (run, world) = fixture_setup(cwd);
    let odo = Path::new(&world).join("odometry");
    let odo_s = odo.to_str().unwrap();
    let base = ["--checkpoint", run.as_str(), "--data", odo_s, "--seq", "09"];
    let with = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra[..1].iter().map(|s| s.to_string()).collect();
        v.extend(base.iter().map(|s| s.to_string()));
        v.extend(extra[1..].iter().map(|s| s.to_string()));
        v
    };
    let run_args = |a: &[String]| ok_in(cwd, &a.iter().map(String::as_str).collect::<Vec<_>>());
    run_args(&with(&[
        "export-trajectory",
        "--format",
        "tum",
        "--out",
        "none.tum",
    ]));
    run_args(&with(&[
        "export-trajectory",
        "--format",
        "tum",
        "--out",
        "gt.tum",
        "--scale",
        "gt",
    ]));
    let first = std::fs::read_to_string(cwd.join("gt.tum")).unwrap();
    let header = first.lines().next().unwrap();
    assert!(
        header.starts_with("# vo export-trajectory: sequence 09, scale gt (factor "),
        "{header}"
    );
    assert!(
        header.contains("metres (scale fitted to ground truth)"),
        "{header}"
    );
    let a = read_trajectory(&cwd.join("none.tum"), FormatHint::Tum).unwrap();
    let b = read_trajectory(&cwd.join("gt.tum"), FormatHint::Tum).unwrap();
    let times = vo_data::odometry::read_times(&odo.join("sequences/09/times.txt")).unwrap();
    let (FrameKeys::Stamped(sa), FrameKeys::Stamped(sb)) = (&a.keys, &b.keys) else {
        panic!()
    };
    assert_eq!(sa.len(), times.len());
    assert!(sa.iter().zip(&times).all(|(s, t)| (s - t).abs() < 1e-6));
    assert_eq!(sa, sb);
    // The gt factor scales every position by one number.
    let factor: f64 = header
        .split("factor ")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let last = a.len() - 1;
    let ratio = b.t_world_cam[last].translation.norm() / a.t_world_cam[last].translation.norm();
    assert!((ratio / factor - 1.0).abs() < 1e-4, "{ratio} vs {factor}");
    // Model-mode eval-pose names the mode and, for a fixed factor, drops sim3's own scale.
    for mode in ["gt", "median", "none"] {
        let out = format!("ep_{mode}.json");
        run_args(&with(&["eval-pose", "--scale", mode, "--json", &out]));
        let r = json(&cwd.join(&out));
        assert_eq!(r["scale"]["mode"], mode, "{r}");
        assert_eq!(r["ate"]["align"], if mode == "gt" { "sim3" } else { "se3" });
    }
}

#[test]
fn bad_frame_times_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    let frames = cwd.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let img = vo_data::RgbImage {
        width: 8,
        height: 8,
        data: vec![0.5; 3 * 64],
    };
    for k in 0..3 {
        vo_data::image_io::save_rgb(&frames.join(format!("{k:06}.png")), &img).unwrap();
    }
    let f = frames.to_str().unwrap();
    for bad in ["0", "-5", "inf"] {
        let e = fails_in(cwd, &["infer", "--images", f, &format!("--fps={bad}")]);
        assert!(
            e.contains(&format!("--fps {bad}: must be a positive number")),
            "{e}"
        );
    }
    // A times.txt beside the frames with the wrong number of lines.
    std::fs::write(frames.join("times.txt"), "0.0\n0.1\n").unwrap();
    let e = fails_in(cwd, &["infer", "--images", f]);
    assert!(
        e.contains("times.txt: 2 timestamps for 3 frames") && e.contains("pass --fps"),
        "{e}"
    );
}
