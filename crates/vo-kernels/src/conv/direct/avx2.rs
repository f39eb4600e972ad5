//! The AVX2 + FMA tiles of the direct convs (x86-64 only; callers check
//! [`super::available`] first), and [`row_512`], the pixel-vector row with 32-pixel tiles on
//! AVX-512 registers. Every function is `unsafe`: it needs the CPU features and reads
//! and writes through raw pointers whose bounds its caller guarantees.

use super::{Padded, Plan, CO, LANES, V};
use std::arch::x86_64::*;
use std::ops::Range;

/// [`fma_chan`] on AVX-512 registers.
macro_rules! fma_chan_512 {
    ($wp:expr, $c:expr, [$($x:ident),+], [$($a:ident),+]) => {
        let wv = _mm512_set1_ps(*$wp.add($c));
        $($a = _mm512_fmadd_ps(wv, $x, $a);)+
    };
}

/// One output row `y` of image `b`, every channel block and pixel tile.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn row(g: &Plan, p: &Padded, packed: &[f32], b: usize, y: usize, out: *mut f32) {
    row_tiles::<false>(g, p, packed, b, y, out)
}

/// [`row`] with 32-pixel tiles on AVX-512 registers (6 channels × 2 registers, [`tile_512`])
/// where the row has them, and [`row`]'s AVX2 tiles for the rest. Every output pixel's sum runs
/// over the same taps in the same order and is added onto `out` once per pass, as in [`row`],
/// so the outputs are the same floats. Needs AVX-512F.
#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) unsafe fn row_512(
    g: &Plan,
    p: &Padded,
    packed: &[f32],
    b: usize,
    y: usize,
    out: *mut f32,
) {
    row_tiles::<true>(g, p, packed, b, y, out)
}

/// The body of [`row`] (`WIDE` false) and [`row_512`] (`WIDE`: 32-pixel tiles first).
#[inline(always)]
unsafe fn row_tiles<const WIDE: bool>(
    g: &Plan,
    p: &Padded,
    packed: &[f32],
    b: usize,
    y: usize,
    out: *mut f32,
) {
    const PX512: usize = 2 * V * LANES;
    let (kk, n_taps) = (g.kh * g.kw, g.c * g.kh * g.kw);
    let wide = if WIDE { g.wo / PX512 } else { 0 };
    let rest0 = wide * PX512;
    let full = (g.wo - rest0) / (V * LANES);
    let singles = (g.wo - rest0 - full * V * LANES).div_ceil(LANES);
    let base = p
        .data
        .as_ptr()
        .add(b * g.c * p.plane + y * g.stride * p.row_step);
    // Input channels per pass: one tile's input (about 8 KiB) stays in L1 while every
    // channel block reuses it; only the weights stream from L2, in order.
    let chunk = (8192 / (4 * g.kh * (V * LANES + g.kw))).clamp(1, g.c);
    for c0 in (0..g.c).step_by(chunk) {
        let offs = &p.offs[c0 * kk..(c0 + chunk).min(g.c) * kk];
        let x0s = (0..wide)
            .map(|t| (t * PX512, 2 * V))
            .chain((0..full).map(|t| (rest0 + t * V * LANES, V)))
            .chain((0..singles).map(|t| (rest0 + full * V * LANES + t * LANES, 1)));
        for (x0, nv) in x0s {
            for blk in 0..g.m.div_ceil(CO) {
                let at = Tile {
                    b,
                    y,
                    x0,
                    co0: blk * CO,
                    chans: (g.m - blk * CO).min(CO),
                    src: base.add(x0),
                    w: packed.as_ptr().add((blk * n_taps + c0 * kk) * CO),
                };
                if nv == 2 * V {
                    tile_512(g, &at, offs, out)
                } else if nv == V {
                    tile::<V>(g, &at, offs, out)
                } else {
                    tile::<1>(g, &at, offs, out)
                }
            }
        }
    }
}

