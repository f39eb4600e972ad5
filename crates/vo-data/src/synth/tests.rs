//! Honesty tests of the synthetic world: it is read by the project's own readers, warping with
//! its ground truth explains its images, its velodyne agrees with its dense depth, and it is
//! deterministic per seed.

use super::*;
use crate::calib::{OdometryCalib, RawCalib};
use crate::image_io::{load_rgb, read_depth_png};
use crate::odometry::{read_kitti_poses, OdometrySequence};
use crate::raw::RawDrive;
use crate::velodyne::{depth_from_velodyne, read_velodyne};
use candle_core::{Device, Tensor};
use std::sync::OnceLock;

/// The tiny world of seed 0, generated once per test process.
fn tiny() -> &'static (tempfile::TempDir, SynthSummary) {
    static WORLD: OnceLock<(tempfile::TempDir, SynthSummary)> = OnceLock::new();
    WORLD.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let summary = generate(dir.path(), &Preset::Tiny.config(0), false).expect("generate tiny");
        (dir, summary)
    })
}

#[test]
fn tiny_layout_is_read_by_the_odometry_and_raw_readers() {
    let (dir, summary) = tiny();
    let root = dir.path();
    assert_eq!(
        SynthSummary::read(&root.join("synth.json")).unwrap(),
        *summary
    );
    assert_eq!(summary.sequences.len(), 11);
    let (fx, fy, cx, cy) = Preset::Tiny.config(0).intrinsics();
    for s in &summary.sequences {
        let seq = OdometrySequence::open(&root.join("odometry"), &s.id).expect("odometry sequence");
        assert_eq!(seq.len(), s.frames);
        assert_eq!(seq.gt_poses().map(|p| p.len()), Some(s.frames));
        let k = seq.intrinsics();
        assert!((k.fx - fx).abs() < 1e-9 && (k.fy - fy).abs() < 1e-9);
        assert!((k.cx - cx).abs() < 1e-9 && (k.cy - cy).abs() < 1e-9);
        let (date, drive) = s.raw_drive.split_once('/').unwrap();
        let raw = RawDrive::open(&root.join("raw"), date, drive).expect("raw drive");
        assert_eq!(raw.len(), s.frames);
        let img = raw.load_image(0).unwrap();
        assert_eq!(
            (img.width, img.height),
            (summary.image_width, summary.image_height)
        );
        // Only test-split frames of held-out drives carry a velodyne scan.
        let start = (Preset::Tiny.config(0).test_stride / 2).max(1);
        assert_eq!(raw.velodyne_path(start).is_file(), s.split == "test");
        if s.split == "test" {
            assert!(!raw.load_velodyne(start).unwrap().is_empty());
        }
        // Raw and odometry frames are the same bytes.
        let a = std::fs::read(seq.image_path(1)).unwrap();
        assert_eq!(a, std::fs::read(raw.image_path(1)).unwrap());
        assert_eq!(s.split == "test", HELD_OUT.contains(&s.id.parse().unwrap()));
    }
    let tests = std::fs::read_to_string(root.join("splits/test_files_eigen.txt")).unwrap();
    assert_eq!(tests.lines().count(), summary.test_frames);
    for line in tests.lines() {
        assert!(line.starts_with("2000_01_02/2000_01_02_drive_00"), "{line}");
        assert!(root.join("raw").join(line).is_file(), "{line}");
    }
    let scenes = std::fs::read_to_string(root.join("splits/test_scenes_eigen.txt")).unwrap();
    assert_eq!(
        scenes.lines().collect::<Vec<_>>(),
        ["2000_01_02_drive_0009", "2000_01_02_drive_0010"]
    );
    // Odometry calib: P2 is the colour camera with its 6 cm offset.
    let calib = OdometryCalib::read(&root.join("odometry/sequences/00/calib.txt")).unwrap();
    let p2 = calib.projection(2).unwrap();
    assert!((p2[3] / p2[0] - B2[0]).abs() < 1e-12);
}

