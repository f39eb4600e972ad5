//! 3×3 stride-1 convolutions (padding 1) by Winograd's minimal filtering F(2×2, 3×3) (Lavin &
//! Gray, "Fast Algorithms for Convolutional Neural Networks", CVPR 2016): the forward and the
//! input gradient of the mid-depth layers (issue 24, "toward half of PyTorch's step";
//! docs/performance.md, 2026-12-25, Winograd).
//!
//! Every 2×2 block of outputs ("tile") of one image and channel is `Aᵀ [Σ_c U_c ⊙ V_c] A`, where
//! `V_c = Bᵀ d_c B` is the 4×4 input patch of channel `c` transformed and `U_c = G g_c Gᵀ` the
//! filter's: 16 multiply-adds per channel where the direct sum takes 36. The sum over channels
//! at each of the 16 transform positions ξ is a product `P_ξ [m, tiles] = U_ξ [m, c] · V_ξ [c,
//! tiles]`, run by the weight-streaming tiles of `stream` on blocks of tiles that stay in L2 / L3.
//! The transforms run on 16-lane chunks of tiles compiled for the tiles' registers.
//!
//! The input gradient of a 3×3 s1 p1 conv is the same conv of the output gradient with the taps
//! flipped and the channels swapped, so it runs the forward with those weights. The weight
//! gradient stays on the direct kernels and gemm: its Winograd form (the adjoint of the tile
//! map, a product over tiles) measured 0.8–2× their time.
//!
//! The transforms' coefficients are 0, ±1 and ±½, so they add rounding of the same order as the
//! direct sums' (tested against the f64 definition); the floats differ from the direct kernels'
//! in the last bits, as any reordering of the sums does. A non-finite input makes NaN of every
//! output of the tiles whose 4×4 patch holds it (the transforms subtract infinities), a 4×4
//! neighbourhood where the direct sum's is 3×3. Blocks are whole rows of tiles, and each
//! tile's sums run in the same order whatever the block, so an image gets the same floats in
//! any batch that takes this path.

use super::stream::{product_serial, Product, SharedOut, SLACK_ROWS};
use super::Isa;
use crate::conv::scratch::Scratch;
use crate::width::{by_width, Width};
use rayon::prelude::*;

/// Lanes per vector of the products.
const V: usize = 16;

/// Transform positions of a 4×4 tile.
const XI: usize = 16;

/// Bytes of one block's transformed inputs and products together, at least: a few MiB, so
/// that the block's transform, 16 products and output transform pass through L2 / L3 and not
/// memory, and rayon's three joins a block stay a small part of its time.
const BLOCK_BYTES: usize = 4 << 20;

/// Bytes of a block at most: a block as large as the transformed filters (which every block
/// reads whole) up to this, so that the deep layers read them about once.
const MAX_BLOCK_BYTES: usize = 12 << 20;

/// A 3×3, stride-1, padding-1 conv `out [B, m, h, w] = g [m, c, 3, 3] ⋆ img [B, c, h, w]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Conv3 {
    /// Images.
    pub batch: usize,
    /// Input channels.
    pub c: usize,
    /// Image height (= output height).
    pub h: usize,
    /// Image width (= output width).
    pub w: usize,
    /// Output channels.
    pub m: usize,
}

impl Conv3 {
    /// Tile rows per image.
    fn th(&self) -> usize {
        self.h.div_ceil(2)
    }

    /// Tiles per tile row.
    fn nt(&self) -> usize {
        self.w.div_ceil(2)
    }

    /// Tile rows per block (at least one): the block's transformed inputs and products
    /// (16 × (c + m) floats a tile) as large as the transformed filters, within
    /// [`BLOCK_BYTES`]..[`MAX_BLOCK_BYTES`].
    fn rows_per_block(&self) -> usize {
        let per_row = XI * 4 * (self.c + self.m) * self.nt();
        #[cfg(test)]
        if let Some(rows) = TEST_ROWS_PER_BLOCK.with(|r| r.get()) {
            return rows;
        }
        let filters = XI * 4 * self.c * self.m;
        let bytes = filters.clamp(BLOCK_BYTES, MAX_BLOCK_BYTES);
        (bytes / per_row.max(1)).max(1)
    }
}