/// A 6-channel × 32-pixel tile of [`row_512`] (two AVX-512 registers per channel), added onto
/// `out`; the tile lies inside the row (`x0 + 32 ≤ wo`).
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn tile_512(g: &Plan, at: &Tile, offs: &[usize], out: *mut f32) {
    let z = _mm512_setzero_ps();
    // Named accumulators, as in `sum2`.
    let (mut a00, mut a01, mut a10, mut a11, mut a20, mut a21) = (z, z, z, z, z, z);
    let (mut a30, mut a31, mut a40, mut a41, mut a50, mut a51) = (z, z, z, z, z, z);
    let mut wp = at.w;
    for &off in offs {
        let src = at.src.add(off);
        let x0 = _mm512_loadu_ps(src);
        let x1 = _mm512_loadu_ps(src.add(16));
        fma_chan_512!(wp, 0, [x0, x1], [a00, a01]);
        fma_chan_512!(wp, 1, [x0, x1], [a10, a11]);
        fma_chan_512!(wp, 2, [x0, x1], [a20, a21]);
        fma_chan_512!(wp, 3, [x0, x1], [a30, a31]);
        fma_chan_512!(wp, 4, [x0, x1], [a40, a41]);
        fma_chan_512!(wp, 5, [x0, x1], [a50, a51]);
        wp = wp.add(CO);
    }
    let acc = [
        [a00, a01],
        [a10, a11],
        [a20, a21],
        [a30, a31],
        [a40, a41],
        [a50, a51],
    ];
    let plane_out = g.ho * g.wo;
    let o_row = at.y * g.wo;
    // Constant indices only, as in `tile`.
    #[allow(clippy::needless_range_loop)]
    for c in 0..CO {
        if c >= at.chans {
            continue;
        }
        let o = out.add((at.b * g.m + at.co0 + c) * plane_out + o_row + at.x0);
        for v in 0..2 {
            let d = o.add(v * 16);
            _mm512_storeu_ps(d, _mm512_add_ps(_mm512_loadu_ps(d), acc[c][v]));
        }
    }
}

/// Where a tile sits: image `b`, grid row `y`, columns from `x0`, channels
/// `co0..co0 + chans`; tap `i` of its pass reads `src + offs[i]` with weights `w + CO·i`.
struct Tile {
    b: usize,
    y: usize,
    x0: usize,
    co0: usize,
    chans: usize,
    src: *const f32,
    w: *const f32,
}

/// `NV` registers of pixels of tile `at`, added onto `out`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile<const NV: usize>(g: &Plan, at: &Tile, offs: &[usize], out: *mut f32) {
    let Tile {
        b,
        y,
        x0,
        co0,
        chans,
        ..
    } = *at;
    // Named accumulators, not an array: LLVM kept an accumulator array in registers but
    // also stored all of them to the stack after every FMA (twice the time of the FMAs).
    let acc: [[__m256; NV]; CO] = if NV == V {
        let a = sum2(at, offs);
        let mut acc = [[_mm256_setzero_ps(); NV]; CO];
        for c in 0..CO {
            for v in 0..NV {
                acc[c][v] = a[c * V + v];
            }
        }
        acc
    } else {
        let a = sum1(at, offs);
        let mut acc = [[_mm256_setzero_ps(); NV]; CO];
        for c in 0..CO {
            acc[c][0] = a[c];
        }
        acc
    };
    let plane_out = g.ho * g.wo;
    let o_row = y * g.wo;
    // Constant indices only (`c < chans` is tested, not iterated): a runtime-length walk
    // over `acc` made LLVM mirror all 12 accumulators to the stack after every FMA.
    #[allow(clippy::needless_range_loop)]
    for c in 0..CO {
        if c >= chans {
            continue;
        }
        let o = out.add((b * g.m + co0 + c) * plane_out + o_row);
        for v in 0..NV {
            let r = acc[c][v];
            let x = x0 + v * LANES;
            if x + LANES <= g.wo {
                let d = o.add(x);
                _mm256_storeu_ps(d, _mm256_add_ps(_mm256_loadu_ps(d), r));
            } else if x < g.wo {
                let mut tmp = [0.0f32; LANES];
                _mm256_storeu_ps(tmp.as_mut_ptr(), r);
                for (i, t) in tmp.iter().enumerate().take(g.wo - x) {
                    *o.add(x + i) += t;
                }
            }
        }
    }
}

