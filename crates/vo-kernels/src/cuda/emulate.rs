//! The CUDA kernels' arithmetic checked without a GPU (issue 23): kernels/*.cu compile as C++
//! with kernels/emulate_shim.h, which runs each launch on the CPU (one thread per CUDA thread,
//! a barrier per block, blocks in turn), and each kernel's results are compared with the CPU op
//! they replace, on the seeded tensors of the GPU tests and within the same tolerances. What this
//! cannot check: anything of the real device (NVRTC's code generation, memory, the launch API,
//! the event tracking); tests.rs does that where a GPU is present. Needs a C++20 compiler (`$CXX`,
//! default `c++`); without one the tests print `skipped:` and pass.

use crate::testutil::{flat_f64, random_coords, random_tensor, Pcg32};
use candle_core::{DType, Device, Tensor, Var};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The driver: `emu MODE` runs one op's kernels on `in_*.bin` (f32) and writes `out_*.bin`;
/// sizes come in `in_dims.bin` (as f32 integers).
const DRIVER: &str = r#"
int main(int argc, char** argv) {
    std::string mode = argc > 1 ? argv[1] : "";
    std::vector<float> dv = rd<float>("dims");
    auto d = [&](int i) { return (int)dv[i]; };
    if (mode == "sampler") {
        auto img = rd<float>("img"), co = rd<float>("coords"), up = rd<float>("up");
        int b = d(0), c = d(1), hi = d(2), wi = d(3), npix = d(4);
        for (int border = 0; border < 2; ++border) {
            std::vector<float> out(b * c * npix), gi(b * c * hi * wi), gc(b * npix * 2);
            std::vector<double> acc(gi.size(), 0.0);
            launch1(b * npix, [&] { vo_sample_fwd(img.data(), co.data(), out.data(), b, c, hi, wi, npix, border); });
            launch1(b * npix, [&] { vo_sample_grad_image(up.data(), co.data(), acc.data(), b, c, hi, wi, npix, border); });
            launch1(acc.size(), [&] { vo_f64_to_f32(acc.data(), gi.data(), acc.size()); });
            launch1(b * npix, [&] { vo_sample_grad_coords(img.data(), co.data(), up.data(), gc.data(), b, c, hi, wi, npix, border); });
            std::string s = std::to_string(border);
            wr("sampled" + s, out); wr("grad_image" + s, gi); wr("grad_coords" + s, gc);
        }
    } else if (mode == "project") {
        auto depth = rd<float>("depth"), pk = rd<float>("pk"), up = rd<float>("up");
        int b = d(0), h = d(1), w = d(2), n = h * w, nblk = (n + BLOCK - 1) / BLOCK;
        std::vector<float> uv(b * n * 2), gd(b * n), gpk(b * 21), valid(b * n);
        std::vector<double> partial(b * nblk * 12);
        launch1(b * n, [&] { vo_project_fwd(depth.data(), pk.data(), uv.data(), b, h, w); });
        launch(dim3{(unsigned)nblk, (unsigned)b, 1}, dim3{BLOCK, 1, 1},
               [&] { vo_project_bwd(depth.data(), pk.data(), up.data(), gd.data(), partial.data(), h, w); });
        launch1(b * 21, [&] { vo_project_bwd_sum(partial.data(), gpk.data(), b, nblk); });
        double xmax = (double)w - 1.0 + TOL, ymax = (double)h - 1.0 + TOL;
        launch1(b * n, [&] { vo_validity(uv.data(), valid.data(), b * n, xmax, ymax); });
        wr("coords", uv); wr("grad_depth", gd); wr("grad_pk", gpk); wr("valid", valid);
    } else if (mode == "photometric") {
        auto x = rd<float>("x"), y = rd<float>("y"), wt = rd<float>("wt"), gs = rd<float>("gs");
        int b = d(0), c = d(1), h = d(2), w = d(3), nel = b * c * h * w, nw = b * h * w;
        int nblk = (nel + BLOCK - 1) / BLOCK;
        std::vector<double> partial(2 * nblk), gmu(nel), gyy(nel), gxy(nel), share(nel);
        std::vector<float> loss(2), gy(nel), gw(nw);
        launch1(nel, [&] { vo_photo_fwd(x.data(), y.data(), wt.data(), partial.data(), b, c, h, w); });
        launch1(BLOCK, [&] { vo_photo_fwd_sum(partial.data(), nblk, (double)nel, loss.data()); });
        launch1(nel, [&] { vo_photo_bwd1(x.data(), y.data(), wt.data(), gs.data(), gmu.data(), gyy.data(),
                                         gxy.data(), share.data(), b, c, h, w, 1, (double)nel); });
        launch1(nel, [&] { vo_photo_bwd2(x.data(), y.data(), wt.data(), gs.data(), gmu.data(), gyy.data(),
                                         gxy.data(), gy.data(), b, c, h, w, (double)nel); });
        launch1(nw, [&] { vo_photo_bwd3(share.data(), gw.data(), b, c, h, w); });
        wr("loss", loss); wr("grad_warped", gy); wr("grad_weight", gw);
    } else if (mode == "amsgrad") {
        auto p = rd<float>("param"), st = rd<float>("state"), g = rd<float>("grad"), k = rd<float>("coeffs");
        unsigned long long n = p.size();
        launch1(n, [&] { vo_amsgrad_moments(st.data(), g.data(), n, k[0], k[1], k[2], k[3]); });
        launch1(n, [&] { vo_amsgrad_param(p.data(), st.data(), n, k[4], k[5], k[6]); });
        wr("param", p); wr("state", st);
    } else if (mode == "finite") {
        auto x = rd<float>("x");
        std::vector<float> flag(1);
        launch1(1, [&] { vo_flag_one(flag.data()); });
        launch(dim3{2, 1, 1}, dim3{BLOCK, 1, 1}, [&] { vo_all_finite(x.data(), x.size(), flag.data()); });
        wr("flag", flag);
    } else {
        return 3;
    }
    return 0;
}
"#;

