use super::*;
use crate::testutil::Pcg32;

pub(super) fn rand(rng: &mut Pcg32, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
}

/// Every element within 1e-5 (relative), NaN included as a mismatch.
pub(super) fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
            "{what} at {i}: {a} vs {b}"
        );
    }
}

/// The definition, in f64.
pub(super) fn reference(g: &Shape, img: &[f32], w: &[f32], bias: &[f32]) -> Vec<f64> {
    let mut out = vec![0.0f64; g.batch * g.m * g.ho * g.wo];
    for b in 0..g.batch {
        for co in 0..g.m {
            for y in 0..g.ho {
                for x in 0..g.wo {
                    let mut acc = bias[co] as f64;
                    for ci in 0..g.c {
                        for i in 0..g.kh {
                            for j in 0..g.kw {
                                let iy = (y * g.stride + i) as isize - g.padding as isize;
                                let ix = (x * g.stride + j) as isize - g.padding as isize;
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                let v =
                                    img[((b * g.c + ci) * g.h + iy as usize) * g.w + ix as usize];
                                let k = w[((co * g.c + ci) * g.kh + i) * g.kw + j];
                                acc += v as f64 * k as f64;
                            }
                        }
                    }
                    out[((b * g.m + co) * g.ho + y) * g.wo + x] = acc;
                }
            }
        }
    }
    out
}

#[allow(clippy::too_many_arguments)]
pub(super) fn shape(
    batch: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
    m: usize,
) -> Shape {
    Shape {
        batch,
        c,
        h,
        w,
        kh: k,
        kw: k,
        stride,
        padding,
        m,
        ho: (h + 2 * padding - k) / stride + 1,
        wo: (w + 2 * padding - k) / stride + 1,
        wide: true,
        isa: Isa::Avx2,
    }
}

