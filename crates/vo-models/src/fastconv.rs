//! Fast CPU `conv2d` / `conv_transpose2d` with correct gradients (issue 8; CANDLE_NOTES.md "Cost").
//!
//! Each is one fused `CustomOp3` on (input, weight, bias) whose own backward calls the adjoint
//! kernels: a conv is, per image, `W · im2col(x)`; its input gradient is `col2im(Wᵀ · g)` (which
//! is also the transposed conv's forward) and its weight gradient `Σ_b g_b · im2col(x_b)ᵀ`.
//! im2col / col2im are hand-written and rayon-parallel over channels, built in cache-sized
//! chunks of output rows, and the products go straight to candle's gemm (no copies, no
//! full-batch column tensor, no autograd temporaries). Every H/W parity works at every stride,
//! unlike the stock stride-2 backward. f32 and f64 on CPU; other devices/dtypes are errors.
//!
//! Which layout each product uses was measured with gemm on this project's shapes: few output
//! channels multiply im2row columns into a channels-last tile, many multiply im2col columns
//! straight into the output; narrow weight gradients accumulate transposed; the deepest layers'
//! weight gradients run batch-wide; 1–4 channel stride-1 products (the disparity and mask heads)
//! skip gemm for direct shifted multiply-adds. ReLU can be fused into any of them
//! ([`conv2d_relu`], [`conv_transpose2d_relu`]).
//!
//! On x86-64 with AVX2 + FMA, f32 products of the high-resolution layers (at least 4 output
//! channels and 48-pixel rows; `direct_conv` and `direct_filter` hold the measured
//! thresholds) run in `directconv`'s register-blocked kernels instead of im2col + gemm.
//!
//! [`backward_capturing`] is `loss.backward()` with the weight and bias gradients of these ops
//! kept outside candle's gradient store (which zero-fills a tensor per variable and adds), and
//! merged into it at the end; the trainer uses it.

use crate::directconv;
use candle_core::backend::BackendStorage;
use candle_core::TensorId;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
    WithDType,
};
use rayon::prelude::*;
use std::collections::HashMap;
use std::ops::Range;

/// Geometry shared by im2col and col2im: image `[B, C, H, W]` <-> columns `[B, C·kh·kw, ho·wo]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geom {
    batch: usize,
    c: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    padding: usize,
    ho: usize,
    wo: usize,
    /// Target element count of one column chunk (tests shrink it to exercise chunking).
    chunk: usize,
}

impl Geom {
    fn image_len(&self) -> usize {
        self.h * self.w
    }

    fn image_shape(&self) -> Shape {
        Shape::from((self.batch, self.c, self.h, self.w))
    }

    /// Output columns `[lo, hi)` whose input column `ow·s + j − p` lies inside `[0, w)`.
    fn valid_cols(&self, j: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.padding);
        let lo = if p > j { (p - j).div_ceil(s) } else { 0 };
        let hi = if self.w + p > j {
            ((self.w + p - j - 1) / s + 1).min(self.wo)
        } else {
            0
        };
        (lo.min(hi), hi)
    }

    /// Input row of output row `oh` at kernel row `i`, if inside the image.
    fn input_row(&self, oh: usize, i: usize) -> Option<usize> {
        let r = oh * self.stride + i;
        (r >= self.padding && r - self.padding < self.h).then(|| r - self.padding)
    }
}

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

fn contiguous_slice<'a, T: WithDType>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a [T]> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("{op}: argument must be contiguous");
    };
    Ok(&storage.as_slice::<T>()?[start..end])
}

/// Columns are built in chunks of about this many elements (4 MiB of f32), so that im2col's
/// output is still in cache when gemm reads it.
const COLS_CHUNK: usize = 1 << 20;

#[cfg(test)]
thread_local! {
    /// Test override of [`COLS_CHUNK`].
    static TEST_CHUNK: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// The chunk size in force: [`COLS_CHUNK`], or a test's override.
fn cols_chunk() -> usize {
    #[cfg(test)]
    if let Some(c) = TEST_CHUNK.with(|c| c.get()) {
        return c;
    }
    COLS_CHUNK
}

/// Wall time spent inside the kernels since the last [`take_kernel_times`] (for `vo bench --profile`).
static KERNEL_NS: [std::sync::atomic::AtomicU64; 5] =
    [const { std::sync::atomic::AtomicU64::new(0) }; 5];

/// Seconds spent in the convolution kernels, by product (including their im2col / col2im).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct KernelTimes {
    /// `conv_like`: conv forward, deconv input gradient.
    pub conv_s: f64,
    /// `adjoint_like`: deconv forward, conv input gradient.
    pub adjoint_s: f64,
    /// `filter_like`: weight gradients.
    pub filter_s: f64,
    /// im2col inside the three (part of them).
    pub im2col_s: f64,
    /// col2im inside `adjoint_like` (part of it).
    pub col2im_s: f64,
}

/// The accumulated kernel times, resetting the counters.
pub fn take_kernel_times() -> KernelTimes {
    let t = |i: usize| KERNEL_NS[i].swap(0, std::sync::atomic::Ordering::Relaxed) as f64 * 1e-9;
    KernelTimes {
        conv_s: t(0),
        adjoint_s: t(1),
        filter_s: t(2),
        im2col_s: t(3),
        col2im_s: t(4),
    }
}

/// Adds the time since `start` to counter `i`.
fn count(i: usize, start: std::time::Instant) {
    KERNEL_NS[i].fetch_add(
        start.elapsed().as_nanos() as u64,
        std::sync::atomic::Ordering::Relaxed,
    );
}

/// Adds the time since `start` to product counter `i` and, when `VO_CONV_TRACE` is set, prints
/// the call's shape and time to stderr (for per-layer profiles of a whole training step).
fn done(i: usize, g: &Geom, m: usize, start: std::time::Instant) {
    count(i, start);
    static TRACE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if *TRACE.get_or_init(|| std::env::var_os("VO_CONV_TRACE").is_some()) {
        let kind = ["conv", "adjoint", "filter"][i];
        eprintln!(
            "conv-trace {kind} b={} c={} h={} w={} k={}x{} s={} p={} m={} ho={} wo={} ms={:.3}",
            g.batch,
            g.c,
            g.h,
            g.w,
            g.kh,
            g.kw,
            g.stride,
            g.padding,
            m,
            g.ho,
            g.wo,
            start.elapsed().as_secs_f64() * 1e3
        );
    }
}