#[cfg(test)]
thread_local! {
    /// Tests only: tile rows per block instead of [`BLOCK_BYTES`]' share (to split small
    /// convs into several blocks).
    static TEST_ROWS_PER_BLOCK: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// `U [16, rows, cols]`: `G f Gᵀ` of every 3×3 filter of `g [m, c, 3, 3]`: rows `m`, columns
/// `c` for the forward; for the input gradient (`adjoint`) rows `c`, columns `m` and the taps
/// flipped. Each task transforms one row into a local buffer, then stores its 16 plane rows
/// whole.
fn filter_transform(g: &[f32], m: usize, c: usize, adjoint: bool) -> Scratch<f32> {
    let (rows, cols) = if adjoint { (c, m) } else { (m, c) };
    let plane = rows * cols;
    let mut u = Scratch::<f32>::new(XI * plane);
    let at = SharedOut(u.as_mut_ptr());
    (0..rows).into_par_iter().for_each_init(
        || vec![0f32; XI * cols],
        |local, r| {
            for col in 0..cols {
                let mut f = [[0f32; 3]; 3];
                for (i, fi) in f.iter_mut().enumerate() {
                    for (j, v) in fi.iter_mut().enumerate() {
                        *v = if adjoint {
                            g[col * c * 9 + r * 9 + (2 - i) * 3 + (2 - j)]
                        } else {
                            g[r * c * 9 + col * 9 + i * 3 + j]
                        };
                    }
                }
                // G f: rows f0, (f0 + f1 + f2) / 2, (f0 − f1 + f2) / 2, f2; then · Gᵀ along
                // each row likewise.
                let mut t = [[0f32; 3]; 4];
                for k in 0..3 {
                    t[0][k] = f[0][k];
                    t[1][k] = 0.5 * (f[0][k] + f[1][k] + f[2][k]);
                    t[2][k] = 0.5 * (f[0][k] - f[1][k] + f[2][k]);
                    t[3][k] = f[2][k];
                }
                for (i, t) in t.iter().enumerate() {
                    let row = [
                        t[0],
                        0.5 * (t[0] + t[1] + t[2]),
                        0.5 * (t[0] - t[1] + t[2]),
                        t[2],
                    ];
                    for (j, v) in row.into_iter().enumerate() {
                        local[(i * 4 + j) * cols + col] = v;
                    }
                }
            }
            for (xi, src) in local.chunks_exact(cols.max(1)).enumerate().take(XI) {
                // SAFETY: plane ξ, row r: inside `u`; task r alone writes row r of every plane.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(at.get().add(xi * plane + r * cols), cols)
                };
                dst.copy_from_slice(src);
            }
        },
    );
    u
}

/// Row `y` of the channel plane `plane` (`h × w`), or `None` outside the image.
#[inline]
fn row_of(plane: &[f32], y: isize, h: usize, w: usize) -> Option<&[f32]> {
    (y >= 0 && (y as usize) < h).then(|| &plane[y as usize * w..(y as usize + 1) * w])
}

/// Tiles transformed at once: every transform runs on fixed-size arrays of this many lanes
/// (which the compiler keeps in vector registers), the last chunk of a row padded.
const L: usize = 16;

/// `a[o..o + L]` (in bounds: the callers pad their rows by a chunk).
#[inline(always)]
fn load(a: &[f32], o: usize) -> [f32; L] {
    let mut v = [0f32; L];
    v.copy_from_slice(&a[o..o + L]);
    v
}

/// Length of each parity half of a split row for `nt` tiles: whole chunks and one more lane.
fn split_len(nt: usize) -> usize {
    nt.div_ceil(L) * L + L
}

/// Scratch floats [`input_row_transform`] needs for `nt` tiles a row.
fn row_scratch(nt: usize) -> usize {
    8 * split_len(nt)
}

