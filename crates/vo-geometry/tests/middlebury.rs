//! Acceptance test of the inverse warp on a real rectified stereo pair (Middlebury 2014
//! "motorcycle", /work/shared/data/middlebury_motorcycle): warping the right image into the left
//! view with the GT depth must cut the grey-level error from ~37.7 to ≤ 7.5.

use candle_core::{DType, Device, Tensor};
use std::path::{Path, PathBuf};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::npy::read_npy;
use vo_geometry::se3::Se3;
use vo_geometry::warp::inverse_warp_with_source_k;

// Calibration of these down-sampled images (shared/data/README.md, "Facts for tests").
const FOCAL: f64 = 994.978;
const CX: f64 = 311.193;
const CY: f64 = 254.877;
const DOFFS: f64 = 31.086;
const BASELINE: f64 = 0.193001;

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/middlebury_motorcycle")
}

fn grey(path: &Path) -> (Vec<f32>, usize, usize) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_luma8();
    let (w, h) = img.dimensions();
    (
        img.into_raw().into_iter().map(f32::from).collect(),
        h as usize,
        w as usize,
    )
}

#[test]
fn right_image_warped_into_left_view_matches_left_image() {
    let dir = data_dir();
    if !dir.join("motorcycle_disp.npy").exists() {
        println!(
            "SKIPPED: {} not found (shared test data absent)",
            dir.display()
        );
        return;
    }
    let (left, h, w) = grey(&dir.join("motorcycle_left.png"));
    let (right, hr, wr) = grey(&dir.join("motorcycle_right.png"));
    assert_eq!((h, w), (hr, wr));
    let disp = read_npy(&dir.join("motorcycle_disp.npy")).unwrap();
    assert_eq!(disp.shape, vec![h, w]);

    let gt_valid: Vec<bool> = disp
        .data
        .iter()
        .map(|d| d.is_finite() && *d > 0.0)
        .collect();
    let depth: Vec<f32> = disp
        .data
        .iter()
        .zip(&gt_valid)
        .map(|(&d, &ok)| {
            if ok {
                (BASELINE * FOCAL / (d as f64 + DOFFS)) as f32
            } else {
                1.0
            }
        })
        .collect();

    let dev = Device::Cpu;
    let source = Tensor::from_vec(right.clone(), (1, 1, h, w), &dev).unwrap();
    let depth = Tensor::from_vec(depth, (1, 1, h, w), &dev).unwrap();
    // A left-camera point X is X − (baseline, 0, 0) in the right camera.
    let t_left_to_right = Se3::new(
        nalgebra::Matrix3::identity(),
        nalgebra::Vector3::new(-BASELINE, 0.0, 0.0),
    );
    let m = t_left_to_right.to_matrix4();
    let m: Vec<f32> = (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)] as f32))
        .collect();
    let t = Tensor::from_vec(m, (1, 4, 4), &dev).unwrap();
    let k_left = Intrinsics::new(FOCAL, FOCAL, CX, CY);
    let k_right = Intrinsics::new(FOCAL, FOCAL, CX + DOFFS, CY);
    let k_tgt = k_left.to_tensor(&dev).unwrap().unsqueeze(0).unwrap();
    let k_src = k_right.to_tensor(&dev).unwrap().unsqueeze(0).unwrap();

    let out = inverse_warp_with_source_k(&source, &depth, &t, &k_tgt, &k_src).unwrap();
    assert_eq!(out.warped.dtype(), DType::F32);
    let warped: Vec<f32> = out.warped.flatten_all().unwrap().to_vec1().unwrap();
    let valid: Vec<f32> = out.valid.flatten_all().unwrap().to_vec1().unwrap();

    let (mut sum_unwarped, mut n_unwarped) = (0.0f64, 0usize);
    let (mut sum_warped, mut sum_unwarped_same, mut n_warped) = (0.0f64, 0.0f64, 0usize);
    for i in 0..h * w {
        if !gt_valid[i] {
            continue;
        }
        sum_unwarped += (left[i] - right[i]).abs() as f64;
        n_unwarped += 1;
        if valid[i] == 1.0 {
            sum_warped += (left[i] - warped[i]).abs() as f64;
            sum_unwarped_same += (left[i] - right[i]).abs() as f64;
            n_warped += 1;
        }
    }
    let unwarped = sum_unwarped / n_unwarped as f64;
    let unwarped_same = sum_unwarped_same / n_warped as f64;
    let warped_err = sum_warped / n_warped as f64;
    println!(
        "Middlebury motorcycle: mean |left − right| = {unwarped:.3} over {n_unwarped} GT pixels \
         ({unwarped_same:.3} over the {n_warped} warp-valid ones); \
         mean |left − warp(right)| = {warped_err:.3}"
    );
    assert!(
        n_warped as f64 > 0.8 * n_unwarped as f64,
        "too few warp-valid pixels: {n_warped}"
    );
    assert!(
        unwarped > 30.0,
        "unwarped error {unwarped} is not the expected ~37.7"
    );
    assert!(warped_err <= 7.5, "warped error {warped_err} > 7.5");
}
