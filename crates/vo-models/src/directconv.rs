//! Register-blocked direct convolution for f32 on x86-64 with AVX2 + FMA (issue 8).
//!
//! im2col + gemm spends most of its time on the high-resolution, few-channel layers (the first
//! and last DispNet blocks, the pose net's first conv) building columns 9–49× the image and
//! multiplying them at 17–35 GFLOP/s. Here the reduction over `(c, ky, kx)` runs in registers
//! instead: a tile of 6 output channels × 16 pixels is 12 AVX accumulators, and each tap costs
//! 2 unaligned loads, 6 broadcasts and 12 FMAs. The input is copied once into zero-padded rows
//! split by column phase (`x mod stride`), so stride 2 reads contiguous vectors too and no tap
//! needs a bounds check.
//!
//! A conv's input gradient (and a transposed conv's forward) is, for each output phase
//! `(y mod s, x mod s)`, a stride-1 conv of the gradient with the flipped, transposed taps of
//! that phase ([`adjoint`]). Stride 2 runs all four phases in one pass over one padded copy,
//! summing a tile's even- and odd-column phases in turn and storing them interleaved; the
//! weight gradient ([`filter`]) keeps 6 channels × 2 taps of vector sums over rows of pixels.
//!
//! Layers with whole 16-channel blocks of outputs (stride 1 or 2) take a second tile shape
//! instead ([`run_wide`]): 16 channels × 6 pixels, two weight registers and six input broadcasts
//! per tap. It computes no padding channels (the 6-channel tiles compute 18 for 16 and 36 for
//! 32), its weight loads are whole cache lines where the pixel loads are split across lines
//! nearly half the time, and it needs no phase-split copy at stride 2. Their weight gradients
//! likewise keep 6 taps × 16 channels in registers over a row's pixels ([`filter_wide`]), and
//! stride-2 adjoints onto 16-channel blocks run each phase as a channel-vector correlation
//! ([`adjoint2_wide`]).
//!
//! Callers go through [`available`] and fall back to im2col + gemm where it is false.

use rayon::prelude::*;

/// A conv `out [B, m, ho, wo] += w [m, c, kh, kw] ⋆ img [B, c, h, w]` with stride and padding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Shape {
    pub batch: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub padding: usize,
    pub m: usize,
    pub ho: usize,
    pub wo: usize,
}

/// Whether this CPU runs the direct kernels (AVX2 and FMA, detected once).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *OK.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Output channels per register tile.
const CO: usize = 6;
/// Pixels per AVX register.
const LANES: usize = 8;
/// Registers of pixels per full tile: 6 × 2 accumulators, 2 inputs and a broadcast fill 15 of
/// the 16 AVX registers (4 × 3 needed all 16, and LLVM spilled inside the loop).
const V: usize = 2;

/// Output channels per block of the channel-vector kernel ([`run_wide`]): two AVX registers.
const CW: usize = 16;
/// Pixels per tile of the channel-vector kernel: 6 × 2 accumulators, 2 weight registers and a
/// broadcast fill 15 of the 16 AVX registers.
const PX: usize = 6;
/// Bytes of one pass's weights in the channel-vector kernel: they stay in L1 while the pass
/// sweeps the row's pixel tiles.
const WIDE_PASS_BYTES: usize = 12 * 1024;

#[cfg(test)]
thread_local! {
    /// `Some(false)` makes tests take the pixel-vector kernel, to compare the two paths.
    static TEST_WIDE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// One kernel call: a correlation of `img [B, c, h, w]` with `[m, c, kh, kw]` taps, adding
/// onto `out [B, m, ho, wo]`; output `(y, x)` reads padded input `(s·y + ky, s·x + kx)`, padded
/// row `r` being input row `r − pad_top` (likewise columns).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Plan {
    batch: usize,
    c: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad_top: isize,
    pad_left: isize,
    m: usize,
    ho: usize,
    wo: usize,
}

/// The padded, phase-split input of one plan: `[B, c, hp, stride, ws]`.
struct Padded {
    data: Vec<f32>,
    /// Elements per channel plane (`hp · stride · ws`).
    plane: usize,
    /// Elements per padded row, all phases (`stride · ws`).
    row_step: usize,
    /// Offset of tap `(ci, ky, kx)` from its tile's first pixel in channel 0, padded row `s·y`.
    offs: Vec<usize>,
}

impl Shape {
    /// Panics unless the output grid fits the padded input.
    fn assert_geometry(&self) {
        assert!(
            self.ho == 0
                || self.wo == 0
                || ((self.ho - 1) * self.stride + self.kh <= self.h + 2 * self.padding
                    && (self.wo - 1) * self.stride + self.kw <= self.w + 2 * self.padding),
            "directconv geometry {self:?}"
        );
    }

    /// The plan of this conv: symmetric padding.
    fn plan(&self) -> Plan {
        Plan {
            batch: self.batch,
            c: self.c,
            h: self.h,
            w: self.w,
            kh: self.kh,
            kw: self.kw,
            stride: self.stride,
            pad_top: self.padding as isize,
            pad_left: self.padding as isize,
            m: self.m,
            ho: self.ho,
            wo: self.wo,
        }
    }
}

impl Plan {
    /// Grid width rounded up to whole registers.
    fn wo_round(&self) -> usize {
        self.wo.div_ceil(LANES) * LANES
    }

