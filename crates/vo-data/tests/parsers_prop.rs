//! Property tests of vo-data's parsers (issue 21): `poses/XX.txt`, `times.txt`, the three
//! calibration formats, the split and static-frame lists and velodyne `.bin`, each fed random
//! bytes and valid files broken the ways of `support/mutations.rs`: no panic, no hang, every error
//! names the file.

#[path = "../../vo-geometry/tests/support/mutations.rs"]
mod mutations;

use std::path::Path;
use std::time::Instant;

use proptest::prelude::*;
use vo_data::calib::{CalibFile, CamToCam, OdometryCalib, VeloToCam};
use vo_data::odometry::{parse_kitti_poses, parse_times};
use vo_data::splits::{parse_scenes, parse_test_files, StaticFrames};
use vo_data::velodyne::parse_velodyne;

const PATH: &str = "fake/dir/input.txt";

const POSES: &str = "1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
9.999978e-01 5.272628e-04 -2.066935e-03 -4.690294e-02 -5.296506e-04 9.999992e-01 -1.154865e-03 -2.839928e-02 2.066324e-03 1.155958e-03 9.999971e-01 8.586941e-01
";

const TIMES: &str = "0.000000e+00\n1.037359e-01\n2.073381e-01\n3.110000e-01\n";

const ODO_CALIB: &str = "P0: 7.18856e+02 0 6.071928e+02 0 0 7.18856e+02 1.852157e+02 0 0 0 1 0
P1: 7.18856e+02 0 6.071928e+02 -3.861448e+02 0 7.18856e+02 1.852157e+02 0 0 0 1 0
P2: 7.18856e+02 0 6.071928e+02 4.538225e+01 0 7.18856e+02 1.852157e+02 -1.130887e-01 0 0 1 3.779761e-03
P3: 7.18856e+02 0 6.071928e+02 -3.372877e+02 0 7.18856e+02 1.852157e+02 2.369057e+00 0 0 1 4.915215e-03
Tr: 4.276802e-04 -9.999672e-01 -8.084491e-03 -1.198459e-02 -7.210626e-03 8.081198e-03 -9.999413e-01 -5.403984e-02 9.999738e-01 4.859485e-04 -7.206933e-03 -2.921968e-01
";

const VELO_TO_CAM: &str = "calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
";

fn cam_to_cam() -> String {
    let mut c2c = String::from("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n");
    for i in 0..4 {
        c2c += &format!(
            "S_{i:02}: 1.392000e+03 5.120000e+02\nK_{i:02}: 9.8e+02 0 6.9e+02 0 9.7e+02 2.4e+02 0 0 1\n\
D_{i:02}: -3.7e-01 2.0e-01 2.2e-03 1.3e-03 -7.2e-02\nR_{i:02}: 1 0 0 0 1 0 0 0 1\nT_{i:02}: 0 0 0\n\
S_rect_{i:02}: 1.242000e+03 3.750000e+02\nR_rect_{i:02}: 1 0 0 0 1 0 0 0 1\n\
P_rect_{i:02}: 7.2e+02 0 6.0e+02 0 0 7.2e+02 1.7e+02 0 0 0 1 0\n"
        );
    }
    c2c
}

const TEST_FILES: &str = "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png
2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000054.png
2011_09_26/2011_09_26_drive_0009_sync/image_03/data/0000000042.png
";

const SCENES: &str = "2011_09_26_drive_0117\n2011_09_28_drive_0002\n2011_09_29_drive_0071\n";

const STATIC: &str = "2011_09_26 2011_09_26_drive_0009_sync 0000000386
2011_09_26 2011_09_26_drive_0009_sync 0000000387
2011_09_26 2011_09_26_drive_0011_sync 0000000011
";

fn velodyne() -> Vec<u8> {
    [[1.5f32, -2.0, 0.25, 0.9], [10.0, 3.0, -1.0, 0.1]]
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect()
}

/// Runs one text parser on (lossily decoded) bytes and checks the error names the file.
fn check_text<T, E: std::fmt::Display>(
    bytes: &[u8],
    parse: impl Fn(&str, &Path) -> Result<T, E>,
) -> Result<(), TestCaseError> {
    let text = String::from_utf8_lossy(bytes);
    let t0 = Instant::now();
    mutations::check(parse(&text, Path::new(PATH)), PATH, t0)
}

proptest! {
    #![proptest_config(mutations::config(1500))]

    #[test]
    fn kitti_poses(bytes in mutations::hostile(POSES.into())) {
        let text = String::from_utf8_lossy(&bytes);
        let t0 = Instant::now();
        let r = parse_kitti_poses(&text, Path::new(PATH));
        if let Ok(rows) = &r {
            prop_assert!(rows.iter().flat_map(|t| t.to_kitti_row()).all(|v| v.is_finite()));
        }
        mutations::check(r, PATH, t0)?;
    }

    #[test]
    fn times(bytes in mutations::hostile(TIMES.into())) {
        let text = String::from_utf8_lossy(&bytes);
        let t0 = Instant::now();
        let r = parse_times(&text, Path::new(PATH));
        if let Ok(t) = &r {
            prop_assert!(t.iter().all(|v| v.is_finite()));
            prop_assert!(t.windows(2).all(|w| w[0] < w[1]));
        }
        mutations::check(r, PATH, t0)?;
    }

    #[test]
    fn generic_calib(bytes in mutations::hostile(ODO_CALIB.into())) {
        check_text(&bytes, CalibFile::parse)?;
    }

    #[test]
    fn odometry_calib(bytes in mutations::hostile(ODO_CALIB.into())) {
        let text = String::from_utf8_lossy(&bytes);
        let t0 = Instant::now();
        let r = OdometryCalib::parse(&text, Path::new(PATH));
        if let Ok(c) = &r {
            prop_assert!(c.p2[0] > 0.0 && c.p2[5] > 0.0);
        }
        mutations::check(r, PATH, t0)?;
    }

    #[test]
    fn cam_to_cam_calib(bytes in mutations::hostile(cam_to_cam().into_bytes())) {
        check_text(&bytes, CamToCam::parse)?;
    }

    #[test]
    fn velo_to_cam_calib(bytes in mutations::hostile(VELO_TO_CAM.into())) {
        check_text(&bytes, VeloToCam::parse)?;
    }

    #[test]
    fn test_file_list(bytes in mutations::hostile(TEST_FILES.into())) {
        check_text(&bytes, parse_test_files)?;
    }

    #[test]
    fn scene_list(bytes in mutations::hostile(SCENES.into())) {
        check_text(&bytes, parse_scenes)?;
    }

    #[test]
    fn static_frames(bytes in mutations::hostile(STATIC.into())) {
        check_text(&bytes, StaticFrames::parse)?;
    }

    #[test]
    fn velodyne_bin(bytes in mutations::hostile(velodyne())) {
        let t0 = Instant::now();
        let r = parse_velodyne(&bytes, Path::new(PATH));
        if let Ok(points) = &r {
            prop_assert_eq!(points.len() * 16, bytes.len());
        }
        mutations::check(r, PATH, t0)?;
    }
}
