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
//! The channel-vector tiles also come as one generic 16-lane algorithm (`tiles16` over
//! `lanes`, issue 24): on AVX-512 one register holds a channel block, and [`Isa`] picks the
//! tiles per conv (AVX-512 where the CPU has it, else the AVX2 tiles here; the generic tiles on
//! AVX2 register pairs run the AVX-512 algorithm on AVX2 CPUs, which is how it is tested there).
//!
//! Callers go through [`available`] and fall back to im2col + gemm where it is false. The
//! plans, padding and task split here are portable; only the tiles in `avx2`, `lanes` and
//! `tiles16` (behind runtime feature detection) are x86-64 specific. `phases` holds the
//! adjoint's phase decomposition, `filter` the weight gradients; `stream` and `thin` the deep
//! layers' weight-streaming products, and `winograd` the F(2×2, 3×3) forward and input gradient
//! of the mid-depth 3×3 stride-1 layers, built on `stream`'s tiles.

#[cfg(target_arch = "x86_64")]
mod avx2;
mod filter;
#[cfg(all(test, target_arch = "x86_64"))]
mod isa_tests;
#[cfg(target_arch = "x86_64")]
mod lanes;
mod phases;
#[cfg(target_arch = "x86_64")]
mod stream;
#[cfg(test)]
mod tests;
#[cfg(target_arch = "x86_64")]
mod thin;
#[cfg(target_arch = "x86_64")]
mod tiles16;
#[cfg(target_arch = "x86_64")]
pub(crate) mod winograd;

pub(crate) use filter::filter;
#[cfg(target_arch = "x86_64")]
use phases::Phase2;
use phases::{adjoint1_plan, adjoint2, adjoint2_wide, pack_blocks, phase_plan, phase_taps};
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
    /// Whether the channel-vector kernels may take this conv where they apply
    /// ([`crate::conv::ConvPolicy::wide`]); `false` keeps the pixel-vector tiles.
    pub wide: bool,
    /// The channel-vector tiles' instruction set ([`crate::conv::ConvPolicy::isa`], resolved).
    pub isa: Isa,
}

/// Which tiles run the channel-vector kernels (the pixel-vector tiles are AVX2, with 32-pixel
/// AVX-512 tiles in [`run`]'s rows under [`Isa::Avx512`], same floats).
/// Each variant sums every output element in the same order, so forward and adjoint outputs
/// are bit-identical across variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// The hand-unrolled AVX2 + FMA tiles in `avx2` (16 channels in two registers).
    Avx2,
    /// The generic 16-lane tiles on pairs of AVX2 registers, with the AVX2 tiles' sizes.
    Avx2Pair16,
    /// The generic 16-lane tiles on AVX-512 registers, with tiles sized for 32 registers.
    Avx512,
    /// Tests only: [`Isa::Avx512`]'s tile sizes on AVX2 register pairs, so that the AVX-512
    /// algorithm (everything but the register type) runs on AVX2 CPUs.
    #[cfg(test)]
    Avx2PairAs512,
}

impl Isa {
    /// Whether this CPU runs these tiles.
    pub(crate) fn supported(self) -> bool {
        match self {
            Isa::Avx512 => available() && avx512_available(),
            _ => available(),
        }
    }

    /// Pixels per tile of the channel-vector forward and adjoint kernels.
    fn px(self) -> usize {
        match self {
            Isa::Avx2 | Isa::Avx2Pair16 => PX,
            Isa::Avx512 => PX_512,
            #[cfg(test)]
            Isa::Avx2PairAs512 => PX_512,
        }
    }

    /// Taps per tile of the channel-vector weight gradient.
    fn filter_taps(self) -> usize {
        match self {
            Isa::Avx2 | Isa::Avx2Pair16 => filter::TAPS_W,
            Isa::Avx512 => TAPS_512,
            #[cfg(test)]
            Isa::Avx2PairAs512 => TAPS_512,
        }
    }
}