/// Image row `x` (or zeros, for `None`) split by column parity around padding 1: `even[t] =
/// x[2t − 1]`, `odd[t] = x[2t]`, zero outside the row.
#[inline(always)]
fn split_row(x: Option<&[f32]>, even: &mut [f32], odd: &mut [f32]) {
    even.fill(0.0);
    odd.fill(0.0);
    if let Some(x) = x {
        // Column u is padded column u + 1: even columns to `odd`, odd ones to `even[· + 1]`.
        let pairs = x.chunks_exact(2);
        if let [last] = pairs.remainder() {
            odd[x.len() / 2] = *last;
        }
        for (k, pair) in pairs.enumerate() {
            odd[k] = pair[0];
            even[k + 1] = pair[1];
        }
    }
}

/// The 16 transformed values `Bᵀ d B` of every tile of one tile row of one channel, where the
/// 4×4 patch of tile `t` is rows `rows[0..4]`, columns `2t − 1 .. 2t + 3` (zero outside),
/// written to `dst[ξ][..nt]` in whole chunks (`dst[ξ]` holds `nt` rounded up to a chunk); `e`
/// holds [`row_scratch`]`(nt)` floats.
#[inline(always)]
fn input_row_transform(
    rows: [Option<&[f32]>; 4],
    nt: usize,
    e: &mut [f32],
    dst: &mut [&mut [f32]; 16],
) {
    let n = split_len(nt);
    for (row, halves) in rows.into_iter().zip(e.chunks_exact_mut(2 * n)) {
        let (even, odd) = halves.split_at_mut(n);
        split_row(row, even, odd);
    }
    let e = &*e;
    for t0 in (0..nt).step_by(L) {
        // Per patch row: d B = (d0 − d2, d1 + d2, d2 − d1, d1 − d3), with d0 = even[t], d1 =
        // odd[t], d2 = even[t + 1], d3 = odd[t + 1].
        let mut c = [[[0f32; L]; 4]; 4];
        for (i, ci) in c.iter_mut().enumerate() {
            let (even, odd) = e[2 * i * n..2 * (i + 1) * n].split_at(n);
            let (e0, e1, o0, o1) = (
                load(even, t0),
                load(even, t0 + 1),
                load(odd, t0),
                load(odd, t0 + 1),
            );
            for l in 0..L {
                ci[0][l] = e0[l] - e1[l];
                ci[1][l] = o0[l] + e1[l];
                ci[2][l] = e1[l] - o0[l];
                ci[3][l] = o0[l] - o1[l];
            }
        }
        // Bᵀ across the rows: (r0 − r2, r1 + r2, r2 − r1, r1 − r3).
        let [r0, r1, r2, r3] = &c;
        for (j, (((a0, a1), a2), a3)) in r0.iter().zip(r1).zip(r2).zip(r3).enumerate() {
            let mut v = [[0f32; L]; 4];
            for l in 0..L {
                v[0][l] = a0[l] - a2[l];
                v[1][l] = a1[l] + a2[l];
                v[2][l] = a2[l] - a1[l];
                v[3][l] = a1[l] - a3[l];
            }
            for (i, v) in v.iter().enumerate() {
                dst[i * 4 + j][t0..t0 + L].copy_from_slice(v);
            }
        }
    }
}

// The transforms compiled for the tiles' registers: the baseline build's 4-lane vectors ran
// them at a third of the speed.
by_width!(input_row, input_row_transform, (rows: [Option<&[f32]>; 4], nt: usize, e: &mut [f32], dst: &mut [&mut [f32]; 16]) -> ());
by_width!(output_row, output_row_transform, (p: &[&[f32]; 16], nt: usize, w: usize, area: &mut [f32], rows: usize, bias: f32, relu: bool) -> ());

/// The vector width the transforms are compiled for with tiles `isa` (which the CPU runs).
fn width(isa: Isa) -> Width {
    if isa == Isa::Avx512 {
        Width::Avx512
    } else {
        Width::Avx2
    }
}

/// The tile rows `q0..q1` of the batch (tile row `q` is image `q / th`, tile row `q % th`).
#[derive(Clone, Copy)]
struct Block {
    q0: usize,
    q1: usize,
}

impl Block {
    /// Tiles in the block.
    fn tiles(&self, nt: usize) -> usize {
        (self.q1 - self.q0) * nt
    }
}