/// Adds one block's share of the weight gradient onto `acc [blocks·CO, c·kh·kw]`: image `b`,
/// grid rows `ys`, every channel block and tap pair.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn filter_block(
    g: &Plan,
    p: &Padded,
    grad: &[f32],
    b: usize,
    ys: Range<usize>,
    acc: &mut [f32],
) {
    let taps = p.offs.len();
    let wr = g.wo_round();
    let blocks = g.m.div_ceil(CO);
    let steps = wr / LANES;
    let img = p.data.as_ptr().add(b * g.c * p.plane);
    for blk in 0..blocks {
        let g0 = grad.as_ptr().add((b * blocks + blk) * CO * g.ho * wr);
        for t in (0..taps).step_by(2) {
            // An odd tap count pairs the last tap with itself; its copy is dropped.
            let (o0, o1) = (p.offs[t], p.offs[(t + 1).min(taps - 1)]);
            let z = _mm256_setzero_ps();
            let (mut a00, mut a01, mut a10, mut a11, mut a20, mut a21) = (z, z, z, z, z, z);
            let (mut a30, mut a31, mut a40, mut a41, mut a50, mut a51) = (z, z, z, z, z, z);
            for y in ys.clone() {
                let row = img.add(y * g.stride * p.row_step);
                let gr = g0.add(y * wr);
                for xv in 0..steps {
                    let x = xv * LANES;
                    let x0 = _mm256_loadu_ps(row.add(o0 + x));
                    let x1 = _mm256_loadu_ps(row.add(o1 + x));
                    let plane = g.ho * wr;
                    let gv = _mm256_loadu_ps(gr.add(x));
                    a00 = _mm256_fmadd_ps(gv, x0, a00);
                    a01 = _mm256_fmadd_ps(gv, x1, a01);
                    let gv = _mm256_loadu_ps(gr.add(plane + x));
                    a10 = _mm256_fmadd_ps(gv, x0, a10);
                    a11 = _mm256_fmadd_ps(gv, x1, a11);
                    let gv = _mm256_loadu_ps(gr.add(2 * plane + x));
                    a20 = _mm256_fmadd_ps(gv, x0, a20);
                    a21 = _mm256_fmadd_ps(gv, x1, a21);
                    let gv = _mm256_loadu_ps(gr.add(3 * plane + x));
                    a30 = _mm256_fmadd_ps(gv, x0, a30);
                    a31 = _mm256_fmadd_ps(gv, x1, a31);
                    let gv = _mm256_loadu_ps(gr.add(4 * plane + x));
                    a40 = _mm256_fmadd_ps(gv, x0, a40);
                    a41 = _mm256_fmadd_ps(gv, x1, a41);
                    let gv = _mm256_loadu_ps(gr.add(5 * plane + x));
                    a50 = _mm256_fmadd_ps(gv, x0, a50);
                    a51 = _mm256_fmadd_ps(gv, x1, a51);
                }
            }
            let sums = [
                [a00, a01],
                [a10, a11],
                [a20, a21],
                [a30, a31],
                [a40, a41],
                [a50, a51],
            ];
            for (c, pair) in sums.iter().enumerate() {
                let dst = &mut acc[(blk * CO + c) * taps..(blk * CO + c + 1) * taps];
                dst[t] += hsum(pair[0]);
                if t + 1 < taps {
                    dst[t + 1] += hsum(pair[1]);
                }
            }
        }
    }
}

/// The sum of a register's 8 lanes.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn hsum(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
    _mm_cvtss_f32(s)
}