/// Whether this CPU has AVX-512F (detected once; the AVX-512 tiles also need [`available`]).
pub(crate) fn avx512_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *OK.get_or_init(|| is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU runs the direct kernels (AVX2 and FMA, detected once).
#[inline]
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
/// Pixels per tile of the AVX-512 channel-vector kernel: 12 accumulators are 12 independent
/// FMA chains, more than the 8 that cover a 4-cycle FMA latency on two FMA ports (6, the AVX2
/// tile's count, would cap it at 75 %), in 14 of the 32 registers. Unmeasured on AVX-512.
const PX_512: usize = 12;
/// Taps per tile of the AVX-512 channel-vector weight gradient (as [`PX_512`]).
const TAPS_512: usize = 12;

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
    /// [`Shape::wide`] of the conv this plan belongs to.
    allow_wide: bool,
    /// [`Shape::isa`] of the conv this plan belongs to.
    isa: Isa,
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
            allow_wide: self.wide,
            isa: self.isa,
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
        self.allow_wide && self.c.is_multiple_of(CW)
    }

    /// Whether [`run`] takes the channel-vector kernel: whole 16-channel blocks (the 6-channel
    /// pixel-vector tiles compute 18 channels for 16 and 36 for 32) at stride 1 or 2.
    fn wide(&self) -> bool {
        self.allow_wide && self.m.is_multiple_of(CW) && (self.stride == 1 || self.stride == 2)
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

/// The most output pixels for which a conv runs as a [`thin`] product: 0.51–0.55× gemm's time
/// at 4 pixels, even at 14, 1.00–1.09× at 16 (AMD Zen 5, weights from memory, 2026-12-25);
/// from 9 pixels [`stream`] takes them.
pub(crate) const THIN_MAX_N: usize = 8;

/// Whether [`thin`] takes a product of `n` output pixels with tiles `isa`: where it was
/// measured to win, AVX-512 registers and `n ≤ THIN_MAX_N` (the AVX2-pair variant runs in the
/// tests only).
pub(crate) fn thin_applies(isa: Isa, n: usize) -> bool {
    cfg!(target_arch = "x86_64") && isa == Isa::Avx512 && isa.supported() && n <= THIN_MAX_N
}

/// `out [m, n] = bias + w [m, k] · rows [n, k]ᵀ` (`bias` empty for none), for a product that
/// [`thin_applies`] to.
pub(crate) fn thin(
    isa: Isa,
    (m, n, k): (usize, usize, usize),
    w: &[f32],
    rows: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    assert!(
        thin_applies(isa, n),
        "thin product outside its measured range"
    );
    #[cfg(target_arch = "x86_64")]
    thin::thin_product(isa, (m, n, k), w, rows, bias, out);
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (m, k, w, rows, bias, out);
}

/// The most output pixels for which a batch-1 conv runs as a [`stream`] product: against gemm
/// with the weights from memory (AMD Zen 5, `deep_bench` example, COLD) 0.51–0.65× at 14
/// pixels (c512–1024, memory-bound), 0.62–0.92× at 52 and 0.73–0.92× at 208; even with gemm
/// and the channel-vector kernel at 832 (16×52), which the latter keeps (docs/performance.md,
/// 2026-12-25, weight streaming).
pub(crate) const STREAM_MAX_N: usize = 256;

/// Whether [`stream`] takes a product of `n` output pixels with tiles `isa`: AVX-512
/// registers, more pixels than [`thin`] takes and at most [`STREAM_MAX_N`] (the AVX2-pair
/// variant runs in the tests only: AVX2 machines keep gemm, not measured against it).
pub(crate) fn stream_applies(isa: Isa, n: usize) -> bool {
    stream_runs_on(isa) && n > THIN_MAX_N && n <= STREAM_MAX_N
}

/// Whether [`stream`] runs in production with tiles `isa`: AVX-512 registers, where it was
/// measured.
pub(crate) fn stream_runs_on(isa: Isa) -> bool {
    cfg!(target_arch = "x86_64") && isa == Isa::Avx512 && isa.supported()
}

/// The padded column row length [`stream`] needs for `n` output pixels.
pub(crate) fn stream_width(n: usize) -> usize {
    n.div_ceil(16) * 16
}

/// `out [m, n] = relu?(bias + w [m, k] · cols [k, np])` (`bias` empty for none; `np` =
/// [`stream_width`]`(n)`, the padding columns' values never reach `out`; `w` stored `[k, m]`
/// when `transposed`). Needs `isa.supported()`; [`stream_applies`] says where it was measured
/// to win.
#[allow(clippy::too_many_arguments)]
pub(crate) fn stream(
    isa: Isa,
    (m, n, k): (usize, usize, usize),
    (w, transposed): (&[f32], bool),
    cols: &[f32],
    bias: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    stream::stream_product(
        isa,
        stream::Product {
            m,
            n,
            np: stream_width(n),
            k,
            w,
            transposed,
            cols,
            bias,
            relu,
        },
        out,
    );
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (m, k, w, transposed, cols, bias, relu, out);
}

/// `w ⋆ img + bias` (`bias [m]`, or empty for none) into a fresh buffer when the
/// channel-vector kernel takes conv `g`: it then stores every output element once, with no
/// bias pre-fill and no read-back of the output. `None` when another kernel would run.
#[cfg(test)]
pub(crate) fn conv_fresh(g: &Shape, img: &[f32], w: &[f32], bias: &[f32]) -> Option<Vec<f32>> {
    conv_fresh_relu(g, img, w, bias, false)
}

/// [`conv_fresh`], with the ReLU applied (when `relu`) to each row's sums while they are in
/// cache, before the one store: no second pass over the output.
pub(crate) fn conv_fresh_relu(
    g: &Shape,
    img: &[f32],
    w: &[f32],
    bias: &[f32],
    relu: bool,
) -> Option<Vec<f32>> {
    let plan = g.plan();
    if !g.isa.supported() || !plan.wide() || !(bias.is_empty() || bias.len() == g.m) {
        return None;
    }
    g.assert_geometry();
    assert_eq!(img.len(), g.batch * g.c * g.h * g.w, "directconv input");
    assert_eq!(w.len(), g.m * g.c * g.kh * g.kw, "directconv weight");
    fresh(g.batch * g.m * g.ho * g.wo, |ptr| {
        run_wide(&plan, img, w, ptr, Some(bias), relu)
    })
}

/// The adjoint of conv `g` plus `bias [c]` (or empty) into a fresh buffer, as [`conv_fresh`]:
/// `None` when the channel-vector kernels do not take it.
pub(crate) fn adjoint_fresh(g: &Shape, src: &[f32], w: &[f32], bias: &[f32]) -> Option<Vec<f32>> {
    if !g.isa.supported() || !(bias.is_empty() || bias.len() == g.c) {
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
            fresh(n, |ptr| run_wide(&plan, src, &taps, ptr, Some(bias), false))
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
/// `relu` (store mode only: with `bias`) clamps the finished sums before they are stored.
fn run_wide(g: &Plan, img: &[f32], w: &[f32], ptr: OutPtr, bias: Option<&[f32]>, relu: bool) {
    assert!(
        g.isa.supported(),
        "directconv tiles {:?} on this CPU",
        g.isa
    );
    let px = g.isa.px();
    let wo_pad = g.wo.div_ceil(px) * px;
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
    // Two blocks per tile where the registers allow: each input pixel is broadcast once for
    // 32 channels (same sums, same order).
    #[cfg(target_arch = "x86_64")]
    let pairs = tiles16::has_wide2(g.isa);
    #[cfg(not(target_arch = "x86_64"))]
    let pairs = false;
    let acc_len = wo_pad * CW;
    (0..g.batch * g.ho).into_par_iter().for_each_init(
        || vec![0.0f32; 2 * acc_len],
        |acc, task| {
            let (b, y) = (task / g.ho, task % g.ho);
            let base = padded.data[(b * g.c * hp + y * g.stride) * wp..].as_ptr();
            let mut blk = 0;
            while blk < blocks {
                let two = pairs && blk + 1 < blocks;
                let (acc0, acc1) = acc.split_at_mut(acc_len);
                start_sums(acc0, bias, blk);
                if two {
                    start_sums(acc1, bias, blk + 1);
                }
                for c0 in (0..g.c).step_by(chunk) {
                    let (t0, t1) = (c0 * kk, (c0 + chunk).min(g.c) * kk);
                    let wts = |blk: usize| &packed[(blk * taps + t0) * CW..(blk * taps + t1) * CW];
                    for x0 in (0..wo_pad).step_by(px) {
                        // SAFETY: the ISA's features were asserted above; the tile's loads
                        // stay inside the padded rows (wp covers wo_pad columns), and it
                        // writes only its own px·CW entries of this task's buffers.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            let src = base.add(x0 * g.stride);
                            let a0 = acc0.as_mut_ptr().add(x0 * CW);
                            let offs = &offs[t0..t1];
                            if two {
                                let a1 = acc1.as_mut_ptr().add(x0 * CW);
                                let w = (wts(blk), wts(blk + 1));
                                tiles16::wide2(g.isa, g.stride, src, offs, w, (a0, a1))
                            } else {
                                tiles16::wide(g.isa, g.stride, src, offs, wts(blk), a0)
                            }
                        }
                    }
                }
                for (i, acc) in [&mut *acc0, &mut *acc1][..1 + two as usize]
                    .iter_mut()
                    .enumerate()
                {
                    if relu && bias.is_some() {
                        // NaN stays NaN, as in `fused::relu_in_place`.
                        for v in acc[..g.wo * CW].iter_mut() {
                            *v = if *v <= 0.0 { 0.0 } else { *v };
                        }
                    }
                    let at = (b * g.m + (blk + i) * CW) * plane_out + y * g.wo;
                    // SAFETY: AVX2 checked by the caller; task (b, y) alone writes row y of
                    // image b's planes, and the buffer holds wo_pad ≥ wo pixels.
                    #[cfg(target_arch = "x86_64")]
                    unsafe {
                        if bias.is_some() {
                            avx2::add_transposed::<true>(acc, g.wo, ptr.get().add(at), plane_out)
                        } else {
                            avx2::add_transposed::<false>(acc, g.wo, ptr.get().add(at), plane_out)
                        }
                    }
                }
                blk += 1 + two as usize;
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
    assert!(g.isa.supported(), "directconv::conv without {:?}", g.isa);
    assert_eq!(out.len(), g.batch * g.m * g.ho * g.wo, "directconv output");
    g.assert_geometry();
    run(&g.plan(), img, w, out);
}

/// The adjoint of conv `g` (its input gradient; a transposed conv's forward):
/// `img [B, c, h, w] += wᵀ ⋆ src [B, m, ho, wo]` (img already holds the bias).
pub(crate) fn adjoint(g: &Shape, src: &[f32], w: &[f32], img: &mut [f32]) {
    assert!(g.isa.supported(), "directconv::adjoint without {:?}", g.isa);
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
        run_wide(g, img, w, OutPtr(out.as_mut_ptr()), None, false);
        return;
    }
    let padded = g.pad(img);
    let packed = g.pack(w);
    let ptr = OutPtr(out.as_mut_ptr());
    let pixels_512 = g.isa == Isa::Avx512 && g.isa.supported();
    (0..g.batch * g.ho).into_par_iter().for_each(|task| {
        let (b, y) = (task / g.ho, task % g.ho);
        // SAFETY: AVX2 and FMA were checked by `available`; task (b, y) writes only grid row y
        // of image b (distinct output pixels), and the asserts above bound every index.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            // The 32-pixel AVX-512 tiles give the same floats (the lanes are pixels).
            if pixels_512 {
                avx2::row_512(g, &padded, &packed, b, y, ptr.get())
            } else {
                avx2::row(g, &padded, &packed, b, y, ptr.get())
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (b, y, ptr.get(), &padded, &packed);
    });
    give_buffer(padded.data);
}