    /// Copies `img` into zero-padded rows, each split into `stride` column phases.
    fn pad(&self, img: &[f32]) -> Padded {
        let s = self.stride;
        let hp = (self.ho - 1) * s + self.kh;
        // Tap kx of grid column x reads phase kx % s at column x + kx / s.
        let ws = self.wo_round() + (self.kw - 1) / s + 1;
        let plane = hp * s * ws;
        let mut data = take_buffer(self.batch * self.c * plane);
        let (pt, pl, w) = (self.pad_top, self.pad_left, self.w as isize);
        data.par_chunks_mut(plane.max(1))
            .zip(img.par_chunks((self.h * self.w).max(1)))
            .for_each(|(dst, src)| {
                // The buffer is recycled: every element is written, zeros included.
                for (r, row) in dst.chunks_exact_mut(s * ws).enumerate() {
                    let ir = r as isize - pt;
                    if ir < 0 || ir >= self.h as isize {
                        row.fill(0.0);
                        continue;
                    }
                    let src_row = &src[ir as usize * self.w..(ir as usize + 1) * self.w];
                    // Phase f, column u holds input column s·u + f − pad_left.
                    for (f, phase) in row.chunks_exact_mut(ws).enumerate() {
                        let f = f as isize;
                        // Columns u in [lo, hi) read inside the input row.
                        let up = |v: isize| (v.max(0) as usize).div_ceil(s);
                        let lo = up(pl - f).min(ws);
                        let hi = up(w + pl - f).clamp(lo, ws);
                        phase[..lo].fill(0.0);
                        phase[hi..].fill(0.0);
                        let first = ((s * lo) as isize + f - pl) as usize;
                        if s == 1 {
                            phase[lo..hi].copy_from_slice(&src_row[first..first + hi - lo]);
                        } else if s == 2 {
                            // Fixed-stride pairs vectorise (a shuffle); `step_by` did not.
                            let src = &src_row[first..];
                            let n = hi - lo;
                            let pairs = (src.len() / 2).min(n);
                            for (d, p) in phase[lo..lo + pairs].iter_mut().zip(src.chunks_exact(2))
                            {
                                *d = p[0];
                            }
                            if pairs < n {
                                phase[lo + pairs] = src[2 * pairs];
                            }
                        } else {
                            let cols = src_row[first..].iter().step_by(s);
                            for (d, &v) in phase[lo..hi].iter_mut().zip(cols) {
                                *d = v;
                            }
                        }
                    }
                }
            });
        let offs = (0..self.c)
            .flat_map(|ci| {
                (0..self.kh).flat_map(move |ky| {
                    (0..self.kw).map(move |kx| ci * plane + ky * s * ws + (kx % s) * ws + kx / s)
                })
            })
            .collect();
        Padded {
            data,
            plane,
            row_step: s * ws,
            offs,
        }
    }

    /// `w [m, c, kh, kw]` as `[m/CO blocks, c, kh, kw, CO]` (zero channels past m).
    fn pack(&self, w: &[f32]) -> Vec<f32> {
        pack_blocks(w, self.m, self.c * self.kh * self.kw, CO)
    }
}

impl Plan {
    /// Whether a stride-2 adjoint of this conv (its input gradient, with `c` channels) takes
    /// the channel-vector kernel ([`adjoint2_wide`]).
    fn wide_adjoint2(&self) -> bool {
        let ok = self.c.is_multiple_of(CW);
        #[cfg(test)]
        if TEST_WIDE.with(|t| t.get()) == Some(false) {
            return false;
        }
        ok
    }

    /// Whether [`run`] takes the channel-vector kernel: whole 16-channel blocks (the 6-channel
    /// pixel-vector tiles compute 18 channels for 16 and 36 for 32) at stride 1 or 2.
    fn wide(&self) -> bool {
        let ok = self.m.is_multiple_of(CW) && (self.stride == 1 || self.stride == 2);
        #[cfg(test)]
        if TEST_WIDE.with(|t| t.get()) == Some(false) {
            return false;
        }
        ok
    }
}

/// The zero-padded input of the channel-vector kernel, `[B, c, hp, wp]` (no phase split: its
/// input loads are scalar broadcasts, which read stride-2 columns as cheaply as contiguous
/// ones). Row `r` is input row `r − pad_top`, column `u` input column `u − pad_left`.
struct PlainPad {
    data: Vec<f32>,
    hp: usize,
    wp: usize,
}

/// Copies `img` into [`PlainPad`] rows wide enough for `wo_pad` output columns.
fn pad_plain(g: &Plan, img: &[f32], wo_pad: usize) -> PlainPad {
    let s = g.stride;
    let hp = (g.ho - 1) * s + g.kh;
    let wp = (wo_pad - 1) * s + g.kw;
    let mut data = take_buffer(g.batch * g.c * hp * wp);
    let (pt, pl, w) = (g.pad_top, g.pad_left, g.w as isize);
    // Columns u in [lo, hi) read inside an input row.
    let lo = pl.clamp(0, wp as isize) as usize;
    let hi = (w + pl).clamp(lo as isize, wp as isize) as usize;
    data.par_chunks_mut((hp * wp).max(1))
        .zip(img.par_chunks((g.h * g.w).max(1)))
        .for_each(|(dst, src)| {
            // The buffer is recycled: every element is written, zeros included.
            for (r, row) in dst.chunks_exact_mut(wp).enumerate() {
                let ir = r as isize - pt;
                if ir < 0 || ir >= g.h as isize || lo == hi {
                    row.fill(0.0);
                    continue;
                }
                let first = ir as usize * g.w + (lo as isize - pl) as usize;
                row[..lo].fill(0.0);
                row[lo..hi].copy_from_slice(&src[first..first + hi - lo]);
                row[hi..].fill(0.0);
            }
        });
    PlainPad { data, hp, wp }
}

