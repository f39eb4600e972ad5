//! Direct shifted multiply-adds for stride-1 products with 1–4 output channels (the disparity
//! and mask heads), where gemm degenerates to a matrix–vector product. Portable, any dtype.
//!
//! The per-row bodies are compiled three times (baseline x86-64, AVX2, AVX-512F) and the
//! widest the CPU runs is chosen once per call: the same scalar operations in the same order
//! (no fused multiply-adds: Rust never contracts `a * b + c`), so every variant's results are
//! bit-identical, only the vector width differs.

use super::Geom;
use crate::width::{by_width, Width};
use candle_core::WithDType;
use rayon::prelude::*;

/// `dst[lo..hi] += a · src[lo + off..hi + off]` for the columns a kernel tap reaches.
#[inline(always)]
fn axpy<T: WithDType>(dst: &mut [T], src: &[T], a: T) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d += a * v;
    }
}

/// `Σ a_i · b_i` over `a`'s length, in 8 independent partial sums (so it vectorises).
#[inline(always)]
fn dot<T: WithDType>(a: &[T], b: &[T]) -> T {
    let b = &b[..a.len()];
    let mut acc = [T::zero(); 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = T::zero();
    for (&x, &y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    acc.iter().fold(tail, |s, &v| s + v)
}

/// One output row `o` (image `b`, channel `co`, row `oh`) of [`conv_direct`].
#[inline(always)]
fn conv_row<T: WithDType>(g: &Geom, m: usize, img: &[T], w: &[T], row: usize, o: &mut [T]) {
    let (kk, hw) = (g.kh * g.kw, g.image_len());
    let (b, co, oh) = (row / (m * g.ho), row / g.ho % m, row % g.ho);
    for c in 0..g.c {
        let plane = &img[(b * g.c + c) * hw..(b * g.c + c + 1) * hw];
        for i in 0..g.kh {
            let Some(ih) = g.input_row(oh, i) else {
                continue;
            };
            let src = &plane[ih * g.w..(ih + 1) * g.w];
            for j in 0..g.kw {
                let (lo, hi) = g.valid_cols(j);
                if lo < hi {
                    let first = lo + j - g.padding;
                    let a = w[co * g.c * kk + c * kk + i * g.kw + j];
                    axpy(&mut o[lo..hi], &src[first..first + hi - lo], a);
                }
            }
        }
    }
}

by_width!(conv_row_at, conv_row, <T: WithDType>, (g: &Geom, m: usize, img: &[T], w: &[T], row: usize, o: &mut [T]) -> ());

/// Direct stride-1 conv of all images: `out [B, m, ho, wo] += w ⋆ img` (out holds the bias).
pub(super) fn conv_direct<T: WithDType>(g: &Geom, m: usize, img: &[T], w: &[T], out: &mut [T]) {
    let width = Width::detect();
    out.par_chunks_mut(g.wo.max(1))
        .enumerate()
        .for_each(|(row, o)| conv_row_at(width, g, m, img, w, row, o));
}

/// One input-image row `dst` (image `b`, channel `c`, row `ih`) of [`adjoint_direct`].
#[inline(always)]
fn adjoint_row<T: WithDType>(g: &Geom, m: usize, src: &[T], w: &[T], row: usize, dst: &mut [T]) {
    let (kk, l) = (g.kh * g.kw, g.l());
    let (b, c, ih) = (row / (g.c * g.h), row / g.h % g.c, row % g.h);
    for co in 0..m {
        let plane = &src[(b * m + co) * l..(b * m + co + 1) * l];
        for i in 0..g.kh {
            // Output row oh reads input row ih at kernel row i when oh + i − p = ih.
            let Some(oh) = (ih + g.padding).checked_sub(i).filter(|&oh| oh < g.ho) else {
                continue;
            };
            let s_row = &plane[oh * g.wo..(oh + 1) * g.wo];
            for j in 0..g.kw {
                let (lo, hi) = g.valid_cols(j);
                if lo < hi {
                    let first = lo + j - g.padding;
                    let a = w[co * g.c * kk + c * kk + i * g.kw + j];
                    axpy(&mut dst[first..first + hi - lo], &s_row[lo..hi], a);
                }
            }
        }
    }
}

by_width!(adjoint_row_at, adjoint_row, <T: WithDType>, (g: &Geom, m: usize, src: &[T], w: &[T], row: usize, dst: &mut [T]) -> ());

/// Direct stride-1 adjoint: `img [B, c, H, W] += wᵀ ⋆ src` (img holds the bias).
pub(super) fn adjoint_direct<T: WithDType>(g: &Geom, m: usize, src: &[T], w: &[T], img: &mut [T]) {
    let width = Width::detect();
    img.par_chunks_mut(g.w.max(1))
        .enumerate()
        .for_each(|(row, dst)| adjoint_row_at(width, g, m, src, w, row, dst));
}

/// The `kk` taps of one (output channel, input channel) pair of [`filter_direct`].
#[inline(always)]
fn filter_pair<T: WithDType>(
    g: &Geom,
    m: usize,
    src: &[T],
    img: &[T],
    pair: usize,
    taps: &mut [T],
) {
    let (hw, l) = (g.image_len(), g.l());
    let (co, c) = (pair / g.c, pair % g.c);
    for b in 0..g.batch {
        let plane = &img[(b * g.c + c) * hw..(b * g.c + c + 1) * hw];
        let s_plane = &src[(b * m + co) * l..(b * m + co + 1) * l];
        for oh in 0..g.ho {
            let s_row = &s_plane[oh * g.wo..(oh + 1) * g.wo];
            for i in 0..g.kh {
                let Some(ih) = g.input_row(oh, i) else {
                    continue;
                };
                let x_row = &plane[ih * g.w..(ih + 1) * g.w];
                for j in 0..g.kw {
                    let (lo, hi) = g.valid_cols(j);
                    if lo < hi {
                        let first = lo + j - g.padding;
                        taps[i * g.kw + j] += dot(&s_row[lo..hi], &x_row[first..]);
                    }
                }
            }
        }
    }
}

by_width!(filter_pair_at, filter_pair, <T: WithDType>, (g: &Geom, m: usize, src: &[T], img: &[T], pair: usize, taps: &mut [T]) -> ());

/// Direct stride-1 weight gradient `[m, K]`: `Σ_b Σ_p src[b, co, p] · img[b, c, p + tap]`.
pub(super) fn filter_direct<T: WithDType>(g: &Geom, m: usize, src: &[T], img: &[T]) -> Vec<T> {
    let kk = g.kh * g.kw;
    let width = Width::detect();
    let mut out = vec![T::zero(); m * g.k()];
    out.par_chunks_mut(kk.max(1))
        .enumerate()
        .for_each(|(pair, taps)| filter_pair_at(width, g, m, src, img, pair, taps));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::ConvPolicy;
    use crate::testutil::Pcg32;

    fn bits<T: WithDType>(v: &[T]) -> Vec<u64> {
        v.iter().map(|x| x.to_f64().to_bits()).collect()
    }

    fn check<T: WithDType>(rng: &mut Pcg32, from: impl Fn(f64) -> T) {
        // Odd widths and 3×3 / 1×5 / 7×7 kernels: every column edge of the shifted rows.
        for (c, h, w, kh, kw, p, m) in [
            (3, 9, 37, 3, 3, 1, 1),
            (5, 6, 21, 1, 5, 2, 2),
            (2, 11, 19, 7, 7, 3, 4),
        ] {
            let g = Geom {
                batch: 2,
                c,
                h,
                w,
                kh,
                kw,
                stride: 1,
                padding: p,
                ho: h + 2 * p + 1 - kh,
                wo: w + 2 * p + 1 - kw,
                policy: ConvPolicy::DEFAULT,
            };
            let mut rand =
                |n: usize| -> Vec<T> { (0..n).map(|_| from(rng.range(-1.0, 1.0))).collect() };
            let img = rand(g.batch * c * h * w);
            let wt = rand(m * g.k());
            let src = rand(g.batch * m * g.ho * g.wo);
            let run = |width: Width| {
                let mut out = vec![T::zero(); g.batch * m * g.ho * g.wo];
                for (row, o) in out.chunks_mut(g.wo).enumerate() {
                    conv_row_at(width, &g, m, &img, &wt, row, o);
                }
                let mut back = vec![T::zero(); g.batch * c * h * w];
                for (row, d) in back.chunks_mut(w).enumerate() {
                    adjoint_row_at(width, &g, m, &src, &wt, row, d);
                }
                let kk = kh * kw;
                let mut dw = vec![T::zero(); m * g.k()];
                for (pair, t) in dw.chunks_mut(kk).enumerate() {
                    filter_pair_at(width, &g, m, &src, &img, pair, t);
                }
                (bits(&out), bits(&back), bits(&dw))
            };
            let base = run(Width::Base);
            for width in crate::width::available() {
                assert!(
                    run(width) == base,
                    "{width:?} differs from the baseline on {c}x{h}x{w} k{kh}x{kw}"
                );
            }
            // The definition: one output element of each product.
            let (b, co, oh, ow) = (1, m - 1, g.ho / 2, g.wo - 1);
            let mut want = 0.0;
            for ci in 0..c {
                for i in 0..kh {
                    for j in 0..kw {
                        let (y, x) = (
                            (oh + i) as isize - p as isize,
                            (ow + j) as isize - p as isize,
                        );
                        if y >= 0 && x >= 0 && (y as usize) < h && (x as usize) < w {
                            want += wt[(co * c + ci) * kh * kw + i * kw + j].to_f64()
                                * img[((b * c + ci) * h + y as usize) * w + x as usize].to_f64();
                        }
                    }
                }
            }
            let got = f64::from_bits(base.0[((b * m + co) * g.ho + oh) * g.wo + ow]);
            assert!((got - want).abs() < 1e-5, "conv {got} against {want}");
        }
    }

    #[test]
    fn every_vector_width_gives_the_baselines_bits() {
        let mut rng = Pcg32::new(41, 2);
        check::<f32>(&mut rng, |v| v as f32);
        check::<f64>(&mut rng, |v| v);
    }
}