#[test]
fn conv_matches_the_definition() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let mut rng = Pcg32::new(21, 3);
    let mut cases = 0;
    // Widths around the 8- and 24-pixel tiles, odd heights, every channel remainder.
    for &(h, w) in &[(5, 7), (6, 24), (7, 33), (4, 50), (9, 17)] {
        for k in [1, 3, 4, 5, 7] {
            for stride in [1, 2] {
                for padding in [0, 1, 3] {
                    for m in [1, 2, 3, 4, 5, 9] {
                        if h + 2 * padding < k || w + 2 * padding < k || padding >= k.max(2) {
                            continue;
                        }
                        let g = shape(2, 3, h, w, k, stride, padding, m);
                        let img = rand(&mut rng, g.batch * g.c * h * w);
                        let wt = rand(&mut rng, m * g.c * k * k);
                        let bias = rand(&mut rng, m);
                        let mut out: Vec<f32> = (0..g.batch * m * g.ho * g.wo)
                            .map(|i| bias[(i / (g.ho * g.wo)) % m])
                            .collect();
                        conv(&g, &img, &wt, &mut out);
                        let want = reference(&g, &img, &wt, &bias);
                        for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                            assert!(
                                (*a as f64 - b).abs() <= 1e-4 * (1.0 + b.abs()),
                                "{g:?} at {i}: {a} vs {b}"
                            );
                        }
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 500, "only {cases} cases ran");
}

#[test]
fn channel_vector_kernel_matches_the_definition() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let mut rng = Pcg32::new(24, 3);
    let mut cases = 0;
    // Widths around the 6-pixel tiles; 13 input channels make 7×7 layers take 3 passes.
    for &(h, w) in &[(5, 7), (6, 25), (9, 50), (4, 12)] {
        for k in [1, 3, 4, 5, 7] {
            for stride in [1, 2] {
                for padding in [0, 1, 3] {
                    for (c, m) in [(3, 16), (13, 32)] {
                        if h + 2 * padding < k || w + 2 * padding < k || padding >= k.max(2) {
                            continue;
                        }
                        let g = shape(2, c, h, w, k, stride, padding, m);
                        assert!(g.plan().wide());
                        let img = rand(&mut rng, g.batch * c * h * w);
                        let wt = rand(&mut rng, m * c * k * k);
                        let bias = rand(&mut rng, m);
                        let mut out: Vec<f32> = (0..g.batch * m * g.ho * g.wo)
                            .map(|i| bias[(i / (g.ho * g.wo)) % m])
                            .collect();
                        conv(&g, &img, &wt, &mut out);
                        let want = reference(&g, &img, &wt, &bias);
                        for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                            assert!(
                                (*a as f64 - b).abs() <= 1e-4 * (1.0 + b.abs()),
                                "{g:?} at {i}: {a} vs {b}"
                            );
                        }
                        // The store-once path: the same sums (a freed NaN buffer of the
                        // same size makes an element it forgot to write show).
                        drop(std::hint::black_box(vec![f32::NAN; out.len()]));
                        let fresh = conv_fresh(&g, &img, &wt, &bias).expect("wide conv");
                        assert_close(&fresh, &out, &format!("{g:?}: stored sums"));
                        let unbiased = conv_fresh(&g, &img, &wt, &[]).expect("wide conv");
                        let plane = g.ho * g.wo;
                        let want: Vec<f32> = (out.iter().enumerate())
                            .map(|(i, b)| b - bias[(i / plane) % m])
                            .collect();
                        assert_close(&unbiased, &want, &format!("{g:?}: no bias"));
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 150, "only {cases} cases ran");
}

#[test]
fn channel_vector_adjoint_is_the_transpose_of_conv() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    // An adjoint onto 16 channels runs the channel-vector kernels: at stride 1 with the
    // adjoint's padding k − 1 − p (negative when p ≥ k), at stride 2 phase by phase.
    let mut rng = Pcg32::new(25, 3);
    let mut cases = 0;
    for &(h, w) in &[(5, 7), (8, 31), (6, 13), (3, 60)] {
        for k in [1, 2, 3, 4, 5, 7] {
            for (stride, padding) in (1..3).flat_map(|s| (0..4).map(move |p| (s, p))) {
                if h + 2 * padding < k || w + 2 * padding < k {
                    continue;
                }
                let g = shape(2, 16, h, w, k, stride, padding, 5);
                let x = rand(&mut rng, g.batch * g.c * h * w);
                let wt = rand(&mut rng, g.m * g.c * k * k);
                let y = rand(&mut rng, g.batch * g.m * g.ho * g.wo);
                let mut cx = vec![0.0f32; y.len()];
                conv(&g, &x, &wt, &mut cx);
                let mut ay = vec![0.0f32; x.len()];
                adjoint(&g, &y, &wt, &mut ay);
                let lhs: f64 = cx.iter().zip(&y).map(|(a, b)| *a as f64 * *b as f64).sum();
                let rhs: f64 = x.iter().zip(&ay).map(|(a, b)| *a as f64 * *b as f64).sum();
                assert!(
                    (lhs - rhs).abs() <= 1e-4 * (1.0 + lhs.abs()),
                    "{g:?}: {lhs} vs {rhs}"
                );
                // The store-once path with a bias equals the accumulating one on a
                // bias-filled output.
                let bias = rand(&mut rng, g.c);
                let plane = h * w;
                let mut biased: Vec<f32> = (0..x.len()).map(|i| bias[(i / plane) % g.c]).collect();
                adjoint(&g, &y, &wt, &mut biased);
                drop(std::hint::black_box(vec![f32::NAN; x.len()]));
                let fresh = adjoint_fresh(&g, &y, &wt, &bias).expect("wide adjoint");
                assert_close(&fresh, &biased, &format!("{g:?}: stored sums"));
                cases += 1;
            }
        }
    }
    assert!(cases > 100, "only {cases} cases ran");
}

/// Times the channel-vector kernel against the pixel-vector one on the paper preset's
/// 16-channel-multiple layers (`cargo test --release -p vo-kernels wide_vs_narrow --
/// --ignored --nocapture`; `VO_SHAPES="b,c,h,w,k,s,p,m;…"` replaces the list).
#[test]
#[ignore]
fn wide_vs_narrow_timing() {
    let mut rng = Pcg32::new(26, 3);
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
    let shapes = crate::profile::shapes_from_env(&shapes);
    for (b, c, h, w, k, s, p, m) in shapes {
        let g = shape(b, c, h, w, k, s, p, m);
        let img = rand(&mut rng, b * c * h * w);
        let wt = rand(&mut rng, m * c * k * k);
        let mut out = vec![0.0f32; b * m * g.ho * g.wo];
        let flop = 2.0 * (b * c * k * k * m * g.ho * g.wo) as f64;
        let mut line = format!("{b} {c}x{h}x{w} k{k} s{s} -> {m}:");
        let src = rand(&mut rng, b * m * g.ho * g.wo);
        let mut back = vec![0.0f32; b * c * h * w];
        for round in 0..3 {
            for wide in [false, true] {
                let g = Shape { wide, ..g };
                adjoint(&g, &src, &wt, &mut back);
                let t0 = std::time::Instant::now();
                for _ in 0..3 {
                    adjoint(&g, &src, &wt, &mut back);
                }
                let ms = t0.elapsed().as_secs_f64() * 1e3 / 3.0;
                if round == 2 {
                    let name = if wide { "adj-wide" } else { "adj-narrow" };
                    line += &format!(" {name} {ms:.1} ms {:.0} GF/s", flop / ms / 1e6);
                }
            }
        }
        for round in 0..3 {
            for wide in [false, true] {
                let g = Shape { wide, ..g };
                std::hint::black_box(filter(&g, &src, &img));
                let t0 = std::time::Instant::now();
                for _ in 0..3 {
                    std::hint::black_box(filter(&g, &src, &img));
                }
                let ms = t0.elapsed().as_secs_f64() * 1e3 / 3.0;
                if round == 2 {
                    let name = if wide { "filt-wide" } else { "filt-narrow" };
                    line += &format!(" {name} {ms:.1} ms {:.0} GF/s", flop / ms / 1e6);
                }
            }
        }
        for round in 0..3 {
            for wide in [false, true] {
                let g = Shape { wide, ..g };
                conv(&g, &img, &wt, &mut out);
                let t0 = std::time::Instant::now();
                for _ in 0..3 {
                    conv(&g, &img, &wt, &mut out);
                }
                let ms = t0.elapsed().as_secs_f64() * 1e3 / 3.0;
                if round == 2 {
                    let name = if wide { "wide" } else { "narrow" };
                    line += &format!(" {name} {ms:.1} ms {:.0} GF/s", flop / ms / 1e6);
                }
            }
        }
        println!("{line}");
    }
}

#[test]
fn adjoint_is_the_transpose_of_conv() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    // <conv(x), y> = <x, adjoint(y)> for every geometry at strides 1 and 2 (the stride-2
    // adjoint sums its four output phases in one pass).
    let mut rng = Pcg32::new(22, 3);
    let mut cases = 0;
    for &(h, w) in &[(5, 7), (8, 30), (3, 26), (9, 17), (6, 41)] {
        for k in [1, 2, 3, 4, 5, 7] {
            for stride in [1, 2] {
                for padding in 0..4 {
                    if h + 2 * padding < k || w + 2 * padding < k {
                        continue;
                    }
                    let g = shape(2, 5, h, w, k, stride, padding, 7);
                    let x = rand(&mut rng, g.batch * g.c * h * w);
                    let wt = rand(&mut rng, g.m * g.c * k * k);
                    let y = rand(&mut rng, g.batch * g.m * g.ho * g.wo);
                    let mut cx = vec![0.0f32; y.len()];
                    conv(&g, &x, &wt, &mut cx);
                    let bias = rand(&mut rng, 1)[0];
                    let mut ay = vec![bias; x.len()];
                    adjoint(&g, &y, &wt, &mut ay);
                    let lhs: f64 = cx.iter().zip(&y).map(|(a, b)| *a as f64 * *b as f64).sum();
                    let rhs: f64 = x
                        .iter()
                        .zip(&ay)
                        .map(|(a, b)| *a as f64 * (*b - bias) as f64)
                        .sum();
                    assert!(
                        (lhs - rhs).abs() <= 1e-4 * (1.0 + lhs.abs()),
                        "{g:?}: {lhs} vs {rhs}"
                    );
                    cases += 1;
                }
            }
        }
    }
    assert!(cases > 200, "only {cases} cases ran");
}

#[test]
fn channel_vector_filter_matches_the_definition() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let mut rng = Pcg32::new(27, 3);
    let mut cases = 0;
    // 13 channels × k² taps leave every remainder of the 6-tap groups; 130-pixel rows take
    // two passes.
    for &(h, w) in &[(5, 7), (6, 25), (4, 130)] {
        for k in [1, 2, 3, 5, 7] {
            for stride in [1, 2] {
                for padding in [0, 1, 3] {
                    for (c, m) in [(3, 16), (13, 32)] {
                        if h + 2 * padding < k || w + 2 * padding < k {
                            continue;
                        }
                        let g = shape(2, c, h, w, k, stride, padding, m);
                        assert!(g.plan().wide());
                        let img = rand(&mut rng, g.batch * c * h * w);
                        let src = rand(&mut rng, g.batch * m * g.ho * g.wo);
                        let got = filter(&g, &src, &img);
                        for co in 0..m {
                            for ci in 0..c {
                                for ky in 0..k {
                                    for kx in 0..k {
                                        let mut want = 0.0f64;
                                        for b in 0..g.batch {
                                            for y in 0..g.ho {
                                                for x in 0..g.wo {
                                                    let iy = (stride * y + ky) as isize
                                                        - padding as isize;
                                                    let ix = (stride * x + kx) as isize
                                                        - padding as isize;
                                                    if iy < 0
                                                        || ix < 0
                                                        || iy >= h as isize
                                                        || ix >= w as isize
                                                    {
                                                        continue;
                                                    }
                                                    let v = img[((b * c + ci) * h + iy as usize)
                                                        * w
                                                        + ix as usize];
                                                    let d =
                                                        src[((b * m + co) * g.ho + y) * g.wo + x];
                                                    want += v as f64 * d as f64;
                                                }
                                            }
                                        }
                                        let t = (ci * k + ky) * k + kx;
                                        let v = got[co * c * k * k + t] as f64;
                                        assert!(
                                            (v - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                            "{g:?} co {co} tap {t}: {v} vs {want}"
                                        );
                                    }
                                }
                            }
                        }
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 100, "only {cases} cases ran");
}

#[test]
fn filter_matches_the_definition() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let mut rng = Pcg32::new(23, 3);
    let mut cases = 0;
    for &(h, w) in &[(5, 7), (6, 24), (9, 33), (20, 9)] {
        for k in [1, 2, 3, 5, 7] {
            for stride in [1, 2] {
                for padding in [0, 1, 3] {
                    for m in [1, 6, 7] {
                        if h + 2 * padding < k || w + 2 * padding < k {
                            continue;
                        }
                        let g = shape(2, 3, h, w, k, stride, padding, m);
                        let img = rand(&mut rng, g.batch * g.c * h * w);
                        let src = rand(&mut rng, g.batch * m * g.ho * g.wo);
                        let got = filter(&g, &src, &img);
                        // dw[co, tap] = <src[:, co], conv_tap(img)>: the reference conv with
                        // a one-hot weight per (ci, ky, kx).
                        let taps = g.c * k * k;
                        for t in 0..taps {
                            let mut onehot = vec![0.0f32; taps];
                            onehot[t] = 1.0;
                            let g1 = Shape { m: 1, ..g };
                            let col = reference(&g1, &img, &onehot, &[0.0]);
                            for co in 0..m {
                                let mut want = 0.0f64;
                                for b in 0..g.batch {
                                    let l = g.ho * g.wo;
                                    for q in 0..l {
                                        want += src[(b * m + co) * l + q] as f64 * col[b * l + q];
                                    }
                                }
                                let v = got[co * taps + t] as f64;
                                assert!(
                                    (v - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                    "{g:?} co {co} tap {t}: {v} vs {want}"
                                );
                            }
                        }
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 200, "only {cases} cases ran");
}

/// Regression (issue 24): the weight gradients are bit-identical for any thread count and from
/// run to run (their sums were split wherever rayon's workers happened to steal, and a resumed
/// training run drifted from the uninterrupted one in the last bits).
#[test]
fn weight_gradients_do_not_depend_on_threads_or_schedule() {
    if !available() {
        eprintln!("no AVX2/FMA: directconv not exercised");
        return;
    }
    let mut rng = Pcg32::new(31, 5);
    // The channel-vector path (16-channel blocks) and the 6-channel tiles, on enough rows
    // that both are split into many tasks.
    for (c, m) in [(5, 32), (3, 6)] {
        let g = shape(4, c, 40, 64, 3, 1, 1, m);
        let img = rand(&mut rng, g.batch * c * g.h * g.w);
        let src = rand(&mut rng, g.batch * m * g.ho * g.wo);
        let want = filter(&g, &src, &img);
        for threads in [1, 2, 3, 5] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for _ in 0..4 {
                let got = pool.install(|| filter(&g, &src, &img));
                assert!(
                    got.iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "c{c} m{m}: {threads} threads summed differently"
                );
            }
        }
    }
}

/// The tile variants the thin and stream products' tests run: the AVX2-pair tiles and the
/// AVX-512 ones where this CPU has them (skipped with a line otherwise, a failure under
/// `VO_REQUIRE_AVX512`).
pub(super) fn product_isas() -> Vec<Isa> {
    let mut v = vec![];
    for isa in [Isa::Avx2Pair16, Isa::Avx512] {
        if isa.supported() {
            v.push(isa);
        } else {
            eprintln!("skipped {isa:?}: not supported on this CPU");
            if isa == Isa::Avx512 && std::env::var_os("VO_REQUIRE_AVX512").is_some() {
                panic!("VO_REQUIRE_AVX512 is set but this CPU lacks AVX-512F");
            }
        }
    }
    v
}