/// Image row `iy` of image `b` (of an `ih × iw` image) of a stride-2 adjoint from grid row
/// `u`: for every channel block and tile, the even-column phase then the odd one, stored
/// interleaved.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn adjoint2_row(
    g: &Plan,
    p: &Padded,
    pair: [Option<&super::Phase2>; 2],
    b: usize,
    (u, iy): (usize, usize),
    (ih, iw): (usize, usize),
    out: *mut f32,
) {
    let base = p.data.as_ptr().add(b * g.c * p.plane + u * p.row_step);
    let full = g.wo / (V * LANES);
    let singles = (g.wo - full * V * LANES).div_ceil(LANES);
    let chunk = (8192 / (4 * g.kh * (V * LANES + g.kw))).clamp(1, g.c);
    let blocks = g.m.div_ceil(CO);
    for c0 in (0..g.c).step_by(chunk) {
        let c1 = (c0 + chunk).min(g.c);
        let x0s = (0..full)
            .map(|t| (t * V * LANES, V))
            .chain((0..singles).map(|t| (full * V * LANES + t * LANES, 1)));
        for (x0, nv) in x0s {
            for blk in 0..blocks {
                let chans = (g.m - blk * CO).min(CO);
                // Phase sums, [phase][channel][pixel].
                let mut sums = [[[0.0f32; V * LANES]; CO]; 2];
                for (ph, sum) in pair.iter().zip(sums.iter_mut()) {
                    let Some(ph) = ph else { continue };
                    let at = Tile {
                        b,
                        y: u,
                        x0,
                        co0: blk * CO,
                        chans,
                        src: base.add(x0),
                        w: ph
                            .packed
                            .as_ptr()
                            .add((blk * g.c * ph.per + c0 * ph.per) * CO),
                    };
                    let offs = &ph.offs[c0 * ph.per..c1 * ph.per];
                    if nv == V {
                        let a = sum2(&at, offs);
                        for (c, row) in sum.iter_mut().enumerate() {
                            _mm256_storeu_ps(row.as_mut_ptr(), a[c * V]);
                            _mm256_storeu_ps(row.as_mut_ptr().add(LANES), a[c * V + 1]);
                        }
                    } else {
                        let a = sum1(&at, offs);
                        for (c, row) in sum.iter_mut().enumerate() {
                            _mm256_storeu_ps(row.as_mut_ptr(), a[c]);
                        }
                    }
                }
                let [even, odd] = &sums;
                for (c, (e, d)) in even.iter().zip(odd).enumerate().take(chans) {
                    let o = out.add(((b * g.m + blk * CO + c) * ih + iy) * iw);
                    let mut j = 0;
                    // Whole registers: interleave 8 even and 8 odd pixels into 16.
                    while j + LANES <= nv * LANES && 2 * (x0 + j + LANES) <= iw {
                        let (ev, od) = (
                            _mm256_loadu_ps(e.as_ptr().add(j)),
                            _mm256_loadu_ps(d.as_ptr().add(j)),
                        );
                        let (lo, hi) = (_mm256_unpacklo_ps(ev, od), _mm256_unpackhi_ps(ev, od));
                        let dst = o.add(2 * (x0 + j));
                        let first = _mm256_permute2f128_ps(lo, hi, 0x20);
                        let second = _mm256_permute2f128_ps(lo, hi, 0x31);
                        _mm256_storeu_ps(dst, _mm256_add_ps(_mm256_loadu_ps(dst), first));
                        let dst = dst.add(LANES);
                        _mm256_storeu_ps(dst, _mm256_add_ps(_mm256_loadu_ps(dst), second));
                        j += LANES;
                    }
                    while j < nv * LANES {
                        let x = 2 * (x0 + j);
                        if x < iw {
                            *o.add(x) += e[j];
                        }
                        if x + 1 < iw {
                            *o.add(x + 1) += d[j];
                        }
                        j += 1;
                    }
                }
            }
        }
    }
}

/// Channels `half·8 .. half·8 + 8` of pixels `x0 .. x0 + 8` of a `[pixel][16]` buffer,
/// as 8 registers of 8 pixels (an 8 × 8 register transpose).
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose8(a: *const f32, x0: usize, half: usize) -> [__m256; 8] {
    let r = |i: usize| a.add((x0 + i) * super::CW + half * LANES);
    let (r0, r1, r2, r3) = (
        _mm256_loadu_ps(r(0)),
        _mm256_loadu_ps(r(1)),
        _mm256_loadu_ps(r(2)),
        _mm256_loadu_ps(r(3)),
    );
    let (r4, r5, r6, r7) = (
        _mm256_loadu_ps(r(4)),
        _mm256_loadu_ps(r(5)),
        _mm256_loadu_ps(r(6)),
        _mm256_loadu_ps(r(7)),
    );
    let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
    let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
    let (t4, t5) = (_mm256_unpacklo_ps(r4, r5), _mm256_unpackhi_ps(r4, r5));
    let (t6, t7) = (_mm256_unpacklo_ps(r6, r7), _mm256_unpackhi_ps(r6, r7));
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// `*d += v` for one register, or `*d = v` when storing.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn add_to<const STORE: bool>(d: *mut f32, v: __m256) {
    if STORE {
        _mm256_storeu_ps(d, v);
    } else {
        _mm256_storeu_ps(d, _mm256_add_ps(_mm256_loadu_ps(d), v));
    }
}

/// `*d += v`, or `*d = v` when storing.
#[inline]
unsafe fn add_one<const STORE: bool>(d: *mut f32, v: f32) {
    if STORE {
        *d = v;
    } else {
        *d += v;
    }
}