/// Starts a channel-vector row buffer `[pixel][16]` for block `blk`: zeros when the sums are
/// added onto the output, the block's bias (zero past its end) when they are stored.
fn start_sums(acc: &mut [f32], bias: Option<&[f32]>, blk: usize) {
    match bias {
        None => acc.fill(0.0),
        Some(bias) => {
            let lanes: [f32; CW] =
                std::array::from_fn(|l| bias.get(blk * CW + l).copied().unwrap_or(0.0));
            for px in acc.chunks_exact_mut(CW) {
                px.copy_from_slice(&lanes);
            }
        }
    }
}

/// `w ⋆ img + bias` (`bias [m]`, or empty for none) into a fresh buffer when the
/// channel-vector kernel takes conv `g`: it then stores every output element once, with no
/// bias pre-fill and no read-back of the output. `None` when another kernel would run.
pub(crate) fn conv_fresh(g: &Shape, img: &[f32], w: &[f32], bias: &[f32]) -> Option<Vec<f32>> {
    let plan = g.plan();
    if !available() || !plan.wide() || !(bias.is_empty() || bias.len() == g.m) {
        return None;
    }
    g.assert_geometry();
    assert_eq!(img.len(), g.batch * g.c * g.h * g.w, "directconv input");
    assert_eq!(w.len(), g.m * g.c * g.kh * g.kw, "directconv weight");
    fresh(g.batch * g.m * g.ho * g.wo, |ptr| {
        run_wide(&plan, img, w, ptr, Some(bias))
    })
}

/// The adjoint of conv `g` plus `bias [c]` (or empty) into a fresh buffer, as [`conv_fresh`]:
/// `None` when the channel-vector kernels do not take it.
pub(crate) fn adjoint_fresh(g: &Shape, src: &[f32], w: &[f32], bias: &[f32]) -> Option<Vec<f32>> {
    if !available() || !(bias.is_empty() || bias.len() == g.c) {
        return None;
    }
    assert_eq!(
        src.len(),
        g.batch * g.m * g.ho * g.wo,
        "directconv adjoint input"
    );
    assert_eq!(
        w.len(),
        g.m * g.c * g.kh * g.kw,
        "directconv adjoint weight"
    );
    let n = g.batch * g.c * g.h * g.w;
    match g.stride {
        1 => {
            let plan = adjoint1_plan(g);
            if !plan.wide() {
                return None;
            }
            let taps = phase_taps(g, w, (0, g.kh), (0, g.kw));
            fresh(n, |ptr| run_wide(&plan, src, &taps, ptr, Some(bias)))
        }
        2 if g.plan().wide_adjoint2() && phase_plan(g).is_some() => {
            fresh(n, |ptr| adjoint2_wide(g, src, w, ptr, Some(bias)))
        }
        _ => None,
    }
}

/// A buffer of `n` elements every one of which `write` stores (through the pointer) before it
/// returns.
fn fresh(n: usize, write: impl FnOnce(OutPtr)) -> Option<Vec<f32>> {
    if n == 0 {
        return Some(Vec::new());
    }
    let mut out: Vec<f32> = Vec::with_capacity(n);
    write(OutPtr(out.as_mut_ptr()));
    // SAFETY: the channel-vector kernels in store mode write every output element (all
    // blocks of channels, every row, every pixel up to the row's width) exactly once.
    unsafe { out.set_len(n) };
    Some(out)
}

/// `run` with 16 output channels × 6 pixels per tile: each tap loads two registers of weights
/// (whole cache lines, never split) and broadcasts six input pixels. A task is one output row;
/// per channel block it sums into a `[pixel][16]` row buffer, pass by pass over input channels
/// (a pass's weights stay in L1), then adds the buffer, transposed, onto `out`.
fn run_wide(g: &Plan, img: &[f32], w: &[f32], ptr: OutPtr, bias: Option<&[f32]>) {
    let wo_pad = g.wo.div_ceil(PX) * PX;
    let padded = pad_plain(g, img, wo_pad);
    let (hp, wp) = (padded.hp, padded.wp);
    let kk = g.kh * g.kw;
    let taps = g.c * kk;
    let blocks = g.m / CW;
    let packed = pack_blocks(w, g.m, taps, CW);
    let offs: Vec<usize> = (0..g.c)
        .flat_map(|ci| (0..g.kh).flat_map(move |ky| (0..g.kw).map(move |kx| (ci, ky, kx))))
        .map(|(ci, ky, kx)| (ci * hp + ky) * wp + kx)
        .collect();
    // Passes of equal size: 65 channels in passes of 21 left a 2-channel pass whose tiles
    // spent more on loading and storing their accumulators than on FMAs.
    let passes =
        g.c.div_ceil((WIDE_PASS_BYTES / (kk * CW * 4)).clamp(1, g.c));
    let chunk = g.c.div_ceil(passes);
    let plane_out = g.ho * g.wo;
    (0..g.batch * g.ho).into_par_iter().for_each_init(
        || vec![0.0f32; wo_pad * CW],
        |acc, task| {
            let (b, y) = (task / g.ho, task % g.ho);
            let base = padded.data[(b * g.c * hp + y * g.stride) * wp..].as_ptr();
            for blk in 0..blocks {
                start_sums(acc, bias, blk);
                for c0 in (0..g.c).step_by(chunk) {
                    let (t0, t1) = (c0 * kk, (c0 + chunk).min(g.c) * kk);
                    let wts = &packed[(blk * taps + t0) * CW..(blk * taps + t1) * CW];
                    for x0 in (0..wo_pad).step_by(PX) {
                        // SAFETY: AVX2/FMA checked by the caller's `available`; the tile's
                        // loads stay inside the padded rows (wp covers wo_pad columns), and
                        // it writes only its own PX·CW entries of this task's buffer.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            let src = base.add(x0 * g.stride);
                            let a = acc.as_mut_ptr().add(x0 * CW);
                            if g.stride == 1 {
                                avx::wide_tile::<1>(src, &offs[t0..t1], wts, a)
                            } else {
                                avx::wide_tile::<2>(src, &offs[t0..t1], wts, a)
                            }
                        }
                    }
                }
                let at = (b * g.m + blk * CW) * plane_out + y * g.wo;
                // SAFETY: AVX2 checked by the caller; task (b, y) alone writes row y of image
                // b's planes, and the buffer holds wo_pad ≥ wo pixels.
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    if bias.is_some() {
                        avx::add_transposed::<true>(acc, g.wo, ptr.get().add(at), plane_out)
                    } else {
                        avx::add_transposed::<false>(acc, g.wo, ptr.get().add(at), plane_out)
                    }
                }
            }
        },
    );
    give_buffer(padded.data);
}

