//! Tests of the sampler: the fused op against the stock-op reference (forward and both
//! gradients), finite differences in f64, hand-computed values for both paddings.

use super::*;
use crate::testutil::{
    check_fd, flat_f64, max_abs_diff, random_coords, random_tensor, scalar, Pcg32,
};
use candle_core::{Device, Var};

fn cpu() -> Device {
    Device::Cpu
}

fn sampler_grads(
    f: fn(&Tensor, &Tensor) -> Result<SampleOutput>,
    image: &Tensor,
    coords: &Tensor,
    upstream: &Tensor,
) -> (Tensor, Tensor, Tensor) {
    let iv = Var::from_tensor(image).unwrap();
    let cv = Var::from_tensor(coords).unwrap();
    let out = f(iv.as_tensor(), cv.as_tensor()).unwrap();
    let loss = (&out.sampled * upstream).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    (
        out.sampled,
        grads.get(iv.as_tensor()).unwrap().clone(),
        grads.get(cv.as_tensor()).unwrap().clone(),
    )
}

#[test]
fn fused_sampler_matches_reference_forward_and_gradients() {
    let mut rng = Pcg32::new(4, 2);
    let (b, c, hi, wi, ho, wo) = (2, 3, 7, 9, 5, 6);
    for dtype in [DType::F64, DType::F32] {
        let image = random_tensor(&mut rng, &[b, c, hi, wi], -1.0, 1.0, dtype);
        let coords = random_coords(&mut rng, b, ho, wo, hi, wi)
            .to_dtype(dtype)
            .unwrap();
        let upstream = random_tensor(&mut rng, &[b, c, ho, wo], -1.0, 1.0, dtype);
        let (s1, gi1, gc1) = sampler_grads(bilinear_sample, &image, &coords, &upstream);
        let (s2, gi2, gc2) = sampler_grads(bilinear_sample_reference, &image, &coords, &upstream);
        assert_eq!(s1.dims(), &[b, c, ho, wo]);
        assert_eq!(s1.dtype(), dtype);
        assert_eq!(gi1.dims(), image.dims());
        assert_eq!(gc1.dims(), coords.dims());
        let (tol_fwd, tol) = if dtype == DType::F64 {
            (1e-12, 1e-12)
        } else {
            (1e-6, 1e-5)
        };
        assert!(max_abs_diff(&s1, &s2) <= tol_fwd, "forward {dtype:?}");
        assert!(max_abs_diff(&gi1, &gi2) <= tol, "image grad {dtype:?}");
        assert!(max_abs_diff(&gc1, &gc2) <= tol, "coords grad {dtype:?}");
        // Not trivially zero.
        assert!(flat_f64(&gc1).iter().any(|v| v.abs() > 1e-3));
        let v1 = bilinear_sample(&image, &coords).unwrap().valid;
        let v2 = bilinear_sample_reference(&image, &coords).unwrap().valid;
        assert_eq!(v1.dims(), &[b, 1, ho, wo]);
        assert_eq!(flat_f64(&v1), flat_f64(&v2));
    }
}

#[test]
fn sampler_hand_computed_values_and_validity() {
    // 1×1×2×3 image [[0, 1, 2], [10, 11, 12]].
    let image = Tensor::from_vec(
        vec![0.0f64, 1.0, 2.0, 10.0, 11.0, 12.0],
        (1, 1, 2, 3),
        &cpu(),
    )
    .unwrap();
    let pts = [
        (0.5, 0.5),
        (2.0, 1.0),
        (2.5, 0.0),
        (-0.5, 0.0),
        (1.25, 0.75),
        (0.0, 0.0),
    ];
    let coords: Vec<f64> = pts.iter().flat_map(|&(x, y)| [x, y]).collect();
    let coords = Tensor::from_vec(coords, (1, 1, pts.len(), 2), &cpu()).unwrap();
    let out = bilinear_sample(&image, &coords).unwrap();
    let s = flat_f64(&out.sampled);
    // (0.5, 0.5): mean of 0, 1, 10, 11 = 5.5. (2, 1): exactly 12. (2.5, 0): half of 2, other
    // half outside = 1. (−0.5, 0): half of 0 → 0. (1.25, 0.75): bilinear = 1.25 + 7.5 = 8.75.
    let expected = [5.5, 12.0, 1.0, 0.0, 8.75, 0.0];
    for (a, e) in s.iter().zip(expected) {
        assert!((a - e).abs() < 1e-12, "{s:?}");
    }
    assert_eq!(flat_f64(&out.valid), vec![1.0, 1.0, 0.0, 0.0, 1.0, 1.0]);
}