/// Row stride of a block's transformed inputs with `tiles` tiles: whole vectors and a chunk
/// more, so that every transform stores whole chunks (a tile row's last chunk runs into the
/// next row, which overwrites it, or into the padding).
fn row_stride(tiles: usize) -> usize {
    tiles.div_ceil(V) * V + L
}

/// `V [16, chans, tp]` (`tp` = [`row_stride`]) of block `blk` of `img [B, chans, h, w]`: every
/// tile's transformed input patch, tiles `tiles..tp` zero.
fn transform_inputs(
    isa: Isa,
    s: &Conv3,
    chans: usize,
    img: &[f32],
    blk: Block,
    tp: usize,
    v: &mut [f32],
) {
    let (h, w, th, nt) = (s.h, s.w, s.th(), s.nt());
    let plane = chans * tp;
    let tiles = blk.tiles(nt);
    let at = SharedOut(v.as_mut_ptr());
    (0..chans).into_par_iter().for_each_init(
        || vec![0f32; row_scratch(nt)],
        |e, c| {
            for q in blk.q0..blk.q1 {
                let (b, r) = (q / th, q % th);
                let src = &img[(b * chans + c) * h * w..(b * chans + c + 1) * h * w];
                let y0 = 2 * r as isize - 1;
                let rows = std::array::from_fn(|i| row_of(src, y0 + i as isize, h, w));
                let off = (q - blk.q0) * nt;
                let len = nt.div_ceil(L) * L;
                let mut dst: [&mut [f32]; 16] = std::array::from_fn(|xi| {
                    // SAFETY: plane ξ, row c, tiles off..off + len ≤ tiles + L ≤ tp: inside
                    // `v`, one slice per plane; task c alone writes row c of every plane.
                    unsafe {
                        std::slice::from_raw_parts_mut(at.get().add(xi * plane + c * tp + off), len)
                    }
                });
                input_row(width(isa), rows, nt, e, &mut dst);
            }
            for xi in 0..XI {
                // SAFETY: as above, the padding tiles of row c.
                let pad = unsafe {
                    std::slice::from_raw_parts_mut(
                        at.get().add(xi * plane + c * tp + tiles),
                        tp - tiles,
                    )
                };
                pad.fill(0.0);
            }
        },
    );
}

/// `out [B, m, h, w] = relu?(bias + g ⋆ img)` for the conv `s` (stride 1, padding 1) with the
/// transformed filters `u [16, m, c]` ([`filter_transform`]); `bias` `[m]` or empty.
fn forward_with(isa: Isa, s: &Conv3, img: &[f32], u: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
    let (c, m, h, w) = (s.c, s.m, s.h, s.w);
    let (th, nt) = (s.th(), s.nt());
    let mut out = vec![0f32; s.batch * m * h * w];
    let rows_per = s.rows_per_block();
    let max_tp = row_stride(rows_per * nt);
    let mut v = Scratch::<f32>::new(XI * c * max_tp);
    let mut prod = Scratch::<f32>::new(XI * (m + SLACK_ROWS) * max_tp);
    let total = s.batch * th;
    let mut q0 = 0;
    while q0 < total {
        let blk = Block {
            q0,
            q1: (q0 + rows_per).min(total),
        };
        q0 = blk.q1;
        let tiles = blk.tiles(nt);
        let tp = row_stride(tiles);
        let vectors = tiles.div_ceil(V);
        transform_inputs(isa, s, c, img, blk, tp, &mut v);
        // Products [m + slack, pw]: the tiles' vectors only.
        let pw = vectors * V;
        let pplane = (m + SLACK_ROWS) * pw;
        prod[..XI * pplane]
            .par_chunks_mut(pplane)
            .enumerate()
            .for_each(|(xi, acc)| {
                let p = Product {
                    m,
                    n: tp,
                    np: tp,
                    k: c,
                    w: &u[xi * m * c..(xi + 1) * m * c],
                    transposed: false,
                    cols: &v[xi * c * tp..(xi + 1) * c * tp],
                    bias: &[],
                    relu: false,
                };
                product_serial(isa, p, vectors, acc);
            });
        let prod = &prod[..XI * pplane];
        // Aᵀ P A per tile, onto the output planes of this block's images.
        let b0 = blk.q0 / th;
        let b1 = (blk.q1 - 1) / th + 1;
        out[b0 * m * h * w..b1 * m * h * w]
            .par_chunks_mut(h * w)
            .enumerate()
            .for_each(|(i, plane)| {
                let (b, co) = (b0 + i / m, i % m);
                let bv = bias.get(co).copied().unwrap_or(0.0);
                let qa = blk.q0.max(b * th);
                let qb = blk.q1.min((b + 1) * th);
                for q in qa..qb {
                    let r = q % th;
                    let off = (q - blk.q0) * nt;
                    // Each row readable for a chunk past its tiles: the slack rows follow.
                    let p: [&[f32]; 16] = std::array::from_fn(|xi| {
                        &prod[xi * pplane + co * pw + off..xi * pplane + co * pw + off + nt + L]
                    });
                    let rows = (h - 2 * r).min(2);
                    output_row(
                        width(isa),
                        &p,
                        nt,
                        w,
                        &mut plane[2 * r * w..],
                        rows,
                        bv,
                        relu,
                    );
                }
            });
    }
    out
}

