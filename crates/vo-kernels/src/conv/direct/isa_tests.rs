//! The channel-vector tile variants of issue 24 against the AVX2 tiles and the definition: every
//! variant this CPU runs, for the forward (accumulating and store-once), both adjoints and the
//! weight gradient, through the fused ops with ReLU and their gradients, plus the lane methods
//! themselves. On a CPU without AVX-512F the `Avx512` runs print
//! `skipped: avx512f not available on this CPU` (and fail under `VO_REQUIRE_AVX512=1`, which
//! the AVX-512 machine's check sets); the AVX-512 algorithm still runs there through
//! [`Isa::Avx2PairAs512`].

use super::lanes::{Avx2Pair, Avx512, Lanes16};
use super::tests::{assert_close, rand, reference, shape};
use super::*;
use crate::conv::{self as fast, ConvPolicy, ConvPolicyError, DirectIsa, DirectPolicy};
use crate::testutil::Pcg32;
use candle_core::{Device, Tensor, Var};

/// Whether the AVX-512 tiles can run here; if not, says so (and fails where they must run).
fn avx512_or_skip(what: &str) -> bool {
    if Isa::Avx512.supported() {
        return true;
    }
    assert!(
        std::env::var("VO_REQUIRE_AVX512").as_deref() != Ok("1"),
        "{what}: VO_REQUIRE_AVX512=1 but avx512f is not available on this CPU"
    );
    eprintln!("{what}: skipped: avx512f not available on this CPU");
    false
}

/// The variants to compare with [`Isa::Avx2`]: the generic tiles on AVX2 pairs at both tile
/// sizes, and on AVX-512 where the CPU has it.
fn variants(what: &str) -> Vec<Isa> {
    let mut v = vec![Isa::Avx2Pair16, Isa::Avx2PairAs512];
    if avx512_or_skip(what) {
        v.push(Isa::Avx512);
    }
    v
}

/// Checks every lane method against scalar arithmetic (inlined into the callers' features).
#[inline(always)]
unsafe fn check_lanes<L: Lanes16>(name: &str) {
    let mut buf = [f32::NAN; 20];
    L::zero().store(buf.as_mut_ptr().add(2));
    assert!(buf[2..18].iter().all(|&v| v == 0.0), "{name} zero");
    assert!(
        buf[..2].iter().chain(&buf[18..]).all(|v| v.is_nan()),
        "{name} zero wrote outside"
    );
    let x = 3.25f32;
    L::broadcast(&x).store(buf.as_mut_ptr().add(1));
    assert!(buf[1..17].iter().all(|&v| v == x), "{name} broadcast");
    // Distinct lanes, read and written unaligned.
    let src: Vec<f32> = (0..19).map(|i| i as f32 * 0.5 - 3.0).collect();
    let mut out = [f32::NAN; 19];
    L::load(src.as_ptr().add(3)).store(out.as_mut_ptr().add(1));
    assert_eq!(&out[1..17], &src[3..19], "{name} load/store");
    assert!(
        out[0].is_nan() && out[17].is_nan(),
        "{name} store wrote outside"
    );
    // a·b + c rounded once: lane 0 is a case where a rounded product would give 0.
    let e = (2.0f32).powi(-12);
    let a: Vec<f32> = (0..16).map(|i| 1.0 + e + i as f32 * 0.37).collect();
    let b: Vec<f32> = (0..16).map(|i| 1.0 + e - i as f32 * 0.11).collect();
    let mut c: Vec<f32> = (0..16).map(|i| i as f32 * 1.7 - 9.0).collect();
    c[0] = -(1.0 + 2.0 * e);
    let r = L::fmadd(
        L::load(a.as_ptr()),
        L::load(b.as_ptr()),
        L::load(c.as_ptr()),
    );
    r.store(out.as_mut_ptr());
    for l in 0..16 {
        let want = a[l].mul_add(b[l], c[l]);
        assert_eq!(out[l].to_bits(), want.to_bits(), "{name} fmadd lane {l}");
    }
    assert_eq!(out[0], e * e, "{name} fmadd rounds once");
}

/// [`check_lanes`] with AVX2 + FMA enabled.
#[target_feature(enable = "avx2,fma")]
unsafe fn check_pair() {
    check_lanes::<Avx2Pair>("Avx2Pair")
}

/// [`check_lanes`] with AVX-512F enabled.
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn check_512() {
    check_lanes::<Avx512>("Avx512")
}

