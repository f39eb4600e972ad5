//! The im2col path of the fused convolutions: im2col / im2row / col2im column builders
//! (rayon-parallel over channels, in cache-sized chunks of output rows) and the products on
//! candle's gemm, straight into the outputs (no copies, no full-batch column tensor).

use super::scratch::Scratch;
use super::Geom;
use crate::profile::{self, Counter};
use candle_core::WithDType;
use rayon::prelude::*;
use std::ops::Range;

/// Unfolds output rows `rows` of one `[H, W]` plane into `kh·kw` rows of `rows.len()·wo`
/// columns, row r at `dst[r·stride + off..]` (`stride` ≥ the row length).
fn im2col_plane<T: WithDType>(
    g: &Geom,
    src: &[T],
    rows: Range<usize>,
    dst: &mut [T],
    (stride, off): (usize, usize),
) {
    let lc = rows.len() * g.wo;
    for i in 0..g.kh {
        for j in 0..g.kw {
            let at = (i * g.kw + j) * stride + off;
            let row = &mut dst[at..at + lc];
            let (lo, hi) = g.valid_cols(j);
            for (out, oh) in row.chunks_mut(g.wo).zip(rows.clone()) {
                let Some(ih) = g.input_row(oh, i) else {
                    out.fill(T::zero());
                    continue;
                };
                let src_row = &src[ih * g.w..(ih + 1) * g.w];
                out[..lo].fill(T::zero());
                out[hi..].fill(T::zero());
                if lo < hi {
                    let first = lo * g.stride + j - g.padding;
                    if g.stride == 1 {
                        out[lo..hi].copy_from_slice(&src_row[first..first + hi - lo]);
                    } else if g.stride == 2 {
                        // Fixed-stride pairs vectorise (a shuffle); `step_by` did not.
                        let n = hi - lo;
                        let src = &src_row[first..];
                        let (pairs, last) = (src.len().min(2 * n) / 2, 2 * n > src.len());
                        for (o, p) in out[lo..lo + pairs].iter_mut().zip(src.chunks_exact(2)) {
                            *o = p[0];
                        }
                        if last {
                            out[lo + pairs] = src[2 * pairs];
                        }
                    } else {
                        for (o, v) in out[lo..hi]
                            .iter_mut()
                            .zip(src_row[first..].iter().step_by(g.stride))
                        {
                            *o = *v;
                        }
                    }
                }
            }
        }
    }
}

/// Adds `kh·kw` rows of `rows.len()·wo` columns (output rows `rows`; row r at
/// `src[r·stride + off..]`) onto one `[H, W]` plane.
fn col2im_plane<T: WithDType>(
    g: &Geom,
    src: &[T],
    rows: Range<usize>,
    dst: &mut [T],
    (stride, off): (usize, usize),
) {
    let lc = rows.len() * g.wo;
    for i in 0..g.kh {
        for j in 0..g.kw {
            let at = (i * g.kw + j) * stride + off;
            let row = &src[at..at + lc];
            let (lo, hi) = g.valid_cols(j);
            if lo >= hi {
                continue;
            }
            let first = lo * g.stride + j - g.padding;
            for (col_row, oh) in row.chunks(g.wo).zip(rows.clone()) {
                let Some(ih) = g.input_row(oh, i) else {
                    continue;
                };
                let dst_row = &mut dst[ih * g.w..(ih + 1) * g.w];
                let col = &col_row[lo..hi];
                if g.stride == 1 {
                    for (d, v) in dst_row[first..first + hi - lo].iter_mut().zip(col) {
                        *d += *v;
                    }
                } else if g.stride == 2 {
                    // Fixed-stride pairs vectorise; `step_by` did not.
                    let dst = &mut dst_row[first..];
                    let pairs = (dst.len() / 2).min(col.len());
                    for (p, v) in dst.chunks_exact_mut(2).zip(&col[..pairs]) {
                        p[0] += *v;
                    }
                    if pairs < col.len() {
                        dst[2 * pairs] += col[pairs];
                    }
                } else {
                    for (d, v) in dst_row[first..].iter_mut().step_by(g.stride).zip(col) {
                        *d += *v;
                    }
                }
            }
        }
    }
}