/// Padded-input buffers kept between calls: a fresh multi-megabyte allocation costs a page
/// fault per 4 KiB on first touch (15–20 ms for the full-resolution layers, as much as the
/// convolution itself).
static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

/// A buffer of `len` elements (contents unspecified) from [`POOL`], or a new one.
fn take_buffer(len: usize) -> Vec<f32> {
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    let best = (0..pool.len())
        .filter(|&i| pool[i].capacity() >= len)
        .min_by_key(|&i| pool[i].capacity());
    let mut v = match best {
        Some(i) => pool.swap_remove(i),
        None => pool.pop().unwrap_or_default(),
    };
    drop(pool);
    v.resize(len, 0.0);
    v
}

/// Returns a buffer to [`POOL`] (at most four are kept).
fn give_buffer(v: Vec<f32>) {
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if pool.len() < 4 {
        pool.push(v);
    }
}

/// A raw output pointer shared by tasks that write disjoint rows.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);

impl OutPtr {
    /// The pointer (a method, so closures capture the whole `Sync` wrapper).
    fn get(self) -> *mut f32 {
        self.0
    }
}
// SAFETY: every task writes a distinct set of output rows (see `run` and `adjoint2`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// `out [B, m, ho, wo] += w ⋆ img` (out already holds the bias). Panics if [`available`] is
/// false or the slices do not match `g`.
pub(crate) fn conv(g: &Shape, img: &[f32], w: &[f32], out: &mut [f32]) {
    assert!(available(), "directconv::conv without AVX2/FMA");
    assert_eq!(out.len(), g.batch * g.m * g.ho * g.wo, "directconv output");
    g.assert_geometry();
    run(&g.plan(), img, w, out);
}

/// The adjoint of conv `g` (its input gradient; a transposed conv's forward):
/// `img [B, c, h, w] += wᵀ ⋆ src [B, m, ho, wo]` (img already holds the bias).
pub(crate) fn adjoint(g: &Shape, src: &[f32], w: &[f32], img: &mut [f32]) {
    assert!(available(), "directconv::adjoint without AVX2/FMA");
    assert_eq!(
        img.len(),
        g.batch * g.c * g.h * g.w,
        "directconv adjoint output"
    );
    match g.stride {
        1 => run(
            &adjoint1_plan(g),
            src,
            &phase_taps(g, w, (0, g.kh), (0, g.kw)),
            img,
        ),
        2 if g.plan().wide_adjoint2() => adjoint2_wide(g, src, w, OutPtr(img.as_mut_ptr()), None),
        2 => adjoint2(g, src, w, img),
        s => panic!("directconv::adjoint at stride {s} (only 1 and 2 are implemented)"),
    }
}

/// The plan of a stride-1 conv's adjoint: output pixel y reads taps ky from gradient row
/// y + p − ky, a correlation with the flipped taps and padding k − 1 − p (negative when p ≥ k,
/// which the plan allows).
fn adjoint1_plan(g: &Shape) -> Plan {
    Plan {
        batch: g.batch,
        c: g.m,
        h: g.ho,
        w: g.wo,
        kh: g.kh,
        kw: g.kw,
        stride: 1,
        pad_top: g.kh as isize - 1 - g.padding as isize,
        pad_left: g.kw as isize - 1 - g.padding as isize,
        m: g.c,
        ho: g.h,
        wo: g.w,
    }
}

/// Output phase `a` (of `s`) along an axis with `k` taps, padding `p` and `n` output pixels:
/// `(r, T, count, pad)`. Output pixel `s·u + a` reads kernel taps `s·t + r` (`t < T`) from
/// gradient pixel `u + d − t`; reversing `t` makes it a correlation with padding `T − 1 − d`.
/// `None` when the phase has no taps or no pixels.
fn phase_of(
    s: usize,
    p: usize,
    a: usize,
    k: usize,
    n: usize,
) -> Option<(usize, usize, usize, isize)> {
    let r = (a + p) % s;
    let taps = k.saturating_sub(r).div_ceil(s);
    let count = n.saturating_sub(a).div_ceil(s);
    let d = ((a + p - r) / s) as isize;
    (taps > 0 && count > 0).then_some((r, taps, count, taps as isize - 1 - d))
}