/// `out[c·stride + x] += acc[x·16 + c]` (`=` when `STORE`) for 16 channels and `wo`
/// pixels: 8 × 8 register transposes (the scalar loop cost 15 % of a 3×3 layer with 17
/// input channels).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn add_transposed<const STORE: bool>(
    acc: &[f32],
    wo: usize,
    out: *mut f32,
    stride: usize,
) {
    assert!(acc.len() >= wo * super::CW, "channel-vector row buffer");
    let mut x0 = 0;
    while x0 + LANES <= wo {
        for half in 0..2 {
            let cols = transpose8(acc.as_ptr(), x0, half);
            for (c, v) in cols.iter().enumerate() {
                add_to::<STORE>(out.add((half * LANES + c) * stride + x0), *v);
            }
        }
        x0 += LANES;
    }
    for x in x0..wo {
        for c in 0..super::CW {
            add_one::<STORE>(out.add(c * stride + x), acc[x * super::CW + c]);
        }
    }
}

/// `out[c·stride + 2v + p] += acc_p[v·16 + c]` (`=` when `STORE`) for the even (`p = 0`)
/// and odd column phases of a `w`-pixel image row.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn add_interleaved<const STORE: bool>(
    even: &[f32],
    odd: &[f32],
    w: usize,
    out: *mut f32,
    stride: usize,
) {
    let half_w = w.div_ceil(2);
    assert!(
        even.len() >= half_w * super::CW && odd.len() >= half_w * super::CW,
        "channel-vector phase buffers"
    );
    let mut v0 = 0;
    while 2 * (v0 + LANES) <= w {
        for half in 0..2 {
            let e = transpose8(even.as_ptr(), v0, half);
            let o = transpose8(odd.as_ptr(), v0, half);
            for c in 0..LANES {
                let (lo, hi) = (
                    _mm256_unpacklo_ps(e[c], o[c]),
                    _mm256_unpackhi_ps(e[c], o[c]),
                );
                let d = out.add((half * LANES + c) * stride + 2 * v0);
                add_to::<STORE>(d, _mm256_permute2f128_ps::<0x20>(lo, hi));
                add_to::<STORE>(d.add(LANES), _mm256_permute2f128_ps::<0x31>(lo, hi));
            }
        }
        v0 += LANES;
    }
    for v in v0..half_w {
        for c in 0..super::CW {
            add_one::<STORE>(out.add(c * stride + 2 * v), even[v * super::CW + c]);
            if 2 * v + 1 < w {
                add_one::<STORE>(out.add(c * stride + 2 * v + 1), odd[v * super::CW + c]);
            }
        }
    }
}

/// Declares 12 accumulator registers loaded from `$p[0..96]` (named statements, not an
/// array or a closure: a closure would not inherit the caller's target features, and an
/// array made LLVM mirror the registers to the stack).
macro_rules! acc_load {
    ($p:expr, $($a:ident),+) => {
        let mut i = 0usize;
        $(
            let mut $a = _mm256_loadu_ps($p.add(i));
            i += LANES;
        )+
        let _ = i;
    };
}

/// Stores the 12 accumulator registers of [`acc_load`] back to `$p[0..96]`.
macro_rules! acc_store {
    ($p:expr, $($a:ident),+) => {
        let mut i = 0usize;
        $(
            _mm256_storeu_ps($p.add(i), $a);
            i += LANES;
        )+
        let _ = i;
    };
}

/// One pixel of a channel-vector tap: a broadcast and 2 FMAs.
macro_rules! fma_px {
    ($p:expr, $j:expr, $w0:ident, $w1:ident, $a0:ident, $a1:ident) => {
        let v = _mm256_broadcast_ss(&*$p.add($j));
        $a0 = _mm256_fmadd_ps(v, $w0, $a0);
        $a1 = _mm256_fmadd_ps(v, $w1, $a1);
    };
}

/// `acc [6 taps][16] += Σ_x src[offs[j] + S·x] · grad[x][16]` over the `grad.len() / 16`
/// pixels of a pass.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn filter_wide_tile<const S: usize>(
    src: *const f32,
    offs: &[usize],
    grad: &[f32],
    acc: &mut [f32],
) {
    assert!(offs.len() == 6 && acc.len() == 6 * super::CW, "filter tile");
    let a = acc.as_mut_ptr();
    acc_load!(a, a00, a01, a10, a11, a20, a21, a30, a31, a40, a41, a50, a51);
    let (p0, p1, p2) = (src.add(offs[0]), src.add(offs[1]), src.add(offs[2]));
    let (p3, p4, p5) = (src.add(offs[3]), src.add(offs[4]), src.add(offs[5]));
    for (x, gv) in grad.chunks_exact(super::CW).enumerate() {
        let g0 = _mm256_loadu_ps(gv.as_ptr());
        let g1 = _mm256_loadu_ps(gv.as_ptr().add(8));
        let i = S * x;
        fma_px!(p0, i, g0, g1, a00, a01);
        fma_px!(p1, i, g0, g1, a10, a11);
        fma_px!(p2, i, g0, g1, a20, a21);
        fma_px!(p3, i, g0, g1, a30, a31);
        fma_px!(p4, i, g0, g1, a40, a41);
        fma_px!(p5, i, g0, g1, a50, a51);
    }
    acc_store!(a, a00, a01, a10, a11, a20, a21, a30, a31, a40, a41, a50, a51);
}