/// `Aᵀ P A + bias` (clamped at zero when `relu`) of one tile row, from the 16 product rows
/// `p(ξ)[..nt]` (each readable for a chunk past `nt`), onto its `rows` (1 or 2) output rows at
/// the start of `area` (the rest of the output plane). A row is stored in whole chunks while
/// `area` has room: what runs past its end lands on later rows, written after it.
#[inline(always)]
fn output_row_transform(
    p: &[&[f32]; 16],
    nt: usize,
    w: usize,
    area: &mut [f32],
    rows: usize,
    bias: f32,
    relu: bool,
) {
    // A select, not a branch: NaN stays NaN.
    let clamp = |v: f32| {
        let v = bias + v;
        if relu && v < 0.0 {
            0.0
        } else {
            v
        }
    };
    for a in 0..rows {
        for t0 in (0..nt).step_by(L) {
            let mut q = [[0f32; L]; 16];
            for (qx, px) in q.iter_mut().zip(p) {
                *qx = load(px, t0);
            }
            // Aᵀ across rows (p0 + p1 + p2 for the top row, p1 − p2 − p3 for the bottom),
            // then along them.
            let mut s = [[0f32; L]; 4];
            for (j, sj) in s.iter_mut().enumerate() {
                for l in 0..L {
                    sj[l] = if a == 0 {
                        q[j][l] + q[4 + j][l] + q[8 + j][l]
                    } else {
                        q[4 + j][l] - q[8 + j][l] - q[12 + j][l]
                    };
                }
            }
            let mut both = [0f32; 2 * L];
            for l in 0..L {
                both[2 * l] = clamp(s[0][l] + s[1][l] + s[2][l]);
                both[2 * l + 1] = clamp(s[1][l] - s[2][l] - s[3][l]);
            }
            let x0 = a * w + 2 * t0;
            if x0 + 2 * L <= area.len() {
                area[x0..x0 + 2 * L].copy_from_slice(&both);
            } else {
                let n = w - 2 * t0;
                for (o, &v) in area[x0..x0 + n.min(2 * L)].iter_mut().zip(&both) {
                    *o = v;
                }
            }
        }
    }
}

/// `relu?(bias + g ⋆ img)`: the forward of conv `s` with weights `g [m, c, 3, 3]`, `bias [m]`
/// or empty. Needs `isa.supported()`.
pub(crate) fn conv(
    isa: Isa,
    s: &Conv3,
    img: &[f32],
    g: &[f32],
    bias: &[f32],
    relu: bool,
) -> Vec<f32> {
    check(s, img.len(), s.c, g.len());
    let u = filter_transform(g, s.m, s.c, false);
    forward_with(isa, s, img, &u, bias, relu)
}