/// The taps of output phase `(ry, ty) × (rx, tx)` of conv `g`'s adjoint, as `[c, m, ty, tx]`:
/// tap `(i, j)` is kernel tap `(s·(ty−1−i) + ry, s·(tx−1−j) + rx)` with the channels swapped.
fn phase_taps(
    g: &Shape,
    w: &[f32],
    (ry, ty): (usize, usize),
    (rx, tx): (usize, usize),
) -> Vec<f32> {
    let (s, kk) = (g.stride, g.kh * g.kw);
    let mut taps = vec![0.0f32; g.c * g.m * ty * tx];
    for co in 0..g.m {
        for ci in 0..g.c {
            for i in 0..ty {
                for j in 0..tx {
                    let (ky, kx) = (s * (ty - 1 - i) + ry, s * (tx - 1 - j) + rx);
                    taps[((ci * g.m + co) * ty + i) * tx + j] =
                        w[(co * g.c + ci) * kk + ky * g.kw + kx];
                }
            }
        }
    }
    taps
}

/// `w [m, taps]` as `[m/lanes blocks, taps, lanes]` (zero channels past m): [`CO`] for the
/// pixel-vector tiles, [`CW`] for the channel-vector ones.
fn pack_blocks(w: &[f32], m: usize, taps: usize, lanes: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; m.div_ceil(lanes) * taps * lanes];
    for co in 0..m {
        let (blk, lane) = (co / lanes, co % lanes);
        for t in 0..taps {
            out[(blk * taps + t) * lanes + lane] = w[co * taps + t];
        }
    }
    out
}

/// One output phase `(a, b)` of a stride-2 adjoint: its packed taps and their offsets in the
/// shared padded gradient.
struct Phase2 {
    /// `[c/CO blocks, m, ty, tx, CO]`.
    packed: Vec<f32>,
    /// Offset of tap `(co, t'y, t'x)` from a tile's first grid pixel.
    offs: Vec<usize>,
    /// Taps per gradient channel (`ty · tx`).
    per: usize,
}

/// A stride-2 adjoint's output phases along rows and columns (see [`phase_of`]).
type Phases = [Option<(usize, usize, usize, isize)>; 2];

/// The shared stride-1 plan of a stride-2 adjoint's four phases over one padded copy of the
/// gradient, its row and column phases and the copy's top and left padding; `None` when
/// nothing is written.
fn phase_plan(g: &Shape) -> Option<(Plan, Phases, Phases, isize, isize)> {
    let rows = [0, 1].map(|a| phase_of(2, g.padding, a, g.kh, g.h));
    let cols = [0, 1].map(|b| phase_of(2, g.padding, b, g.kw, g.w));
    if g.batch == 0
        || g.c == 0
        || rows.iter().all(Option::is_none)
        || cols.iter().all(Option::is_none)
    {
        return None;
    }
    let top = rows.iter().flatten().map(|x| x.3).max().unwrap_or(0).max(0);
    let left = cols.iter().flatten().map(|x| x.3).max().unwrap_or(0).max(0);
    let ext = |v: &Phases, pad: isize| {
        v.iter()
            .flatten()
            .map(|x| (pad - x.3) as usize + x.1)
            .max()
            .unwrap_or(1)
    };
    let plan = Plan {
        batch: g.batch,
        c: g.m,
        h: g.ho,
        w: g.wo,
        kh: ext(&rows, top),
        kw: ext(&cols, left),
        stride: 1,
        pad_top: top,
        pad_left: left,
        m: g.c,
        ho: g.h.div_ceil(2),
        wo: g.w.div_ceil(2),
    };
    Some((plan, rows, cols, top, left))
}

/// The stride-2 adjoint in one pass: the gradient is padded once, and for each image row the
/// even- and odd-column phases of a tile are summed in turn and stored interleaved (no
/// per-phase copies, no interleaving pass; 2–3× four separate phase convolutions).
fn adjoint2(g: &Shape, src: &[f32], w: &[f32], img: &mut [f32]) {
    let Some((plan, rows, cols, top, left)) = phase_plan(g) else {
        return;
    };
    let padded = plan.pad(src);
    let phases: Vec<Option<Phase2>> = (0..4)
        .map(|ab| {
            let (ry, ty, _, py) = rows[ab / 2]?;
            let (rx, tx, _, px) = cols[ab % 2]?;
            let taps = phase_taps(g, w, (ry, ty), (rx, tx));
            let (dy, dx) = ((top - py) as usize, (left - px) as usize);
            let offs = (0..g.m)
                .flat_map(|co| {
                    let base = co * padded.plane;
                    (0..ty).flat_map(move |i| (0..tx).map(move |j| (i, j, base)))
                })
                .map(|(i, j, base)| base + (dy + i) * padded.row_step + dx + j)
                .collect();
            Some(Phase2 {
                packed: pack_blocks(&taps, g.c, g.m * ty * tx, CO),
                offs,
                per: ty * tx,
            })
        })
        .collect();
    let ptr = OutPtr(img.as_mut_ptr());
    (0..g.batch * plan.ho).into_par_iter().for_each(|task| {
        let (b, u) = (task / plan.ho, task % plan.ho);
        for a in 0..2 {
            if 2 * u + a >= g.h {
                continue;
            }
            let pair = [phases[2 * a].as_ref(), phases[2 * a + 1].as_ref()];
            // SAFETY: AVX2/FMA checked by the caller's `available`; task (b, u) writes only
            // image rows 2u and 2u + 1 of image b, and every load stays in the padded rows.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                avx::adjoint2_row(
                    &plan,
                    &padded,
                    pair,
                    b,
                    (u, 2 * u + a),
                    (g.h, g.w),
                    ptr.get(),
                )
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (b, ptr.get(), &pair);
        }
    });
    give_buffer(padded.data);
}