#[test]
fn avx2_pair_lanes_match_scalar_arithmetic() {
    if !available() {
        eprintln!("no AVX2/FMA: Avx2Pair not exercised");
        return;
    }
    // SAFETY: AVX2 + FMA detected above.
    unsafe { check_pair() }
}

#[test]
fn avx512_lanes_match_scalar_arithmetic() {
    if !avx512_or_skip("avx512_lanes_match_scalar_arithmetic") {
        return;
    }
    // SAFETY: AVX-512F, AVX2 and FMA detected above.
    unsafe { check_512() }
}

/// `(conv accumulating onto the bias, store-once with bias, store-once without)` of `g`.
fn forward_all(g: &Shape, img: &[f32], wt: &[f32], bias: &[f32]) -> [Vec<f32>; 3] {
    let plane = g.ho * g.wo;
    let mut out: Vec<f32> = (0..g.batch * g.m * plane)
        .map(|i| bias[(i / plane) % g.m])
        .collect();
    conv(g, img, wt, &mut out);
    // A freed NaN buffer of the same size makes an element the store-once path forgot show.
    drop(std::hint::black_box(vec![f32::NAN; out.len()]));
    let fresh = conv_fresh(g, img, wt, bias).expect("wide conv");
    let unbiased = conv_fresh(g, img, wt, &[]).expect("wide conv");
    [out, fresh, unbiased]
}

/// The pixel-vector tiles (output channels not a multiple of 16) with the AVX-512 policy run
/// 32-pixel tiles on AVX-512 registers where a row has them: the same floats as the AVX2 tiles
/// (rows of 32–70 pixels, so 32-pixel, 16-pixel and 8-pixel tiles all occur; 1–3 channel
/// blocks of 6; both strides), and the reference values.
#[test]
fn pixel_tiles_on_avx512_give_the_avx2_floats() {
    if !avx512_or_skip("pixel_tiles_on_avx512_give_the_avx2_floats") {
        return;
    }
    let mut rng = Pcg32::new(43, 9);
    let mut cases = 0;
    for &(h, w) in &[(4, 32), (3, 47), (5, 70)] {
        for (k, stride, padding) in [(3, 1, 1), (5, 1, 2), (3, 2, 1), (7, 2, 3)] {
            for (c, m) in [(3, 5), (9, 13), (17, 6)] {
                let g = Shape {
                    wide: false,
                    ..shape(1, c, h, w, k, stride, padding, m)
                };
                let img = rand(&mut rng, c * h * w);
                let wt = rand(&mut rng, m * c * k * k);
                let bias = rand(&mut rng, m);
                let run = |isa: Isa| {
                    let gi = Shape { isa, ..g };
                    let plane = g.ho * g.wo;
                    let mut out: Vec<f32> = (0..g.m * plane).map(|i| bias[i / plane]).collect();
                    conv(&gi, &img, &wt, &mut out);
                    out
                };
                let (base, got) = (run(Isa::Avx2), run(Isa::Avx512));
                let what = format!("{g:?}");
                assert!(
                    base.iter()
                        .zip(&got)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{what}: AVX-512 pixel tiles differ from AVX2's"
                );
                let want = reference(&g, &img, &wt, &bias);
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (*a as f64 - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "{what} at {i}"
                    );
                }
                cases += 1;
            }
        }
    }
    assert_eq!(cases, 36);
}