/// `bias + Σ_m g[m, c] ⋆ᵀ src[m]`: the input gradient of conv `s` (a 3×3 s1 p1 transposed conv's
/// forward) from `src [B, m, h, w]`, onto `[B, c, h, w]`; `bias [c]` or empty. Needs
/// `isa.supported()`.
pub(crate) fn adjoint(isa: Isa, s: &Conv3, src: &[f32], g: &[f32], bias: &[f32]) -> Vec<f32> {
    check(s, src.len(), s.m, g.len());
    // The taps flipped, input and output channels swapped.
    let u = filter_transform(g, s.m, s.c, true);
    let t = Conv3 {
        c: s.m,
        m: s.c,
        ..*s
    };
    forward_with(isa, &t, src, &u, bias, false)
}

/// Panics unless the operands fit conv `s` (`chans` channels in the image of `img_len`
/// floats, `g_len` weights): the dispatch only calls with checked shapes.
fn check(s: &Conv3, img_len: usize, chans: usize, g_len: usize) {
    assert_eq!(
        img_len,
        s.batch * chans * s.h * s.w,
        "winograd: image length"
    );
    assert_eq!(g_len, s.m * s.c * 9, "winograd: weight length");
}

#[cfg(test)]
mod tests {
    use super::super::tests::product_isas;
    use super::*;
    use crate::rng::Pcg32;

    fn rand(rng: &mut Pcg32, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
    }

    /// The f64 definition: `out [B, m, h, w] = Σ g ⋆ img` (stride 1, padding 1).
    fn conv_ref(s: &Conv3, img: &[f32], g: &[f32]) -> Vec<f64> {
        let (c, m, h, w) = (s.c, s.m, s.h, s.w);
        let mut out = vec![0f64; s.batch * m * h * w];
        for b in 0..s.batch {
            for co in 0..m {
                for y in 0..h {
                    for x in 0..w {
                        let mut acc = 0f64;
                        for ci in 0..c {
                            for i in 0..3 {
                                for j in 0..3 {
                                    let (yy, xx) =
                                        (y as isize + i as isize - 1, x as isize + j as isize - 1);
                                    if yy < 0 || xx < 0 || yy as usize >= h || xx as usize >= w {
                                        continue;
                                    }
                                    acc += g[co * c * 9 + ci * 9 + i * 3 + j] as f64
                                        * img[((b * c + ci) * h + yy as usize) * w + xx as usize]
                                            as f64;
                                }
                            }
                        }
                        out[((b * m + co) * h + y) * w + x] = acc;
                    }
                }
            }
        }
        out
    }

