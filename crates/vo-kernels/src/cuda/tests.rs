//! Tests of the CUDA paths (issue 23). `every_kernel_source_compiles_with_nvrtc` needs only
//! libnvrtc and runs in any `cuda` build; the others compare each op's CUDA path with its CPU
//! path (forward and gradients, seeded f32 tensors) and need a GPU: without one they print
//! `skipped: no CUDA device (…)` and pass, unless `VO_REQUIRE_GPU=1`, where they fail.
//! Tolerances: relative to the largest magnitude of the CPU result; the kernels compute in f64
//! and round to f32 once, so 1e-5 covers the f32 rounding plus the different order of the f64
//! sums (the scatters and block reductions); AMSGrad is exact f32 arithmetic in the same order.

use super::imp::{all_modules, arch_for, compile};
use crate::testutil::{flat_f64, random_coords, random_tensor, Pcg32};
use candle_core::{DType, Device, Tensor, Var};

/// The GPU, or `None` after printing why the test is skipped; panics under `VO_REQUIRE_GPU=1`.
fn gpu(test: &str) -> Option<Device> {
    match Device::new_cuda(0) {
        Ok(d) => Some(d),
        Err(e) => {
            let why = e.to_string().lines().next().unwrap_or("").to_string();
            if std::env::var("VO_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("{test}: VO_REQUIRE_GPU=1 but no CUDA device ({why})");
            }
            eprintln!("{test}: skipped: no CUDA device ({why})");
            None
        }
    }
}

/// Largest |a − b| over the largest |b| (or 1e-12 when `b` is all zeros).
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (flat_f64(a), flat_f64(b));
    assert_eq!(a.len(), b.len(), "sizes differ");
    let scale = b.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
    let worst = a.iter().zip(&b).fold(0.0f64, |m, (x, y)| {
        m.max(if x.is_nan() && y.is_nan() {
            0.0
        } else {
            (x - y).abs()
        })
    });
    worst / scale
}

fn assert_rel(what: &str, got: &Tensor, want: &Tensor, tol: f64) {
    let e = rel_err(got, want);
    assert!(e <= tol, "{what}: relative error {e:e} > {tol:e}");
}

fn to(t: &Tensor, dev: &Device) -> Tensor {
    t.to_device(dev).unwrap()
}

#[test]
fn every_kernel_source_compiles_with_nvrtc() {
    // Kernel names each module must define (the ones the Rust side loads).
    let expected: [(&str, &[&str]); 5] = [
        (
            "vo_sampler",
            &[
                "vo_sample_fwd",
                "vo_sample_grad_image",
                "vo_sample_grad_coords",
                "vo_f64_to_f32",
            ],
        ),
        (
            "vo_project",
            &[
                "vo_project_fwd",
                "vo_project_bwd",
                "vo_project_bwd_sum",
                "vo_validity",
            ],
        ),
        (
            "vo_photometric",
            &[
                "vo_photo_fwd",
                "vo_photo_fwd_sum",
                "vo_photo_bwd1",
                "vo_photo_bwd2",
                "vo_photo_bwd3",
            ],
        ),
        ("vo_amsgrad", &["vo_amsgrad_moments", "vo_amsgrad_param"]),
        ("vo_finite", &["vo_flag_one", "vo_all_finite"]),
    ];
    for arch in ["compute_90", "compute_80"] {
        for (m, (name, kernels)) in all_modules().iter().zip(expected) {
            assert_eq!(m.name, name);
            let ptx = compile(&m.source(), m.name, arch).unwrap_or_else(|e| panic!("{e}"));
            for k in kernels {
                assert!(
                    ptx.contains(&format!(".entry {k}(")),
                    "{name} for {arch}: no kernel {k}"
                );
            }
            let target = arch.replace("compute", "sm");
            assert!(
                ptx.contains(&format!(".target {target}")),
                "{name}: not PTX for {target}"
            );
        }
    }
}

