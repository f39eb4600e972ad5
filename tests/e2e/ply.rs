//! `vo infer --ply` and `vo export-trajectory --ply` (issue 19): readable binary PLY point
//! clouds, one per frame and one fused, with the header comments that say how they were made;
//! bad settings are one-line errors. The model is the fixture run (no training here).

use std::path::{Path, PathBuf};

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Encoding, Property};

use crate::common::{json, run_vo, stderr, text, tiny_world};

fn fixture_run() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0")
}

/// Header comments and vertices (x, y, z) of a PLY, read by an independent parser.
fn read_ply(path: &Path) -> (Vec<String>, Vec<[f32; 3]>) {
    let mut f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let ply = Parser::<DefaultElement>::new()
        .read_ply(&mut f)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(ply.header.encoding, Encoding::BinaryLittleEndian);
    let xyz = ply.payload["vertex"]
        .iter()
        .map(|v| {
            assert!(matches!(v["red"], Property::UChar(_)), "{v:?}");
            ["x", "y", "z"].map(|k| match v[k] {
                Property::Float(x) => x,
                ref other => panic!("{k}: {other:?}"),
            })
        })
        .collect();
    (ply.header.comments, xyz)
}

fn ply_files(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn infer_and_export_trajectory_write_readable_point_clouds() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let seq = Path::new(&world).join("odometry/sequences/09");
    let ckpt = fixture_run();
    let out = tmp.path().join("inf");
    let o = run_vo(&[
        "infer",
        "--images",
        seq.join("image_2").to_str().unwrap(),
        "--calib",
        seq.join("calib.txt").to_str().unwrap(),
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--ply",
        "--ply-max-depth",
        "60",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let n = std::fs::read_dir(seq.join("image_2")).unwrap().count();
    let names = ply_files(&out.join("ply"));
    assert_eq!(names.len(), n + 1, "{names:?}");
    assert!(names.contains(&"000000.ply".to_string()) && names.contains(&"fused.ply".to_string()));
    let (comments, frame0) = read_ply(&out.join("ply/000000.ply"));
    assert!(!frame0.is_empty() && frame0.iter().all(|p| p[2] > 0.0 && p[2] <= 60.0));
    for want in [
        "vo ",
        "source: depth network of ",
        "frame: camera",
        "scale: model units",
        "voxel size: none",
        "max depth: 60",
    ] {
        assert!(
            comments.iter().any(|c| c.starts_with(want)),
            "{want}: {comments:?}"
        );
    }
    let (comments, fused) = read_ply(&out.join("ply/fused.ply"));
    assert!(!fused.is_empty());
    assert!(
        comments.iter().any(|c| c.starts_with("voxel size: 0.1 ")),
        "{comments:?}"
    );
    assert!(
        comments
            .iter()
            .any(|c| c.contains(&format!("{n} of {n} frames fused"))),
        "{comments:?}"
    );
    let summary = json(&out.join("infer.json"));
    assert_eq!(summary["device"], "cpu");
    assert_eq!(summary["point_clouds"]["frames"], n);
    assert_eq!(summary["point_clouds"]["fused_points"], fused.len());

    // export-trajectory runs the depth network only with --ply.
    let traj = tmp.path().join("09.txt");
    let dir = tmp.path().join("clouds");
    let o = run_vo(&[
        "export-trajectory",
        "--data",
        &world,
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out",
        traj.to_str().unwrap(),
        "--ply",
        dir.to_str().unwrap(),
        "--ply-voxel",
        "0.5",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(ply_files(&dir).len(), n + 1);
    let (comments, coarse) = read_ply(&dir.join("fused.ply"));
    assert!(
        comments.iter().any(|c| c.starts_with("voxel size: 0.5 ")),
        "{comments:?}"
    );
    assert!(
        coarse.len() < fused.len(),
        "{} vs {}",
        coarse.len(),
        fused.len()
    );
    assert!(String::from_utf8_lossy(&o.stdout).contains("fused along the trajectory"));
}

#[test]
fn bad_point_cloud_settings_are_one_line_errors_before_any_work() {
    for (flag, value, msg) in [
        (
            "--ply-voxel",
            "0",
            "--ply-voxel: voxel size 0 must be a positive finite number",
        ),
        (
            "--ply-voxel",
            "NaN",
            "--ply-voxel: voxel size NaN must be a positive finite number",
        ),
        (
            "--ply-max-depth",
            "-3",
            "--ply-max-depth: maximum depth -3 must be a positive number",
        ),
    ] {
        let o = run_vo(&[
            "export-trajectory",
            "--data",
            "/nonexistent",
            "--ply",
            "/tmp/never",
            &format!("{flag}={value}"),
        ]);
        assert!(!o.status.success());
        let e = stderr(&o);
        assert!(e.contains(msg), "{flag} {value}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{e}");
        let arg = format!("{flag}={value}");
        let o = run_vo(&["infer", "--images", "/nonexistent", "--ply", &arg]);
        assert!(stderr(&o).contains(msg), "{}", stderr(&o));
    }
}
