//! The dataset readers validate what the file-mode readers validate (issue 21): `poses/XX.txt`
//! gets vo-metrics' finiteness and orthonormality checks, `times.txt` must be finite and strictly
//! increasing, a zero focal length in a calibration is named, a UTF-8 BOM is accepted; every
//! message names the file and line (and column where there is one).

use std::path::Path;

use vo_data::calib::{CalibFile, OdometryCalib};
use vo_data::odometry::{parse_kitti_poses, parse_times};
use vo_data::splits::{parse_scenes, parse_test_files, StaticFrames};
use vo_data::DataError;

const ID12: &str = "1 0 0 0 0 1 0 0 0 0 1 0";

fn p() -> &'static Path {
    Path::new("seq/poses/00.txt")
}

#[test]
fn poses_reject_what_the_trajectory_reader_rejects() {
    let e = parse_kitti_poses(&format!("{ID12}\n1 0 0 NaN 0 1 0 0 0 0 1 0\n"), p()).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::ParseAt {
                line: 2,
                column: 7,
                ..
            }
        ),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        "seq/poses/00.txt:2:7: `NaN` is not a finite number"
    );
    let e = parse_kitti_poses("1 0 0 0 0 1 0 0 0 0 1 inf\n", p()).unwrap_err();
    assert_eq!(
        e.to_string(),
        "seq/poses/00.txt:1:23: `inf` is not a finite number"
    );
    let e = parse_kitti_poses("1 0 0 0 0 1 0 0 0 0 1 1e309\n", p()).unwrap_err();
    assert!(
        e.to_string().contains("`1e309` is not a finite number"),
        "{e}"
    );

    let e =
        parse_kitti_poses(&format!("{ID12}\n1.00001 0 0 0 0 1 0 0 0 0 1 0\n"), p()).unwrap_err();
    assert!(matches!(e, DataError::BadPose { line: 2, .. }), "{e:?}");
    assert!(
        e.to_string().starts_with(
            "seq/poses/00.txt:2: rotation is not orthonormal (max |RᵀR − I| = 2.000e-5 > 1e-6)"
        ),
        "{e}"
    );
    let e = parse_kitti_poses("-1 0 0 0 0 1 0 0 0 0 1 0\n", p()).unwrap_err();
    assert_eq!(
        e.to_string(),
        "seq/poses/00.txt:1: rotation has determinant −1 (a reflection, not a rotation)"
    );
    // Within the stated tolerance, as in vo-metrics.
    parse_kitti_poses("1 0 0 0 0 1 0 0 0 0 1.0000004 0\n", p()).unwrap();
    // A zero matrix is not a rotation either.
    let e = parse_kitti_poses("0 0 0 0 0 0 0 0 0 0 0 0\n", p()).unwrap_err();
    assert!(e.to_string().contains("not orthonormal"), "{e}");
}

#[test]
fn poses_and_vo_metrics_agree_on_every_rotation() {
    use vo_metrics::traj::{parse_trajectory, FormatHint};
    for row in [
        ID12,
        "1.0000009 0 0 0 0 1 0 0 0 0 1 0",
        "1.0000004 0 0 0 0 1 0 0 0 0 1 0",
        "0 1 0 0 1 0 0 0 0 0 1 0",
        "0 -1 0 0 1 0 0 0 0 0 1 0",
        "1 0 0 0 0 0 -1 0 0 1 0 0",
        "2 0 0 0 0 0.5 0 0 0 0 1 0",
    ] {
        let data = parse_kitti_poses(row, p()).is_ok();
        let metrics = parse_trajectory(row, "f", FormatHint::Kitti).is_ok();
        assert_eq!(data, metrics, "{row}");
    }
}