#[test]
fn every_variant_computes_the_avx2_tiles_floats() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let variants = variants("every_variant_computes_the_avx2_tiles_floats (Avx512)");
    let mut rng = Pcg32::new(41, 3);
    let mut cases = 0;
    // Widths around both tile sizes (6 and 12 pixels, 13 = 12 + 1), 13 input channels take
    // several passes at 7×7; 16 and 32 output channels one and two blocks.
    for &(h, w) in &[(5, 7), (4, 13), (6, 25), (3, 50)] {
        for k in [1, 3, 4, 5, 7] {
            for stride in [1, 2] {
                for padding in [0, 1, 3] {
                    if h + 2 * padding < k || w + 2 * padding < k || padding >= k.max(2) {
                        continue;
                    }
                    // One block, two (one paired tile) and three (a pair and a single).
                    let (c, m) = match k {
                        4 => (13, 32),
                        5 | 7 => (5, 48),
                        _ => (3, 16),
                    };
                    let g = shape(2, c, h, w, k, stride, padding, m);
                    let img = rand(&mut rng, g.batch * c * h * w);
                    let wt = rand(&mut rng, m * c * k * k);
                    let bias = rand(&mut rng, m);
                    let src = rand(&mut rng, g.batch * m * g.ho * g.wo);
                    let base = forward_all(&g, &img, &wt, &bias);
                    let base_dw = filter(&g, &src, &img);
                    let want = reference(&g, &img, &wt, &bias);
                    for &isa in &variants {
                        let gi = Shape { isa, ..g };
                        let what = format!("{isa:?} {g:?}");
                        let got = forward_all(&gi, &img, &wt, &bias);
                        for (j, (a, b)) in got.iter().zip(&base).enumerate() {
                            let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                            assert!(same && a.len() == b.len(), "{what}: forward output {j}");
                        }
                        for (i, (a, b)) in got[0].iter().zip(&want).enumerate() {
                            let ok = (*a as f64 - b).abs() <= 1e-4 * (1.0 + b.abs());
                            assert!(ok, "{what} at {i}: {a} vs {b}");
                        }
                        // The weight gradient's per-thread sums are folded in whatever order
                        // rayon splits the rows: equal up to rounding, not bit for bit.
                        let dw = filter(&gi, &src, &img);
                        assert_close(&dw, &base_dw, &format!("{what}: weight gradient"));
                    }
                    cases += 1;
                }
            }
        }
    }
    assert!(cases > 50, "only {cases} cases ran");
}

#[test]
fn every_variant_computes_the_avx2_adjoints_floats() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let variants = variants("every_variant_computes_the_avx2_adjoints_floats (Avx512)");
    // Adjoints onto 16, 32 or 48 channels: stride 1 runs the forward tile with the flipped taps,
    // stride 2 one stride-1 correlation per output phase, interleaved.
    let mut rng = Pcg32::new(42, 3);
    let mut cases = 0;
    for &(h, w) in &[(5, 7), (8, 27), (3, 50)] {
        for k in [1, 2, 3, 4, 5, 7] {
            for (stride, padding) in (1..3).flat_map(|s| (0..4).map(move |p| (s, p))) {
                if h + 2 * padding < k || w + 2 * padding < k {
                    continue;
                }
                // One block, two (one paired tile) and three (a pair and a single).
                let c = match k {
                    2 | 4 => 32,
                    3 | 7 => 48,
                    _ => 16,
                };
                let g = shape(2, c, h, w, k, stride, padding, 5);
                let x = rand(&mut rng, g.batch * c * h * w);
                let wt = rand(&mut rng, g.m * c * k * k);
                let y = rand(&mut rng, g.batch * g.m * g.ho * g.wo);
                let bias = rand(&mut rng, c);
                let run = |g: &Shape| {
                    let mut acc = vec![0.25f32; x.len()];
                    adjoint(g, &y, &wt, &mut acc);
                    let fresh = adjoint_fresh(g, &y, &wt, &bias).expect("wide adjoint");
                    (acc, fresh)
                };
                let base = run(&g);
                // The adjoint itself: <conv x, y> = <x, adjointᵀ y>.
                let mut cx = vec![0.0f32; y.len()];
                conv(&g, &x, &wt, &mut cx);
                let lhs: f64 = cx.iter().zip(&y).map(|(a, b)| *a as f64 * *b as f64).sum();
                for &isa in &variants {
                    let gi = Shape { isa, ..g };
                    let got = run(&gi);
                    let same = |a: &[f32], b: &[f32]| {
                        a.len() == b.len()
                            && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
                    };
                    assert!(same(&got.0, &base.0), "{isa:?} {g:?}: accumulated");
                    assert!(same(&got.1, &base.1), "{isa:?} {g:?}: stored");
                    let rhs: f64 = x
                        .iter()
                        .zip(&got.0)
                        .map(|(a, b)| *a as f64 * (*b - 0.25) as f64)
                        .sum();
                    let ok = (lhs - rhs).abs() <= 1e-4 * (1.0 + lhs.abs());
                    assert!(ok, "{isa:?} {g:?}: {lhs} vs {rhs}");
                }
                cases += 1;
            }
        }
    }
    assert!(cases > 80, "only {cases} cases ran");
}

/// The output and the gradients of `Σ r · f(x, w, b)` with respect to x, w and b.
fn output_and_grads(
    f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>,
    (x, w, b): (&Tensor, &Tensor, &Tensor),
    r: &Tensor,
) -> (Vec<f32>, [Vec<f32>; 3]) {
    let vars = [x, w, b].map(|t| Var::from_tensor(t).unwrap());
    let y = f(
        vars[0].as_tensor(),
        vars[1].as_tensor(),
        vars[2].as_tensor(),
    )
    .unwrap();
    let grads = (&y * r).unwrap().sum_all().unwrap().backward().unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let g = vars.map(|v| flat(grads.get(v.as_tensor()).expect("gradient")));
    (flat(&y), g)
}

