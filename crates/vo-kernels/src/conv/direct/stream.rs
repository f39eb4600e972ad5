//! Products of the deep layers that stream their weights once (issue 24, "the deep layers" and
//! "inference without training's bookkeeping"): `out [m, n] = bias + w [m, k] · cols [k, np]`,
//! where `cols` are the im2col columns of one image, or of a batch's images side by side,
//! padded to whole 16-pixel vectors (`np`). At batch 1 DispNet's c256–1024 layers have 14–208 output pixels and weights of
//! 2.4–19 MB, read from memory (the whole network's weights are ~130 MB): gemm packs the weights
//! into panels first, reading and writing them once more, and ran these at 46–110 GFLOP/s with
//! the weights cold (docs/performance.md, 2026-12-25, weight streaming).
//!
//! Here a tile of `R` weight rows × `J` pixel vectors keeps its R·J partial sums in registers;
//! each weight is broadcast straight from the weight tensor (no packing) and meets `16·J`
//! pixels at once. The reduction dimension is cut into blocks whose columns fit in L2, so every
//! weight is read from memory once and the columns are reused from cache by all rows.

use super::lanes::{Avx2Pair, Avx512, Lanes16};
use super::Isa;
use rayon::prelude::*;
use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};

/// How far ahead (in floats, 1 KiB) a row's weights are prefetched.
const PREFETCH_AHEAD: usize = 256;

/// Lanes per pixel vector.
const V: usize = 16;

/// Weight rows per parallel task (a multiple of every tile's rows).
const TASK_ROWS: usize = 24;

/// The most rows of a tile.
const MAX_TILE_ROWS: usize = 8;

/// Column vectors per task at most (256 floats).
const CHUNK_VECTORS: usize = 16;

/// Bytes of columns per reduction block: about a quarter of a Zen 4/5 or Ice Lake core's L2
/// (1–1.25 MiB), so the block stays there while a task's rows pass over it.
const BLOCK_BYTES: usize = 256 << 10;

/// The product's sizes and operands.
#[derive(Clone, Copy)]
pub(crate) struct Product<'a> {
    /// Output rows (output channels).
    pub m: usize,
    /// Output pixels.
    pub n: usize,
    /// Column row length: `n` rounded up to whole vectors.
    pub np: usize,
    /// Reduction length (`c·kh·kw`).
    pub k: usize,
    /// `[m, k]` weights, row-major; `[k, m]` (the product's rows contiguous) when
    /// `transposed`.
    pub w: &'a [f32],
    /// Whether `w` is stored `[k, m]` (a reduction index's rows contiguous): the transposed
    /// convs' `colsᵀ [L, K] = srcᵀ · weights`, where `w` is the source `[src channels, L]` and
    /// `cols` the weight tensor `[src channels, K]`.
    pub transposed: bool,
    /// `[k, np]` columns; the padding columns only reach padding outputs.
    pub cols: &'a [f32],
    /// `[m]` bias, or empty.
    pub bias: &'a [f32],
    /// Whether to clamp the outputs at zero (the layer's ReLU).
    pub relu: bool,
}

