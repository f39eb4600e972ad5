//! Tests of the warp: pose vectors and their composition, finite-difference gradients of the
//! full warp in f64, identity warps, bad-input errors, and the padding's config form. The fused
//! projection and sampler have their own tests in `vo_kernels::{project, sampler}`.

use super::*;
use crate::pose_vec::euler_to_rotation;
use crate::rng::Pcg32;
use candle_core::{Device, Var};
use vo_kernels::testutil::{
    check_fd, flat_f64, max_abs_diff, random_coords, random_tensor, scalar,
};

fn cpu() -> Device {
    Device::Cpu
}

/// A smooth image: a sum of low-frequency sinusoids per channel.
fn smooth_image(b: usize, c: usize, h: usize, w: usize, dtype: DType) -> Tensor {
    let mut data = Vec::with_capacity(b * c * h * w);
    for bi in 0..b {
        for ci in 0..c {
            for v in 0..h {
                for u in 0..w {
                    let (x, y) = (u as f64, v as f64);
                    let p = (bi * 3 + ci) as f64;
                    data.push((0.7 * x + 0.3 * p).sin() + 0.5 * (0.45 * y - 0.2 * x + p).cos());
                }
            }
        }
    }
    Tensor::from_vec(data, (b, c, h, w), &cpu())
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

fn intrinsics_batch(b: usize, fx: f64, fy: f64, cx: f64, cy: f64, dtype: DType) -> Tensor {
    let k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
    let data: Vec<f64> = (0..b).flat_map(|_| k).collect();
    Tensor::from_vec(data, (b, 3, 3), &cpu())
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

#[test]
fn pose_vec_to_mat_matches_f64_convention() {
    let mut rng = Pcg32::new(1, 1);
    let pv = random_tensor(&mut rng, &[3, 6], -0.8, 0.8, DType::F64);
    let m = pose_vec_to_mat(&pv).unwrap();
    assert_eq!(m.dims(), &[3, 4, 4]);
    let rows: Vec<Vec<f64>> = pv.to_vec2().unwrap();
    let mats: Vec<Vec<Vec<f64>>> = m.to_vec3().unwrap();
    for (v, mat) in rows.iter().zip(&mats) {
        let r = euler_to_rotation(v[3], v[4], v[5]);
        for i in 0..3 {
            for j in 0..3 {
                assert!((mat[i][j] - r[(i, j)]).abs() < 1e-14);
            }
            assert_eq!(mat[i][3], v[i]);
        }
        assert_eq!(mat[3], vec![0.0, 0.0, 0.0, 1.0]);
    }
    // f32 works too.
    let m32 = pose_vec_to_mat(&pv.to_dtype(DType::F32).unwrap()).unwrap();
    assert_eq!(m32.dtype(), DType::F32);
    assert!(max_abs_diff(&m32.to_dtype(DType::F64).unwrap(), &m) < 1e-6);
}

#[test]
fn compose_mats_is_batched_product() {
    let mut rng = Pcg32::new(2, 1);
    let a = pose_vec_to_mat(&random_tensor(&mut rng, &[2, 6], -1.0, 1.0, DType::F64)).unwrap();
    let b = pose_vec_to_mat(&random_tensor(&mut rng, &[2, 6], -1.0, 1.0, DType::F64)).unwrap();
    let ab = compose_mats(&a, &b).unwrap();
    let av: Vec<Vec<Vec<f64>>> = a.to_vec3().unwrap();
    let bv: Vec<Vec<Vec<f64>>> = b.to_vec3().unwrap();
    let abv: Vec<Vec<Vec<f64>>> = ab.to_vec3().unwrap();
    for k in 0..2 {
        for i in 0..4 {
            for j in 0..4 {
                let s: f64 = (0..4).map(|l| av[k][i][l] * bv[k][l][j]).sum();
                assert!((abv[k][i][j] - s).abs() < 1e-14);
            }
        }
    }
}

/// Loss `Σ r ⊙ warped` of the full warp for given image, depth and pose vector.
fn warp_loss(image: &Tensor, depth: &Tensor, pose_vec: &Tensor, k: &Tensor, r: &Tensor) -> Tensor {
    let t = pose_vec_to_mat(pose_vec).unwrap();
    let out = inverse_warp(image, depth, &t, k).unwrap();
    (out.warped * r).unwrap().sum_all().unwrap()
}

#[test]
fn full_warp_gradients_match_finite_differences_f64() {
    let (b, c, h, w) = (2, 3, 6, 8);
    let mut rng = Pcg32::new(5, 3);
    let image = smooth_image(b, c, h, w, DType::F64);
    let depth = random_tensor(&mut rng, &[b, 1, h, w], 2.0, 4.0, DType::F64);
    let pose = Tensor::from_vec(
        vec![
            0.05, -0.03, 0.1, 0.02, -0.04, 0.03, -0.06, 0.04, -0.08, -0.03, 0.05, -0.02,
        ],
        (b, 6),
        &cpu(),
    )
    .unwrap();
    let k = intrinsics_batch(b, 7.0, 6.0, 3.7, 2.6, DType::F64);
    let r = random_tensor(&mut rng, &[b, c, h, w], -1.0, 1.0, DType::F64);

    // No sample point may sit on an integer coordinate (bilinear is not differentiable there).
    let t = pose_vec_to_mat(&pose).unwrap();
    let k_inv = batched_inverse_3x3(&k).unwrap();
    let proj = k
        .matmul(&t.narrow(1, 0, 3).unwrap().contiguous().unwrap())
        .unwrap();
    let uv = flat_f64(&cam_to_pixel(&pixel_to_cam(&depth, &k_inv).unwrap(), &proj, h, w).unwrap());
    let min_frac = uv
        .iter()
        .map(|v| (v - v.round()).abs())
        .fold(1.0f64, f64::min);
    assert!(
        min_frac > 1e-4,
        "sample point too close to an integer: {min_frac}"
    );

    let iv = Var::from_tensor(&image).unwrap();
    let dv = Var::from_tensor(&depth).unwrap();
    let pv = Var::from_tensor(&pose).unwrap();
    let loss = warp_loss(iv.as_tensor(), dv.as_tensor(), pv.as_tensor(), &k, &r);
    let grads = loss.backward().unwrap();
    let g_image = grads.get(iv.as_tensor()).unwrap();
    let g_depth = grads.get(dv.as_tensor()).unwrap();
    let g_pose = grads.get(pv.as_tensor()).unwrap();

    check_fd("pose", &pose, g_pose, |p| {
        scalar(&warp_loss(&image, &depth, p, &k, &r))
    });
    check_fd("depth", &depth, g_depth, |d| {
        scalar(&warp_loss(&image, d, &pose, &k, &r))
    });
    check_fd("image", &image, g_image, |i| {
        scalar(&warp_loss(i, &depth, &pose, &k, &r))
    });
}

#[test]
fn identity_pose_reproduces_the_source() {
    let (b, c, h, w) = (2, 3, 5, 7);
    let mut rng = Pcg32::new(6, 1);
    for dtype in [DType::F32, DType::F64] {
        let image = random_tensor(&mut rng, &[b, c, h, w], -1.0, 1.0, dtype);
        let depth = random_tensor(&mut rng, &[b, 1, h, w], 0.5, 50.0, dtype);
        let t = Tensor::eye(4, dtype, &cpu())
            .unwrap()
            .unsqueeze(0)
            .unwrap()
            .repeat((b, 1, 1))
            .unwrap();
        let k = intrinsics_batch(b, 5.0, 4.0, 3.0, 2.0, dtype);
        let out = inverse_warp(&image, &depth, &t, &k).unwrap();
        let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
        assert!(max_abs_diff(&out.warped, &image) < tol, "{dtype:?}");
        assert!(flat_f64(&out.valid).iter().all(|&v| v == 1.0));
        // Zero pose vector is the identity too.
        let t0 = pose_vec_to_mat(&Tensor::zeros((b, 6), dtype, &cpu()).unwrap()).unwrap();
        let out0 = inverse_warp(&image, &depth, &t0, &k).unwrap();
        assert!(max_abs_diff(&out0.warped, &image) < tol);
    }
}

#[test]
fn pure_translation_shifts_by_hand_computed_pixels() {
    // Constant depth 2, fx = 4: a translation of −0.5 along x moves every point by −0.5·4/2 = −1 px.
    let (h, w) = (3, 5);
    let image = smooth_image(1, 1, h, w, DType::F64);
    let depth = Tensor::full(2.0f64, (1, 1, h, w), &cpu()).unwrap();
    let pose = Tensor::from_vec(vec![-0.5f64, 0.0, 0.0, 0.0, 0.0, 0.0], (1, 6), &cpu()).unwrap();
    let k = intrinsics_batch(1, 4.0, 4.0, 2.0, 1.0, DType::F64);
    let out = inverse_warp(&image, &depth, &pose_vec_to_mat(&pose).unwrap(), &k).unwrap();
    let warped = flat_f64(&out.warped);
    let src = flat_f64(&image);
    let valid = flat_f64(&out.valid);
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            if u == 0 {
                assert_eq!(valid[i], 0.0);
                assert_eq!(warped[i], 0.0);
            } else {
                assert_eq!(valid[i], 1.0);
                assert!((warped[i] - src[i - 1]).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn bad_inputs_are_errors_with_messages() {
    let dev = cpu();
    let img = Tensor::zeros((1, 3, 4, 5), DType::F32, &dev).unwrap();
    let depth = Tensor::ones((1, 1, 4, 5), DType::F32, &dev).unwrap();
    let t = Tensor::eye(4, DType::F32, &dev)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let k = intrinsics_batch(1, 5.0, 5.0, 2.0, 2.0, DType::F32);

    let err = pose_vec_to_mat(&Tensor::zeros((2, 5), DType::F32, &dev).unwrap()).unwrap_err();
    assert!(
        err.to_string().contains("pose_vec: expected shape [B, 6]"),
        "{err}"
    );
    let err = pose_vec_to_mat(&Tensor::zeros((2, 6), DType::U32, &dev).unwrap()).unwrap_err();
    assert!(
        err.to_string().contains("expected dtype f32 or f64"),
        "{err}"
    );
    let err = compose_mats(&t, &Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap()).unwrap_err();
    assert!(err.to_string().contains("compose_mats"), "{err}");

    let bad_depth = Tensor::ones((1, 2, 4, 5), DType::F32, &dev).unwrap();
    let err = inverse_warp(&img, &bad_depth, &t, &k).unwrap_err();
    assert!(
        err.to_string()
            .contains("target_depth: expected shape [1, 1, H, W]"),
        "{err}"
    );
    let err = inverse_warp(
        &img,
        &depth,
        &Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap(),
        &k,
    )
    .unwrap_err();
    assert!(
        err.to_string()
            .contains("t_tgt_to_src: expected shape [1, 4, 4]"),
        "{err}"
    );
    let err = inverse_warp(
        &img,
        &depth,
        &t,
        &Tensor::zeros((2, 3, 3), DType::F32, &dev).unwrap(),
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("k_tgt: expected shape [1, 3, 3]"),
        "{err}"
    );
    let err = inverse_warp(&img, &depth.to_dtype(DType::F64).unwrap(), &t, &k).unwrap_err();
    assert!(err.to_string().contains("dtype"), "{err}");
    let singular = Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap();
    let err = inverse_warp(&img, &depth, &t, &singular).unwrap_err();
    assert!(
        err.to_string().contains("intrinsics[0] is singular"),
        "{err}"
    );
    let err = inverse_warp(&img.flatten_all().unwrap(), &depth, &t, &k).unwrap_err();
    assert!(
        err.to_string()
            .contains("source: expected shape [B, C, H, W]"),
        "{err}"
    );

    let coords = Tensor::zeros((1, 4, 5, 3), DType::F32, &dev).unwrap();
    let err = bilinear_sample(&img, &coords).unwrap_err();
    assert!(
        err.to_string()
            .contains("coords: expected shape [1, H, W, 2]"),
        "{err}"
    );
    let err = bilinear_sample_reference(&img, &coords).unwrap_err();
    assert!(err.to_string().contains("coords"), "{err}");
    let points = Tensor::zeros((1, 3, 7), DType::F32, &dev).unwrap();
    let proj = Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap();
    let err = cam_to_pixel(&points, &proj, 2, 3).unwrap_err();
    assert!(
        err.to_string().contains("points: expected shape [B, 3, 6]"),
        "{err}"
    );
    let err =
        pixel_to_cam(&depth, &Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap()).unwrap_err();
    assert!(
        err.to_string().contains("k_inv: expected shape [1, 3, 3]"),
        "{err}"
    );
}

#[test]
#[ignore = "timing: run with --ignored --nocapture"]
fn timing_forward_backward_kitti_size() {
    let (b, c, h, w) = (4, 3, 128, 416);
    let mut rng = Pcg32::new(9, 9);
    let image = Var::from_tensor(&random_tensor(
        &mut rng,
        &[b, c, h, w],
        -1.0,
        1.0,
        DType::F32,
    ))
    .unwrap();
    let depth = Var::from_tensor(&random_tensor(
        &mut rng,
        &[b, 1, h, w],
        1.0,
        50.0,
        DType::F32,
    ))
    .unwrap();
    let pose =
        Var::from_tensor(&random_tensor(&mut rng, &[b, 6], -0.05, 0.05, DType::F32)).unwrap();
    let k = intrinsics_batch(b, 240.0, 240.0, 208.0, 64.0, DType::F32);
    for _ in 0..2 {
        let t0 = std::time::Instant::now();
        let t = pose_vec_to_mat(pose.as_tensor()).unwrap();
        let out = inverse_warp(image.as_tensor(), depth.as_tensor(), &t, &k).unwrap();
        let loss = out.warped.abs().unwrap().mean_all().unwrap();
        let fwd = t0.elapsed();
        let _ = loss.backward().unwrap();
        let total = t0.elapsed();
        println!("inverse_warp 4×3×128×416 f32: forward {fwd:?}, forward+backward {total:?}");
        let coords = random_coords(&mut rng, b, h, w, h, w)
            .to_dtype(DType::F32)
            .unwrap();
        let cv = Var::from_tensor(&coords).unwrap();
        let t1 = std::time::Instant::now();
        let s = bilinear_sample(image.as_tensor(), cv.as_tensor()).unwrap();
        let f1 = t1.elapsed();
        let _ = s.sampled.sum_all().unwrap().backward().unwrap();
        println!(
            "fused sampler: forward {f1:?}, forward+backward {:?}",
            t1.elapsed()
        );
        // The kernel alone and the validity mask: `vo_kernels::sampler`'s timing test.
        let t2 = std::time::Instant::now();
        let s = bilinear_sample_reference(image.as_tensor(), cv.as_tensor()).unwrap();
        let f2 = t2.elapsed();
        let _ = s.sampled.sum_all().unwrap().backward().unwrap();
        println!(
            "reference sampler: forward {f2:?}, forward+backward {:?}",
            t2.elapsed()
        );
    }
}

#[test]
fn padding_is_a_lowercase_config_value_that_selects_the_kernel_rule() {
    assert_eq!(Padding::default(), Padding::Zeros);
    assert_eq!(
        serde_json::to_string(&Padding::Border).unwrap(),
        "\"border\""
    );
    assert_eq!(
        serde_json::from_str::<Padding>("\"zeros\"").unwrap(),
        Padding::Zeros
    );
    assert_eq!(
        sampler::Padding::from(Padding::Border),
        sampler::Padding::Border
    );
    assert_eq!(
        sampler::Padding::from(Padding::Zeros),
        sampler::Padding::Zeros
    );
    // The padded entry points keep their config-typed signature.
    let image = Tensor::from_vec(vec![0.0f64, 1.0, 2.0, 3.0], (1, 1, 2, 2), &cpu()).unwrap();
    let coords = Tensor::from_vec(vec![-1.0f64, 0.0], (1, 1, 1, 2), &cpu()).unwrap();
    let fused = bilinear_sample_padded(&image, &coords, Padding::Border).unwrap();
    let reference = bilinear_sample_reference_padded(&image, &coords, Padding::Border).unwrap();
    assert_eq!(flat_f64(&fused.sampled), vec![0.0]);
    assert_eq!(flat_f64(&reference.sampled), vec![0.0]);
}