/// One output phase of [`adjoint2_wide`].
struct WidePhase {
    /// `[c/16 blocks, m, ty, tx, 16]`.
    packed: Vec<f32>,
    /// Offset of tap `(ci, t'y, t'x)` from a tile's first grid pixel in the padded gradient.
    offs: Vec<usize>,
    /// Taps per gradient channel (`ty · tx`).
    per: usize,
}

/// [`adjoint2`] with 16 output channels as the vector lanes: each phase is a stride-1
/// channel-vector correlation over the half-resolution grid into a `[pixel][16]` row buffer, and
/// a row's even- and odd-column phases are added back transposed and interleaved.
fn adjoint2_wide(g: &Shape, src: &[f32], w: &[f32], ptr: OutPtr, bias: Option<&[f32]>) {
    let Some((plan, rows, cols, top, left)) = phase_plan(g) else {
        return;
    };
    let wo_pad = plan.wo.div_ceil(PX) * PX;
    let padded = pad_plain(&plan, src, wo_pad);
    let (hp, wp) = (padded.hp, padded.wp);
    let blocks = g.c / CW;
    let phases: Vec<Option<WidePhase>> = (0..4)
        .map(|ab| {
            let (ry, ty, _, py) = rows[ab / 2]?;
            let (rx, tx, _, px) = cols[ab % 2]?;
            let taps = phase_taps(g, w, (ry, ty), (rx, tx));
            let (dy, dx) = ((top - py) as usize, (left - px) as usize);
            let n = g.m * ty * tx;
            let packed = pack_blocks(&taps, g.c, n, CW);
            let offs = (0..g.m)
                .flat_map(|ci| (0..ty).flat_map(move |i| (0..tx).map(move |j| (ci, i, j))))
                .map(|(ci, i, j)| (ci * hp + dy + i) * wp + dx + j)
                .collect();
            Some(WidePhase {
                packed,
                offs,
                per: ty * tx,
            })
        })
        .collect();
    let most = phases.iter().flatten().map(|p| p.per).max().unwrap_or(1);
    let passes =
        g.m.div_ceil((WIDE_PASS_BYTES / (most * CW * 4)).clamp(1, g.m));
    let chunk = g.m.div_ceil(passes);
    let plane = g.h * g.w;
    (0..g.batch * plan.ho).into_par_iter().for_each_init(
        || [vec![0.0f32; wo_pad * CW], vec![0.0f32; wo_pad * CW]],
        |acc, task| {
            let (b, u) = (task / plan.ho, task % plan.ho);
            let base = padded.data[(b * g.m * hp + u) * wp..].as_ptr();
            for a in 0..2 {
                let iy = 2 * u + a;
                if iy >= g.h {
                    continue;
                }
                for blk in 0..blocks {
                    for (bb, sum) in acc.iter_mut().enumerate() {
                        start_sums(sum, bias, blk);
                        let Some(WidePhase { packed, offs, per }) = &phases[2 * a + bb] else {
                            continue;
                        };
                        let n = g.m * per;
                        for c0 in (0..g.m).step_by(chunk) {
                            let (t0, t1) = (c0 * per, (c0 + chunk).min(g.m) * per);
                            let wts = &packed[(blk * n + t0) * CW..(blk * n + t1) * CW];
                            for x0 in (0..wo_pad).step_by(PX) {
                                // SAFETY: AVX2/FMA checked by `adjoint`'s `available`; the
                                // tile's loads stay inside the padded rows (wp covers wo_pad
                                // columns plus the phase's taps) and it writes only its own
                                // PX·CW entries of this task's buffer.
                                #[cfg(target_arch = "x86_64")]
                                unsafe {
                                    let a = sum.as_mut_ptr().add(x0 * CW);
                                    avx::wide_tile::<1>(base.add(x0), &offs[t0..t1], wts, a)
                                }
                            }
                        }
                    }
                    let at = (b * g.c + blk * CW) * plane + iy * g.w;
                    // SAFETY: AVX2 checked by `adjoint`; task (b, u) alone writes image rows
                    // 2u and 2u + 1 of image b, and each buffer holds wo_pad ≥ ⌈w/2⌉ pixels.
                    #[cfg(target_arch = "x86_64")]
                    unsafe {
                        let o = ptr.get().add(at);
                        if bias.is_some() {
                            avx::add_interleaved::<true>(&acc[0], &acc[1], g.w, o, plane)
                        } else {
                            avx::add_interleaved::<false>(&acc[0], &acc[1], g.w, o, plane)
                        }
                    }
                }
            }
        },
    );
    give_buffer(padded.data);
}