/// 16 channels × 6 pixels at stride `S`: `acc [6][16] += Σ_taps w[tap] · src[off + S·j]`.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn wide_tile<const S: usize>(
    src: *const f32,
    offs: &[usize],
    w: &[f32],
    acc: *mut f32,
) {
    debug_assert_eq!(w.len(), offs.len() * super::CW);
    acc_load!(acc, a00, a01, a10, a11, a20, a21, a30, a31, a40, a41, a50, a51);
    let mut wp = w.as_ptr();
    for &off in offs {
        let p = src.add(off);
        let w0 = _mm256_loadu_ps(wp);
        let w1 = _mm256_loadu_ps(wp.add(8));
        fma_px!(p, 0, w0, w1, a00, a01);
        fma_px!(p, S, w0, w1, a10, a11);
        fma_px!(p, 2 * S, w0, w1, a20, a21);
        fma_px!(p, 3 * S, w0, w1, a30, a31);
        fma_px!(p, 4 * S, w0, w1, a40, a41);
        fma_px!(p, 5 * S, w0, w1, a50, a51);
        wp = wp.add(super::CW);
    }
    acc_store!(acc, a00, a01, a10, a11, a20, a21, a30, a31, a40, a41, a50, a51);
}

/// One channel of a tap: a broadcast and `NV` FMAs.
macro_rules! fma_chan {
    ($wp:expr, $c:expr, [$($x:ident),+], [$($a:ident),+]) => {
        let wv = _mm256_broadcast_ss(&*$wp.add($c));
        $($a = _mm256_fmadd_ps(wv, $x, $a);)+
    };
}

/// The 6 channels × 16 pixels of a full tile, summed over the taps of its pass.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum2(at: &Tile, offs: &[usize]) -> [__m256; 12] {
    let z = _mm256_setzero_ps();
    let (mut a00, mut a01, mut a10, mut a11, mut a20, mut a21) = (z, z, z, z, z, z);
    let (mut a30, mut a31, mut a40, mut a41, mut a50, mut a51) = (z, z, z, z, z, z);
    let mut wp = at.w;
    // One flat loop over (channel, ky, kx): the 1–4 tap sub-kernels of a strided
    // adjoint spent more on nested loop overhead than on FMAs.
    for &off in offs {
        let src = at.src.add(off);
        let x0 = _mm256_loadu_ps(src);
        let x1 = _mm256_loadu_ps(src.add(LANES));
        fma_chan!(wp, 0, [x0, x1], [a00, a01]);
        fma_chan!(wp, 1, [x0, x1], [a10, a11]);
        fma_chan!(wp, 2, [x0, x1], [a20, a21]);
        fma_chan!(wp, 3, [x0, x1], [a30, a31]);
        fma_chan!(wp, 4, [x0, x1], [a40, a41]);
        fma_chan!(wp, 5, [x0, x1], [a50, a51]);
        wp = wp.add(CO);
    }
    [a00, a01, a10, a11, a20, a21, a30, a31, a40, a41, a50, a51]
}

/// The 6 channels × 8 pixels of a tail tile.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum1(at: &Tile, offs: &[usize]) -> [__m256; 6] {
    let z = _mm256_setzero_ps();
    let (mut a0, mut a1, mut a2, mut a3, mut a4, mut a5) = (z, z, z, z, z, z);
    let mut wp = at.w;
    for &off in offs {
        let x = _mm256_loadu_ps(at.src.add(off));
        fma_chan!(wp, 0, [x], [a0]);
        fma_chan!(wp, 1, [x], [a1]);
        fma_chan!(wp, 2, [x], [a2]);
        fma_chan!(wp, 3, [x], [a3]);
        fma_chan!(wp, 4, [x], [a4]);
        fma_chan!(wp, 5, [x], [a5]);
        wp = wp.add(CO);
    }
    [a0, a1, a2, a3, a4, a5]
}
