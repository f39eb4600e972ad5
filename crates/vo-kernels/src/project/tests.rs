//! Tests of the projection and the validity mask: fused ops against the stock-op composite and
//! finite differences in f64, hand-computed values.

use super::*;
use crate::testutil::{
    check_fd, flat_f64, max_abs_diff, random_coords, random_tensor, scalar, Pcg32,
};

fn cpu() -> Device {
    Device::Cpu
}

fn intrinsics_batch(b: usize, fx: f64, fy: f64, cx: f64, cy: f64, dtype: DType) -> Tensor {
    let k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
    let data: Vec<f64> = (0..b).flat_map(|_| k).collect();
    Tensor::from_vec(data, (b, 3, 3), &cpu())
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// Inverse of each `[B, 3, 3]` matrix (adjugate over determinant, in f64), same dtype.
fn batched_inverse_3x3(k: &Tensor) -> Result<Tensor> {
    let rows: Vec<Vec<Vec<f64>>> = k.to_dtype(DType::F64)?.to_vec3()?;
    let mut out = Vec::with_capacity(rows.len() * 9);
    for m in &rows {
        let c = |r: usize, c: usize| m[r % 3][c % 3];
        let cof = |r: usize, col: usize| {
            c(r + 1, col + 1) * c(r + 2, col + 2) - c(r + 1, col + 2) * c(r + 2, col + 1)
        };
        let det = m[0][0] * cof(0, 0) + m[0][1] * cof(0, 1) + m[0][2] * cof(0, 2);
        // inv[i][j] = cofactor(j, i) / det.
        out.extend(
            (0..3)
                .flat_map(|i| (0..3).map(move |j| (i, j)))
                .map(|(i, j)| cof(j, i) / det),
        );
    }
    Tensor::from_vec(out, (rows.len(), 3, 3), k.device())?.to_dtype(k.dtype())
}

#[test]
fn pixel_to_cam_and_back_is_identity() {
    let (b, h, w) = (2, 4, 5);
    let mut rng = Pcg32::new(3, 1);
    let depth = random_tensor(&mut rng, &[b, 1, h, w], 1.0, 5.0, DType::F64);
    let k = intrinsics_batch(b, 4.0, 3.0, 2.0, 1.5, DType::F64);
    let k_inv = batched_inverse_3x3(&k).unwrap();
    let pts = pixel_to_cam(&depth, &k_inv).unwrap();
    assert_eq!(pts.dims(), &[b, 3, h * w]);
    // Hand-computed: pixel (u=3, v=2) of batch 0 is X = D·((3−2)/4, (2−1.5)/3, 1).
    let dflat = flat_f64(&depth);
    let z = dflat[2 * w + 3];
    let p: Vec<Vec<Vec<f64>>> = pts.to_vec3().unwrap();
    let idx = 2 * w + 3;
    assert!((p[0][0][idx] - z * 0.25).abs() < 1e-14);
    assert!((p[0][1][idx] - z * 0.5 / 3.0).abs() < 1e-14);
    assert!((p[0][2][idx] - z).abs() < 1e-14);
    // Project back with K·[I | 0]: integer pixel centres come back.
    let eye = Tensor::eye(4, DType::F64, &cpu())
        .unwrap()
        .narrow(0, 0, 3)
        .unwrap();
    let proj = k
        .matmul(&eye.unsqueeze(0).unwrap().repeat((b, 1, 1)).unwrap())
        .unwrap();
    let uv = cam_to_pixel(&pts, &proj, h, w).unwrap();
    assert_eq!(uv.dims(), &[b, h, w, 2]);
    let uvf = flat_f64(&uv);
    for bi in 0..b {
        for v in 0..h {
            for u in 0..w {
                let o = ((bi * h + v) * w + u) * 2;
                assert!((uvf[o] - u as f64).abs() < 1e-12);
                assert!((uvf[o + 1] - v as f64).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn cam_to_pixel_clamps_depth() {
    // A point behind the camera projects with z = 1e-3: finite, far outside the image.
    let pts = Tensor::from_vec(vec![1.0f64, 2.0, -1.0], (1, 3, 1), &cpu()).unwrap();
    let proj = Tensor::eye(3, DType::F64, &cpu())
        .unwrap()
        .pad_with_zeros(1, 0, 1)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let uv = flat_f64(&cam_to_pixel(&pts, &proj, 1, 1).unwrap());
    assert_eq!(
        uv,
        vec![1.0 / MIN_PROJECTED_DEPTH, 2.0 / MIN_PROJECTED_DEPTH]
    );
}

#[test]
fn fused_projection_matches_the_composite_and_its_gradients() {
    let mut rng = Pcg32::new(31, 7);
    let (b, h, w) = (2, 5, 7);
    let depth = random_tensor(&mut rng, &[b, 1, h, w], 0.5, 20.0, DType::F64);
    let k = intrinsics_batch(b, 6.0, 5.0, 3.2, 2.1, DType::F64);
    let k_inv = batched_inverse_3x3(&k).unwrap();
    let mut proj_vals = flat_f64(&random_tensor(&mut rng, &[b, 3, 4], -0.3, 0.3, DType::F64));
    // Near-identity rotations, the K of a camera, and one batch item pushed so that some
    // points land behind the clamp (z < 1e-3).
    for bi in 0..b {
        for i in 0..3 {
            proj_vals[12 * bi + 4 * i + i] += [6.0, 5.0, 1.0][i];
            proj_vals[12 * bi + 4 * i + 2] += [3.2, 2.1, 0.0][i];
        }
    }
    proj_vals[12 + 11] = -6.0;
    let proj = Tensor::from_vec(proj_vals, (b, 3, 4), &cpu()).unwrap();
    let fused = project_pixels(&depth, &k_inv, &proj).unwrap();
    let composite = cam_to_pixel(&pixel_to_cam(&depth, &k_inv).unwrap(), &proj, h, w).unwrap();
    assert_eq!(fused.dims(), &[b, h, w, 2]);
    assert!(max_abs_diff(&fused, &composite) < 1e-9);
    // Some points are clamped, so both branches of the gradient run.
    let cam = proj
        .narrow(2, 0, 3)
        .unwrap()
        .matmul(&pixel_to_cam(&depth, &k_inv).unwrap())
        .unwrap()
        .broadcast_add(&proj.narrow(2, 3, 1).unwrap())
        .unwrap();
    let z = flat_f64(&cam.narrow(1, 2, 1).unwrap());
    assert!(z.iter().any(|&v| v < 1e-3) && z.iter().any(|&v| v > 1e-3));
    let r = random_tensor(&mut rng, &[b, h, w, 2], -1.0, 1.0, DType::F64);
    let grads = |f: &dyn Fn(&Tensor, &Tensor) -> Tensor| {
        let (dv, pv) = (
            candle_core::Var::from_tensor(&depth).unwrap(),
            candle_core::Var::from_tensor(&proj).unwrap(),
        );
        let loss = (f(dv.as_tensor(), pv.as_tensor()) * &r)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        (
            g.get(dv.as_tensor()).unwrap().clone(),
            g.get(pv.as_tensor()).unwrap().clone(),
        )
    };
    let (gd_f, gp_f) = grads(&|d, p| project_pixels(d, &k_inv, p).unwrap());
    let (gd_c, gp_c) =
        grads(&|d, p| cam_to_pixel(&pixel_to_cam(d, &k_inv).unwrap(), p, h, w).unwrap());
    assert!(max_abs_diff(&gd_f, &gd_c) < 1e-8, "depth gradient");
    assert!(max_abs_diff(&gp_f, &gp_c) < 1e-8, "proj gradient");
    // And against finite differences (depth), away from the clamp's kink.
    let loss_of = |d: &Tensor| {
        scalar(
            &(project_pixels(d, &k_inv, &proj).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap(),
        )
    };
    check_fd("fused projection depth", &depth, &gd_f, loss_of);
    // f32 agrees with f64.
    let f32_out = project_pixels(
        &depth.to_dtype(DType::F32).unwrap(),
        &k_inv.to_dtype(DType::F32).unwrap(),
        &proj.to_dtype(DType::F32).unwrap(),
    )
    .unwrap();
    let mask: Vec<bool> = z.iter().flat_map(|&v| [v > 1e-3, v > 1e-3]).collect();
    let (a, c) = (flat_f64(&f32_out), flat_f64(&fused));
    for ((x, y), keep) in a.iter().zip(&c).zip(&mask) {
        if *keep {
            assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{x} vs {y}");
        }
    }
    let e = project_pixels(&depth, &k_inv, &proj.narrow(2, 0, 3).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("proj: expected shape [2, 3, 4]"), "{e}");
}

#[test]
fn fused_validity_matches_the_composite_mask() {
    let mut rng = Pcg32::new(41, 2);
    for dtype in [DType::F32, DType::F64] {
        let mut coords = flat_f64(&random_coords(&mut rng, 2, 6, 9, 5, 8));
        // Points exactly on and just beyond the borders (within and outside the tolerance).
        coords[0] = 0.0;
        coords[1] = -VALID_TOLERANCE_PX * 0.5;
        coords[2] = 7.0 + VALID_TOLERANCE_PX * 0.5;
        coords[3] = 4.0;
        coords[4] = -0.01;
        coords[5] = 2.0;
        coords[6] = f64::NAN;
        let c = Tensor::from_vec(coords, (2, 6, 9, 2), &cpu())
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        let fused = c
            .apply_op1_no_bwd(&Validity {
                height: 5,
                width: 8,
            })
            .unwrap();
        let composite = sample_validity_reference(&c, 5, 8).unwrap();
        assert_eq!(fused.dims(), &[2, 1, 6, 9]);
        assert_eq!(flat_f64(&fused), flat_f64(&composite), "{dtype:?}");
        let v = flat_f64(&fused);
        assert_eq!(&v[..4], &[1.0, 1.0, 0.0, 0.0]);
    }
}