/// Runs one plan: `out += taps ⋆ img` on its grid.
fn run(g: &Plan, img: &[f32], w: &[f32], out: &mut [f32]) {
    assert_eq!(img.len(), g.batch * g.c * g.h * g.w, "directconv input");
    assert_eq!(w.len(), g.m * g.c * g.kh * g.kw, "directconv weight");
    assert_eq!(out.len(), g.batch * g.m * g.ho * g.wo, "directconv output");
    if g.ho == 0 || g.wo == 0 || g.m == 0 || g.batch == 0 {
        return;
    }
    assert!(
        g.kh >= 1
            && g.kw >= 1
            && g.stride >= 1
            && (g.stride == 1 || (g.pad_top >= 0 && g.pad_left >= 0)),
        "directconv plan {g:?}"
    );
    if g.wide() {
        run_wide(g, img, w, OutPtr(out.as_mut_ptr()), None);
        return;
    }
    let padded = g.pad(img);
    let packed = g.pack(w);
    let ptr = OutPtr(out.as_mut_ptr());
    (0..g.batch * g.ho).into_par_iter().for_each(|task| {
        let (b, y) = (task / g.ho, task % g.ho);
        // SAFETY: AVX2 and FMA were checked by `available`; task (b, y) writes only grid row y
        // of image b (distinct output pixels), and the asserts above bound every index.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx::row(g, &padded, &packed, b, y, ptr.get())
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (b, y, ptr.get(), &padded, &packed);
    });
    give_buffer(padded.data);
}

/// The weight gradient of conv `g`: `dw [m, c, kh, kw] = Σ_b Σ_p src[b, :, p] · img[b, :, p + tap]`
/// (`src` is the gradient of the conv's output). Tiles of 6 output channels × 2 taps keep 12
/// vector accumulators over a block of output rows, then fold them into a per-thread sum.
pub(crate) fn filter(g: &Shape, src: &[f32], img: &[f32]) -> Vec<f32> {
    assert!(available(), "directconv::filter without AVX2/FMA");
    assert_eq!(
        src.len(),
        g.batch * g.m * g.ho * g.wo,
        "directconv filter gradient"
    );
    assert_eq!(
        img.len(),
        g.batch * g.c * g.h * g.w,
        "directconv filter input"
    );
    let taps = g.c * g.kh * g.kw;
    if g.ho == 0 || g.wo == 0 || g.batch == 0 || g.m == 0 || taps == 0 {
        return vec![0.0; g.m * taps];
    }
    let plan = g.plan();
    if plan.wide() {
        return filter_wide(&plan, src, img);
    }
    let padded = plan.pad(img);
    // The gradient with rows padded to whole registers (zeros past wo add nothing).
    let wr = plan.wo_round();
    let blocks = g.m.div_ceil(CO);
    let mut grad = take_buffer(g.batch * blocks * CO * g.ho * wr);
    grad.par_chunks_mut(wr).enumerate().for_each(|(row, dst)| {
        let (plane, y) = (row / g.ho, row % g.ho);
        let (b, co) = (plane / (blocks * CO), plane % (blocks * CO));
        if co < g.m {
            let at = ((b * g.m + co) * g.ho + y) * g.wo;
            dst[..g.wo].copy_from_slice(&src[at..at + g.wo]);
            dst[g.wo..].fill(0.0);
        } else {
            dst.fill(0.0);
        }
    });
    // Output rows per block: about 512 pixels, so the 6 gradient rows of a tile stay in L1.
    let rows = (512 / wr).clamp(1, g.ho);
    let per_image = g.ho.div_ceil(rows);
    let mut sum = (0..g.batch * per_image)
        .into_par_iter()
        .with_min_len(4)
        .fold(
            || vec![0.0f32; blocks * CO * taps],
            |mut acc, blk| {
                let (b, y0) = (blk / per_image, blk % per_image * rows);
                let ys = y0..(y0 + rows).min(g.ho);
                // SAFETY: AVX2/FMA checked above; every load stays inside the padded input
                // and gradient rows (see `Plan::pad` and the row padding above).
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    avx::filter_block(&plan, &padded, &grad, b, ys, &mut acc)
                }
                #[cfg(not(target_arch = "x86_64"))]
                let _ = (b, ys, &padded, &grad);
                acc
            },
        )
        .reduce(
            || vec![0.0f32; blocks * CO * taps],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    *x += y;
                }
                a
            },
        );
    give_buffer(grad);
    give_buffer(padded.data);
    sum.truncate(g.m * taps);
    sum
}

/// Taps per tile of the channel-vector weight gradient.
const TAPS_W: usize = 6;
/// Output pixels per pass of the channel-vector weight gradient: the pass's gradient
/// (`16 × 128` floats, 8 KiB) stays in L1 while every tap group sweeps it.
const FILTER_PASS_PX: usize = 128;