#[test]
fn sampler_ignores_non_finite_coordinates() {
    let image = Tensor::ones((1, 2, 3, 3), DType::F32, &cpu()).unwrap();
    let coords = Tensor::from_vec(
        vec![f32::NAN, 1.0, 1.0, f32::INFINITY, 1.0, 1.0],
        (1, 1, 3, 2),
        &cpu(),
    )
    .unwrap();
    let out = bilinear_sample(&image, &coords).unwrap();
    assert_eq!(flat_f64(&out.sampled), vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0]);
    assert_eq!(flat_f64(&out.valid), vec![0.0, 0.0, 1.0]);
}

fn border_fused(image: &Tensor, coords: &Tensor) -> Result<SampleOutput> {
    bilinear_sample_padded(image, coords, Padding::Border)
}

fn border_reference(image: &Tensor, coords: &Tensor) -> Result<SampleOutput> {
    bilinear_sample_reference_padded(image, coords, Padding::Border)
}

#[test]
fn border_padding_fused_matches_reference_and_finite_differences() {
    let mut rng = Pcg32::new(9, 3);
    let (b, c, hi, wi, ho, wo) = (2, 3, 7, 9, 5, 6);
    for dtype in [DType::F64, DType::F32] {
        let image = random_tensor(&mut rng, &[b, c, hi, wi], -1.0, 1.0, dtype);
        let coords = random_coords(&mut rng, b, ho, wo, hi, wi)
            .to_dtype(dtype)
            .unwrap();
        let upstream = random_tensor(&mut rng, &[b, c, ho, wo], -1.0, 1.0, dtype);
        let (s1, gi1, gc1) = sampler_grads(border_fused, &image, &coords, &upstream);
        let (s2, gi2, gc2) = sampler_grads(border_reference, &image, &coords, &upstream);
        let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
        assert!(max_abs_diff(&s1, &s2) <= tol, "forward {dtype:?}");
        assert!(max_abs_diff(&gi1, &gi2) <= tol, "image grad {dtype:?}");
        assert!(max_abs_diff(&gc1, &gc2) <= tol, "coords grad {dtype:?}");
        // The validity mask does not depend on the padding.
        let zeros = bilinear_sample(&image, &coords).unwrap();
        let border = border_fused(&image, &coords).unwrap();
        assert_eq!(flat_f64(&zeros.valid), flat_f64(&border.valid));
        // Samples whose four neighbours are all inside read the same either way.
        let cs = flat_f64(&coords);
        let (sz, sb) = (flat_f64(&zeros.sampled), flat_f64(&border.sampled));
        let mut interior = 0;
        for bi in 0..b {
            for p in 0..ho * wo {
                let (x, y) = (cs[(bi * ho * wo + p) * 2], cs[(bi * ho * wo + p) * 2 + 1]);
                if x >= 0.0 && y >= 0.0 && x < (wi - 1) as f64 && y < (hi - 1) as f64 {
                    interior += 1;
                    for ci in 0..c {
                        let i = (bi * c + ci) * ho * wo + p;
                        assert!((sz[i] - sb[i]).abs() <= tol, "interior sample {i}");
                    }
                }
            }
        }
        assert!(interior > 5, "only {interior} interior samples");
    }
    // Central differences of the fused kernel (f64), away from the kinks at integer coordinates.
    let image = random_tensor(&mut rng, &[1, 2, 4, 5], -1.0, 1.0, DType::F64);
    let pts = [
        (-0.6, 1.3),
        (4.4, 2.7),
        (1.7, -0.8),
        (3.2, 3.6),
        (2.3, 1.4),
        (-1.5, 4.5),
    ];
    let coords: Vec<f64> = pts.iter().flat_map(|&(x, y)| [x, y]).collect();
    let coords = Tensor::from_vec(coords, (1, 1, pts.len(), 2), &cpu()).unwrap();
    let upstream = random_tensor(&mut rng, &[1, 2, 1, pts.len()], -1.0, 1.0, DType::F64);
    let (_, gi, gc) = sampler_grads(border_fused, &image, &coords, &upstream);
    let loss_of = |img: &Tensor, crd: &Tensor| {
        scalar(
            &(border_fused(img, crd).unwrap().sampled * &upstream)
                .unwrap()
                .sum_all()
                .unwrap(),
        )
    };
    check_fd("border image grad", &image, &gi, |x| loss_of(x, &coords));
    check_fd("border coords grad", &coords, &gc, |x| loss_of(&image, x));
}