/// A strided read-only matrix view for gemm.
#[derive(Clone, Copy)]
struct MatRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a, T> MatRef<'a, T> {
    fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// Columns `off..off + cols` of a row-major matrix whose rows are `rs` long.
    fn sub(data: &'a [T], rows: usize, cols: usize, rs: usize, off: usize) -> Self {
        Self {
            data: &data[off..],
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst (m×n, rows dst_rs apart) = [dst +] lhs · rhs` with candle's gemm on rayon's pool.
fn gemm_into<T: WithDType>(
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
fn gemm_strided<T: WithDType>(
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
    /// 1x1, stride 1, no padding: the columns are the image itself.
    fn is_identity(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.padding == 0
    }

    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }

    fn l(&self) -> usize {
        self.ho * self.wo
    }

    /// Output-row chunks whose columns stay cache-sized (about `chunk` elements).
    fn row_chunks(&self) -> Vec<Range<usize>> {
        let per = if self.is_identity() {
            self.ho.max(1)
        } else {
            (self.chunk / (self.k() * self.wo).max(1)).clamp(1, self.ho.max(1))
        };
        (0..self.ho)
            .step_by(per)
            .map(|r| r..(r + per).min(self.ho))
            .collect()
    }

    /// The `[K, rows·wo]` columns of output rows `rows` of one image (the image itself if 1x1).
    fn columns<'a, T: WithDType>(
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
        count(3, start);
        MatRef::row_major(buf, self.k(), lc)
    }

    /// The batch's `[K, B·L]` columns, image `b`'s in columns `b·L..(b+1)·L`, each image
    /// written in place (no per-image buffer and copy).
    fn batch_columns<T: WithDType>(&self, img: &[T]) -> Scratch<T> {
        let start = std::time::Instant::now();
        let (kk, l) = (self.kh * self.kw, self.l());
        let bl = self.batch * l;
        let mut all = Scratch::new(self.k() * bl);
        for (b, img_b) in img.chunks((self.c * self.image_len()).max(1)).enumerate() {
            all.par_chunks_mut((kk * bl).max(1))
                .zip(img_b.par_chunks(self.image_len().max(1)))
                .for_each(|(out, plane)| im2col_plane(self, plane, 0..self.ho, out, (bl, b * l)));
        }
        count(3, start);
        all
    }

    /// Adds columns `b·L..(b+1)·L` of the batch's `[K, B·L]` columns onto image `b`.
    fn fold_from<T: WithDType>(&self, all: &[T], b: usize, img_b: &mut [T]) {
        let start = std::time::Instant::now();
        let (kk, l) = (self.kh * self.kw, self.l());
        let bl = self.batch * l;
        img_b
            .par_chunks_mut(self.image_len().max(1))
            .zip(all[..self.k() * bl].par_chunks((kk * bl).max(1)))
            .for_each(|(plane, col)| col2im_plane(self, col, 0..self.ho, plane, (bl, b * l)));
        count(4, start);
    }

    /// Adds the `[K, rows·wo]` columns of output rows `rows` onto one image.
    fn fold<T: WithDType>(&self, cols: &[T], rows: Range<usize>, img: &mut [T]) {
        let start = std::time::Instant::now();
        let lc = rows.len() * self.wo;
        img.par_chunks_mut(self.image_len().max(1))
            .zip(cols.par_chunks((self.kh * self.kw * lc).max(1)))
            .for_each(|(plane, col)| col2im_plane(self, col, rows.clone(), plane, (lc, 0)));
        count(4, start);
    }

    fn cols_buffer<T: WithDType>(&self) -> Scratch<T> {
        if self.is_identity() {
            Scratch(Vec::new())
        } else {
            let rows = self.row_chunks().first().map_or(0, |r| r.len());
            Scratch::new(self.k() * rows * self.wo)
        }
    }
}

/// Recycled work buffers (columns, product outputs) that every use overwrites in full: a fresh
/// zeroed allocation per layer wrote each 4–15 MiB column buffer twice.
static SCRATCH: std::sync::Mutex<Vec<Box<dyn std::any::Any + Send>>> =
    std::sync::Mutex::new(Vec::new());

/// Buffers kept for reuse at most.
const SCRATCH_KEEP: usize = 8;

/// A work buffer of `n` elements with unspecified (stale) contents; back to the pool on drop.
struct Scratch<T: WithDType>(Vec<T>);

impl<T: WithDType> Scratch<T> {
    fn new(n: usize) -> Self {
        let reused = {
            let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
            let best = (0..pool.len())
                .filter_map(|i| pool[i].downcast_ref::<Vec<T>>().map(|v| (i, v.capacity())))
                .filter(|&(_, cap)| cap >= n)
                .min_by_key(|&(_, cap)| cap)
                .map(|(i, _)| i);
            best.and_then(|i| pool.swap_remove(i).downcast::<Vec<T>>().ok())
        };
        let mut v = reused.map_or_else(|| Vec::with_capacity(n), |b| *b);
        // Shrinking writes nothing; only elements past the old length are initialised.
        if v.len() >= n {
            v.truncate(n);
        } else {
            v.resize(n, T::zero());
        }
        Scratch(v)
    }
}

impl<T: WithDType> std::ops::Deref for Scratch<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.0
    }
}

impl<T: WithDType> std::ops::DerefMut for Scratch<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.0
    }
}

impl<T: WithDType> Drop for Scratch<T> {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.0);
        if v.capacity() == 0 {
            return;
        }
        let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
        pool.push(Box::new(v));
        if pool.len() > SCRATCH_KEEP {
            // Drop the smallest: the large column buffers are the ones worth keeping.
            let cap = |b: &Box<dyn std::any::Any + Send>| {
                b.downcast_ref::<Vec<T>>().map_or(0, |v| v.capacity())
            };
            if let Some(i) = (0..pool.len()).min_by_key(|&i| cap(&pool[i])) {
                pool.swap_remove(i);
            }
        }
    }
}

/// `runs` runs of `len` elements, run r holding `bias[r % bias.len()]`, written once (a zeroed
/// allocation then a fill wrote every output twice) and in parallel (a serial fill of the
/// full-resolution outputs left the second core idle for 1–2 ms a layer).
fn bias_filled<T: WithDType>(runs: usize, len: usize, bias: &[T]) -> Vec<T> {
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

/// Output channels up to which a conv multiplies im2row columns (`[L, K]`, one patch per row)
/// into a channels-last tile: gemm runs 1.3–3× faster that way for few output channels, and
/// slower for many.
const SMALL_M: usize = 64;

#[cfg(test)]
thread_local! {
    /// Test override of [`SMALL_M`] (to run both product layouts on the same shapes).
    static TEST_SMALL_M: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// The [`SMALL_M`] in force.
fn small_m() -> usize {
    #[cfg(test)]
    if let Some(v) = TEST_SMALL_M.with(|c| c.get()) {
        return v;
    }
    SMALL_M
}

/// The `[rows.len()·wo, K]` im2row columns of output rows `rows` of one image `[C, H, W]`: row
/// `p` holds pixel p's patch in the weight's `(c, i, j)` order.
fn im2row<T: WithDType>(g: &Geom, img: &[T], rows: Range<usize>, dst: &mut [T]) {
    let start = std::time::Instant::now();
    // A fixed kernel width turns each patch row into a few register moves instead of a memcpy
    // call per 3–7 elements (which cost more than the copy).
    match g.kw {
        3 => im2row_kw::<T, 3>(g, img, rows, dst),
        5 => im2row_kw::<T, 5>(g, img, rows, dst),
        7 => im2row_kw::<T, 7>(g, img, rows, dst),
        _ => im2row_kw::<T, 0>(g, img, rows, dst),
    }
    count(3, start);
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

/// Output channels up to which a stride-1 product runs as direct shifted multiply-adds instead
/// of gemm: the 1- and 2-channel disparity and mask heads ran at 2–4 GFLOP/s through gemm (a
/// matrix–vector product in disguise) and cost more than the 512-channel layers.
const TINY_M: usize = 4;

/// Whether the direct kernels take this product.
fn tiny(g: &Geom, m: usize) -> bool {
    m <= tiny_m() && g.stride == 1 && !g.is_identity()
}

#[cfg(test)]
thread_local! {
    /// Test override of [`TINY_M`].
    static TEST_TINY_M: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// The [`TINY_M`] in force.
fn tiny_m() -> usize {
    #[cfg(test)]
    if let Some(v) = TEST_TINY_M.with(|c| c.get()) {
        return v;
    }
    TINY_M
}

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
fn conv_direct<T: WithDType>(g: &Geom, m: usize, img: &[T], w: &[T], out: &mut [T]) {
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
fn adjoint_direct<T: WithDType>(g: &Geom, m: usize, src: &[T], w: &[T], img: &mut [T]) {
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
fn filter_direct<T: WithDType>(g: &Geom, m: usize, src: &[T], img: &[T]) -> Vec<T> {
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

/// Output channels from which a conv (or a stride-1 conv's input gradient) runs in
/// [`directconv`] rather than im2col + gemm: its 6-channel tiles waste most of their work on
/// the 1–2 channel heads.
const DIRECT_MIN_C: usize = 4;

/// Output width from which the direct kernels are used: measured 1.5–3× faster than
/// im2col + gemm from 52 pixels up (the few-channel, high-resolution layers, where gemm's
/// columns are 9–49× the image), and up to 3× slower at 7–26 pixels, where 16-pixel tiles
/// are mostly padding and gemm's deep products run well.
const DIRECT_MIN_WO: usize = 48;

#[cfg(test)]
thread_local! {
    /// Test override of the direct-kernel policy: `Some(true)` takes every eligible product.
    static TEST_DIRECT: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Whether a product with `m` output channels over `g` (as a conv) runs in [`directconv`].
fn direct_conv(g: &Geom, m: usize, adjoint: bool) -> bool {
    let eligible = directconv::available() && g.stride <= 2;
    #[cfg(test)]
    if let Some(v) = TEST_DIRECT.with(|c| c.get()) {
        return eligible && v;
    }
    // Stride-2 adjoints (a transposed conv's forward, a strided conv's input gradient) win
    // 1.3–2.2× at 416-pixel rows and 1.0–2× at 208, and are even to 0.7× at 104 and below,
    // where gemm's deep products run well.
    // With 16-channel blocks of outputs the channel-vector kernel is even to 1.3× gemm from
    // 104-pixel rows (and 0.7–0.9× at 52).
    let s2_min_w = if g.c.is_multiple_of(16) {
        DIRECT_S2_WIDE_ADJOINT_MIN_W
    } else {
        DIRECT_S2_ADJOINT_MIN_W
    };
    if adjoint && g.stride == 2 && g.w < s2_min_w {
        return false;
    }
    let (out_c, out_w) = if adjoint { (g.c, g.w) } else { (m, g.wo) };
    eligible && out_c >= DIRECT_MIN_C && out_w >= DIRECT_MIN_WO && !g.is_identity()
}

/// Image width from which a stride-2 adjoint runs in [`directconv`].
const DIRECT_S2_ADJOINT_MIN_W: usize = 200;
/// [`DIRECT_S2_ADJOINT_MIN_W`] for adjoints onto whole 16-channel blocks.
const DIRECT_S2_WIDE_ADJOINT_MIN_W: usize = 100;

/// Whether the weight gradient of conv `g` with `m` output channels runs in [`directconv`].
fn direct_filter(g: &Geom, m: usize) -> bool {
    let eligible = directconv::available() && g.stride <= 2;
    #[cfg(test)]
    if let Some(v) = TEST_DIRECT.with(|c| c.get()) {
        return eligible && v;
    }
    eligible && m >= DIRECT_MIN_C && g.wo >= DIRECT_FILTER_MIN_WO && !g.is_identity()
}

/// Output width from which weight gradients run in [`directconv`]: 1.2–1.8× gemm at 208–416
/// pixels, 1.0–1.6× at 104, even to 0.5× below (where gemm's inner dimension is long and the
/// direct tiles' per-tap reductions are short).
const DIRECT_FILTER_MIN_WO: usize = 100;

/// The [`directconv`] shape of conv `g` with `m` output channels.
fn direct_shape(g: &Geom, m: usize) -> directconv::Shape {
    directconv::Shape {
        batch: g.batch,
        c: g.c,
        h: g.h,
        w: g.w,
        kh: g.kh,
        kw: g.kw,
        stride: g.stride,
        padding: g.padding,
        m,
        ho: g.ho,
        wo: g.wo,
    }
}

/// `v` as f32, if `T` is f32.
fn as_f32<T: WithDType>(v: &[T]) -> Option<&[f32]> {
    // SAFETY: T is f32 when its dtype is F32, so the cast is the identity.
    (T::DTYPE == DType::F32)
        .then(|| unsafe { std::slice::from_raw_parts(v.as_ptr().cast(), v.len()) })
}

/// A buffer the f32 kernels filled, as `Vec<T>`; only called where `T` is f32 (the kernels'
/// inputs came through [`as_f32`]).
fn from_f32_vec<T: WithDType>(v: Vec<f32>) -> Vec<T> {
    assert_eq!(T::DTYPE, DType::F32, "f32 kernel output for another dtype");
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: T is f32 (checked above), so the allocation's layout is the same.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<T>(), v.len(), v.capacity()) }
}

/// `v` as mutable f32, if `T` is f32.
fn as_f32_mut<T: WithDType>(v: &mut [T]) -> Option<&mut [f32]> {
    // SAFETY: as in `as_f32`.
    (T::DTYPE == DType::F32)
        .then(|| unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast(), v.len()) })
}

/// Per image: `out_b [m, L] = w [m, K] · im2col(img_b) + bias` (a conv; a deconv's input grad).
fn conv_like<T: WithDType>(g: &Geom, m: usize, img: &[T], w: &[T], bias: &[T]) -> Vec<T> {
    let start = std::time::Instant::now();
    let (k, l) = (g.k(), g.l());
    if direct_conv(g, m, false) {
        if let (Some(img), Some(w), Some(b)) = (as_f32(img), as_f32(w), as_f32(bias)) {
            // The channel-vector kernel stores the output once: no bias pre-fill, no read-back.
            if let Some(out) = directconv::conv_fresh(&direct_shape(g, m), img, w, b) {
                done(0, g, m, start);
                return from_f32_vec(out);
            }
        }
    }
    let mut out = bias_filled(g.batch * m, l, bias);
    if direct_conv(g, m, false) {
        if let (Some(img), Some(w), Some(o)) = (as_f32(img), as_f32(w), as_f32_mut(&mut out)) {
            directconv::conv(&direct_shape(g, m), img, w, o);
            done(0, g, m, start);
            return out;
        }
    }
    if tiny(g, m) {
        conv_direct(g, m, img, w, &mut out);
        done(0, g, m, start);
        return out;
    }
    let img_len = g.c * g.image_len();
    let small = m <= small_m() && !g.is_identity();
    if !small && batch_wide(g) {
        // One product over the whole batch (B·L columns) instead of B thin ones.
        let bl = g.batch * l;
        let cols_all = g.batch_columns(img);
        let mut out_all = Scratch::<T>::new(m * bl);
        gemm_into(
            &mut out_all,
            bl,
            false,
            MatRef::row_major(w, m, k),
            MatRef::row_major(&cols_all, k, bl),
        );
        out.par_chunks_mut(l.max(1))
            .enumerate()
            .for_each(|(r, row)| {
                let (b, co) = (r / m, r % m);
                for (o, v) in row.iter_mut().zip(&out_all[co * bl + b * l..]) {
                    *o += *v;
                }
            });
        done(0, g, m, start);
        return out;
    }
    let mut buf = g.cols_buffer::<T>();
    let mut tile = if small {
        Scratch::new(m * buf.len() / k.max(1))
    } else {
        Scratch(Vec::new())
    };
    for (out_b, img_b) in out
        .chunks_mut((m * l).max(1))
        .zip(img.chunks(img_len.max(1)))
    {
        for rows in g.row_chunks() {
            let off = rows.start * g.wo;
            if small {
                let lc = rows.len() * g.wo;
                im2row(g, img_b, rows, &mut buf);
                let cols = MatRef {
                    data: &buf[..lc * k],
                    rows: k,
                    cols: lc,
                    rs: 1,
                    cs: k,
                };
                let tile = &mut tile[..lc * m];
                gemm_strided(tile, (1, m), false, MatRef::row_major(w, m, k), cols);
                let tile = &*tile;
                out_b.par_chunks_mut(l).enumerate().for_each(|(co, row)| {
                    for (p, o) in row[off..off + lc].iter_mut().enumerate() {
                        *o += tile[p * m + co];
                    }
                });
            } else {
                let cols = g.columns(img_b, rows, &mut buf);
                gemm_into(&mut out_b[off..], l, true, MatRef::row_major(w, m, k), cols);
            }
        }
    }
    done(0, g, m, start);
    out
}

/// Per image: `img_b = col2im(wᵀ [K, m] · src_b [m, L]) + bias` (a deconv; a conv's input grad).
fn adjoint_like<T: WithDType>(g: &Geom, m: usize, src: &[T], w: &[T], bias: &[T]) -> Vec<T> {
    let start = std::time::Instant::now();
    let (k, l) = (g.k(), g.l());
    let img_len = g.c * g.image_len();
    if direct_conv(g, m, true) {
        if let (Some(src), Some(w), Some(b)) = (as_f32(src), as_f32(w), as_f32(bias)) {
            if let Some(out) = directconv::adjoint_fresh(&direct_shape(g, m), src, w, b) {
                done(1, g, m, start);
                return from_f32_vec(out);
            }
        }
    }
    let mut out = bias_filled(g.batch * g.c, g.image_len(), bias);
    if direct_conv(g, m, true) {
        if let (Some(src), Some(w), Some(o)) = (as_f32(src), as_f32(w), as_f32_mut(&mut out)) {
            directconv::adjoint(&direct_shape(g, m), src, w, o);
            done(1, g, m, start);
            return out;
        }
    }
    if tiny(g, m) {
        adjoint_direct(g, m, src, w, &mut out);
        done(1, g, m, start);
        return out;
    }
    let wt = MatRef::row_major(w, m, k).t();
    if batch_wide(g) {
        let bl = g.batch * l;
        let src_all = batch_major(src, g.batch, m, l);
        let mut cols_all = Scratch::<T>::new(k * bl);
        gemm_into(
            &mut cols_all,
            bl,
            false,
            wt,
            MatRef::row_major(&src_all, m, bl),
        );
        for (b, img_b) in out.chunks_mut(img_len).enumerate() {
            g.fold_from(&cols_all, b, img_b);
        }
        done(1, g, m, start);
        return out;
    }
    let mut buf = g.cols_buffer::<T>();
    for (img_b, src_b) in out
        .chunks_mut(img_len.max(1))
        .zip(src.chunks((m * l).max(1)))
    {
        if g.is_identity() {
            gemm_into(img_b, l, true, wt, MatRef::row_major(src_b, m, l));
            continue;
        }
        for rows in g.row_chunks() {
            let lc = rows.len() * g.wo;
            let src_c = MatRef::sub(src_b, m, lc, l, rows.start * g.wo);
            gemm_into(&mut buf[..k * lc], lc, false, wt, src_c);
            g.fold(&buf[..k * lc], rows, img_b);
        }
    }
    done(1, g, m, start);
    out
}

/// `Σ_b src_b [m, L] · im2col(img_b)ᵀ [L, K]`: the weight gradient of both conv kinds.
fn filter_like<T: WithDType>(g: &Geom, m: usize, src: &[T], img: &[T]) -> Vec<T> {
    let start = std::time::Instant::now();
    if direct_filter(g, m) {
        if let (Some(src), Some(img)) = (as_f32(src), as_f32(img)) {
            let dw = directconv::filter(&direct_shape(g, m), src, img);
            let mut out = vec![T::zero(); dw.len()];
            if let Some(o) = as_f32_mut(&mut out) {
                o.copy_from_slice(&dw);
            }
            done(2, g, m, start);
            return out;
        }
    }
    if tiny(g, m) {
        let out = filter_direct(g, m, src, img);
        done(2, g, m, start);
        return out;
    }
    let (k, l) = (g.k(), g.l());
    // Few channels: accumulated transposed ([K, m], channels contiguous), 1.1–4× faster in
    // gemm; many: straight into [m, K], where gemm gains little and the transpose would cost
    // a pass over millions of weights.
    let transposed = m <= small_m();
    let strides = if transposed { (1, m) } else { (k, 1) };
    let mut out_t = vec![T::zero(); m * k];
    if batch_wide(g) {
        // The deepest layers have 4–52 output pixels per image: one product over the whole
        // batch (inner dimension B·L) instead of B products with an inner dimension of L.
        let bl = g.batch * l;
        let cols_all = g.batch_columns(img);
        let src_all = batch_major(src, g.batch, m, l);
        gemm_strided(
            &mut out_t,
            strides,
            false,
            MatRef::row_major(&src_all, m, bl),
            MatRef::row_major(&cols_all, k, bl).t(),
        );
    } else {
        filter_per_image(g, m, src, img, (&mut out_t, strides), &mut g.cols_buffer());
    }
    if !transposed {
        done(2, g, m, start);
        return out_t;
    }
    let mut out = vec![T::zero(); m * k];
    out.par_chunks_mut(k.max(1))
        .enumerate()
        .for_each(|(co, row)| {
            for (kk, v) in row.iter_mut().enumerate() {
                *v = out_t[kk * m + co];
            }
        });
    done(2, g, m, start);
    out
}

/// `[B, m, L]` -> `[m, B·L]` (each channel's pixels of all images side by side), in parallel.
fn batch_major<T: WithDType>(src: &[T], batch: usize, m: usize, l: usize) -> Scratch<T> {
    let mut all = Scratch::<T>::new(m * batch * l);
    all.par_chunks_mut((batch * l).max(1))
        .enumerate()
        .for_each(|(co, row)| {
            for (b, seg) in row.chunks_mut(l.max(1)).enumerate() {
                seg.copy_from_slice(&src[(b * m + co) * l..(b * m + co + 1) * l]);
            }
        });
    all
}

/// Output pixels per image below which a product runs over the whole batch at once.
const BATCHED_L: usize = 256;

/// Whether a product runs batch-wide: several images, each with few output pixels (the deepest
/// layers have 4–52) whose columns fit one chunk. B thin products with an inner or outer
/// dimension of L ran at 3–20 GFLOP/s there.
fn batch_wide(g: &Geom) -> bool {
    g.batch > 1 && g.l() < BATCHED_L && !g.is_identity() && g.row_chunks().len() == 1
}

/// `out [m, K] (with strides) += Σ_b src_b · im2col(img_b)ᵀ`, one image and row chunk at a time.
fn filter_per_image<T: WithDType>(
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

/// Sum of `[B, C, N]` over B and N: the bias gradient.
fn channel_sum<T: WithDType>(batch: usize, c: usize, src: &[T]) -> Vec<T> {
    let n = src.len().checked_div(batch * c).unwrap_or(0);
    (0..c)
        .into_par_iter()
        .map(|ci| {
            let mut acc = T::zero();
            for b in 0..batch {
                for &v in &src[(b * c + ci) * n..(b * c + ci + 1) * n] {
                    acc += v;
                }
            }
            acc
        })
        .collect()
}

/// Which of the two adjoint products an op computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// `[B, c, H, W]` image -> `[B, m, ho, wo]` (conv2d forward).
    Conv,
    /// `[B, m, ho, wo]` -> `[B, c, H, W]` image (conv_transpose2d forward).
    Adjoint,
}

macro_rules! dispatch {
    ($op:expr, $storage:expr, |$t:ident| $body:expr) => {
        match $storage {
            CpuStorage::F32(_) => {
                type $t = f32;
                $body
            }
            CpuStorage::F64(_) => {
                type $t = f64;
                $body
            }
            other => bail!("{}: unsupported dtype {:?}", $op, other.dtype()),
        }
    };
}

/// `(input, weight [m, K], bias)` -> output of `kind`, differentiable in all three.
struct FusedConv {
    g: Geom,
    m: usize,
    kind: Kind,
    /// Applies ReLU to the output (and masks the incoming gradient by `output > 0`), which
    /// saves the activation's own pass, its three-op autograd and a gradient buffer.
    relu: bool,
}

/// `grad ⊙ (res > 0)`: the gradient through a fused ReLU (not differentiable).
struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "fastconv-relu-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            bail!(
                "{}: shapes {:?} and {:?}",
                self.name(),
                l1.shape(),
                l2.shape()
            );
        }
        let out = dispatch!(self.name(), s1, |T| {
            let g = contiguous_slice::<T>(s1, l1, self.name())?;
            let r = contiguous_slice::<T>(s2, l2, self.name())?;
            let out = relu_mask(g, r);
            T::to_cpu_storage_owned(out)
        });
        Ok((out, l1.shape().clone()))
    }
}

/// `g` where `r > 0`, else 0.
fn relu_mask<T: WithDType>(g: &[T], r: &[T]) -> Vec<T> {
    g.par_iter()
        .zip(r.par_iter())
        .with_min_len(1 << 14)
        .map(|(&g, &r)| if r > T::zero() { g } else { T::zero() })
        .collect()
}

/// ReLU in place.
fn relu_in_place<T: WithDType>(v: &mut [T]) {
    v.par_chunks_mut(1 << 14).for_each(|c| {
        for x in c {
            if *x <= T::zero() {
                *x = T::zero();
            }
        }
    });
}

/// The weight gradient `(src [B, m, L], img [B, c, H, W])` -> `[m, K]` (not differentiable).
struct FilterGrad {
    g: Geom,
    m: usize,
}

/// The bias gradient `[B, C, …]` -> `[C]` (not differentiable).
struct ChannelSum;

impl FusedConv {
    fn in_shape(&self) -> Shape {
        match self.kind {
            Kind::Conv => self.g.image_shape(),
            Kind::Adjoint => Shape::from((self.g.batch, self.m, self.g.ho, self.g.wo)),
        }
    }

    fn out_shape(&self) -> Shape {
        match self.kind {
            Kind::Conv => Shape::from((self.g.batch, self.m, self.g.ho, self.g.wo)),
            Kind::Adjoint => self.g.image_shape(),
        }
    }
}

impl CustomOp3 for FusedConv {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Conv => "fastconv-conv2d",
            Kind::Adjoint => "fastconv-conv-transpose2d",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, m) = (&self.g, self.m);
        let bias_len = match self.kind {
            Kind::Conv => m,
            Kind::Adjoint => g.c,
        };
        if l1.shape() != &self.in_shape()
            || l2.shape().elem_count() != m * g.k()
            || l2.shape().dims().first() != Some(&m)
            || l3.shape().dims() != [bias_len]
        {
            bail!(
                "{}: argument shapes {:?} {:?} {:?} do not match {self:?}",
                self.name(),
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let out = dispatch!(self.name(), s1, |T| {
            let x = contiguous_slice::<T>(s1, l1, self.name())?;
            let w = contiguous_slice::<T>(s2, l2, self.name())?;
            let b = contiguous_slice::<T>(s3, l3, self.name())?;
            let mut out = match self.kind {
                Kind::Conv => conv_like(g, m, x, w, b),
                Kind::Adjoint => adjoint_like(g, m, x, w, b),
            };
            if self.relu {
                relu_in_place(&mut out);
            }
            T::to_cpu_storage_owned(out)
        });
        Ok((out, self.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = if self.relu {
            grad.contiguous()?
                .apply_op2_no_bwd(&res.contiguous()?, &ReluMask)?
        } else {
            grad.contiguous()?
        };
        let other = match self.kind {
            Kind::Conv => Kind::Adjoint,
            Kind::Adjoint => Kind::Conv,
        };
        // Leaves that are not variables (the input image, an absent bias) need no gradient.
        let gx = if x.track_op() {
            let zeros = Tensor::zeros(x.dims()[1], x.dtype(), x.device())?;
            let op = FusedConv {
                g: self.g,
                m: self.m,
                kind: other,
                relu: false,
            };
            Some(grad.apply_op3_no_bwd(w, &zeros, &op)?)
        } else {
            None
        };
        let gw = if w.track_op() {
            let op = FilterGrad {
                g: self.g,
                m: self.m,
            };
            let gw = match self.kind {
                Kind::Conv => grad.apply_op2_no_bwd(x, &op)?,
                Kind::Adjoint => x.contiguous()?.apply_op2_no_bwd(&grad, &op)?,
            };
            stash_param_grad(w, gw.reshape(w.shape())?)?
        } else {
            None
        };
        let gb = if bias.track_op() {
            stash_param_grad(bias, grad.apply_op1_no_bwd(&ChannelSum)?)?
        } else {
            None
        };
        Ok((gx, gw, gb))
    }
}

impl std::fmt::Debug for FusedConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:?} m={} relu={} {:?}",
            self.kind, self.m, self.relu, self.g
        )
    }
}

impl CustomOp2 for FilterGrad {
    fn name(&self) -> &'static str {
        "fastconv-filter-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, m) = (&self.g, self.m);
        if l1.shape().elem_count() != g.batch * m * g.l() || l2.shape() != &g.image_shape() {
            bail!(
                "{}: argument shapes {:?} {:?} do not match",
                self.name(),
                l1.shape(),
                l2.shape()
            );
        }
        let out = dispatch!(self.name(), s1, |T| {
            let src = contiguous_slice::<T>(s1, l1, self.name())?;
            let img = contiguous_slice::<T>(s2, l2, self.name())?;
            T::to_cpu_storage_owned(filter_like(g, m, src, img))
        });
        Ok((out, Shape::from((m, g.k()))))
    }
}

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "fastconv-channel-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = layout.shape().dims();
        if dims.len() < 2 {
            bail!("{}: need at least 2 dimensions, got {dims:?}", self.name());
        }
        let (batch, c) = (dims[0], dims[1]);
        let out = dispatch!(self.name(), storage, |T| {
            let src = contiguous_slice::<T>(storage, layout, self.name())?;
            T::to_cpu_storage_owned(channel_sum(batch, c, src))
        });
        Ok((out, Shape::from(c)))
    }
}

thread_local! {
    /// While [`backward_capturing`] runs: the gradients of the weights and biases (variables)
    /// of every fused convolution, by variable, summed in place.
    static PARAM_GRADS: std::cell::RefCell<Option<HashMap<TensorId, (Tensor, Tensor)>>> =
        const { std::cell::RefCell::new(None) };
}

/// Keeps `grad` for `param` in [`PARAM_GRADS`] when capturing and `param` is a variable (and
/// returns `None`, so candle neither zero-fills nor adds a gradient for it); else `Some(grad)`.
fn stash_param_grad(param: &Tensor, grad: Tensor) -> Result<Option<Tensor>> {
    PARAM_GRADS.with(|cell| {
        let mut store = cell.borrow_mut();
        let Some(store) = store.as_mut().filter(|_| param.is_variable()) else {
            return Ok(Some(grad));
        };
        match store.entry(param.id()) {
            std::collections::hash_map::Entry::Occupied(mut e) => {
                // A weight used more than once (the pose net runs once per re-estimation step).
                let sum = e.get().1.add(&grad)?;
                e.get_mut().1 = sum;
            }
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert((param.clone(), grad));
            }
        }
        Ok(None)
    })
}

/// Ends a capture even when the backward pass fails.
struct CaptureGuard;

impl Drop for CaptureGuard {
    fn drop(&mut self) {
        PARAM_GRADS.with(|cell| cell.borrow_mut().take());
    }
}

/// `loss.backward()`, with the fused convolutions' weight and bias gradients summed outside
/// candle's gradient store and merged into it at the end.
///
/// candle's backward pass puts every gradient onto a freshly zeroed tensor of its variable's
/// shape and adds (a memset and an add pass over 35 M weights in a `paper` step); here the gradient
/// each kernel returns is kept as it is, and only a variable used more than once is added.
/// The result is the same store (same values) as `loss.backward()`.
pub fn backward_capturing(loss: &Tensor) -> Result<candle_core::backprop::GradStore> {
    PARAM_GRADS.with(|cell| {
        if cell.borrow().is_some() {
            bail!("fastconv::backward_capturing is already running on this thread");
        }
        *cell.borrow_mut() = Some(HashMap::new());
        Ok(())
    })?;
    let guard = CaptureGuard;
    let mut grads = loss.backward()?;
    let captured = PARAM_GRADS
        .with(|cell| cell.borrow_mut().take())
        .unwrap_or_default();
    drop(guard);
    for (param, grad) in captured.into_values() {
        // The same variable may also feed ops other than the fused convolutions.
        let grad = match grads.get(&param) {
            Some(other) => other.add(&grad)?,
            None => grad,
        };
        grads.insert(&param, grad);
    }
    Ok(grads)
}

/// Checks that every tensor is a CPU f32/f64 tensor of one dtype (the stock op is the fallback).
fn check_device_dtype(op: &str, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<()> {
    for (name, t) in [("input", Some(x)), ("weight", Some(weight)), ("bias", bias)] {
        let Some(t) = t else { continue };
        if !t.device().is_cpu() {
            bail!(
                "{op}: {name} is on {:?}; the fast path is CPU only, use the stock op",
                t.device()
            );
        }
        if !matches!(t.dtype(), DType::F32 | DType::F64) {
            bail!(
                "{op}: {name} has dtype {:?}; the fast path supports f32 and f64 only",
                t.dtype()
            );
        }
        if t.dtype() != x.dtype() {
            bail!(
                "{op}: {name} has dtype {:?} but the input is {:?}",
                t.dtype(),
                x.dtype()
            );
        }
    }
    Ok(())
}

fn dims4(op: &str, name: &str, t: &Tensor) -> Result<(usize, usize, usize, usize)> {
    match t.dims() {
        &[a, b, c, d] => Ok((a, b, c, d)),
        dims => bail!("{op}: {name} must have 4 dimensions, got shape {dims:?}"),
    }
}

/// The bias as a contiguous `[channels]` tensor; zeros (not a variable, so no gradient) if absent.
fn bias_or_zeros(op: &str, bias: Option<&Tensor>, channels: usize, x: &Tensor) -> Result<Tensor> {
    match bias {
        None => Tensor::zeros(channels, x.dtype(), x.device()),
        Some(b) if b.dims() == [channels] => b.contiguous(),
        Some(b) => bail!(
            "{op}: bias must have shape [{channels}], got {:?}",
            b.dims()
        ),
    }
}

/// 2-D convolution, `x [B,Cin,H,W]` * `weight [Cout,Cin,kh,kw]` (+ `bias [Cout]`), as candle's `conv2d`.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv2d_act(x, weight, bias, stride, padding, false)
}

/// `relu(conv2d(…))` as one op (the ReLU and its gradient fused into the kernel).
pub fn conv2d_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv2d_act(x, weight, bias, stride, padding, true)
}

fn conv2d_act(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    const OP: &str = "fastconv conv2d";
    check_device_dtype(OP, x, weight, bias)?;
    let (batch, cin, h, w) = dims4(OP, "input", x)?;
    let (cout, wcin, kh, kw) = dims4(OP, "weight", weight)?;
    if stride == 0 {
        bail!("{OP}: stride must be at least 1");
    }
    if wcin != cin {
        bail!("{OP}: weight expects {wcin} input channels but the input has {cin}");
    }
    if kh == 0 || kw == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
        bail!("{OP}: kernel {kh}x{kw} does not fit the input {h}x{w} padded by {padding}");
    }
    let g = Geom {
        batch,
        c: cin,
        h,
        w,
        kh,
        kw,
        stride,
        padding,
        ho: (h + 2 * padding - kh) / stride + 1,
        wo: (w + 2 * padding - kw) / stride + 1,
        chunk: cols_chunk(),
    };
    let bias = bias_or_zeros(OP, bias, cout, x)?;
    let op = FusedConv {
        g,
        m: cout,
        kind: Kind::Conv,
        relu,
    };
    // The weight goes in as it is (a variable stays a leaf of the graph, with no reshape node
    // whose gradient candle would zero-fill and add); the kernels read it as `[m, K]`.
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias, op)
}

/// Transposed 2-D convolution, `x [B,Cin,H,W]`, `weight [Cin,Cout,kh,kw]` (+ `bias [Cout]`),
/// as candle's `conv_transpose2d` (dilation 1): output `(H−1)·s − 2p + kh + output_padding`.
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    conv_transpose2d_act(x, weight, bias, stride, padding, output_padding, false)
}

/// `relu(conv_transpose2d(…))` as one op.
pub fn conv_transpose2d_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    conv_transpose2d_act(x, weight, bias, stride, padding, output_padding, true)
}

fn conv_transpose2d_act(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    relu: bool,
) -> Result<Tensor> {
    const OP: &str = "fastconv conv_transpose2d";
    check_device_dtype(OP, x, weight, bias)?;
    let (batch, cin, h, w) = dims4(OP, "input", x)?;
    let (wcin, cout, kh, kw) = dims4(OP, "weight", weight)?;
    if stride == 0 {
        bail!("{OP}: stride must be at least 1");
    }
    if output_padding >= stride {
        bail!("{OP}: output_padding {output_padding} must be smaller than stride {stride}");
    }
    if wcin != cin {
        bail!("{OP}: weight expects {wcin} input channels but the input has {cin}");
    }
    if h == 0 || w == 0 || kh == 0 || kw == 0 {
        bail!("{OP}: empty input {h}x{w} or kernel {kh}x{kw}");
    }
    let full_h = (h - 1) * stride + kh + output_padding;
    let full_w = (w - 1) * stride + kw + output_padding;
    if full_h <= 2 * padding || full_w <= 2 * padding {
        bail!("{OP}: padding {padding} leaves no output for input {h}x{w} and kernel {kh}x{kw}");
    }
    // The transposed conv is the adjoint of a conv over the output image, whose columns are
    // exactly the input's h·w positions.
    let g = Geom {
        batch,
        c: cout,
        h: full_h - 2 * padding,
        w: full_w - 2 * padding,
        kh,
        kw,
        stride,
        padding,
        ho: h,
        wo: w,
        chunk: cols_chunk(),
    };
    let bias = bias_or_zeros(OP, bias, cout, x)?;
    let op = FusedConv {
        g,
        m: cin,
        kind: Kind::Adjoint,
        relu,
    };
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use vo_geometry::rng::Pcg32;

    fn rand_tensor(rng: &mut Pcg32, dims: &[usize], dtype: DType) -> Tensor {
        let n: usize = dims.iter().product();
        let data: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        Tensor::from_vec(data, dims, &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    fn max_abs(t: &Tensor) -> f64 {
        t.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// Max |a − b| relative to max |b| (floored at 1e-12 so zero references still compare).
    fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
        assert_eq!(a.dims(), b.dims());
        max_abs(&(a - b).unwrap()) / max_abs(b).max(1e-12)
    }

    #[test]
    fn conv2d_forward_matches_stock() {
        let mut rng = Pcg32::new(1, 1);
        let mut cases = 0;
        for &(h, w) in &[(9, 12), (8, 11), (7, 7)] {
            for k in [1, 3, 5, 7] {
                for stride in [1, 2] {
                    for padding in 0..=3 {
                        if h + 2 * padding < k || w + 2 * padding < k {
                            continue;
                        }
                        let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F32);
                        let wt = rand_tensor(&mut rng, &[4, 3, k, k], DType::F32);
                        let b = rand_tensor(&mut rng, &[4], DType::F32);
                        let fast = conv2d(&x, &wt, Some(&b), stride, padding).unwrap();
                        let stock = x
                            .conv2d(&wt, padding, stride, 1, 1)
                            .unwrap()
                            .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                            .unwrap();
                        let e = rel_err(&fast, &stock);
                        assert!(
                            e <= 1e-5,
                            "h{h} w{w} k{k} s{stride} p{padding}: rel err {e}"
                        );
                        cases += 1;
                    }
                }
            }
        }
        assert!(cases > 80, "only {cases} cases ran");
    }

    #[test]
    fn conv2d_forward_f64_and_non_contiguous_input() {
        let mut rng = Pcg32::new(2, 1);
        // A transposed view exercises the contiguous() copy before im2col.
        let x = rand_tensor(&mut rng, &[2, 3, 6, 5], DType::F64)
            .transpose(2, 3)
            .unwrap();
        let wt = rand_tensor(&mut rng, &[2, 3, 3, 3], DType::F64);
        let fast = conv2d(&x, &wt, None, 2, 1).unwrap();
        let stock = x.contiguous().unwrap().conv2d(&wt, 1, 2, 1, 1).unwrap();
        assert_eq!(fast.dtype(), DType::F64);
        assert!(rel_err(&fast, &stock) < 1e-12);
    }

    struct Grads {
        x: Tensor,
        w: Tensor,
        b: Tensor,
    }

    /// Gradients of `sum(out · r)` for a conv computed by `f`.
    fn grads_of(
        f: impl Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        r: &Tensor,
    ) -> Grads {
        let (xv, wv, bv) = (
            Var::from_tensor(x).unwrap(),
            Var::from_tensor(w).unwrap(),
            Var::from_tensor(b).unwrap(),
        );
        let out = f(xv.as_tensor(), wv.as_tensor(), bv.as_tensor());
        let loss = (out * r).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        Grads {
            x: g.get(xv.as_tensor()).unwrap().clone(),
            w: g.get(wv.as_tensor()).unwrap().clone(),
            b: g.get(bv.as_tensor()).unwrap().clone(),
        }
    }

    fn assert_grads_close(a: &Grads, b: &Grads, tol: f64, what: &str) {
        for (n, ga, gb) in [("x", &a.x, &b.x), ("w", &a.w, &b.w), ("b", &a.b, &b.b)] {
            let e = rel_err(ga, gb);
            assert!(e <= tol, "{what}: grad {n} rel err {e}");
        }
    }

    #[test]
    fn conv2d_gradients_match_stock_autograd() {
        let mut rng = Pcg32::new(3, 1);
        let mut cases = 0;
        // Stride 1 at any parity, stride 2 only where H and W share parity (stock is right there).
        for &(h, w, stride) in &[(7, 10, 1), (8, 8, 1), (8, 12, 2), (9, 7, 2)] {
            for k in [1, 3, 5] {
                for padding in [0, 1, 2] {
                    let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
                    let wt = rand_tensor(&mut rng, &[4, 3, k, k], DType::F64);
                    let b = rand_tensor(&mut rng, &[4], DType::F64);
                    let r = rand_tensor(
                        &mut rng,
                        conv2d(&x, &wt, None, stride, padding).unwrap().dims(),
                        DType::F64,
                    );
                    let fast = grads_of(
                        |x, w, b| conv2d(x, w, Some(b), stride, padding).unwrap(),
                        &x,
                        &wt,
                        &b,
                        &r,
                    );
                    let stock = grads_of(
                        |x, w, b| {
                            x.conv2d(w, padding, stride, 1, 1)
                                .unwrap()
                                .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                                .unwrap()
                        },
                        &x,
                        &wt,
                        &b,
                        &r,
                    );
                    assert_grads_close(
                        &fast,
                        &stock,
                        1e-10,
                        &format!("h{h} w{w} k{k} s{stride} p{padding}"),
                    );
                    cases += 1;
                }
            }
        }
        assert_eq!(cases, 36);
    }

    /// Central-difference gradient of `sum(f(..) · r)` with respect to input number `which`.
    fn finite_diff(
        f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
        inputs: [&Tensor; 3],
        which: usize,
        r: &Tensor,
    ) -> Tensor {
        let eps = 1e-6;
        let base: Vec<f64> = inputs[which].flatten_all().unwrap().to_vec1().unwrap();
        let shape = inputs[which].dims().to_vec();
        let loss = |v: &[f64]| -> f64 {
            let t = Tensor::from_vec(v.to_vec(), shape.as_slice(), &Device::Cpu).unwrap();
            let mut args = [inputs[0].clone(), inputs[1].clone(), inputs[2].clone()];
            args[which] = t;
            (f(&args[0], &args[1], &args[2]) * r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let mut grad = vec![0.0; base.len()];
        let mut v = base.clone();
        for (i, g) in grad.iter_mut().enumerate() {
            v[i] = base[i] + eps;
            let up = loss(&v);
            v[i] = base[i] - eps;
            let down = loss(&v);
            v[i] = base[i];
            *g = (up - down) / (2.0 * eps);
        }
        Tensor::from_vec(grad, shape.as_slice(), &Device::Cpu).unwrap()
    }

    fn check_finite_diff(
        f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        what: &str,
    ) {
        let mut rng = Pcg32::new(5, 5);
        let out_dims = f(x, w, b).dims().to_vec();
        let r = rand_tensor(&mut rng, &out_dims, DType::F64);
        let analytic = grads_of(f, x, w, b, &r);
        let numeric = Grads {
            x: finite_diff(f, [x, w, b], 0, &r),
            w: finite_diff(f, [x, w, b], 1, &r),
            b: finite_diff(f, [x, w, b], 2, &r),
        };
        assert_grads_close(&analytic, &numeric, 1e-7, what);
    }

    #[test]
    fn conv2d_stride2_mixed_parity_gradients_match_finite_differences() {
        let mut rng = Pcg32::new(4, 1);
        // DispNet's 4x13 -> 2x7 kind of shape, where stock backward fails.
        for &(h, w, k, padding) in &[(4, 13, 3, 1), (5, 8, 3, 1), (7, 6, 5, 2), (6, 9, 1, 0)] {
            let x = rand_tensor(&mut rng, &[2, 2, h, w], DType::F64);
            let wt = rand_tensor(&mut rng, &[3, 2, k, k], DType::F64);
            let b = rand_tensor(&mut rng, &[3], DType::F64);
            check_finite_diff(
                &|x, w, b| conv2d(x, w, Some(b), 2, padding).unwrap(),
                &x,
                &wt,
                &b,
                &format!("h{h} w{w} k{k} p{padding}"),
            );
        }
    }

    #[test]
    fn conv_transpose2d_forward_matches_stock() {
        let mut rng = Pcg32::new(6, 1);
        let mut cases = 0;
        for &(h, w) in &[(4, 13), (5, 6), (3, 3)] {
            for &(k, stride, padding, op) in &[
                (3, 2, 1, 1),
                (4, 2, 1, 0),
                (3, 1, 1, 0),
                (1, 1, 0, 0),
                (5, 2, 2, 1),
                (3, 2, 0, 0),
                (7, 2, 3, 1),
            ] {
                let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F32);
                let wt = rand_tensor(&mut rng, &[3, 4, k, k], DType::F32);
                let b = rand_tensor(&mut rng, &[4], DType::F32);
                let fast = conv_transpose2d(&x, &wt, Some(&b), stride, padding, op).unwrap();
                let stock = x
                    .conv_transpose2d(&wt, padding, op, stride, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                    .unwrap();
                let e = rel_err(&fast, &stock);
                assert!(
                    e <= 1e-5,
                    "h{h} w{w} k{k} s{stride} p{padding} op{op}: rel err {e}"
                );
                cases += 1;
            }
        }
        assert_eq!(cases, 21);
    }

    #[test]
    fn conv_transpose2d_gradients_match_stock_and_finite_differences() {
        let mut rng = Pcg32::new(7, 1);
        // The decoder shapes: k3 s2 p1 op1 (DispNet) and k4 s2 p1 (mask decoder).
        for &(h, w, k, padding, op) in &[(4, 13, 3, 1, 1), (3, 5, 4, 1, 0), (2, 3, 3, 1, 1)] {
            let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
            let wt = rand_tensor(&mut rng, &[3, 2, k, k], DType::F64);
            let b = rand_tensor(&mut rng, &[2], DType::F64);
            let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
                conv_transpose2d(x, w, Some(b), 2, padding, op).unwrap()
            };
            let what = format!("h{h} w{w} k{k} p{padding} op{op}");
            let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
            let fast = grads_of(f, &x, &wt, &b, &r);
            let stock = grads_of(
                |x, w, b| {
                    x.conv_transpose2d(w, padding, op, 2, 1)
                        .unwrap()
                        .broadcast_add(&b.reshape((1, 2, 1, 1)).unwrap())
                        .unwrap()
                },
                &x,
                &wt,
                &b,
                &r,
            );
            assert_grads_close(&fast, &stock, 1e-10, &what);
            if h * w <= 15 {
                check_finite_diff(&f, &x, &wt, &b, &what);
            }
        }
    }

    #[test]
    fn chained_layers_and_constant_input_match_stock_gradients() {
        let mut rng = Pcg32::new(11, 1);
        // The image is a constant (no input gradient is computed) and the bias is absent;
        // the gradient must still reach the first layer's weight through the second layer.
        let x = rand_tensor(&mut rng, &[2, 3, 9, 13], DType::F64);
        let w1 = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 3, 3], DType::F64)).unwrap();
        let w2 = Var::from_tensor(&rand_tensor(&mut rng, &[3, 4, 3, 3], DType::F64)).unwrap();
        let w3 = Var::from_tensor(&rand_tensor(&mut rng, &[3, 2, 3, 3], DType::F64)).unwrap();
        let run = |fast: bool| -> Vec<Tensor> {
            let h3 = if fast {
                let h1 = conv2d(&x, w1.as_tensor(), None, 2, 1)
                    .unwrap()
                    .relu()
                    .unwrap();
                let h2 = conv2d(&h1, w2.as_tensor(), None, 1, 1).unwrap();
                conv_transpose2d(&h2, w3.as_tensor(), None, 2, 1, 1).unwrap()
            } else {
                let h1 = x
                    .conv2d(w1.as_tensor(), 1, 2, 1, 1)
                    .unwrap()
                    .relu()
                    .unwrap();
                let h2 = h1.conv2d(w2.as_tensor(), 1, 1, 1, 1).unwrap();
                h2.conv_transpose2d(w3.as_tensor(), 1, 1, 2, 1).unwrap()
            };
            let loss = h3.sqr().unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            // Stock conv computes it anyway; the fast path skips the wasted work.
            if fast {
                assert!(g.get(&x).is_none(), "a constant input got a gradient");
            }
            [&w1, &w2, &w3]
                .iter()
                .map(|w| g.get(w.as_tensor()).unwrap().clone())
                .collect()
        };
        let (fast, stock) = (run(true), run(false));
        for (i, (a, b)) in fast.iter().zip(&stock).enumerate() {
            let e = rel_err(a, b);
            assert!(e < 1e-10, "layer {i}: weight grad rel err {e}");
        }
    }

    #[test]
    fn one_row_column_chunks_match_stock() {
        // Production chunks only split large layers; one output row per chunk here runs the
        // chunked im2col / col2im / gemm offsets on small tensors, with both conv product
        // layouts (im2row into a channels-last tile, and im2col into the output).
        TEST_CHUNK.with(|c| c.set(Some(1)));
        for small in [usize::MAX, 0] {
            TEST_SMALL_M.with(|c| c.set(Some(small)));
            chunked_convs_match_stock();
        }
        TEST_SMALL_M.with(|c| c.set(None));
        // And the direct shifted multiply-add kernels for every stride-1 product.
        TEST_TINY_M.with(|c| c.set(Some(usize::MAX)));
        chunked_convs_match_stock();
        TEST_TINY_M.with(|c| c.set(None));
        TEST_CHUNK.with(|c| c.set(None));
    }

    #[test]
    fn fused_relu_matches_conv_then_relu_with_gradients() {
        let mut rng = Pcg32::new(21, 3);
        let x = rand_tensor(&mut rng, &[2, 3, 7, 9], DType::F64);
        let r = rand_tensor(&mut rng, &[2, 4, 4, 5], DType::F64);
        let wt = rand_tensor(&mut rng, &[4, 3, 3, 3], DType::F64);
        let b = rand_tensor(&mut rng, &[4], DType::F64);
        let fused = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d_relu(x, w, Some(b), 2, 1).unwrap();
        let plain = |x: &Tensor, w: &Tensor, b: &Tensor| {
            conv2d(x, w, Some(b), 2, 1).unwrap().relu().unwrap()
        };
        let out = fused(&x, &wt, &b);
        assert!(rel_err(&out, &plain(&x, &wt, &b)) < 1e-14);
        // Both signs occur, so the mask matters.
        let v: Vec<f64> = out.flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.contains(&0.0) && v.iter().any(|&e| e > 0.0));
        assert_grads_close(
            &grads_of(fused, &x, &wt, &b, &r),
            &grads_of(plain, &x, &wt, &b, &r),
            1e-12,
            "conv2d_relu",
        );
        check_finite_diff(&fused, &x, &wt, &b, "conv2d_relu");
        let xd = rand_tensor(&mut rng, &[2, 3, 4, 5], DType::F64);
        let wd = rand_tensor(&mut rng, &[3, 2, 3, 3], DType::F64);
        let bd = rand_tensor(&mut rng, &[2], DType::F64);
        let rd = rand_tensor(&mut rng, &[2, 2, 8, 10], DType::F64);
        let fused = |x: &Tensor, w: &Tensor, b: &Tensor| {
            conv_transpose2d_relu(x, w, Some(b), 2, 1, 1).unwrap()
        };
        let plain = |x: &Tensor, w: &Tensor, b: &Tensor| {
            conv_transpose2d(x, w, Some(b), 2, 1, 1)
                .unwrap()
                .relu()
                .unwrap()
        };
        assert!(rel_err(&fused(&xd, &wd, &bd), &plain(&xd, &wd, &bd)) < 1e-14);
        assert_grads_close(
            &grads_of(fused, &xd, &wd, &bd, &rd),
            &grads_of(plain, &xd, &wd, &bd, &rd),
            1e-12,
            "conv_transpose2d_relu",
        );
    }

    /// The captured parameter gradients equal candle's own, for convolutions and transposed
    /// convolutions with and without bias, a weight used twice, and a weight that also feeds
    /// a stock op; a failed capture leaves none behind.
    #[test]
    fn captured_parameter_gradients_match_candle_backward() {
        let mut rng = Pcg32::new(8, 8);
        let x = rand_tensor(&mut rng, &[2, 3, 9, 11], DType::F64);
        let w1 = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 3, 3], DType::F64)).unwrap();
        let b1 = Var::from_tensor(&rand_tensor(&mut rng, &[4], DType::F64)).unwrap();
        let w2 = Var::from_tensor(&rand_tensor(&mut rng, &[4, 4, 3, 3], DType::F64)).unwrap();
        let wt = Var::from_tensor(&rand_tensor(&mut rng, &[4, 2, 4, 4], DType::F64)).unwrap();
        let bt = Var::from_tensor(&rand_tensor(&mut rng, &[2], DType::F64)).unwrap();
        let loss = || {
            let h = conv2d_relu(&x, w1.as_tensor(), Some(b1.as_tensor()), 1, 1).unwrap();
            // w2 twice (as the pose net's weights in the re-estimation steps), no bias.
            let h = conv2d(&h, w2.as_tensor(), None, 1, 1).unwrap();
            let h = conv2d_relu(&h, w2.as_tensor(), None, 1, 1).unwrap();
            let y =
                conv_transpose2d_relu(&h, wt.as_tensor(), Some(bt.as_tensor()), 2, 1, 0).unwrap();
            // w1 also feeds a stock op.
            (y.sqr().unwrap().sum_all().unwrap() + w1.as_tensor().sum_all().unwrap()).unwrap()
        };
        let plain = loss().backward().unwrap();
        let captured = backward_capturing(&loss()).unwrap();
        for (name, v) in [
            ("w1", &w1),
            ("b1", &b1),
            ("w2", &w2),
            ("wt", &wt),
            ("bt", &bt),
        ] {
            let a = plain.get(v.as_tensor()).expect("plain gradient");
            let b = captured.get(v.as_tensor()).expect("captured gradient");
            assert_eq!(a.dims(), b.dims(), "{name}");
            assert!(rel_err(a, b) < 1e-12, "{name}: {}", rel_err(a, b));
        }
        // A second capture on the same thread works (the first one was cleaned up).
        let again = backward_capturing(&loss()).unwrap();
        assert!(
            rel_err(
                again.get(w2.as_tensor()).unwrap(),
                plain.get(w2.as_tensor()).unwrap()
            ) < 1e-12
        );
        PARAM_GRADS.with(|c| assert!(c.borrow().is_none(), "capture left open"));
    }

    /// Regression for the recycled work buffers: stale contents (here NaN) of a reused column
    /// or product buffer must never reach a result, on the batch-wide and per-image paths.
    #[test]
    fn recycled_work_buffers_do_not_leak_stale_values() {
        let mut rng = Pcg32::new(21, 4);
        // (batch, c, h, w, m): 4×13 images run batch-wide, 24×40 per image.
        for (batch, c, h, w, m) in [(3, 5, 4, 13, 7), (2, 3, 24, 40, 70), (2, 3, 24, 40, 5)] {
            let g = Geom {
                batch,
                c,
                h,
                w,
                kh: 3,
                kw: 3,
                stride: 1,
                padding: 1,
                ho: h,
                wo: w,
                chunk: COLS_CHUNK,
            };
            let img: Vec<f32> = (0..batch * c * h * w)
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect();
            let wt: Vec<f32> = (0..m * g.k())
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect();
            let src: Vec<f32> = (0..batch * m * h * w)
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect();
            let run = || {
                TEST_DIRECT.with(|d| d.set(Some(false)));
                let r = (
                    conv_like(&g, m, &img, &wt, &vec![0.5; m]),
                    adjoint_like(&g, m, &src, &wt, &vec![0.5; c]),
                    filter_like(&g, m, &src, &img),
                );
                TEST_DIRECT.with(|d| d.set(None));
                r
            };
            let clean = run();
            for n in [1usize << 10, 1 << 14, 1 << 18, 1 << 20] {
                let mut poison = Scratch::<f32>::new(n);
                poison.fill(f32::NAN);
            }
            let again = run();
            for (a, b) in [
                (&clean.0, &again.0),
                (&clean.1, &again.1),
                (&clean.2, &again.2),
            ] {
                assert!(
                    b.iter().all(|v| v.is_finite()),
                    "stale NaN in a result ({batch},{c},{h},{w},{m})"
                );
                assert_eq!(a, b, "({batch},{c},{h},{w},{m})");
            }
        }
    }

    #[test]
    fn direct_kernels_match_gemm_on_head_shapes() {
        // A 1-channel disparity head and a 2-channel mask head (3x3, stride 1, padding 1), and
        // a 5x5 padding-2 case, through the direct kernels versus the gemm path.
        let mut rng = Pcg32::new(8, 4);
        for &(cin, cout, k, pad) in &[(16, 1, 3, 1), (16, 2, 3, 1), (3, 2, 5, 2), (2, 3, 3, 0)] {
            let x = rand_tensor(&mut rng, &[2, cin, 9, 14], DType::F64);
            let wt = rand_tensor(&mut rng, &[cout, cin, k, k], DType::F64);
            let b = rand_tensor(&mut rng, &[cout], DType::F64);
            let f = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 1, pad).unwrap();
            let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
            let direct = (f(&x, &wt, &b), grads_of(f, &x, &wt, &b, &r));
            TEST_TINY_M.with(|c| c.set(Some(0)));
            let via_gemm = (f(&x, &wt, &b), grads_of(f, &x, &wt, &b, &r));
            TEST_TINY_M.with(|c| c.set(None));
            let what = format!("cin {cin} cout {cout} k {k} pad {pad}");
            assert!(rel_err(&direct.0, &via_gemm.0) < 1e-12, "{what}");
            assert_grads_close(&direct.1, &via_gemm.1, 1e-12, &what);
        }
    }

    #[test]
    fn register_blocked_kernels_match_the_gemm_path() {
        if !directconv::available() {
            eprintln!("no AVX2/FMA: the direct kernels are not exercised");
            return;
        }
        // f32 forward and all three gradients of conv2d and conv_transpose2d, with every
        // eligible product forced through directconv, against im2col + gemm (itself checked
        // against stock above). Widths straddle the 8- and 16-pixel tiles; 7 and 13 output
        // channels leave partial 6-channel blocks, and 16 or 32 channels on both sides take the
        // channel-vector kernels (their store-once outputs included).
        let mut rng = Pcg32::new(31, 7);
        let mut cases = 0;
        let run = |direct: bool,
                   f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
                   x: &Tensor,
                   w: &Tensor,
                   b: &Tensor,
                   r: &Tensor| {
            TEST_DIRECT.with(|d| d.set(Some(direct)));
            let out = (f(x, w, b), grads_of(f, x, w, b, r));
            TEST_DIRECT.with(|d| d.set(None));
            out
        };
        for (&(h, w), cin) in [(6, 21), (9, 40), (5, 8)]
            .iter()
            .flat_map(|hw| [(hw, 5), (hw, 16)])
        {
            for k in [1, 3, 4, 5, 7] {
                for stride in [1, 2] {
                    for padding in [0, 1, 3] {
                        if h + 2 * padding < k || w + 2 * padding < k {
                            continue;
                        }
                        let cout = match (cin, k % 2) {
                            (5, 0) => 13,
                            (5, _) => 7,
                            (_, 0) => 32,
                            _ => 16,
                        };
                        let x = rand_tensor(&mut rng, &[2, cin, h, w], DType::F32);
                        let wt = rand_tensor(&mut rng, &[cout, cin, k, k], DType::F32);
                        let b = rand_tensor(&mut rng, &[cout], DType::F32);
                        let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
                            conv2d(x, w, Some(b), stride, padding).unwrap()
                        };
                        let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F32);
                        let what = format!("conv h{h} w{w} k{k} s{stride} p{padding}");
                        let (d, g) = (
                            run(true, &f, &x, &wt, &b, &r),
                            run(false, &f, &x, &wt, &b, &r),
                        );
                        assert!(rel_err(&d.0, &g.0) < 1e-5, "{what}");
                        assert_grads_close(&d.1, &g.1, 1e-5, &what);
                        cases += 1;
                        if padding >= k || stride > k {
                            continue;
                        }
                        // The transposed conv with the same geometry (output padding s − 1).
                        let op = stride - 1;
                        let xt = rand_tensor(&mut rng, &[2, cout, h, w], DType::F32);
                        let wtt = rand_tensor(&mut rng, &[cout, cin, k, k], DType::F32);
                        let bt = rand_tensor(&mut rng, &[cin], DType::F32);
                        let ft = |x: &Tensor, w: &Tensor, b: &Tensor| {
                            conv_transpose2d(x, w, Some(b), stride, padding, op).unwrap()
                        };
                        let rt = rand_tensor(&mut rng, ft(&xt, &wtt, &bt).dims(), DType::F32);
                        let what = format!("deconv h{h} w{w} k{k} s{stride} p{padding} op{op}");
                        let (d, g) = (
                            run(true, &ft, &xt, &wtt, &bt, &rt),
                            run(false, &ft, &xt, &wtt, &bt, &rt),
                        );
                        assert!(rel_err(&d.0, &g.0) < 1e-5, "{what}");
                        assert_grads_close(&d.1, &g.1, 1e-5, &what);
                        cases += 1;
                    }
                }
            }
        }
        assert!(cases > 200, "only {cases} cases ran");
    }

    #[test]
    fn both_conv_product_layouts_agree_on_a_wide_layer() {
        // 80 output channels take the im2col path by default; force the im2row path too.
        let mut rng = Pcg32::new(5, 2);
        let x = rand_tensor(&mut rng, &[2, 8, 20, 30], DType::F32);
        let wt = rand_tensor(&mut rng, &[80, 8, 3, 3], DType::F32);
        let b = rand_tensor(&mut rng, &[80], DType::F32);
        let r = rand_tensor(&mut rng, &[2, 80, 10, 15], DType::F32);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 2, 1).unwrap();
        let wide = grads_of(f, &x, &wt, &b, &r);
        let out_wide = f(&x, &wt, &b);
        TEST_SMALL_M.with(|c| c.set(Some(usize::MAX)));
        let narrow = grads_of(f, &x, &wt, &b, &r);
        let out_narrow = f(&x, &wt, &b);
        TEST_SMALL_M.with(|c| c.set(None));
        assert!(rel_err(&out_wide, &out_narrow) < 1e-5);
        assert_grads_close(&wide, &narrow, 1e-5, "80-channel conv");
        let stock = x
            .conv2d(&wt, 1, 2, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 80, 1, 1)).unwrap())
            .unwrap();
        assert!(rel_err(&out_wide, &stock) < 1e-5);
        // Stride 1 (whose stock backward is right): the batch-wide products against stock
        // autograd, in f64.
        let x = rand_tensor(&mut rng, &[3, 8, 6, 7], DType::F64);
        let wt = rand_tensor(&mut rng, &[80, 8, 3, 3], DType::F64);
        let b = rand_tensor(&mut rng, &[80], DType::F64);
        let r = rand_tensor(&mut rng, &[3, 80, 6, 7], DType::F64);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 1, 1).unwrap();
        let stock = |x: &Tensor, w: &Tensor, b: &Tensor| {
            x.conv2d(w, 1, 1, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 80, 1, 1)).unwrap())
                .unwrap()
        };
        assert!(rel_err(&f(&x, &wt, &b), &stock(&x, &wt, &b)) < 1e-12);
        assert_grads_close(
            &grads_of(f, &x, &wt, &b, &r),
            &grads_of(stock, &x, &wt, &b, &r),
            1e-10,
            "80-channel stride-1 conv, batch-wide",
        );
    }

    fn chunked_convs_match_stock() {
        let mut rng = Pcg32::new(12, 1);
        for &(h, w, k, stride, padding) in &[(9, 13, 3, 1, 1), (8, 10, 5, 2, 2), (7, 9, 1, 2, 0)] {
            let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
            let wt = rand_tensor(&mut rng, &[4, 3, k, k], DType::F64);
            let b = rand_tensor(&mut rng, &[4], DType::F64);
            let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
                conv2d(x, w, Some(b), stride, padding).unwrap()
            };
            let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
            let stock = |x: &Tensor, w: &Tensor, b: &Tensor| {
                x.conv2d(w, padding, stride, 1, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                    .unwrap()
            };
            let what = format!("conv h{h} w{w} k{k} s{stride} p{padding}");
            assert!(
                rel_err(&f(&x, &wt, &b), &stock(&x, &wt, &b)) < 1e-12,
                "{what}"
            );
            let (gf, gs) = (
                grads_of(f, &x, &wt, &b, &r),
                grads_of(stock, &x, &wt, &b, &r),
            );
            assert_grads_close(&gf, &gs, 1e-10, &what);
        }
        for &(h, w, k, padding, op) in &[(4, 7, 3, 1, 1), (5, 6, 4, 1, 0)] {
            let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
            let wt = rand_tensor(&mut rng, &[3, 2, k, k], DType::F64);
            let b = rand_tensor(&mut rng, &[2], DType::F64);
            let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
                conv_transpose2d(x, w, Some(b), 2, padding, op).unwrap()
            };
            let stock = |x: &Tensor, w: &Tensor, b: &Tensor| {
                x.conv_transpose2d(w, padding, op, 2, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, 2, 1, 1)).unwrap())
                    .unwrap()
            };
            let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
            let what = format!("deconv h{h} w{w} k{k} p{padding} op{op}");
            assert!(
                rel_err(&f(&x, &wt, &b), &stock(&x, &wt, &b)) < 1e-12,
                "{what}"
            );
            let (gf, gs) = (
                grads_of(f, &x, &wt, &b, &r),
                grads_of(stock, &x, &wt, &b, &r),
            );
            assert_grads_close(&gf, &gs, 1e-10, &what);
        }
    }

    fn err_of(r: Result<Tensor>) -> String {
        match r {
            Ok(t) => panic!("expected an error, got a tensor of shape {:?}", t.dims()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 3, 5, 5), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((2, 3, 3, 3), DType::F32, &dev).unwrap();
        let cases: Vec<(Result<Tensor>, &str)> = vec![
            (
                conv2d(&x.to_dtype(DType::BF16).unwrap(), &w, None, 1, 1),
                "supports f32 and f64 only",
            ),
            (
                conv2d(&x, &w.to_dtype(DType::F64).unwrap(), None, 1, 1),
                "weight has dtype F64",
            ),
            (
                conv2d(&x.flatten_all().unwrap(), &w, None, 1, 1),
                "input must have 4 dimensions",
            ),
            (conv2d(&x, &w, None, 0, 1), "stride must be at least 1"),
            (
                conv2d(&x.narrow(1, 0, 2).unwrap(), &w, None, 1, 1),
                "weight expects 3 input channels but the input has 2",
            ),
            (
                conv2d(&x.narrow(2, 0, 1).unwrap(), &w, None, 1, 0),
                "kernel 3x3 does not fit the input 1x5",
            ),
            (
                conv2d(
                    &x,
                    &w,
                    Some(&Tensor::zeros(3, DType::F32, &dev).unwrap()),
                    1,
                    1,
                ),
                "bias must have shape [2]",
            ),
            (
                conv_transpose2d(&x, &w.transpose(0, 1).unwrap(), None, 2, 1, 2),
                "output_padding 2 must be smaller than stride 2",
            ),
            (
                conv_transpose2d(&x, &w, None, 2, 1, 1),
                "weight expects 2 input channels but the input has 3",
            ),
            (
                conv_transpose2d(
                    &x.narrow(2, 0, 1).unwrap(),
                    &w.transpose(0, 1).unwrap(),
                    None,
                    1,
                    2,
                    0,
                ),
                "padding 2 leaves no output",
            ),
            (
                conv_transpose2d(&x, &w.transpose(0, 1).unwrap(), None, 0, 0, 0),
                "stride must be at least 1",
            ),
        ];
        for (r, want) in cases {
            let msg = err_of(r);
            assert!(
                msg.contains(want),
                "error {msg:?} does not mention {want:?}"
            );
        }
    }

    /// Times the direct kernels against im2col + gemm on the paper preset's shapes (run with
    /// `cargo test --release -p vo-models direct_vs_gemm -- --ignored --nocapture`).
    #[test]
    #[ignore]
    fn direct_vs_gemm_timing() {
        let mut rng = Pcg32::new(5, 5);
        // (b, c, h, w, k, stride, padding, m)
        let shapes = [
            (4, 32, 64, 208, 7, 1, 3, 32),
            (4, 65, 64, 208, 3, 1, 1, 32),
            (4, 17, 128, 416, 3, 1, 1, 16),
            (4, 16, 128, 416, 3, 1, 1, 2),
            (4, 9, 128, 416, 7, 2, 3, 16),
            (4, 3, 128, 416, 7, 2, 3, 32),
            (4, 64, 32, 104, 5, 1, 2, 64),
            (4, 129, 32, 104, 3, 1, 1, 64),
            (4, 16, 128, 416, 3, 2, 1, 32),
            (1, 32, 64, 208, 7, 1, 3, 32),
        ];
        // VO_SHAPES="b,c,h,w,k,s,p,m;…" replaces the list.
        let shapes = crate::testutil::shapes_from_env(&shapes);
        for (b, c, h, w, k, stride, padding, m) in shapes {
            let g = Geom {
                batch: b,
                c,
                h,
                w,
                kh: k,
                kw: k,
                stride,
                padding,
                ho: (h + 2 * padding - k) / stride + 1,
                wo: (w + 2 * padding - k) / stride + 1,
                chunk: COLS_CHUNK,
            };
            let img: Vec<f32> = (0..b * c * h * w)
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect();
            let wt: Vec<f32> = (0..m * g.k())
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect();
            let src: Vec<f32> = (0..b * m * g.l())
                .map(|_| rng.range(-1.0, 1.0) as f32)
                .collect();
            let bias = vec![0.0f32; m.max(c)];
            let flop = 2.0 * (b * c * k * k * m * g.l()) as f64;
            let mut line = format!("{b} {c}x{h}x{w} k{k} s{stride} -> {m}:");
            for adjoint in [false, true] {
                for direct in [false, true] {
                    TEST_DIRECT.with(|d| d.set(Some(direct)));
                    let mut times = vec![];
                    for _ in 0..7 {
                        let t = std::time::Instant::now();
                        let out = if adjoint {
                            adjoint_like(&g, m, &src, &wt, &bias[..c])
                        } else {
                            conv_like(&g, m, &img, &wt, &bias[..m])
                        };
                        std::hint::black_box(out);
                        times.push(t.elapsed().as_secs_f64());
                    }
                    times.sort_by(f64::total_cmp);
                    // The minimum: this machine's steal time makes medians wander 2×.
                    let t = times[0];
                    line += &format!(
                        " {}{} {:.1} ms {:.0} GF/s",
                        if adjoint { "adj" } else { "fwd" },
                        if direct { "-direct" } else { "-gemm" },
                        t * 1e3,
                        flop / t * 1e-9
                    );
                }
            }
            for direct in [false, true] {
                TEST_DIRECT.with(|d| d.set(Some(direct)));
                let mut times = vec![];
                for _ in 0..7 {
                    let t = std::time::Instant::now();
                    std::hint::black_box(filter_like(&g, m, &src, &img));
                    times.push(t.elapsed().as_secs_f64());
                }
                times.sort_by(f64::total_cmp);
                line += &format!(
                    " filt{} {:.1} ms {:.0} GF/s",
                    if direct { "-direct" } else { "-gemm" },
                    times[0] * 1e3,
                    flop / times[0] * 1e-9
                );
            }
            TEST_DIRECT.with(|d| d.set(None));
            println!("{line}");
        }
    }
}