#[test]
fn warping_with_gt_depth_and_pose_cuts_photometric_error_fourfold() {
    let (dir, summary) = tiny();
    let odo = dir.path().join("odometry");
    let dev = Device::Cpu;
    let (mut warped_err, mut plain_err, mut pairs) = (0.0f64, 0.0f64, 0);
    for s in &summary.sequences {
        let seq_dir = odo.join("sequences").join(&s.id);
        let calib = OdometryCalib::read(&seq_dir.join("calib.txt")).unwrap();
        let p2 = calib.projection(2).unwrap();
        let k = [
            p2[0], p2[1], p2[2], p2[4], p2[5], p2[6], p2[8], p2[9], p2[10],
        ];
        let b = rigid(&Matrix3::identity(), [p2[3] / p2[0], 0.0, 0.0]);
        let b_inv = b.inverse();
        let poses = read_kitti_poses(&odo.join("poses").join(format!("{}.txt", s.id))).unwrap();
        for t in 0..s.frames - 1 {
            let (g_t, g_s) = (poses[t], poses[t + 1]);
            if (g_s.translation - g_t.translation).norm() < 0.3 {
                continue;
            }
            // Colour-camera motion from the cam0 poses and P2's offset.
            let t_tgt_to_src = (b * g_s.inverse() * g_t * b_inv).to_matrix4();
            let tgt = load_rgb(&seq_dir.join(format!("image_2/{t:06}.png"))).unwrap();
            let src = load_rgb(&seq_dir.join(format!("image_2/{:06}.png", t + 1))).unwrap();
            let depth = read_depth_png(&seq_dir.join(format!("depth_2/{t:06}.png"))).unwrap();
            let (h, w) = (tgt.height, tgt.width);
            let src_t = Tensor::from_vec(src.data.clone(), (1, 3, h, w), &dev).unwrap();
            let depth_t = Tensor::from_vec(depth.data.clone(), (1, 1, h, w), &dev).unwrap();
            let pose: Vec<f32> = (0..16)
                .map(|i| t_tgt_to_src[(i / 4, i % 4)] as f32)
                .collect();
            let pose_t = Tensor::from_vec(pose, (1, 4, 4), &dev).unwrap();
            let k_t = Tensor::from_vec(
                k.iter().map(|&v| v as f32).collect::<Vec<_>>(),
                (1, 3, 3),
                &dev,
            )
            .unwrap();
            let out = vo_geometry::warp::inverse_warp(&src_t, &depth_t, &pose_t, &k_t).unwrap();
            let warped: Vec<f32> = out.warped.flatten_all().unwrap().to_vec1().unwrap();
            let valid: Vec<f32> = out.valid.flatten_all().unwrap().to_vec1().unwrap();
            for (i, (&ok, &d)) in valid.iter().zip(&depth.data).enumerate() {
                if ok < 0.5 || d <= 0.0 {
                    continue;
                }
                for c in 0..3 {
                    let j = c * h * w + i;
                    warped_err += (tgt.data[j] - warped[j]).abs() as f64;
                    plain_err += (tgt.data[j] - src.data[j]).abs() as f64;
                }
            }
            pairs += 1;
        }
    }
    assert!(pairs >= 20, "only {pairs} moving pairs");
    let ratio = plain_err / warped_err;
    eprintln!("photometric L1: unwarped {plain_err:.1}, warped {warped_err:.1}, ratio {ratio:.2} over {pairs} pairs");
    assert!(ratio >= 4.0, "warping cut the error only {ratio:.2}x");
}