/// `out [m, n] = relu?(bias + w · cols)` (row-major; `w` read as `[k, m]` when
/// `p.transposed`). Needs `isa.supported()`.
pub(crate) fn stream_product(isa: Isa, p: Product<'_>, out: &mut [f32]) {
    assert!(isa.supported(), "stream_product: tiles not supported here");
    let Product { m, n, np, k, .. } = p;
    assert!(
        np >= n && np.is_multiple_of(V),
        "stream_product: padded width"
    );
    assert!(
        p.w.len() >= m * k
            && p.cols.len() >= k * np
            && (p.bias.is_empty() || p.bias.len() >= m)
            && out.len() >= m * n,
        "stream_product shapes"
    );
    if m * n == 0 {
        return;
    }
    let nv = np / V;
    // Column chunks of at most CHUNK_VECTORS vectors, so that a reduction block of a few
    // hundred indices fits the cache whatever the width.
    let cv = nv.min(CHUNK_VECTORS);
    let chunks = nv.div_ceil(cv);
    let kc = (BLOCK_BYTES / (4 * cv * V)).clamp(64, k.max(64));
    // A transposed task reads its rows' weights as runs of `task_rows` floats, one per
    // reduction index: 48 floats are three whole cache lines.
    let task_rows = if p.transposed {
        2 * TASK_ROWS
    } else {
        TASK_ROWS
    };
    let out_at = SharedOut(out.as_mut_ptr());
    (0..m.div_ceil(task_rows) * chunks)
        .into_par_iter()
        .for_each(|t| {
            let (row0, v0) = (t / chunks * task_rows, t % chunks * cv);
            let rows = task_rows.min(m - row0);
            let vectors = cv.min(nv - v0);
            let aw = vectors * V;
            // MAX_TILE_ROWS rows of slack: a tile at the block's end stores whole tiles (a
            // store loop of constant length keeps the sums in registers).
            let mut acc = vec![0f32; (rows + MAX_TILE_ROWS) * aw];
            for k0 in (0..k).step_by(kc) {
                let block = Block {
                    row0,
                    rows,
                    k0,
                    kn: kc.min(k - k0),
                    first: k0 == 0,
                    v0,
                    vectors,
                };
                // SAFETY: the tiles were checked above; every index stays inside the slices
                // (row0 + rows ≤ m rows of k weights, k0 + kn ≤ k rows of np columns,
                // v0 + vectors ≤ np / 16, and `acc` holds rows × aw).
                unsafe {
                    match (isa, p.transposed) {
                        (Isa::Avx512, false) => block_512::<false>(p, block, &mut acc),
                        (Isa::Avx512, true) => block_512::<true>(p, block, &mut acc),
                        (_, false) => block_pair::<false>(p, block, &mut acc),
                        (_, true) => block_pair::<true>(p, block, &mut acc),
                    }
                }
            }
            let c0 = v0 * V;
            let cn = aw.min(n.saturating_sub(c0));
            for (r, a) in acc.chunks(aw).take(rows).enumerate() {
                let b = p.bias.get(row0 + r).copied().unwrap_or(0.0);
                // SAFETY: output row row0 + r < m, columns c0..c0 + cn ≤ n: inside `out`
                // (checked above), and no other task writes them (tasks own disjoint rows ×
                // column chunks).
                let o = unsafe {
                    std::slice::from_raw_parts_mut(out_at.get().add((row0 + r) * n + c0), cn)
                };
                for (o, &a) in o.iter_mut().zip(a) {
                    let v = a + b;
                    // A select, not a branch: it vectorises, and NaN stays NaN.
                    *o = if p.relu && v < 0.0 { 0.0 } else { v };
                }
            }
        });
}

/// Rows of slack an accumulator of [`product_serial`] needs past its `m` rows.
pub(super) const SLACK_ROWS: usize = MAX_TILE_ROWS;

/// `acc [m + SLACK_ROWS, 16 · vectors] = w · cols[.., ..16 · vectors]`, on the calling thread
/// and with the whole reduction in one block: the products of the Winograd convolutions, which
/// are already split into cache-sized blocks and run one product per task. `cols` rows are `p.np` apart (`16 · vectors ≤ np`); `p.bias`, `p.relu` and
/// `p.transposed` are ignored (the weights are read `[m, k]`). Needs `isa.supported()`.
pub(super) fn product_serial(isa: Isa, p: Product<'_>, vectors: usize, acc: &mut [f32]) {
    assert!(isa.supported(), "product_serial: tiles not supported here");
    assert!(
        vectors * V <= p.np
            && p.w.len() >= p.m * p.k
            && p.cols.len() >= p.k.saturating_sub(1) * p.np + vectors * V
            && acc.len() >= (p.m + SLACK_ROWS) * vectors * V,
        "product_serial shapes"
    );
    if p.m == 0 || vectors == 0 {
        return;
    }
    let block = Block {
        row0: 0,
        rows: p.m,
        k0: 0,
        kn: p.k,
        first: true,
        v0: 0,
        vectors,
    };
    // SAFETY: the tiles were checked above; rows < m of k weights, k rows of np columns, and
    // `acc` holds (m + SLACK_ROWS) × np (the last tile's slack rows).
    unsafe {
        match isa {
            Isa::Avx512 => block_512::<false>(p, block, acc),
            _ => block_pair::<false>(p, block, acc),
        }
    }
}

/// An output's base pointer, shared by tasks that write disjoint parts of it (here and in
/// `winograd`).
#[derive(Clone, Copy)]
pub(super) struct SharedOut(pub(super) *mut f32);

// SAFETY: only used for outputs whose tasks write disjoint elements.
unsafe impl Send for SharedOut {}
// SAFETY: as above.
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// The pointer (a method, so that closures capture the whole `Sync` wrapper).
    pub(super) fn get(self) -> *mut f32 {
        self.0
    }
}