/// [`filter`] with 16 output channels as the vector lanes: a tile keeps 6 taps × 16 channels
/// in 12 registers over a row's pixels, loading two registers of gradient (from a
/// `[pixel][16]` copy) and broadcasting six input pixels per output pixel.
fn filter_wide(g: &Plan, src: &[f32], img: &[f32]) -> Vec<f32> {
    let padded = pad_plain(g, img, g.wo);
    let (hp, wp) = (padded.hp, padded.wp);
    let kk = g.kh * g.kw;
    let taps = g.c * kk;
    let blocks = g.m / CW;
    let plane = g.ho * g.wo;
    // The gradient as [B, blocks, ho, wo, 16].
    let mut grad = take_buffer(g.batch * g.m * plane);
    grad.par_chunks_mut(g.wo * CW)
        .enumerate()
        .for_each(|(row, dst)| {
            let (bb, y) = (row / g.ho, row % g.ho);
            let (b, blk) = (bb / blocks, bb % blocks);
            for lane in 0..CW {
                let at = ((b * g.m + blk * CW + lane) * g.ho + y) * g.wo;
                for (x, v) in src[at..at + g.wo].iter().enumerate() {
                    dst[x * CW + lane] = *v;
                }
            }
        });
    let groups = taps.div_ceil(TAPS_W);
    // A short last group repeats its last tap; the copy's sums are dropped.
    let offs: Vec<usize> = (0..groups * TAPS_W)
        .map(|t| {
            let t = t.min(taps - 1);
            let (ci, k) = (t / kk, t % kk);
            (ci * hp + k / g.kw) * wp + k % g.kw
        })
        .collect();
    let per_block = groups * TAPS_W * CW;
    let sum = (0..g.batch * g.ho)
        .into_par_iter()
        .fold(
            || vec![0.0f32; blocks * per_block],
            |mut acc, task| {
                let (b, y) = (task / g.ho, task % g.ho);
                let base = padded.data[(b * g.c * hp + y * g.stride) * wp..].as_ptr();
                for x0 in (0..g.wo).step_by(FILTER_PASS_PX) {
                    let n = FILTER_PASS_PX.min(g.wo - x0);
                    for blk in 0..blocks {
                        let at = (((b * blocks + blk) * g.ho + y) * g.wo + x0) * CW;
                        let gr = &grad[at..at + n * CW];
                        for (grp, o) in offs.chunks_exact(TAPS_W).enumerate() {
                            let a = &mut acc[blk * per_block + grp * TAPS_W * CW..][..TAPS_W * CW];
                            // SAFETY: AVX2/FMA checked by `filter`; the tile reads n pixels
                            // at stride s from each tap's padded row (wp covers wo columns).
                            #[cfg(target_arch = "x86_64")]
                            unsafe {
                                let src = base.add(x0 * g.stride);
                                if g.stride == 1 {
                                    avx::filter_wide_tile::<1>(src, o, gr, a)
                                } else {
                                    avx::filter_wide_tile::<2>(src, o, gr, a)
                                }
                            }
                        }
                    }
                }
                acc
            },
        )
        .reduce(
            || vec![0.0f32; blocks * per_block],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    *x += y;
                }
                a
            },
        );
    give_buffer(grad);
    give_buffer(padded.data);
    let mut dw = vec![0.0f32; g.m * taps];
    for co in 0..g.m {
        let (blk, lane) = (co / CW, co % CW);
        for t in 0..taps {
            dw[co * taps + t] = sum[blk * per_block + t * CW + lane];
        }
    }
    dw
}

#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{Padded, Plan, CO, LANES, V};
    use std::arch::x86_64::*;
    use std::ops::Range;

    /// One output row `y` of image `b`, every channel block and pixel tile.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row(
        g: &Plan,
        p: &Padded,
        packed: &[f32],
        b: usize,
        y: usize,
        out: *mut f32,
    ) {
        let (kk, n_taps) = (g.kh * g.kw, g.c * g.kh * g.kw);
        let full = g.wo / (V * LANES);
        let singles = (g.wo - full * V * LANES).div_ceil(LANES);
        let base = p
            .data
            .as_ptr()
            .add(b * g.c * p.plane + y * g.stride * p.row_step);
        // Input channels per pass: one tile's input (about 8 KiB) stays in L1 while every
        // channel block reuses it; only the weights stream from L2, in order.
        let chunk = (8192 / (4 * g.kh * (V * LANES + g.kw))).clamp(1, g.c);
        for c0 in (0..g.c).step_by(chunk) {
            let offs = &p.offs[c0 * kk..(c0 + chunk).min(g.c) * kk];
            let x0s = (0..full)
                .map(|t| (t * V * LANES, V))
                .chain((0..singles).map(|t| (full * V * LANES + t * LANES, 1)));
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
                    if nv == V {
                        tile::<V>(g, &at, offs, out);
                    } else {
                        tile::<1>(g, &at, offs, out);
                    }
                }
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use vo_geometry::rng::Pcg32;

    fn rand(rng: &mut Pcg32, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
    }

    /// Every element within 1e-5 (relative), NaN included as a mismatch.
    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        for (i, (a, b)) in got.iter().zip(want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "{what} at {i}: {a} vs {b}"
            );
        }
    }

    /// The definition, in f64.
    fn reference(g: &Shape, img: &[f32], w: &[f32], bias: &[f32]) -> Vec<f64> {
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
                                    if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize
                                    {
                                        continue;
                                    }
                                    let v = img
                                        [((b * g.c + ci) * g.h + iy as usize) * g.w + ix as usize];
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
    fn shape(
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
                    let mut biased: Vec<f32> =
                        (0..x.len()).map(|i| bias[(i / plane) % g.c]).collect();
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
    /// 16-channel-multiple layers (`cargo test --release -p vo-models wide_vs_narrow --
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
        let shapes = crate::testutil::shapes_from_env(&shapes);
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
                    TEST_WIDE.with(|t| t.set(Some(wide)));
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
                    TEST_WIDE.with(|t| t.set(Some(wide)));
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
                    TEST_WIDE.with(|t| t.set(Some(wide)));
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
            TEST_WIDE.with(|t| t.set(None));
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
                                                        let v = img[((b * c + ci) * h
                                                            + iy as usize)
                                                            * w
                                                            + ix as usize];
                                                        let d = src
                                                            [((b * m + co) * g.ho + y) * g.wo + x];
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
                                            want +=
                                                src[(b * m + co) * l + q] as f64 * col[b * l + q];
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
}
