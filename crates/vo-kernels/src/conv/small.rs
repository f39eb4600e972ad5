//! Direct shifted multiply-adds for stride-1 products with 1–4 output channels (the disparity
//! and mask heads), where gemm degenerates to a matrix–vector product. Portable, any dtype.

use super::Geom;
use candle_core::WithDType;
use rayon::prelude::*;

/// `dst[lo..hi] += a · src[lo + off..hi + off]` for the columns a kernel tap reaches.
#[inline]
fn axpy<T: WithDType>(dst: &mut [T], src: &[T], a: T) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d += a * v;
    }
}

/// `Σ a_i · b_i` over `a`'s length, in 8 independent partial sums (so it vectorises).
#[inline]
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

/// Direct stride-1 conv of all images: `out [B, m, ho, wo] += w ⋆ img` (out holds the bias).
pub(super) fn conv_direct<T: WithDType>(g: &Geom, m: usize, img: &[T], w: &[T], out: &mut [T]) {
    let (kk, hw) = (g.kh * g.kw, g.image_len());
    out.par_chunks_mut(g.wo.max(1))
        .enumerate()
        .for_each(|(row, o)| {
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
        });
}

/// Direct stride-1 adjoint: `img [B, c, H, W] += wᵀ ⋆ src` (img holds the bias).
pub(super) fn adjoint_direct<T: WithDType>(g: &Geom, m: usize, src: &[T], w: &[T], img: &mut [T]) {
    let (kk, l) = (g.kh * g.kw, g.l());
    img.par_chunks_mut(g.w.max(1))
        .enumerate()
        .for_each(|(row, dst)| {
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
        });
}

/// Direct stride-1 weight gradient `[m, K]`: `Σ_b Σ_p src[b, co, p] · img[b, c, p + tap]`.
pub(super) fn filter_direct<T: WithDType>(g: &Geom, m: usize, src: &[T], img: &[T]) -> Vec<T> {
    let (kk, hw, l) = (g.kh * g.kw, g.image_len(), g.l());
    let mut out = vec![T::zero(); m * g.k()];
    out.par_chunks_mut(kk.max(1))
        .enumerate()
        .for_each(|(pair, taps)| {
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
        });
    out
}