/// One reduction block of one task: weight rows `row0..row0 + rows`, reduction indices
/// `k0..k0 + kn`, column vectors `v0..v0 + vectors`; `first` when the partial sums start at
/// zero.
#[derive(Clone, Copy)]
struct Block {
    row0: usize,
    rows: usize,
    k0: usize,
    kn: usize,
    first: bool,
    v0: usize,
    vectors: usize,
}

/// A block on AVX-512 registers: tiles of 6 rows × 4 vectors (24 sums), 8 × 3, 8 × 2 and
/// 8 × 1 for the last vectors of a row (8 rows: one weight pointer per row, and more rows
/// than fit the general registers spill them in the inner loop).
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn block_512<const T: bool>(p: Product<'_>, b: Block, acc: &mut [f32]) {
    let nv = b.vectors;
    let mut v0 = 0;
    while v0 < nv {
        match nv - v0 {
            1 => tiles::<Avx512, 8, 1, T>(p, b, v0, acc),
            2 => tiles::<Avx512, 8, 2, T>(p, b, v0, acc),
            3 => tiles::<Avx512, 8, 3, T>(p, b, v0, acc),
            _ => tiles::<Avx512, 6, 4, T>(p, b, v0, acc),
        }
        v0 += (nv - v0).min(4);
    }
}

/// A block on AVX2 register pairs (16 registers): tiles of 6 rows × 1 vector.
#[target_feature(enable = "avx2,fma")]
unsafe fn block_pair<const T: bool>(p: Product<'_>, b: Block, acc: &mut [f32]) {
    for v0 in 0..b.vectors {
        tiles::<Avx2Pair, 6, 1, T>(p, b, v0, acc);
    }
}