/// A `[dims]` f32 tensor of uniform values in [−1, 1).
fn tensor(rng: &mut Pcg32, dims: &[usize]) -> Tensor {
    let n = dims.iter().product();
    Tensor::from_vec(rand(rng, n), dims, &Device::Cpu).unwrap()
}

#[test]
fn fused_relu_ops_match_across_variants() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let mut isas = vec![DirectIsa::Avx2Pair16];
    if avx512_or_skip("fused_relu_ops_match_across_variants (Avx512)") {
        isas.push(DirectIsa::Avx512);
    }
    let policy = |isa| ConvPolicy {
        direct: DirectPolicy::Always,
        isa,
        ..ConvPolicy::DEFAULT
    };
    let mut rng = Pcg32::new(43, 3);
    // 16 and 32 channels on both sides: every product (forward, input and weight gradient)
    // takes the channel-vector tiles; ReLU's mask is applied to the stored sums.
    for (h, w, k, s, p, cin, cout) in [
        (6, 21, 3, 1, 1, 16, 32),
        (5, 13, 4, 2, 1, 32, 16),
        (7, 26, 5, 2, 2, 16, 16),
    ] {
        let x = tensor(&mut rng, &[2, cin, h, w]);
        let wt = tensor(&mut rng, &[cout, cin, k, k]);
        let b = tensor(&mut rng, &[cout]);
        let conv = |isa| {
            move |x: &Tensor, w: &Tensor, b: &Tensor| {
                fast::conv2d_relu_with(&policy(isa), x, w, Some(b), s, p)
            }
        };
        let r = tensor(&mut rng, conv(DirectIsa::Avx2)(&x, &wt, &b).unwrap().dims());
        let base = output_and_grads(&conv(DirectIsa::Avx2), (&x, &wt, &b), &r);
        // The transposed conv back to `cin` channels (output padding s − 1).
        let xt = tensor(&mut rng, &[2, cout, h, w]);
        let wtt = tensor(&mut rng, &[cout, cin, k, k]);
        let bt = tensor(&mut rng, &[cin]);
        let deconv = |isa| {
            move |x: &Tensor, w: &Tensor, b: &Tensor| {
                fast::conv_transpose2d_relu_with(&policy(isa), x, w, Some(b), s, p, s - 1)
            }
        };
        let rt = tensor(
            &mut rng,
            deconv(DirectIsa::Avx2)(&xt, &wtt, &bt).unwrap().dims(),
        );
        let base_t = output_and_grads(&deconv(DirectIsa::Avx2), (&xt, &wtt, &bt), &rt);
        for &isa in &isas {
            let what = format!("{isa:?} {h}x{w} k{k} s{s} p{p} {cin}->{cout}");
            for (got, want, kind) in [
                (
                    output_and_grads(&conv(isa), (&x, &wt, &b), &r),
                    &base,
                    "conv",
                ),
                (
                    output_and_grads(&deconv(isa), (&xt, &wtt, &bt), &rt),
                    &base_t,
                    "deconv",
                ),
            ] {
                assert!(got.0.contains(&0.0), "{what} {kind}: ReLU masked nothing");
                assert_eq!(got.0, want.0, "{what} {kind}: output");
                for (i, (a, b)) in got.1.iter().zip(&want.1).enumerate() {
                    assert_close(a, b, &format!("{what} {kind}: gradient {i}"));
                }
            }
        }
    }
}