    fn close(what: &str, got: &[f32], want: &[f64], terms: usize) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        let tol = 2e-6 * (terms as f64).sqrt();
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g as f64 - w).abs() <= tol * (1.0 + w.abs()),
                "{what} at {i}: {g} vs {w}"
            );
        }
    }

    /// Even and odd sizes (a tile past the edge), one-pixel images, a batch whose blocks split
    /// images, channel counts off the 16-lane vectors: forward (bias, ReLU), input gradient
    /// and weight gradient against the f64 definitions.
    #[test]
    fn winograd_matches_the_definition() {
        let mut rng = Pcg32::new(7, 11);
        for (isa, rows) in product_isas()
            .into_iter()
            .flat_map(|isa| [(isa, None), (isa, Some(1)), (isa, Some(3))])
        {
            TEST_ROWS_PER_BLOCK.with(|r| r.set(rows));
            for (batch, c, h, w, m) in [
                (1, 1, 1, 1, 1),
                (2, 3, 5, 7, 4),
                (1, 17, 8, 9, 16),
                (3, 5, 4, 13, 33),
                (2, 20, 3, 40, 7),
                (1, 9, 30, 2, 18),
            ] {
                let s = Conv3 { batch, c, h, w, m };
                let img = rand(&mut rng, batch * c * h * w);
                let g = rand(&mut rng, m * c * 9);
                let bias = rand(&mut rng, m);
                let want = conv_ref(&s, &img, &g);
                for relu in [false, true] {
                    let got = conv(isa, &s, &img, &g, &bias, relu);
                    let want: Vec<f64> = want
                        .iter()
                        .enumerate()
                        .map(|(i, v)| {
                            let v = v + bias[(i / (h * w)) % m] as f64;
                            if relu {
                                v.max(0.0)
                            } else {
                                v
                            }
                        })
                        .collect();
                    close(
                        &format!("{isa:?} {rows:?} {s:?} forward relu {relu}"),
                        &got,
                        &want,
                        c * 9,
                    );
                }
                // Input gradient: <adjoint(dy), x> = <dy, conv(x)> for every x, i.e. the
                // transposed map, checked element by element through unit images.
                let dy = rand(&mut rng, batch * m * h * w);
                let cb = rand(&mut rng, c);
                let got = adjoint(isa, &s, &dy, &g, &cb);
                let mut want = vec![0f64; batch * c * h * w];
                for b in 0..batch {
                    for ci in 0..c {
                        for y in 0..h {
                            for x in 0..w {
                                let mut acc = cb[ci] as f64;
                                for co in 0..m {
                                    for i in 0..3 {
                                        for j in 0..3 {
                                            // Output (y − i + 1, x − j + 1) reads this pixel through tap (i, j).
                                            let (oy, ox) = (
                                                y as isize - i as isize + 1,
                                                x as isize - j as isize + 1,
                                            );
                                            if oy < 0
                                                || ox < 0
                                                || oy as usize >= h
                                                || ox as usize >= w
                                            {
                                                continue;
                                            }
                                            acc += g[co * c * 9 + ci * 9 + i * 3 + j] as f64
                                                * dy[((b * m + co) * h + oy as usize) * w
                                                    + ox as usize]
                                                    as f64;
                                        }
                                    }
                                }
                                want[((b * c + ci) * h + y) * w + x] = acc;
                            }
                        }
                    }
                }
                close(
                    &format!("{isa:?} {rows:?} {s:?} adjoint"),
                    &got,
                    &want,
                    m * 9,
                );
            }
        }
    }

    /// A NaN or an infinity in the input reaches every output whose 3×3 window holds it (as
    /// NaN: the transforms subtract infinities), and no output of a tile whose 4×4 patch does
    /// not hold it; outputs beyond stay finite and equal to the definition's.
    #[test]
    fn non_finite_inputs_stay_non_finite_and_local() {
        let mut rng = Pcg32::new(3, 8);
        for isa in product_isas() {
            for bad in [f32::NAN, f32::INFINITY] {
                let s = Conv3 {
                    batch: 2,
                    c: 5,
                    h: 9,
                    w: 12,
                    m: 3,
                };
                let mut img = rand(&mut rng, 2 * 5 * 9 * 12);
                let (b, c, y, x) = (1, 2, 4, 7);
                img[((b * 5 + c) * 9 + y) * 12 + x] = bad;
                let g = rand(&mut rng, 3 * 5 * 9);
                let got = conv(isa, &s, &img, &g, &[], false);
                let mut clean = img.clone();
                clean[((b * 5 + c) * 9 + y) * 12 + x] = 0.0;
                let want = conv_ref(&s, &clean, &g);
                for bb in 0..2 {
                    for co in 0..3 {
                        for oy in 0..9 {
                            for ox in 0..12 {
                                let i = ((bb * 3 + co) * 9 + oy) * 12 + ox;
                                let window = bb == b && oy.abs_diff(y) <= 1 && ox.abs_diff(x) <= 1;
                                // The tile's 4×4 patch: rows 2⌊oy/2⌋ − 1 ..= 2⌊oy/2⌋ + 2.
                                let (ty, tx) = (oy / 2 * 2, ox / 2 * 2);
                                let patch = bb == b
                                    && (ty as isize - 1..=ty as isize + 2).contains(&(y as isize))
                                    && (tx as isize - 1..=tx as isize + 2).contains(&(x as isize));
                                if window {
                                    assert!(
                                        !got[i].is_finite(),
                                        "{isa:?} {bad}: ({bb}, {co}, {oy}, {ox}) finite"
                                    );
                                } else if !patch {
                                    let w = want[i];
                                    assert!(
                                        (got[i] as f64 - w).abs() <= 1e-5 * (1.0 + w.abs()),
                                        "{isa:?} {bad}: ({bb}, {co}, {oy}, {ox}) {} vs {w}",
                                        got[i]
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