/// The emulator executable, or `None` without a C++ compiler. It is built once per source text
/// and kept in the temp folder under the source's hash (later runs reuse it).
fn emulator() -> Option<&'static Path> {
    static EXE: OnceLock<Option<PathBuf>> = OnceLock::new();
    EXE.get_or_init(|| {
        let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
        let src = [
            include_str!("kernels/emulate_shim.h").to_string(),
            super::project_prelude(),
            super::photometric_prelude(),
            include_str!("kernels/sampler.cu").to_string(),
            include_str!("kernels/project.cu").to_string(),
            include_str!("kernels/photometric.cu").to_string(),
            include_str!("kernels/amsgrad.cu").to_string(),
            include_str!("kernels/finite.cu").to_string(),
            DRIVER.to_string(),
        ]
        .join("\n");
        let mut h = std::collections::hash_map::DefaultHasher::new();
        std::hash::Hash::hash(&(&cxx, &src), &mut h);
        let tmp = std::env::temp_dir();
        let exe = tmp.join(format!(
            "vo-cuda-emu-{:016x}",
            std::hash::Hasher::finish(&h)
        ));
        if exe.is_file() {
            return Some(exe);
        }
        let dir = tmp.join(format!("vo-cuda-emu-build-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("emu.cpp"), src).unwrap();
        // -O0: the tensors are tiny, and compiling is most of the test's time.
        let args = [
            "-std=c++20",
            "-O0",
            "-ffp-contract=off",
            "-pthread",
            "emu.cpp",
            "-o",
            "emu",
        ];
        let built = Command::new(&cxx).args(args).current_dir(&dir).output();
        let out = match built {
            Err(e) => {
                eprintln!("skipped: no C++ compiler `{cxx}` to emulate the CUDA kernels ({e})");
                None
            }
            Ok(o) if !o.status.success() => panic!(
                "the CUDA kernels do not compile as C++ with `{cxx}`:\n{}",
                String::from_utf8_lossy(&o.stderr)
            ),
            // A rename, so that a concurrent test process never runs a half-written file.
            Ok(_) => std::fs::rename(dir.join("emu"), &exe).ok().map(|()| exe),
        };
        let _ = std::fs::remove_dir_all(&dir);
        out
    })
    .as_deref()
}

/// One emulated run: a working folder with the inputs, then the outputs.
struct Run {
    dir: PathBuf,
}

impl Run {
    fn new(mode: &str, dims: &[usize]) -> Run {
        let dir = std::env::temp_dir().join(format!("vo-cuda-emu-{}-{mode}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let run = Run { dir };
        run.put("dims", &dims.iter().map(|&v| v as f64).collect::<Vec<_>>());
        run
    }

    fn put(&self, name: &str, v: &[f64]) {
        let bytes: Vec<u8> = v.iter().flat_map(|&x| (x as f32).to_le_bytes()).collect();
        std::fs::write(self.dir.join(format!("in_{name}.bin")), bytes).unwrap();
    }

    fn put_t(&self, name: &str, t: &Tensor) {
        self.put(name, &flat_f64(t));
    }

    fn exec(&self, exe: &Path, mode: &str) {
        let o = Command::new(exe)
            .arg(mode)
            .current_dir(&self.dir)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "emulated {mode}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }

    fn get(&self, name: &str, shape: &[usize]) -> Tensor {
        let bytes = std::fs::read(self.dir.join(format!("out_{name}.bin"))).unwrap();
        let v: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Largest |a − b| over the largest |b| (or 1e-12 when `b` is all zeros).
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (flat_f64(a), flat_f64(b));
    assert_eq!(a.len(), b.len(), "sizes differ");
    let scale = b.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
    a.iter()
        .zip(&b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

fn assert_rel(what: &str, got: &Tensor, want: &Tensor, tol: f64) {
    let e = rel_err(got, want);
    assert!(e <= tol, "{what}: relative error {e:e} > {tol:e}");
}

#[test]
fn emulated_sampler_kernels_match_the_cpu_op() {
    let Some(exe) = emulator() else { return };
    let mut rng = Pcg32::new(23, 1);
    let (b, c, hi, wi, ho, wo) = (2, 3, 9, 13, 7, 11);
    let image = random_tensor(&mut rng, &[b, c, hi, wi], -1.0, 1.0, DType::F32);
    let mut pts = flat_f64(&random_coords(&mut rng, b, ho, wo, hi, wi));
    pts[6] = f64::NAN;
    pts[9] = 4.0;
    let coords = Tensor::from_vec(pts, (b, ho, wo, 2), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let up = random_tensor(&mut rng, &[b, c, ho, wo], -1.0, 1.0, DType::F32);
    let run = Run::new("sampler", &[b, c, hi, wi, ho * wo]);
    run.put_t("img", &image);
    run.put_t("coords", &coords);
    run.put_t("up", &up);
    run.exec(exe, "sampler");
    for (k, padding) in [
        crate::sampler::Padding::Zeros,
        crate::sampler::Padding::Border,
    ]
    .into_iter()
    .enumerate()
    {
        let (iv, cv) = (
            Var::from_tensor(&image).unwrap(),
            Var::from_tensor(&coords).unwrap(),
        );
        let out = crate::sampler::bilinear_sample_padded(iv.as_tensor(), cv.as_tensor(), padding)
            .unwrap();
        let g = (&out.sampled * &up)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let sampled = run.get(&format!("sampled{k}"), &[b, c, ho, wo]);
        assert_rel(
            &format!("{padding:?} sampled"),
            &sampled,
            &out.sampled,
            1e-6,
        );
        let gi = run.get(&format!("grad_image{k}"), &[b, c, hi, wi]);
        assert_rel(
            &format!("{padding:?} grad image"),
            &gi,
            g.get(iv.as_tensor()).unwrap(),
            1e-5,
        );
        let gc = run.get(&format!("grad_coords{k}"), &[b, ho, wo, 2]);
        assert_rel(
            &format!("{padding:?} grad coords"),
            &gc,
            g.get(cv.as_tensor()).unwrap(),
            1e-5,
        );
    }
}

#[test]
fn emulated_projection_kernels_match_the_cpu_op() {
    let Some(exe) = emulator() else { return };
    let mut rng = Pcg32::new(23, 2);
    let (b, h, w) = (2, 6, 9);
    let depth = random_tensor(&mut rng, &[b, 1, h, w], 0.5, 20.0, DType::F32);
    let kv: Vec<f64> = (0..b)
        .flat_map(|_| [1.0 / 6.0, 0.0, -0.7, 0.0, 0.2, -0.5, 0.0, 0.0, 1.0])
        .collect();
    let k_inv = Tensor::from_vec(kv, (b, 3, 3), &Device::Cpu)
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
    let run = Run::new("project", &[b, h, w]);
    run.put_t("depth", &depth);
    let pk = Tensor::cat(
        &[
            proj.reshape((b, 12)).unwrap(),
            k_inv.reshape((b, 9)).unwrap(),
        ],
        1,
    )
    .unwrap();
    run.put_t("pk", &pk);
    run.put_t("up", &up);
    run.exec(exe, "project");
    let (dv, pvar) = (
        Var::from_tensor(&depth).unwrap(),
        Var::from_tensor(&proj).unwrap(),
    );
    let uv = crate::project::project_pixels(dv.as_tensor(), &k_inv, pvar.as_tensor()).unwrap();
    let g = (&uv * &up).unwrap().sum_all().unwrap().backward().unwrap();
    assert_rel("coords", &run.get("coords", &[b, h, w, 2]), &uv, 1e-6);
    assert_rel(
        "grad depth",
        &run.get("grad_depth", &[b, 1, h, w]),
        g.get(dv.as_tensor()).unwrap(),
        1e-5,
    );
    let gpk = run.get("grad_pk", &[b, 21]);
    let gp = gpk.narrow(1, 0, 12).unwrap().reshape((b, 3, 4)).unwrap();
    assert_rel("grad proj", &gp, g.get(pvar.as_tensor()).unwrap(), 1e-5);
    let gk = flat_f64(&gpk.narrow(1, 12, 9).unwrap());
    assert!(gk.iter().all(|&v| v == 0.0), "k_inv is a constant: {gk:?}");
    let valid = crate::project::sample_validity(&uv, h, w).unwrap();
    assert_eq!(
        flat_f64(&run.get("valid", &[b, 1, h, w])),
        flat_f64(&valid),
        "validity"
    );
}

#[test]
fn emulated_photometric_kernels_match_the_cpu_op() {
    let Some(exe) = emulator() else { return };
    let mut rng = Pcg32::new(23, 3);
    let dims = [2, 3, 8, 11];
    let target = random_tensor(&mut rng, &dims, 0.0, 1.0, DType::F32);
    let noise = random_tensor(&mut rng, &dims, -0.2, 0.2, DType::F32);
    let warped = ((&target * 0.8).unwrap() + noise).unwrap();
    let weight = random_tensor(&mut rng, &[2, 1, 8, 11], 0.0, 1.0, DType::F32);
    let (gl, gd) = (0.15, 0.85);
    let run = Run::new("photometric", &dims);
    run.put_t("x", &target);
    run.put_t("y", &warped);
    run.put_t("wt", &weight);
    run.put("gs", &[gl, gd]);
    run.exec(exe, "photometric");
    let (xv, wv) = (
        Var::from_tensor(&warped).unwrap(),
        Var::from_tensor(&weight).unwrap(),
    );
    let t = crate::photometric::photometric_terms(&target, xv.as_tensor(), wv.as_tensor()).unwrap();
    let loss = ((&t.l1 * gl).unwrap() + (&t.dssim * gd).unwrap()).unwrap();
    let g = loss.backward().unwrap();
    let want = Tensor::stack(&[&t.l1, &t.dssim], 0).unwrap();
    assert_rel("l1, dssim", &run.get("loss", &[2]), &want, 1e-6);
    assert_rel(
        "grad warped",
        &run.get("grad_warped", &dims),
        g.get(xv.as_tensor()).unwrap(),
        1e-5,
    );
    let gw = run.get("grad_weight", &[2, 1, 8, 11]);
    assert_rel("grad weight", &gw, g.get(wv.as_tensor()).unwrap(), 1e-5);
}

#[test]
fn emulated_amsgrad_kernels_match_the_cpu_op_bit_for_bit() {
    let Some(exe) = emulator() else { return };
    use crate::amsgrad::{amsgrad_update, AmsGradCoeffs};
    let mut rng = Pcg32::new(23, 4);
    let n = 3000;
    let param = random_tensor(&mut rng, &[n], -2.0, 2.0, DType::F32);
    let state = (random_tensor(&mut rng, &[3 * n], 0.0, 0.01, DType::F32))
        .abs()
        .unwrap();
    let grad = random_tensor(&mut rng, &[n], -1.0, 1.0, DType::F32);
    let c = AmsGradCoeffs::at_step(1e-2, 0.9, 0.999, 1e-8, 3);
    let run = Run::new("amsgrad", &[n]);
    run.put_t("param", &param);
    run.put_t("state", &state);
    run.put_t("grad", &grad);
    // As cuda/amsgrad.rs passes them: f32 coefficients, 1 − β in f32.
    let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
    let k = [
        b1,
        b2,
        1.0 - b1,
        1.0 - b2,
        c.step_size as f32,
        c.inv_sqrt_bias2 as f32,
        c.eps as f32,
    ];
    run.put("coeffs", &k.map(f64::from));
    run.exec(exe, "amsgrad");
    let (p, s) = (param.copy().unwrap(), state.copy().unwrap());
    amsgrad_update(&p, &s, &grad, c).unwrap();
    assert_eq!(
        flat_f64(&run.get("param", &[n])),
        flat_f64(&p),
        "parameters"
    );
    assert_eq!(
        flat_f64(&run.get("state", &[3 * n])),
        flat_f64(&s),
        "moments"
    );
}

#[test]
fn emulated_finite_kernel_flags_nan_and_inf_anywhere() {
    let Some(exe) = emulator() else { return };
    let n = 1500; // more than the 2 × 256 threads: the grid-stride loop is exercised
    let ok: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3 - 0.7).collect();
    for (at, bad) in [
        (None, 0.0),
        (Some(n - 1), f64::NAN),
        (Some(0), f64::INFINITY),
        (Some(700), f64::NEG_INFINITY),
    ] {
        let mut v = ok.clone();
        if let Some(i) = at {
            v[i] = bad;
        }
        let run = Run::new("finite", &[n]);
        run.put("x", &v);
        run.exec(exe, "finite");
        let want = if at.is_none() { 1.0 } else { 0.0 };
        assert_eq!(
            flat_f64(&run.get("flag", &[1])),
            vec![want],
            "{bad} at {at:?}"
        );
    }
}