#[test]
fn forcing_an_isa_the_cpu_lacks_is_an_error() {
    let forced = ConvPolicy {
        isa: DirectIsa::Avx512,
        ..ConvPolicy::DEFAULT
    };
    let x = Tensor::ones((1, 16, 4, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::ones((16, 16, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
    let result = fast::conv2d_with(&forced, &x, &w, None, 1, 1);
    if Isa::Avx512.supported() {
        assert_eq!(forced.validate(), Ok(()));
        assert_eq!(result.unwrap().dims(), &[1, 16, 4, 4]);
        return;
    }
    let err = forced.validate().unwrap_err();
    assert_eq!(
        err,
        ConvPolicyError::IsaUnavailable {
            isa: "avx512",
            needs: "AVX-512F (with AVX2 + FMA)"
        }
    );
    let msg = "the conv policy forces the avx512 direct kernels, but this CPU lacks AVX-512F \
               (with AVX2 + FMA)";
    assert_eq!(err.to_string(), msg);
    let err = result.unwrap_err().to_string();
    assert!(err.contains(msg), "{err}");
    let deconv = fast::conv_transpose2d_relu_with(&forced, &x, &w, None, 2, 1, 1);
    assert!(deconv.unwrap_err().to_string().contains(msg));
}

#[test]
fn auto_takes_avx512_exactly_where_the_cpu_has_it() {
    let auto = DirectIsa::Auto.effective().unwrap();
    if Isa::Avx512.supported() {
        assert_eq!(auto, DirectIsa::Avx512);
    } else {
        assert_eq!(auto, DirectIsa::Avx2);
        avx512_or_skip("auto_takes_avx512_exactly_where_the_cpu_has_it (Avx512)");
    }
    assert_eq!(ConvPolicy::DEFAULT.isa, DirectIsa::Auto);
    for isa in [DirectIsa::Avx2, DirectIsa::Avx2Pair16] {
        assert_eq!(isa.effective().is_ok(), available(), "{isa:?}");
    }
}

/// Times each variant's channel-vector products against the AVX2 tiles, in interleaved rounds
/// (`cargo test --release -p vo-kernels --lib isa_variants_timing -- --ignored --nocapture`;
/// `VO_ROUNDS` rounds, default 8; `VO_SHAPES="b,c,h,w,k,s,p,m;…"` replaces the list). Products
/// whose shape the channel-vector tiles do not take run identical code in every variant: their
/// ratios show the machine's noise.
#[test]
#[ignore]
fn isa_variants_timing() {
    let mut rng = Pcg32::new(44, 3);
    let shapes = [
        (4, 32, 64, 208, 7, 1, 3, 32),
        (4, 64, 32, 104, 5, 1, 2, 64),
        (4, 65, 64, 208, 3, 1, 1, 32),
        (4, 129, 32, 104, 3, 1, 1, 64),
        (4, 9, 128, 416, 7, 2, 3, 16),
        (4, 17, 128, 416, 3, 1, 1, 16),
        (4, 32, 64, 208, 5, 2, 2, 64),
        (4, 16, 128, 416, 3, 2, 1, 32),
    ];
    let rounds = crate::profile::rounds_from_env(8);
    let mut isas = vec![Isa::Avx2, Isa::Avx2Pair16, Isa::Avx2PairAs512];
    if Isa::Avx512.supported() {
        isas.push(Isa::Avx512);
    }
    println!("variants {isas:?}, {rounds} interleaved rounds, medians in ms (ratio to Avx2)");
    for (b, c, h, w, k, s, p, m) in crate::profile::shapes_from_env(&shapes) {
        let g = shape(b, c, h, w, k, s, p, m);
        let img = rand(&mut rng, b * c * h * w);
        let wt = rand(&mut rng, m * c * k * k);
        let src = rand(&mut rng, b * m * g.ho * g.wo);
        let (mut out, mut back) = (vec![0.0f32; src.len()], vec![0.0f32; img.len()]);
        // times[op][variant][round]
        let mut times = vec![vec![Vec::new(); isas.len()]; 3];
        for _ in 0..rounds {
            for (v, &isa) in isas.iter().enumerate() {
                let g = Shape { isa, ..g };
                let mut time = |op: usize, f: &mut dyn FnMut()| {
                    f();
                    let t0 = std::time::Instant::now();
                    for _ in 0..3 {
                        f();
                    }
                    times[op][v].push(t0.elapsed().as_secs_f64() * 1e3 / 3.0);
                };
                time(0, &mut || conv(&g, &img, &wt, &mut out));
                time(1, &mut || adjoint(&g, &src, &wt, &mut back));
                time(2, &mut || {
                    drop(std::hint::black_box(filter(&g, &src, &img)))
                });
            }
        }
        let mut line = format!("{b} {c}x{h}x{w} k{k} s{s} -> {m}:");
        for (op, name) in ["conv", "adjoint", "filter"].iter().enumerate() {
            let med: Vec<f64> = times[op].iter().map(|t| median(t.clone())).collect();
            line += &format!(" | {name}");
            for (isa, t) in isas.iter().zip(&med) {
                line += &format!(" {isa:?} {t:.1} ({:.2})", t / med[0]);
            }
        }
        println!("{line}");
    }
}

/// The median of `v`.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