#[test]
fn velodyne_ground_truth_matches_dense_depth() {
    let (dir, summary) = tiny();
    let raw = dir.path().join("raw");
    let (w, h) = (summary.image_width, summary.image_height);
    let tests = std::fs::read_to_string(dir.path().join("splits/test_files_eigen.txt")).unwrap();
    let mut rel_same = Vec::new();
    let mut rel_shift = Vec::new();
    for line in tests.lines() {
        let date = &line[..10];
        let calib = RawCalib::read(&raw.join(date)).unwrap();
        let velo = raw.join(
            line.replace("image_02/data", "velodyne_points/data")
                .replace(".png", ".bin"),
        );
        let dense_path = raw.join(line.replace("image_02/data", "proj_depth/groundtruth/image_02"));
        let gt = depth_from_velodyne(&read_velodyne(&velo).unwrap(), &calib, 2, h, w).unwrap();
        let dense = read_depth_png(&dense_path).unwrap();
        for v in 0..h {
            for u in 0..w {
                let g = gt.data[v * w + u] as f64;
                if g <= 0.0 {
                    continue;
                }
                let d = dense.data[v * w + u] as f64;
                if d > 0.0 {
                    rel_same.push((d - g).abs() / g);
                }
                // The protocol's round − 1 puts a point one pixel up-left of where it projects.
                if u + 1 < w && v + 1 < h {
                    let d1 = dense.data[(v + 1) * w + u + 1] as f64;
                    if d1 > 0.0 {
                        rel_shift.push((d1 - g).abs() / g);
                    }
                }
            }
        }
    }
    let pct = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[((v.len() - 1) as f64 * q) as usize]
    };
    assert!(rel_shift.len() > 1000, "only {} GT pixels", rel_shift.len());
    let (m0, p0) = (pct(&mut rel_same, 0.5), pct(&mut rel_same, 0.95));
    let (m1, p1) = (pct(&mut rel_shift, 0.5), pct(&mut rel_shift, 0.95));
    eprintln!("velodyne vs dense: same pixel median {m0:.4} p95 {p0:.4}; +1 pixel median {m1:.4} p95 {p1:.4}");
    assert!(m1 <= 0.01, "median relative error {m1}");
    assert!(p1 <= 0.10, "95th percentile relative error {p1}");
}

#[test]
fn kitti_pose_files_parse_with_the_metrics_reader() {
    let (dir, summary) = tiny();
    for s in &summary.sequences {
        let path = dir
            .path()
            .join("odometry/poses")
            .join(format!("{}.txt", s.id));
        let traj =
            vo_metrics::traj::read_trajectory(&path, vo_metrics::traj::FormatHint::Kitti).unwrap();
        assert_eq!(traj.len(), s.frames);
        assert!(traj.t_world_cam[0].max_abs_diff(&Se3::identity()) < 1e-9);
        // Camera z points along the direction of travel over the sequence (forward driving).
        let p = traj.positions();
        let moved = p[s.frames - 1] - p[0];
        assert!(moved.norm() > 1.0);
        assert!(
            moved.z > 0.0,
            "sequence {} moves backwards: {moved:?}",
            s.id
        );
        for t in &traj.t_world_cam {
            let r = t.rotation;
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-6);
        }
    }
}

fn micro(seed: u64) -> SynthConfig {
    SynthConfig {
        preset: "micro".into(),
        seed,
        width: 64,
        height: 24,
        sequences: vec![
            SequenceSpec { id: 0, frames: 4 },
            SequenceSpec { id: 9, frames: 4 },
        ],
        lidar_azimuth_steps: 64,
        stop_spacing: 10.0,
        stop_ramp: 1,
        stop_hold: (1, 1),
        test_stride: 2,
    }
}