#[test]
fn a_broken_kernel_source_is_a_clear_error() {
    let e = compile(
        "extern \"C\" __global__ void k() { undeclared(); }",
        "broken",
        "compute_90",
    )
    .unwrap_err();
    assert!(
        e.contains("NVRTC could not compile the `broken` kernels for compute_90"),
        "{e}"
    );
    assert!(e.contains("undeclared"), "the compiler log is kept: {e}");
}

#[test]
fn devices_take_the_newest_arch_not_above_their_capability() {
    assert_eq!(arch_for(9, 0), Some("compute_90"));
    assert_eq!(arch_for(8, 9), Some("compute_89"));
    assert_eq!(arch_for(8, 7), Some("compute_86"));
    assert_eq!(arch_for(12, 1), Some("compute_120"));
    assert_eq!(arch_for(7, 0), None);
}

#[test]
fn cpu_tensors_never_take_the_cuda_kernels() {
    let t = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
    assert!(!super::runs_fused(&t));
}

/// Sampled image, its validity and both gradients, for one device.
fn sampler_run(
    image: &Tensor,
    coords: &Tensor,
    up: &Tensor,
    padding: crate::sampler::Padding,
) -> [Tensor; 4] {
    let (iv, cv) = (
        Var::from_tensor(image).unwrap(),
        Var::from_tensor(coords).unwrap(),
    );
    let out =
        crate::sampler::bilinear_sample_padded(iv.as_tensor(), cv.as_tensor(), padding).unwrap();
    let g = (&out.sampled * up)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gi = g.get(iv.as_tensor()).unwrap().clone();
    let gc = g.get(cv.as_tensor()).unwrap().clone();
    [out.sampled, out.valid, gi, gc]
}