#[test]
fn times_must_be_finite_and_strictly_increasing() {
    let t = Path::new("seq/times.txt");
    let e = parse_times("0.0\n0.1\n0.1\n", t).unwrap_err();
    assert!(
        matches!(e, DataError::TimeNotIncreasing { line: 3, .. }),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        "seq/times.txt:3: timestamp 0.1 does not increase (previous 0.1); times must be strictly increasing"
    );
    let e = parse_times("0.0\n0.2\n\n0.1\n", t).unwrap_err();
    assert!(
        e.to_string().starts_with("seq/times.txt:4: timestamp 0.1"),
        "{e}"
    );
    let e = parse_times("0.0\nNaN\n", t).unwrap_err();
    assert_eq!(
        e.to_string(),
        "seq/times.txt:2: `NaN` is not a finite time in seconds"
    );
    let e = parse_times("inf\n", t).unwrap_err();
    assert!(e.to_string().starts_with("seq/times.txt:1:"), "{e}");
    assert_eq!(
        parse_times("\u{feff}0.0\r\n0.1\r\n", t).unwrap(),
        vec![0.0, 0.1]
    );
}

const CALIB: &str = "P0: 7.18856e+02 0 6.071928e+02 0 0 7.18856e+02 1.852157e+02 0 0 0 1 0
P1: 7.18856e+02 0 6.071928e+02 -3.861448e+02 0 7.18856e+02 1.852157e+02 0 0 0 1 0
P2: 7.18856e+02 0 6.071928e+02 4.538225e+01 0 7.18856e+02 1.852157e+02 -1.130887e-01 0 0 1 3.779761e-03
P3: 7.18856e+02 0 6.071928e+02 -3.372877e+02 0 7.18856e+02 1.852157e+02 2.369057e+00 0 0 1 4.915215e-03
Tr: 1 0 0 0 0 1 0 0 0 0 1 0
";

#[test]
fn calibration_with_zero_focal_is_named() {
    let c = Path::new("seq/calib.txt");
    OdometryCalib::parse(CALIB, c).unwrap();
    let zero_fx = CALIB.replace("P2: 7.18856e+02", "P2: 0");
    let e = OdometryCalib::parse(&zero_fx, c).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::BadFocal {
                line: 3,
                which: "fx",
                ..
            }
        ),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        "seq/calib.txt:3: `P2` has fx = 0; a camera needs a positive focal length"
    );
    let zero_fy = CALIB.replace(
        "P0: 7.18856e+02 0 6.071928e+02 0 0 7.18856e+02",
        "P0: 7.18856e+02 0 6.071928e+02 0 0 0",
    );
    let e = OdometryCalib::parse(&zero_fy, c).unwrap_err().to_string();
    assert!(e.starts_with("seq/calib.txt:1: `P0` has fy = 0"), "{e}");
    let nan = CALIB.replace("P3: 7.18856e+02", "P3: nan");
    let e = OdometryCalib::parse(&nan, c).unwrap_err().to_string();
    assert_eq!(e, "seq/calib.txt:4: `P3` holds a non-finite number");
    // A BOM and CRLF line ends are accepted.
    let bom = format!("\u{feff}{}", CALIB.replace('\n', "\r\n"));
    assert_eq!(
        OdometryCalib::parse(&bom, c).unwrap(),
        OdometryCalib::parse(CALIB, c).unwrap()
    );
    assert_eq!(CalibFile::parse(&bom, c).unwrap().entries[0].key, "P0");
}

#[test]
fn split_lists_accept_a_byte_order_mark() {
    let path = Path::new("splits/x.txt");
    let f = parse_test_files(
        "\u{feff}2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png\r\n",
        path,
    )
    .unwrap();
    assert_eq!(f[0].date, "2011_09_26");
    assert_eq!(
        parse_scenes("\u{feff}2011_09_26_drive_0117\n", path).unwrap(),
        vec!["2011_09_26_drive_0117".to_string()]
    );
    let s = StaticFrames::parse(
        "\u{feff}2011_09_26 2011_09_26_drive_0009_sync 0000000386\n",
        path,
    )
    .unwrap();
    assert!(s.contains("2011_09_26_drive_0009", 386));
}