#[test]
fn border_padding_hand_computed_values() {
    // 1×1×2×3 image [[0, 1, 2], [10, 11, 12]]; outside reads repeat the nearest edge pixel.
    let image = Tensor::from_vec(
        vec![0.0f64, 1.0, 2.0, 10.0, 11.0, 12.0],
        (1, 1, 2, 3),
        &cpu(),
    )
    .unwrap();
    let pts = [
        (2.5, 0.0),
        (-0.5, 0.0),
        (-3.0, 5.0),
        (0.5, -0.5),
        (0.5, 0.5),
    ];
    let coords: Vec<f64> = pts.iter().flat_map(|&(x, y)| [x, y]).collect();
    let coords = Tensor::from_vec(coords, (1, 1, pts.len(), 2), &cpu()).unwrap();
    let out = bilinear_sample_padded(&image, &coords, Padding::Border).unwrap();
    // (2.5, 0): 2 and its copy = 2 (zeros padding gives 1). (−0.5, 0): 0. (−3, 5): the corner 10.
    // (0.5, −0.5): half-way along the top row = 0.5. (0.5, 0.5): 5.5 as with zeros.
    let expected = [2.0, 0.0, 10.0, 0.5, 5.5];
    let s = flat_f64(&out.sampled);
    for (a, e) in s.iter().zip(expected) {
        assert!((a - e).abs() < 1e-12, "{s:?}");
    }
    assert_eq!(flat_f64(&out.valid), vec![0.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(Padding::default(), Padding::Zeros);
}

#[test]
#[ignore = "timing: run with --ignored --nocapture"]
fn timing_sampler_kitti_size() {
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
    for _ in 0..2 {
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
        let mut f3 = std::time::Duration::MAX;
        for _ in 0..5 {
            let t = std::time::Instant::now();
            let _ = image
                .as_tensor()
                .apply_op2_no_bwd(
                    &coords,
                    &BilinearSample {
                        padding: Padding::Zeros,
                    },
                )
                .unwrap();
            f3 = f3.min(t.elapsed());
        }
        let t3 = std::time::Instant::now();
        let _ = sample_validity_reference(&coords, h, w).unwrap();
        println!(
            "  kernel alone (best of 5) {f3:?}, validity mask {:?}",
            t3.elapsed()
        );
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

/// An image that is data (no variable behind it, as the warp's source frames) gets no
/// gradient, and the coordinates' gradient is the same as with a variable image.
#[test]
fn a_data_image_gets_no_gradient_and_the_coordinates_the_same_one() {
    let mut rng = Pcg32::new(12, 7);
    let (b, c, hi, wi, ho, wo) = (2, 3, 7, 9, 5, 6);
    let image = random_tensor(&mut rng, &[b, c, hi, wi], -1.0, 1.0, DType::F64);
    let coords = random_coords(&mut rng, b, ho, wo, hi, wi)
        .to_dtype(DType::F64)
        .unwrap();
    let upstream = random_tensor(&mut rng, &[b, c, ho, wo], -1.0, 1.0, DType::F64);
    let (_, _, want) = sampler_grads(bilinear_sample, &image, &coords, &upstream);
    assert!(!image.track_op());
    let cv = Var::from_tensor(&coords).unwrap();
    let out = bilinear_sample(&image, cv.as_tensor()).unwrap();
    let grads = (&out.sampled * &upstream)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(grads.get(&image).is_none(), "a gradient for a data image");
    let got = grads.get(cv.as_tensor()).expect("coordinate gradient");
    assert_eq!(max_abs_diff(got, &want), 0.0);
}

/// The sampler's bodies compiled for every vector width give the baseline's bits (both
/// paddings, points inside, outside, on the border and NaN).
#[test]
fn every_vector_width_gives_the_baselines_bits() {
    let mut rng = Pcg32::new(5, 9);
    let (b, c, hi, wi, ho, wo) = (2, 3, 7, 9, 5, 6);
    let image = random_tensor(&mut rng, &[b, c, hi, wi], -1.0, 1.0, DType::F64);
    let img = image.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let mut coords: Vec<f64> = (0..b * ho * wo * 2)
        .map(|_| rng.range(-2.0, 10.0))
        .collect();
    coords[3] = f64::NAN;
    coords[8] = 0.0;
    coords[9] = (hi - 1) as f64;
    let grad: Vec<f64> = (0..b * c * ho * wo).map(|_| rng.range(-1.0, 1.0)).collect();
    let (di, dc, dg) = ([b, c, hi, wi], [b, ho, wo, 2], [b, c, ho, wo]);
    for padding in [Padding::Zeros, Padding::Border] {
        let run = |w: crate::width::Width| {
            let rows: Vec<Vec<f64>> = (0..b * ho)
                .map(|k| fwd_row_at(w, &img, &coords, di, dc, padding, k))
                .collect();
            let mut gi = vec![0.0; b * c * hi * wi];
            for (bi, planes) in gi.chunks_mut(c * hi * wi).enumerate() {
                grad_image_item_at(w, &grad, &coords, dg, (hi, wi), padding, bi, planes);
            }
            let mut gc = vec![0.0; b * ho * wo * 2];
            for (k, row) in gc.chunks_mut(wo * 2).enumerate() {
                grad_coords_row_at(w, &img, &coords, &grad, (di, dc), padding, k, row);
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            (bits(&rows.concat()), bits(&gi), bits(&gc))
        };
        let base = run(crate::width::Width::Base);
        for w in crate::width::available() {
            assert!(
                run(w) == base,
                "{w:?} differs from the baseline ({padding:?})"
            );
        }
    }
}