#[test]
fn sampler_cuda_matches_cpu_forward_and_gradients() {
    let Some(dev) = gpu("sampler_cuda_matches_cpu_forward_and_gradients") else {
        return;
    };
    let mut rng = Pcg32::new(23, 1);
    let (b, c, hi, wi, ho, wo) = (2, 3, 9, 13, 7, 11);
    let image = random_tensor(&mut rng, &[b, c, hi, wi], -1.0, 1.0, DType::F32);
    let mut pts = flat_f64(&random_coords(&mut rng, b, ho, wo, hi, wi));
    pts[6] = f64::NAN; // a non-finite point reads nothing
    pts[9] = 4.0; // an exact integer
    let coords = Tensor::from_vec(pts, (b, ho, wo, 2), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let up = random_tensor(&mut rng, &[b, c, ho, wo], -1.0, 1.0, DType::F32);
    for padding in [
        crate::sampler::Padding::Zeros,
        crate::sampler::Padding::Border,
    ] {
        let cpu = sampler_run(&image, &coords, &up, padding);
        let gpu = sampler_run(
            &to(&image, &dev),
            &to(&coords, &dev),
            &to(&up, &dev),
            padding,
        );
        assert!(gpu[0].device().is_cuda(), "the result stays on the device");
        for (k, what) in ["sampled", "valid", "grad image", "grad coords"]
            .iter()
            .enumerate()
        {
            assert_rel(&format!("{padding:?} {what}"), &gpu[k], &cpu[k], 1e-5);
        }
    }
}

#[test]
fn projection_cuda_matches_cpu_forward_and_gradients() {
    let Some(dev) = gpu("projection_cuda_matches_cpu_forward_and_gradients") else {
        return;
    };
    let mut rng = Pcg32::new(23, 2);
    let (b, h, w) = (2, 6, 9);
    let depth = random_tensor(&mut rng, &[b, 1, h, w], 0.5, 20.0, DType::F32);
    let k_inv_v: Vec<f64> = (0..b)
        .flat_map(|_| [1.0 / 6.0, 0.0, -0.7, 0.0, 0.2, -0.5, 0.0, 0.0, 1.0])
        .collect();
    let k_inv = Tensor::from_vec(k_inv_v, (b, 3, 3), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let mut pv = flat_f64(&random_tensor(&mut rng, &[b, 3, 4], -0.3, 0.3, DType::F64));
    for bi in 0..b {
        for i in 0..3 {
            pv[12 * bi + 4 * i + i] += [6.0, 5.0, 1.0][i];
        }
    }
    pv[12 + 11] = -6.0; // some points behind the depth clamp
    let proj = Tensor::from_vec(pv, (b, 3, 4), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let up = random_tensor(&mut rng, &[b, h, w, 2], -1.0, 1.0, DType::F32);
    let run = |d: &Tensor, k: &Tensor, p: &Tensor, u: &Tensor| {
        let (dv, pvar) = (Var::from_tensor(d).unwrap(), Var::from_tensor(p).unwrap());
        let uv = crate::project::project_pixels(dv.as_tensor(), k, pvar.as_tensor()).unwrap();
        // Bounded upstream weights: tanh keeps the clamped points' huge coords finite.
        let g = (uv.tanh().unwrap() * u)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        [
            uv,
            g.get(dv.as_tensor()).unwrap().clone(),
            g.get(pvar.as_tensor()).unwrap().clone(),
        ]
    };
    let cpu = run(&depth, &k_inv, &proj, &up);
    let gpu = run(
        &to(&depth, &dev),
        &to(&k_inv, &dev),
        &to(&proj, &dev),
        &to(&up, &dev),
    );
    for (k, what) in ["coords", "grad depth", "grad proj"].iter().enumerate() {
        assert_rel(what, &gpu[k], &cpu[k], 1e-5);
    }
}

#[test]
fn photometric_cuda_matches_cpu_forward_and_gradients() {
    let Some(dev) = gpu("photometric_cuda_matches_cpu_forward_and_gradients") else {
        return;
    };
    let mut rng = Pcg32::new(23, 3);
    let dims = [2, 3, 8, 11];
    let target = random_tensor(&mut rng, &dims, 0.0, 1.0, DType::F32);
    let noise = random_tensor(&mut rng, &dims, -0.2, 0.2, DType::F32);
    let warped = ((&target * 0.8).unwrap() + noise).unwrap();
    let weight = random_tensor(&mut rng, &[2, 1, 8, 11], 0.0, 1.0, DType::F32);
    let run = |t: &Tensor, x: &Tensor, wt: &Tensor| {
        let (xv, wv) = (Var::from_tensor(x).unwrap(), Var::from_tensor(wt).unwrap());
        let terms =
            crate::photometric::photometric_terms(t, xv.as_tensor(), wv.as_tensor()).unwrap();
        let loss = ((&terms.l1 * 0.15).unwrap() + (&terms.dssim * 0.85).unwrap()).unwrap();
        let g = loss.backward().unwrap();
        [
            terms.l1,
            terms.dssim,
            g.get(xv.as_tensor()).unwrap().clone(),
            g.get(wv.as_tensor()).unwrap().clone(),
        ]
    };
    let cpu = run(&target, &warped, &weight);
    let gpu = run(&to(&target, &dev), &to(&warped, &dev), &to(&weight, &dev));
    for (k, what) in ["l1", "dssim", "grad warped", "grad weight"]
        .iter()
        .enumerate()
    {
        assert_rel(what, &gpu[k], &cpu[k], 1e-5);
    }
}

#[test]
fn amsgrad_cuda_matches_cpu_bit_for_bit() {
    let Some(dev) = gpu("amsgrad_cuda_matches_cpu_bit_for_bit") else {
        return;
    };
    use crate::amsgrad::{amsgrad_update, AmsGradCoeffs};
    let mut rng = Pcg32::new(23, 4);
    let n = 3000;
    let init = random_tensor(&mut rng, &[n], -2.0, 2.0, DType::F32);
    let (p_cpu, s_cpu) = (
        init.copy().unwrap(),
        Tensor::zeros(3 * n, DType::F32, &Device::Cpu).unwrap(),
    );
    let (p_gpu, s_gpu) = (
        to(&init, &dev),
        Tensor::zeros(3 * n, DType::F32, &dev).unwrap(),
    );
    for step in 1..=3u64 {
        let c = AmsGradCoeffs::at_step(1e-2, 0.9, 0.999, 1e-8, step);
        let g = random_tensor(&mut rng, &[n], -1.0, 1.0, DType::F32);
        amsgrad_update(&p_cpu, &s_cpu, &g, c).unwrap();
        amsgrad_update(&p_gpu, &s_gpu, &to(&g, &dev), c).unwrap();
    }
    assert_eq!(flat_f64(&p_gpu), flat_f64(&p_cpu), "parameters");
    assert_eq!(flat_f64(&s_gpu), flat_f64(&s_cpu), "moments");
    assert!(rel_err(&p_cpu, &init) > 1e-4, "nothing moved");
}

#[test]
fn all_finite_cuda_flags_nan_and_inf_on_the_device() {
    let Some(dev) = gpu("all_finite_cuda_flags_nan_and_inf_on_the_device") else {
        return;
    };
    use crate::finite::{all_finite, all_finite_flag};
    let n = 70_001;
    let ok: Vec<f32> = (0..n).map(|i| i as f32 * 1e-3 - 7.0).collect();
    let t = Tensor::new(ok.as_slice(), &dev).unwrap();
    assert!(all_finite(&t).unwrap());
    let flag = all_finite_flag(&t).unwrap();
    assert!(flag.device().is_cuda() && flag.dims().is_empty());
    for (at, bad) in [
        (n - 1, f32::NAN),
        (0, f32::INFINITY),
        (n / 2, f32::NEG_INFINITY),
    ] {
        let mut v = ok.clone();
        v[at] = bad;
        let t = Tensor::new(v.as_slice(), &dev).unwrap();
        assert!(!all_finite(&t).unwrap(), "{bad} at {at}");
        // A strided view goes through `contiguous` first.
        let m = t
            .narrow(0, 0, n - 1)
            .unwrap()
            .reshape((7, (n - 1) / 7))
            .unwrap()
            .t()
            .unwrap();
        assert_eq!(all_finite(&m).unwrap(), at >= n - 1, "{bad} at {at} (view)");
    }
}

#[test]
fn conv_on_cuda_takes_candles_ops_with_cpu_gradients() {
    let Some(dev) = gpu("conv_on_cuda_takes_candles_ops_with_cpu_gradients") else {
        return;
    };
    let mut rng = Pcg32::new(23, 5);
    // Stride 2 with H and W of different parity: the shape candle's own backward gets wrong.
    let x = random_tensor(&mut rng, &[2, 3, 7, 10], -1.0, 1.0, DType::F32);
    let wt = random_tensor(&mut rng, &[4, 3, 3, 3], -0.5, 0.5, DType::F32);
    let bias = random_tensor(&mut rng, &[4], -0.1, 0.1, DType::F32);
    let run = |x: &Tensor, w: &Tensor, b: &Tensor| {
        let (xv, wv, bv) = (
            Var::from_tensor(x).unwrap(),
            Var::from_tensor(w).unwrap(),
            Var::from_tensor(b).unwrap(),
        );
        let y =
            crate::conv::conv2d_relu(xv.as_tensor(), wv.as_tensor(), Some(bv.as_tensor()), 2, 1)
                .unwrap();
        let z = crate::conv::conv_transpose2d(&y, wv.as_tensor(), None, 2, 1, 1).unwrap();
        let g = z.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let grad = |v: &Var| g.get(v.as_tensor()).unwrap().clone();
        [z, grad(&xv), grad(&wv), grad(&bv)]
    };
    let cpu = run(&x, &wt, &bias);
    let gpu = run(&to(&x, &dev), &to(&wt, &dev), &to(&bias, &dev));
    for (k, what) in ["output", "grad x", "grad weight", "grad bias"]
        .iter()
        .enumerate()
    {
        assert_rel(what, &gpu[k], &cpu[k], 1e-4);
    }
}