/// Vectors `v0..v0 + J` of block `b`'s vectors, every row, in tiles of `R` rows; `T`: the weights are
/// stored `[k, m]` ([`Product::transposed`]).
#[inline(always)]
unsafe fn tiles<L: Lanes16, const R: usize, const J: usize, const T: bool>(
    p: Product<'_>,
    b: Block,
    v0: usize,
    acc: &mut [f32],
) {
    let Block {
        row0,
        rows,
        k0,
        kn,
        first,
        v0: b0,
        vectors,
    } = b;
    let (np, aw) = (p.np, vectors * V);
    let cols = p.cols.as_ptr().add(k0 * np + (b0 + v0) * V);
    for r0 in (0..rows).step_by(R) {
        let rr = R.min(rows - r0);
        // Rows past the block's end repeat its last row; their sums are not stored.
        // Weight (row, index q) is at `wp[row] + q · qs`.
        let (rs, qs) = if T { (1, p.m) } else { (p.k, 1) };
        let wp: [*const f32; R] =
            std::array::from_fn(|i| p.w.as_ptr().add((row0 + r0 + i.min(rr - 1)) * rs + k0 * qs));
        let ap: [*mut f32; R] =
            std::array::from_fn(|i| acc.as_mut_ptr().add((r0 + i) * aw + v0 * V));
        let mut sums = [[L::zero(); J]; R];
        if !first {
            for (row, a) in sums.iter_mut().zip(ap) {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = L::load(a.add(j * V));
                }
            }
        }
        let mut c = cols;
        // One reduction index: J column vectors against R broadcast weights.
        macro_rules! step {
            ($q:expr) => {{
                let x: [L; J] = std::array::from_fn(|j| L::load(c.add(j * V)));
                for i in 0..R {
                    let wv = L::broadcast(wp[i].add($q * qs));
                    for j in 0..J {
                        sums[i][j] = L::fmadd(wv, x[j], sums[i][j]);
                    }
                }
                c = c.add(np);
            }};
        }
        let mut q = 0;
        while q + V <= kn {
            // Transposed weights come in runs along the rows, which the hardware's stride
            // prefetcher follows; a row's own run of indices (not transposed) is asked for
            // ahead, one cache line per row per 16 indices.
            if !T {
                for w in wp {
                    _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(q + PREFETCH_AHEAD).cast());
                }
            }
            for qq in q..q + V {
                step!(qq);
            }
            q += V;
        }
        for qq in q..kn {
            step!(qq);
        }
        for (row, a) in sums.iter().zip(ap) {
            for (j, v) in row.iter().enumerate() {
                v.store(a.add(j * V));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::product_isas;
    use super::*;
    use crate::rng::Pcg32;

    fn rand(rng: &mut Pcg32, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
    }

    /// Every tile edge (rows not a multiple of a tile or a task, 1–5 vectors, reduction blocks
    /// with a short last one, one row, one pixel), bias and ReLU, against the f64 definition;
    /// the padding columns hold NaN, which must not reach a stored output.
    #[test]
    fn stream_product_matches_the_definition() {
        let mut rng = Pcg32::new(41, 3);
        for isa in product_isas() {
            for (m, n, k, relu, transposed) in [
                (1, 1, 1, false, false),
                (7, 5, 37, true, false),
                (25, 16, 160, false, true),
                (33, 14, 4608, true, false),
                (50, 52, 1153, false, true),
                (13, 75, 9000, true, false),
                (49, 33, 300, false, false),
                (97, 20, 700, true, true),
                (5, 600, 70, false, false),
                (14, 4608, 512, false, true),
                (3, 290, 1000, true, true),
            ] {
                let np = usize::div_ceil(n, V) * V;
                let w = rand(&mut rng, m * k);
                let mut cols = vec![f32::NAN; k * np];
                for q in 0..k {
                    for (c, v) in cols[q * np..q * np + n].iter_mut().zip(rand(&mut rng, n)) {
                        *c = v;
                    }
                }
                let bias = rand(&mut rng, m);
                let mut out = vec![f32::NAN; m * n];
                let product = Product {
                    m,
                    n,
                    np,
                    k,
                    w: &w,
                    transposed,
                    cols: &cols,
                    bias: &bias,
                    relu,
                };
                stream_product(isa, product, &mut out);
                let weight = |co: usize, q: usize| {
                    if transposed {
                        w[q * m + co]
                    } else {
                        w[co * k + q]
                    }
                };
                for co in 0..m {
                    for px in 0..n {
                        let mut want = bias[co] as f64
                            + (0..k)
                                .map(|q| weight(co, q) as f64 * cols[q * np + px] as f64)
                                .sum::<f64>();
                        if relu {
                            want = want.max(0.0);
                        }
                        let got = out[co * n + px] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (k as f64).sqrt() * (1.0 + want.abs()),
                            "{isa:?} m {m} n {n} k {k} transposed {transposed} at ({co}, {px}): \
                             {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    /// The serial product (Winograd's per-position products): rows not a multiple of a tile,
    /// column rows longer than the vectors computed (their tail holds NaN, never read), one
    /// to five vectors, against the f64 definition.
    #[test]
    fn product_serial_matches_the_definition() {
        let mut rng = Pcg32::new(43, 5);
        for isa in product_isas() {
            for (m, k, vectors, np) in [
                (1, 1, 1, 32),
                (7, 33, 2, 48),
                (25, 200, 5, 96),
                (13, 9, 3, 48),
            ] {
                let w = rand(&mut rng, m * k);
                let mut cols = vec![f32::NAN; k * np];
                for q in 0..k {
                    let row = &mut cols[q * np..q * np + vectors * V];
                    row.copy_from_slice(&rand(&mut rng, vectors * V));
                }
                let mut acc = vec![f32::NAN; (m + SLACK_ROWS) * vectors * V];
                let p = Product {
                    m,
                    n: np,
                    np,
                    k,
                    w: &w,
                    transposed: false,
                    cols: &cols,
                    bias: &[],
                    relu: false,
                };
                product_serial(isa, p, vectors, &mut acc);
                for r in 0..m {
                    for c in 0..vectors * V {
                        let want: f64 = (0..k)
                            .map(|q| w[r * k + q] as f64 * cols[q * np + c] as f64)
                            .sum();
                        let got = acc[r * vectors * V + c] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (k as f64).sqrt() * (1.0 + want.abs()),
                            "{isa:?} m {m} k {k} at ({r}, {c}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    /// Without a bias the outputs are the bare products (an empty bias is none), and a NaN
    /// weight stays NaN through the ReLU.
    #[test]
    fn stream_product_without_bias_keeps_nan() {
        for isa in product_isas() {
            let (m, n, k) = (3, 2, 20);
            let np = V;
            let mut w = vec![0.5f32; m * k];
            w[k] = f32::NAN;
            let cols = vec![-1f32; k * np];
            let mut out = vec![7f32; m * n];
            let product = Product {
                m,
                n,
                np,
                k,
                w: &w,
                transposed: false,
                cols: &cols,
                bias: &[],
                relu: true,
            };
            stream_product(isa, product, &mut out);
            assert_eq!(&out[..n], &[0.0, 0.0], "{isa:?}: clamped");
            assert!(out[n..2 * n].iter().all(|v| v.is_nan()), "{isa:?}: NaN row");
            let product = Product {
                relu: false,
                ..product
            };
            stream_product(isa, product, &mut out);
            assert_eq!(&out[..n], &[-10.0, -10.0], "{isa:?}: no bias, no clamp");
        }
    }
}