fn all_files(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let bytes = std::fs::read(&p).unwrap();
                out.push((p.strip_prefix(root).unwrap().to_path_buf(), bytes));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes_different_seed_different_world() {
    let dirs: Vec<tempfile::TempDir> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    generate(dirs[0].path(), &micro(5), false).unwrap();
    generate(dirs[1].path(), &micro(5), false).unwrap();
    generate(dirs[2].path(), &micro(6), false).unwrap();
    let (a, b, c) = (
        all_files(dirs[0].path()),
        all_files(dirs[1].path()),
        all_files(dirs[2].path()),
    );
    assert!(a.len() > 20);
    assert!(a == b, "two generations with seed 5 differ");
    let names = |v: &[(PathBuf, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&c));
    let img = Path::new("odometry/sequences/00/image_2/000001.png");
    let get = |v: &[(PathBuf, Vec<u8>)]| v.iter().find(|x| x.0 == img).unwrap().1.clone();
    assert_ne!(get(&a), get(&c), "seeds 5 and 6 render the same image");
    // Regenerating over an existing world replaces its files with identical ones.
    generate(dirs[0].path(), &micro(5), false).unwrap();
    assert!(all_files(dirs[0].path()) == b);
}

#[test]
fn demo_preset_drives_like_a_car() {
    let config = Preset::Demo.config(0);
    config.validate().unwrap();
    let total: usize = config.sequences.iter().map(|s| s.frames).sum();
    assert!(total >= 4000 && config.width >= 416 && config.height >= 128);
    let (mut left, mut right, mut stopped, mut max_step) = (0, 0, 0, 0.0f64);
    for &spec in &config.sequences {
        let mut rng = Pcg32::new(config.seed, 1000 + spec.id as u64);
        let settings = path::SpeedSettings {
            stop_spacing: config.stop_spacing,
            stop_ramp: config.stop_ramp,
            stop_hold: config.stop_hold,
        };
        let v = path::speed_profile(&mut rng, spec.frames, &settings);
        stopped += v.iter().filter(|&&x| x == 0.0).count();
        max_step = v.iter().fold(max_step, |m, &x| m.max(x));
        let s = path::arc_lengths(&v);
        let centre = path::Path::generate(&mut rng, -70.0, s[s.len() - 1] + 180.0);
        let traj = path::trajectory(&mut rng, &centre, s);
        // Heading rate over 10 frames: count clear turns of each sign.
        let heading = |m: &Se3| m.rotation[(1, 2)].atan2(m.rotation[(0, 2)]);
        for k in (10..spec.frames).step_by(10) {
            let mut d = heading(&traj.t_world_cam[k]) - heading(&traj.t_world_cam[k - 10]);
            d = (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            if d > 0.1 {
                left += 1;
            } else if d < -0.1 {
                right += 1;
            }
        }
    }
    assert!(max_step <= 1.5 && max_step > 1.2, "max step {max_step}");
    assert!(stopped >= 20, "{stopped} stopped frames");
    assert!(left >= 5 && right >= 5, "left {left} right {right}");
}

#[test]
fn bad_configurations_and_outputs_are_typed_errors() {
    let e = "huge".parse::<Preset>().unwrap_err();
    assert_eq!(
        e.to_string(),
        "unknown preset 'huge' (expected one of: demo, tiny)"
    );
    let mut c = micro(1);
    c.width = 4;
    assert!(generate(Path::new("/nonexistent-unused"), &c, false)
        .unwrap_err()
        .to_string()
        .contains("image size 4x24 outside 16..=4096"));
    let mut c = micro(1);
    c.sequences.push(SequenceSpec { id: 0, frames: 3 });
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("sequence id 0 repeated"));
    let mut c = micro(1);
    c.sequences[0].frames = 1;
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("sequence 00 has 1 frames"));
    let mut c = micro(1);
    c.test_stride = 0;
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("test_stride"));
    // Output below a regular file.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a_file");
    std::fs::write(&file, b"x").unwrap();
    let e = generate(&file.join("world"), &micro(1), false)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("cannot write ") && e.contains("a_file"),
        "{e}"
    );
    let e = SynthSummary::read(&dir.path().join("missing.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.json"), "{e}");
    std::fs::write(dir.path().join("bad.json"), b"{").unwrap();
    let e = SynthSummary::read(&dir.path().join("bad.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.json") && e.contains("line 1"), "{e}");
}

#[test]
fn calibration_text_has_every_kitti_field() {
    let c = Preset::Tiny.config(0);
    let text = cam_to_cam_calib(&c);
    for cam in 0..4 {
        for key in ["S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect"] {
            assert!(text.contains(&format!("\n{key}_0{cam}: ")), "{key}_0{cam}");
        }
    }
    assert!(text.starts_with("calib_time: ") && text.contains("\ncorner_dist: "));
    assert_eq!(sci(721.5377, 6), "7.215377e+02");
    assert_eq!(sci(-0.00012, 3), "-1.200e-04");
    assert_eq!(sci(0.0, 2), "0.00e+00");
    // The velodyne x axis is the colour camera's z axis and the offset has no z component.
    let t = t_cam2_cam0() * t_cam0_velo();
    let row = t.to_kitti_row();
    assert_eq!(row[8..], [1.0, 0.0, 0.0, 0.0]);
}
