//! `vo synth`: the tiny world is written in both KITTI layouts; bad arguments are errors.

use crate::common::run_vo;

#[test]
fn synth_tiny_writes_both_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("world");
    let out_s = out.to_str().unwrap();
    let res = run_vo(&[
        "synth", "--out", out_s, "--preset", "tiny", "--seed", "3", "--quiet",
    ]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(stdout.contains("'tiny' world (seed 3)"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("synth.json")).unwrap()).unwrap();
    assert_eq!(summary["preset"], "tiny");
    assert_eq!(summary["seed"], 3);
    let seqs = summary["sequences"].as_array().unwrap();
    assert_eq!(seqs.len(), 11);
    for s in seqs {
        let id = s["id"].as_str().unwrap();
        let frames = s["frames"].as_u64().unwrap() as usize;
        let seq = out.join("odometry/sequences").join(id);
        assert!(seq.join("calib.txt").is_file() && seq.join("times.txt").is_file());
        assert!(seq.join(format!("image_2/{:06}.png", frames - 1)).is_file());
        assert!(seq.join(format!("depth_2/{:06}.png", frames - 1)).is_file());
        let poses = std::fs::read_to_string(out.join(format!("odometry/poses/{id}.txt"))).unwrap();
        assert_eq!(poses.lines().count(), frames);
        assert!(poses.lines().all(|l| l.split(' ').count() == 12));
        let drive = out.join("raw").join(s["raw_drive"].as_str().unwrap());
        assert!(drive
            .join(format!("image_02/data/{:010}.png", frames - 1))
            .is_file());
        // Velodyne scans exist exactly for the test-split frames of held-out drives.
        let scans = std::fs::read_dir(drive.join("velodyne_points/data"))
            .map(|d| d.count())
            .unwrap_or(0);
        if s["split"].as_str() == Some("test") {
            assert!(scans > 0, "{id}: no velodyne scans");
        } else {
            assert_eq!(scans, 0, "{id}: training drives carry no scans");
        }
        assert!(drive
            .join(format!(
                "proj_depth/groundtruth/image_02/{:010}.png",
                frames - 1
            ))
            .is_file());
    }
    for date in ["2000_01_01", "2000_01_02"] {
        let cam = std::fs::read_to_string(out.join("raw").join(date).join("calib_cam_to_cam.txt"))
            .unwrap();
        assert!(cam.contains("P_rect_02: ") && cam.contains("R_rect_00: "));
        let velo =
            std::fs::read_to_string(out.join("raw").join(date).join("calib_velo_to_cam.txt"))
                .unwrap();
        assert!(velo.contains("\nR: ") && velo.contains("\nT: "));
    }
    let split = std::fs::read_to_string(out.join("splits/test_files_eigen.txt")).unwrap();
    assert!(split.lines().count() > 0);
    assert!(split.lines().all(|l| out.join("raw").join(l).is_file()));
    assert!(split.lines().all(|l| out
        .join("raw")
        .join(
            l.replace("image_02/data", "velodyne_points/data")
                .replace(".png", ".bin")
        )
        .is_file()));
}

#[test]
fn synth_rejects_an_unknown_preset() {
    let dir = tempfile::tempdir().unwrap();
    let res = run_vo(&[
        "synth",
        "--out",
        dir.path().to_str().unwrap(),
        "--preset",
        "huge",
    ]);
    assert!(!res.status.success());
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(
        stderr.contains("unknown preset 'huge' (expected one of: demo, tiny)"),
        "{stderr}"
    );
}

#[test]
fn synth_reports_an_unwritable_output_folder() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("plain_file");
    std::fs::write(&file, b"x").unwrap();
    let out = file.join("world");
    let res = run_vo(&[
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--preset",
        "tiny",
        "--quiet",
    ]);
    assert_eq!(res.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(
        stderr.starts_with("error: generating the 'tiny' synthetic world"),
        "{stderr}"
    );
    assert!(
        stderr.contains(": cannot write")
            && stderr.contains("plain_file")
            && stderr.lines().count() == 1,
        "{stderr}"
    );
}