/// A strided read-only matrix view for gemm.
#[derive(Clone, Copy)]
pub(super) struct MatRef<'a, T> {
    pub(super) data: &'a [T],
    pub(super) rows: usize,
    pub(super) cols: usize,
    pub(super) rs: usize,
    pub(super) cs: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// A whole row-major `rows × cols` matrix.
    pub(super) fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// Columns `off..off + cols` of a row-major matrix whose rows are `rs` long.
    pub(super) fn sub(data: &'a [T], rows: usize, cols: usize, rs: usize, off: usize) -> Self {
        Self {
            data: &data[off..],
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    /// The transposed view.
    pub(super) fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    /// Whether every element the view addresses lies inside its slice.
    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst (m×n, rows dst_rs apart) = [dst +] lhs · rhs` with candle's gemm on rayon's pool.
pub(super) fn gemm_into<T: WithDType>(
    dst: &mut [T],
    dst_rs: usize,
    accumulate: bool,
    lhs: MatRef<T>,
    rhs: MatRef<T>,
) {
    gemm_strided(dst, (dst_rs, 1), accumulate, lhs, rhs)
}

/// As [`gemm_into`] with any destination strides `(rs, cs)`: gemm is 2–3× faster on this
/// project's shapes when a short dimension (few channels) is the contiguous one.
pub(super) fn gemm_strided<T: WithDType>(
    dst: &mut [T],
    (dst_rs, dst_cs): (usize, usize),
    accumulate: bool,
    lhs: MatRef<T>,
    rhs: MatRef<T>,
) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    let dst_fits = m == 0 || n == 0 || (m - 1) * dst_rs + (n - 1) * dst_cs < dst.len();
    assert!(
        rhs.rows == k && dst_fits && lhs.fits() && rhs.fits(),
        "gemm_into shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * dst_rs + j * dst_cs] = T::zero();
                }
            }
        }
        return;
    }
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above keep every index gemm forms for these strides inside the slices,
    // and dst is a distinct mutable borrow.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            if accumulate { T::one() } else { T::zero() },
            T::one(),
            false,
            false,
            false,
            par,
        )
    }
}

impl Geom {
    /// Output-row chunks whose columns stay cache-sized (about `chunk` elements).
    pub(super) fn row_chunks(&self) -> Vec<Range<usize>> {
        let per = if self.is_identity() {
            self.ho.max(1)
        } else {
            (self.policy.cols_chunk / (self.k() * self.wo).max(1)).clamp(1, self.ho.max(1))
        };
        (0..self.ho)
            .step_by(per)
            .map(|r| r..(r + per).min(self.ho))
            .collect()
    }

    /// The `[K, rows·wo]` columns of output rows `rows` of one image (the image itself if 1x1).
    pub(super) fn columns<'a, T: WithDType>(
        &self,
        img: &'a [T],
        rows: Range<usize>,
        buf: &'a mut [T],
    ) -> MatRef<'a, T> {
        let lc = rows.len() * self.wo;
        if self.is_identity() {
            return MatRef::sub(img, self.k(), lc, self.l(), rows.start * self.wo);
        }
        let start = std::time::Instant::now();
        let kk = self.kh * self.kw;
        let buf = &mut buf[..self.k() * lc];
        buf.par_chunks_mut((kk * lc).max(1))
            .zip(img.par_chunks(self.image_len().max(1)))
            .for_each(|(out, plane)| im2col_plane(self, plane, rows.clone(), out, (lc, 0)));
        profile::count(Counter::Im2col, start);
        MatRef::row_major(buf, self.k(), lc)
    }

    /// The batch's `[K, np]` columns (`np ≥ B·L`): image `b`'s in columns `b·L..(b+1)·L`,
    /// the padding columns after the last image zero (so that no stale value slows the
    /// product that reads them).
    pub(super) fn padded_columns<T: WithDType>(&self, img: &[T], np: usize) -> Scratch<T> {
        let start = std::time::Instant::now();
        let (kk, l) = (self.kh * self.kw, self.l());
        let bl = self.batch * l;
        let mut all = Scratch::new(self.k() * np);
        all.par_chunks_mut((kk * np).max(1))
            .enumerate()
            .for_each(|(ch, out)| {
                for b in 0..self.batch {
                    let at = (b * self.c + ch) * self.image_len();
                    let plane = &img[at..at + self.image_len()];
                    im2col_plane(self, plane, 0..self.ho, out, (np, b * l));
                }
                for row in out.chunks_mut(np) {
                    row[bl..].fill(T::zero());
                }
            });
        profile::count(Counter::Im2col, start);
        all
    }

    /// The batch's `[K, B·L]` columns, image `b`'s in columns `b·L..(b+1)·L`, each image
    /// written in place (no per-image buffer and copy).
    pub(super) fn batch_columns<T: WithDType>(&self, img: &[T]) -> Scratch<T> {
        self.padded_columns(img, self.batch * self.l())
    }

    /// Adds columns `b·L..(b+1)·L` of the batch's `[K, B·L]` columns onto image `b`.
    pub(super) fn fold_from<T: WithDType>(&self, all: &[T], b: usize, img_b: &mut [T]) {
        let start = std::time::Instant::now();
        let (kk, l) = (self.kh * self.kw, self.l());
        let bl = self.batch * l;
        img_b
            .par_chunks_mut(self.image_len().max(1))
            .zip(all[..self.k() * bl].par_chunks((kk * bl).max(1)))
            .for_each(|(plane, col)| col2im_plane(self, col, 0..self.ho, plane, (bl, b * l)));
        profile::count(Counter::Col2im, start);
    }

    /// Adds the `[K, rows·wo]` columns of output rows `rows` onto one image.
    pub(super) fn fold<T: WithDType>(&self, cols: &[T], rows: Range<usize>, img: &mut [T]) {
        let start = std::time::Instant::now();
        let lc = rows.len() * self.wo;
        img.par_chunks_mut(self.image_len().max(1))
            .zip(cols.par_chunks((self.kh * self.kw * lc).max(1)))
            .for_each(|(plane, col)| col2im_plane(self, col, rows.clone(), plane, (lc, 0)));
        profile::count(Counter::Col2im, start);
    }

    /// A column buffer for one row chunk of one image (empty for 1x1 convs, which read the
    /// image itself).
    pub(super) fn cols_buffer<T: WithDType>(&self) -> Scratch<T> {
        if self.is_identity() {
            Scratch(Vec::new())
        } else {
            let rows = self.row_chunks().first().map_or(0, |r| r.len());
            Scratch::new(self.k() * rows * self.wo)
        }
    }
}

/// `runs` runs of `len` elements, run r holding `bias[r % bias.len()]`, written once (a zeroed
/// allocation then a fill wrote every output twice) and in parallel (a serial fill of the
/// full-resolution outputs left the second core idle for 1–2 ms a layer).
pub(super) fn bias_filled<T: WithDType>(runs: usize, len: usize, bias: &[T]) -> Vec<T> {
    let n = runs * len;
    let mut out: Vec<T> = Vec::with_capacity(n);
    let value = |r: usize| {
        bias.get(r % bias.len().max(1))
            .copied()
            .unwrap_or(T::zero())
    };
    out.spare_capacity_mut()[..n]
        .par_chunks_mut(len.max(1))
        .enumerate()
        .for_each(|(r, run)| {
            let v = value(r);
            for x in run {
                x.write(v);
            }
        });
    // SAFETY: every one of the n elements was initialised just above (runs·len of them).
    unsafe { out.set_len(n) };
    out
}

/// The `[rows.len()·wo, K]` im2row columns of output rows `rows` of one image `[C, H, W]`: row
/// `p` holds pixel p's patch in the weight's `(c, i, j)` order.
pub(super) fn im2row<T: WithDType>(g: &Geom, img: &[T], rows: Range<usize>, dst: &mut [T]) {
    let start = std::time::Instant::now();
    // A fixed kernel width turns each patch row into a few register moves instead of a memcpy
    // call per 3–7 elements (which cost more than the copy).
    match g.kw {
        3 => im2row_kw::<T, 3>(g, img, rows, dst),
        5 => im2row_kw::<T, 5>(g, img, rows, dst),
        7 => im2row_kw::<T, 7>(g, img, rows, dst),
        _ => im2row_kw::<T, 0>(g, img, rows, dst),
    }
    profile::count(Counter::Im2col, start);
}

/// [`im2row`] for kernel width `KW` (0 = any width, read from `g`).
fn im2row_kw<T: WithDType, const KW: usize>(
    g: &Geom,
    img: &[T],
    rows: Range<usize>,
    dst: &mut [T],
) {
    let k = g.k();
    let kw = if KW == 0 { g.kw } else { KW };
    let plane_len = g.image_len();
    dst[..rows.len() * g.wo * k]
        .par_chunks_mut(k.max(1))
        .with_min_len(16)
        .enumerate()
        .for_each(|(p, d)| {
            let (oh, ow) = (rows.start + p / g.wo, p % g.wo);
            let x0 = (ow * g.stride) as isize - g.padding as isize;
            let interior = x0 >= 0 && x0 as usize + kw <= g.w;
            for c in 0..g.c {
                let plane = &img[c * plane_len..(c + 1) * plane_len];
                for i in 0..g.kh {
                    let seg = &mut d[(c * g.kh + i) * kw..(c * g.kh + i + 1) * kw];
                    let Some(ih) = g.input_row(oh, i) else {
                        seg.fill(T::zero());
                        continue;
                    };
                    let r = &plane[ih * g.w..(ih + 1) * g.w];
                    if interior {
                        let x0 = x0 as usize;
                        if KW > 0 {
                            let src: &[T; KW] = r[x0..x0 + KW].try_into().expect("KW elements");
                            let out: &mut [T; KW] = seg.try_into().expect("KW elements");
                            *out = *src;
                        } else {
                            seg.copy_from_slice(&r[x0..x0 + kw]);
                        }
                    } else {
                        for (j, v) in seg.iter_mut().enumerate() {
                            let x = x0 + j as isize;
                            *v = if x >= 0 && (x as usize) < g.w {
                                r[x as usize]
                            } else {
                                T::zero()
                            };
                        }
                    }
                }
            }
        });
}

/// `[B, m, L]` -> `[m, B·L]` (each channel's pixels of all images side by side), in parallel.
pub(super) fn batch_major<T: WithDType>(src: &[T], batch: usize, m: usize, l: usize) -> Scratch<T> {
    batch_major_padded(src, batch, m, l, batch * l)
}

/// [`batch_major`] with rows of `width ≥ B·L`, the padding after the last image zero.
pub(super) fn batch_major_padded<T: WithDType>(
    src: &[T],
    batch: usize,
    m: usize,
    l: usize,
    width: usize,
) -> Scratch<T> {
    let mut all = Scratch::<T>::new(m * width);
    all.par_chunks_mut(width.max(1))
        .enumerate()
        .for_each(|(co, row)| {
            let (images, padding) = row.split_at_mut(batch * l);
            for (b, seg) in images.chunks_mut(l.max(1)).enumerate() {
                seg.copy_from_slice(&src[(b * m + co) * l..(b * m + co + 1) * l]);
            }
            padding.fill(T::zero());
        });
    all
}

/// `out [m, K] (with strides) += Σ_b src_b · im2col(img_b)ᵀ`, one image and row chunk at a time.
pub(super) fn filter_per_image<T: WithDType>(
    g: &Geom,
    m: usize,
    src: &[T],
    img: &[T],
    (out_t, strides): (&mut [T], (usize, usize)),
    buf: &mut [T],
) {
    let l = g.l();
    let img_len = g.c * g.image_len();
    for (src_b, img_b) in src.chunks((m * l).max(1)).zip(img.chunks(img_len.max(1))) {
        for rows in g.row_chunks() {
            let (lc, off) = (rows.len() * g.wo, rows.start * g.wo);
            let cols = g.columns(img_b, rows, buf);
            gemm_strided(
                out_t,
                strides,
                true,
                MatRef::sub(src_b, m, lc, l, off),
                cols.t(),
            );
        }
    }
}
