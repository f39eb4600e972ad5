//! Which path each product of a conv takes, as measured on this project's shapes: the
//! register-blocked direct kernels, the tiny-head multiply-adds, the deep-layer products that
//! stream their weights once (at batch 1 `direct::thin` up to 8 output pixels and
//! `direct::stream` up to 256; for a batch `direct::stream` with every image's columns side by
//! side, up to 64 pixels an image), Winograd's F(2×2, 3×3) for the forward and input gradient of
//! the 3×3 stride-1 layers at 8×26 and 16×52 (`direct::winograd`), one batch-wide gemm, or per
//! image im2col / im2row + gemm.
//! [`ConvPolicy`] carries the thresholds that are tunable (and that tests move to force a
//! path); the rest are constants here.

use super::direct;
use super::gemm::{
    batch_major, batch_major_padded, bias_filled, filter_per_image, gemm_into, gemm_strided,
    im2row, MatRef,
};
use super::scratch::Scratch;
use super::small::{adjoint_direct, conv_direct, filter_direct};
use super::Geom;
use crate::profile::{self, Counter};
use candle_core::{DType, WithDType};
use rayon::prelude::*;

/// Columns are built in chunks of about this many elements (4 MiB of f32), so that im2col's
/// output is still in cache when gemm reads it.
const COLS_CHUNK: usize = 1 << 20;

/// Output channels up to which a conv multiplies im2row columns (`[L, K]`, one patch per row)
/// into a channels-last tile: gemm runs 1.3–3× faster that way for few output channels, and
/// slower for many.
const SMALL_M: usize = 64;

/// Output channels up to which a stride-1 product runs as direct shifted multiply-adds instead
/// of gemm: the 1- and 2-channel disparity and mask heads ran at 2–4 GFLOP/s through gemm (a
/// matrix–vector product in disguise) and cost more than the 512-channel layers.
const TINY_M: usize = 4;

/// When the register-blocked [`direct`] kernels take a product.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DirectPolicy {
    /// Where the measured thresholds say they win (the default).
    Measured,
    /// Every product they can run (AVX2 + FMA, f32, stride 1 or 2).
    Always,
    /// Never: im2col + gemm (or the tiny-head kernels) instead.
    Never,
}

/// Which instruction set the direct kernels' channel-vector tiles (whole 16-channel blocks)
/// use (issue 24); the pixel-vector tiles are AVX2 + FMA, with 32-pixel AVX-512 tiles in the
/// forward convs' and stride-1 adjoints' rows under `Avx512` (the same floats: their lanes are
/// pixels).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DirectIsa {
    /// AVX-512 where the CPU has AVX-512F (with AVX2 + FMA), else AVX2 (the default).
    Auto,
    /// The hand-unrolled AVX2 + FMA tiles (two registers per 16 channels).
    Avx2,
    /// The generic 16-lane tiles on pairs of AVX2 registers (AVX2 + FMA): the AVX-512 tiles'
    /// code with AVX2 registers and the AVX2 tiles' sizes.
    Avx2Pair16,
    /// The generic 16-lane tiles on AVX-512 registers (AVX-512F, AVX2, FMA).
    Avx512,
}

/// A [`ConvPolicy`] that this CPU cannot run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvPolicyError {
    /// The policy forces direct tiles whose instruction set the CPU lacks.
    #[error("the conv policy forces the {isa} direct kernels, but this CPU lacks {needs}")]
    IsaUnavailable {
        /// The forced variant ([`DirectIsa::name`]).
        isa: &'static str,
        /// The CPU features it needs.
        needs: &'static str,
    },
}

impl DirectIsa {
    /// The variant's name as `vo bench` reports it: `auto`, `avx2`, `avx2pair16`, `avx512`.
    pub fn name(self) -> &'static str {
        match self {
            DirectIsa::Auto => "auto",
            DirectIsa::Avx2 => "avx2",
            DirectIsa::Avx2Pair16 => "avx2pair16",
            DirectIsa::Avx512 => "avx512",
        }
    }

    /// The concrete variant that runs: `Auto` resolved by run-time feature detection, or an
    /// error when a forced variant needs features this CPU lacks.
    pub fn effective(self) -> Result<DirectIsa, ConvPolicyError> {
        let isa = match self {
            DirectIsa::Auto if direct::avx512_available() && direct::available() => {
                DirectIsa::Avx512
            }
            DirectIsa::Auto => DirectIsa::Avx2,
            forced => forced,
        };
        let needs = match isa {
            DirectIsa::Avx512 => "AVX-512F (with AVX2 + FMA)",
            _ => "AVX2 + FMA",
        };
        match self {
            // Auto on a CPU without AVX2 resolves to AVX2 and the direct kernels stay unused.
            DirectIsa::Auto => Ok(isa),
            _ if isa.tiles().supported() => Ok(isa),
            _ => Err(ConvPolicyError::IsaUnavailable {
                isa: isa.name(),
                needs,
            }),
        }
    }

    /// The kernels' tiles for a concrete variant (`Auto` is taken as AVX2).
    fn tiles(self) -> direct::Isa {
        match self {
            DirectIsa::Auto | DirectIsa::Avx2 => direct::Isa::Avx2,
            DirectIsa::Avx2Pair16 => direct::Isa::Avx2Pair16,
            DirectIsa::Avx512 => direct::Isa::Avx512,
        }
    }

    /// The tiles the direct kernels run with under this setting, when this CPU runs them.
    fn usable_tiles(self) -> Option<direct::Isa> {
        let isa = self.effective().ok()?.tiles();
        isa.supported().then_some(isa)
    }
}

/// The tuning of the fused convolutions: which path each product takes and how large its
/// column chunks are. [`ConvPolicy::DEFAULT`] holds the values measured on this project's
/// machine; tests move them to run every path on small shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvPolicy {
    /// Target element count of one chunk of im2col columns (default 2²⁰, 4 MiB of f32, so
    /// that the columns are still in cache when gemm reads them).
    pub cols_chunk: usize,
    /// Output channels up to which a conv multiplies im2row columns into a channels-last tile
    /// (and a weight gradient accumulates transposed); default 64.
    pub small_m: usize,
    /// Output channels up to which a stride-1 product runs as direct shifted multiply-adds
    /// (the 1–4 channel heads); default 4.
    pub tiny_m: usize,
    /// When the register-blocked direct kernels run.
    pub direct: DirectPolicy,
    /// Whether the direct kernels may use their channel-vector tiles on whole 16-channel
    /// blocks (default `true`); `false` keeps the pixel-vector tiles.
    pub wide: bool,
    /// The channel-vector tiles' instruction set (default [`DirectIsa::Auto`]); forcing one the
    /// CPU lacks makes the conv functions return [`ConvPolicyError::IsaUnavailable`].
    pub isa: DirectIsa,
    /// Whether 3×3 stride-1 convs may run their forward and input gradient by Winograd's
    /// F(2×2, 3×3) where it was measured to win (default `true`; `direct::winograd`); `false`
    /// keeps the direct kernels and gemm.
    pub winograd: bool,
}

impl ConvPolicy {
    /// The measured defaults.
    pub const DEFAULT: ConvPolicy = ConvPolicy {
        cols_chunk: COLS_CHUNK,
        small_m: SMALL_M,
        tiny_m: TINY_M,
        direct: DirectPolicy::Measured,
        wide: true,
        isa: DirectIsa::Auto,
        winograd: true,
    };

    /// `Ok` when this CPU can run the policy (its forced [`DirectIsa`], if any).
    pub fn validate(&self) -> Result<(), ConvPolicyError> {
        self.isa.effective().map(|_| ())
    }
}

impl Default for ConvPolicy {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Whether the tiny-head kernels take this product.
#[inline]
fn tiny(g: &Geom, m: usize) -> bool {
    m <= g.policy.tiny_m && g.stride == 1 && !g.is_identity()
}

/// Output channels from which a conv (or a stride-1 conv's input gradient) runs in
/// [`direct`] rather than im2col + gemm: its 6-channel tiles waste most of their work on
/// the 1–2 channel heads.
const DIRECT_MIN_C: usize = 4;

/// Output width from which the direct kernels are used: measured 1.5–3× faster than
/// im2col + gemm from 52 pixels up (the few-channel, high-resolution layers, where gemm's
/// columns are 9–49× the image), and up to 3× slower at 7–26 pixels, where 16-pixel tiles
/// are mostly padding and gemm's deep products run well.
const DIRECT_MIN_WO: usize = 48;

/// Whether a product with `m` output channels over `g` (as a conv) runs in [`direct`].
fn direct_conv(g: &Geom, m: usize, adjoint: bool) -> bool {
    let eligible = g.policy.isa.usable_tiles().is_some() && g.stride <= 2;
    match g.policy.direct {
        DirectPolicy::Always => return eligible,
        DirectPolicy::Never => return false,
        DirectPolicy::Measured => {}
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

/// Deep products with at most [`direct::THIN_MAX_N`] output pixels (DispNet's c512 layers at
/// 1×4) run in `direct::thin` at batch 1, which streams each weight row once. From this depth
/// `k = c·kh·kw`, so the heads stay in gemm.
const THIN_MIN_K: usize = 512;

/// Whether conv `g` with `m` output channels is a batch-1 deep layer that the
/// weight-streaming products may take; each product then checks its own pixel range.
fn deep_batch1(g: &Geom, m: usize) -> bool {
    g.batch == 1 && deep_streamable(g, m)
}

/// Whether conv `g` with `m` output channels is a deep layer that the weight-streaming
/// products may take (policy not `Never`, `k` from [`THIN_MIN_K`], not a head).
fn deep_streamable(g: &Geom, m: usize) -> bool {
    g.policy.direct != DirectPolicy::Never
        && g.k() >= THIN_MIN_K
        && m >= DIRECT_MIN_C
        && !tiny(g, m)
        && !g.is_identity()
}

/// A batch-1 conv with few output pixels through `direct::thin` (f32, AVX-512 tiles, policy not
/// `Never`): the image's patches as rows, one product.
///
/// Batch 1 only: that is inference, where it wins (0.51–0.55× gemm at 4 pixels); a batch of 4
/// at 1×4 is 16 pixels, where it is even with gemm. Taking it in training as well moved the
/// weights of a 2-worker run 9e-6 (relative) from the 1-worker run's after 3 steps, against
/// 4e-8 with gemm on both: the forward values differ from gemm's in the last bits and AMSGrad's
/// first steps (≈ lr·sign g) amplify that into the comparison, so training keeps one path.
fn thin_conv<T: WithDType>(g: &Geom, m: usize, img: &[T], w: &[T], bias: &[T]) -> Option<Vec<T>> {
    let (k, l) = (g.k(), g.l());
    let isa = g.policy.isa.usable_tiles()?;
    if !deep_batch1(g, m) || l == 0 || !direct::thin_applies(isa, l) {
        return None;
    }
    let (img, w, bias) = (as_f32(img)?, as_f32(w)?, as_f32(bias)?);
    let bias = if bias.len() == m { bias } else { &[] };
    let mut rows = Scratch::<f32>::new(l * k);
    im2row(g, img, 0..g.ho, &mut rows);
    let mut out = vec![0f32; m * l];
    direct::thin(isa, (m, l, k), w, &rows[..l * k], bias, &mut out);
    Some(from_f32_vec(out))
}

/// A deep conv with a few dozen output pixels through `direct::stream` (f32, AVX-512 tiles,
/// policy not `Never`): at batch 1 one image's padded columns; for a batch ([`stream_batch`])
/// every image's columns side by side in one product, so each weight is still read once.
/// Returns the output and whether it is already clamped (it is when `relu`).
///
/// A column's sum does not depend on the other columns of the product, so every image gets
/// the same floats whatever the batch it came in, as long as the batch takes this path.
fn stream_conv<T: WithDType>(
    g: &Geom,
    m: usize,
    img: &[T],
    w: &[T],
    bias: &[T],
    relu: bool,
) -> Option<Vec<T>> {
    let (k, l) = (g.k(), g.l());
    let isa = g.policy.isa.usable_tiles()?;
    let applies = if g.batch == 1 {
        deep_batch1(g, m) && direct::stream_applies(isa, l)
    } else {
        stream_batch(g, m).is_some()
    };
    if !applies || direct_conv(g, m, false) {
        return None;
    }
    let (img, w, bias) = (as_f32(img)?, as_f32(w)?, as_f32(bias)?);
    let bias = if bias.len() == m { bias } else { &[] };
    #[cfg(test)]
    STREAM_RUNS.with(|n| n.set(n.get() + 1));
    if g.batch == 1 {
        let cols = g.padded_columns(img, direct::stream_width(l));
        let mut out = vec![0f32; m * l];
        direct::stream(isa, (m, l, k), (w, false), &cols, bias, relu, &mut out);
        return Some(from_f32_vec(out));
    }
    let mut out = vec![0f32; g.batch * m * l];
    let img_len = g.c * g.image_len();
    let per = stream_group(l);
    for (out_g, img_g) in out.chunks_mut(per * m * l).zip(img.chunks(per * img_len)) {
        let gg = Geom {
            batch: out_g.len() / (m * l),
            ..*g
        };
        let bl = gg.batch * l;
        let cols = gg.padded_columns(img_g, direct::stream_width(bl));
        let mut out_all = Scratch::<f32>::new(m * bl);
        direct::stream(isa, (m, bl, k), (w, false), &cols, bias, relu, &mut out_all);
        // [m, B·L] → [B, m, L].
        out_g.par_chunks_mut(l).enumerate().for_each(|(r, row)| {
            let (b, co) = (r / m, r % m);
            row.copy_from_slice(&out_all[co * bl + b * l..co * bl + (b + 1) * l]);
        });
    }
    Some(from_f32_vec(out))
}

/// Output pixels per image up to which a batch's deep convs run in `direct::stream`: the
/// paper's 4×13, 2×7 and 1×4 layers. Paired calls alternating the two paths in one process:
/// `vo infer`'s batches of 8, 0.75–0.98× gemm's time (0.89× over these layers); the training
/// step's batches of 4, 0.77–1.06× (even over these layers). Weight gradients stay in gemm:
/// the stream product took 1.0–1.3× its time there.
const STREAM_BATCH_MAX_L: usize = 64;

/// Columns up to which one product takes a batch's images side by side: at 832 (batch 4 at
/// 8×26) the columns no longer stayed in cache and the product took 1.2× gemm's time. Larger
/// batches run one product per group of images, so that the path (and every image's floats)
/// does not depend on the batch size.
const STREAM_BATCH_MAX_N: usize = 512;

/// Source pixels per image up to which a batch's adjoint streams: in the paper's step and in
/// inference at batch 8 the adjoints from 1×4 took 0.61–0.72× gemm's time, those from 2×7 and
/// 4×13 1.0–1.3× (paired calls alternating the two paths in one process).
const STREAM_BATCH_ADJOINT_MAX_L: usize = 8;

/// Images per product of [`stream_conv`] and [`stream_adjoint_batch`] at `l` output pixels
/// per image.
fn stream_group(l: usize) -> usize {
    (STREAM_BATCH_MAX_N / l.max(1)).max(1)
}

/// The tiles when a batch of ≥ 2 images of deep conv `g` with `m` output channels runs its
/// forward (and, from few pixels, its adjoint) in `direct::stream`: each image at most
/// [`STREAM_BATCH_MAX_L`] output pixels, whatever the batch size, so that data-parallel shards
/// take the path of the whole batch.
fn stream_batch(g: &Geom, m: usize) -> Option<direct::Isa> {
    let isa = g.policy.isa.usable_tiles()?;
    (g.batch >= 2
        && deep_streamable(g, m)
        && direct::stream_runs_on(isa)
        && (1..=STREAM_BATCH_MAX_L).contains(&g.l()))
    .then_some(isa)
}

/// A batch's adjoint (a deep conv's input gradient, or a transposed conv of a deep decoder
/// layer) through `direct::stream` where [`stream_batch`] takes it: `cols [K, B·L] = wᵀ [K, m]
/// · src [m, B·L]`, the weights read along their rows once (stored `[m, K]`, the product's
/// transposed layout), then folded onto `out` (which holds the bias); one product per
/// [`stream_group`] of images. Whether it ran.
fn stream_adjoint_batch<T: WithDType>(
    g: &Geom,
    m: usize,
    src: &[T],
    w: &[T],
    out: &mut [T],
) -> bool {
    let Some(isa) = stream_batch(g, m) else {
        return false;
    };
    if g.l() > STREAM_BATCH_ADJOINT_MAX_L || g.c < DIRECT_MIN_C || direct_conv(g, m, true) {
        return false;
    }
    let (Some(src), Some(w), Some(out)) = (as_f32(src), as_f32(w), as_f32_mut(out)) else {
        return false;
    };
    #[cfg(test)]
    STREAM_RUNS.with(|n| n.set(n.get() + 1));
    let (k, l) = (g.k(), g.l());
    let img_len = g.c * g.image_len();
    let per = stream_group(l);
    for (out_g, src_g) in out.chunks_mut(per * img_len).zip(src.chunks(per * m * l)) {
        let gg = Geom {
            batch: out_g.len() / img_len,
            ..*g
        };
        let bl = gg.batch * l;
        let np = direct::stream_width(bl);
        let src_all = batch_major_padded(src_g, gg.batch, m, l, np);
        let mut cols_all = Scratch::<f32>::new(k * bl);
        direct::stream(
            isa,
            (k, bl, m),
            (w, true),
            &src_all,
            &[],
            false,
            &mut cols_all,
        );
        for (b, img_b) in out_g.chunks_mut(img_len).enumerate() {
            gg.fold_from(&cols_all, b, img_b);
        }
    }
    true
}

#[cfg(test)]
thread_local! {
    /// Tests only: how many products this thread's conv calls ran by Winograd.
    pub(super) static WINOGRAD_RUNS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

#[cfg(test)]
thread_local! {
    /// Tests only: how many products this thread's conv calls ran in `direct::stream`.
    pub(super) static STREAM_RUNS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// A batch-1 adjoint of a deep layer with few source pixels through `direct::stream` (as
/// [`stream_conv`]), computed transposed so that the weights stream along their rows:
/// `colsᵀ [L, K] = srcᵀ [L, m] · w [m, K]`, each weight read once, then folded onto `out`
/// (which holds the bias). Whether it ran.
fn stream_adjoint<T: WithDType>(g: &Geom, m: usize, src: &[T], w: &[T], out: &mut [T]) -> bool {
    let (k, l) = (g.k(), g.l());
    let Some(isa) = g.policy.isa.usable_tiles() else {
        return false;
    };
    if g.policy.direct == DirectPolicy::Never
        || g.batch != 1
        || !direct::stream_runs_on(isa)
        || l == 0
        || l > STREAM_ADJOINT_MAX_N
        || m < STREAM_ADJOINT_MIN_M
        || !k.is_multiple_of(16)
        || g.c < DIRECT_MIN_C
        || g.is_identity()
        || direct_conv(g, m, true)
    {
        return false;
    }
    let (Some(src), Some(w), Some(out)) = (as_f32(src), as_f32(w), as_f32_mut(out)) else {
        return false;
    };
    #[cfg(test)]
    STREAM_RUNS.with(|n| n.set(n.get() + 1));
    let mut cols_t = Scratch::<f32>::new(l * k);
    direct::stream(isa, (l, k, m), (src, true), w, &[], false, &mut cols_t);
    let mut cols = Scratch::<f32>::new(k * l);
    for (r, row) in cols_t.chunks(k).enumerate() {
        for (q, &v) in row.iter().enumerate() {
            cols[q * l + r] = v;
        }
    }
    g.fold(&cols, 0..g.ho, out);
    true
}

/// Source channels from which a batch-1 adjoint runs in `direct::stream`.
const STREAM_ADJOINT_MIN_M: usize = 256;

/// Source pixels up to which a batch-1 adjoint runs in `direct::stream`: 0.40–0.44× gemm's
/// time at 4 (c512, 1×4 → 2×8) and 0.67–0.80× at 14 (2×7 → 4×14), with the weights from
/// memory; 1.2–1.4× at 52 and 208, where the product is compute-bound and gemm's packed panels
/// serve the many pixel rows better.
const STREAM_ADJOINT_MAX_N: usize = 16;

/// Image width from which a stride-2 adjoint runs in [`direct`].
const DIRECT_S2_ADJOINT_MIN_W: usize = 200;
/// [`DIRECT_S2_ADJOINT_MIN_W`] for adjoints onto whole 16-channel blocks.
const DIRECT_S2_WIDE_ADJOINT_MIN_W: usize = 100;

/// Whether the weight gradient of conv `g` with `m` output channels runs in [`direct`].
fn direct_filter(g: &Geom, m: usize) -> bool {
    let eligible = g.policy.isa.usable_tiles().is_some() && g.stride <= 2;
    match g.policy.direct {
        DirectPolicy::Always => return eligible,
        DirectPolicy::Never => return false,
        DirectPolicy::Measured => {}
    }
    eligible && m >= DIRECT_MIN_C && g.wo >= DIRECT_FILTER_MIN_WO && !g.is_identity()
}

/// Output width from which weight gradients run in [`direct`]: 1.2–1.8× gemm at 208–416
/// pixels, 1.0–1.6× at 104, even to 0.5× below (where gemm's inner dimension is long and the
/// direct tiles' per-tap reductions are short).
const DIRECT_FILTER_MIN_WO: usize = 100;

/// The [`direct`] shape of conv `g` with `m` output channels.
fn direct_shape(g: &Geom, m: usize) -> direct::Shape {
    direct::Shape {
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
        wide: g.policy.wide,
        // Only reached where `direct_conv` / `direct_filter` found the tiles usable.
        isa: g.policy.isa.usable_tiles().unwrap_or(direct::Isa::Avx2),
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
#[cfg(test)]
pub(super) fn conv_like<T: WithDType>(
    g: &Geom,
    m: usize,
    img: &[T],
    w: &[T],
    bias: &[T],
) -> Vec<T> {
    conv_like_relu(g, m, img, w, bias, false).0
}

/// [`conv_like`], and whether the kernel also applied the ReLU (asked by `relu`; only the
/// channel-vector kernel does, on sums still in cache): when not, the caller applies it.
pub(super) fn conv_like_relu<T: WithDType>(
    g: &Geom,
    m: usize,
    img: &[T],
    w: &[T],
    bias: &[T],
    relu: bool,
) -> (Vec<T>, bool) {
    let start = std::time::Instant::now();
    if let Some(out) = winograd_conv(g, m, img, w, bias, relu) {
        done(Counter::Conv, g, m, start);
        return (from_f32_vec(out), relu);
    }
    if direct_conv(g, m, false) {
        if let (Some(img), Some(w), Some(b)) = (as_f32(img), as_f32(w), as_f32(bias)) {
            // The channel-vector kernel stores the output once: no bias pre-fill, no read-back.
            if let Some(out) = direct::conv_fresh_relu(&direct_shape(g, m), img, w, b, relu) {
                done(Counter::Conv, g, m, start);
                return (from_f32_vec(out), relu);
            }
        }
    }
    if let Some(out) = stream_conv(g, m, img, w, bias, relu) {
        done(Counter::Conv, g, m, start);
        return (out, relu);
    }
    (conv_like_rest(g, m, img, w, bias, start), false)
}

/// [`conv_like`] on every path but the channel-vector kernel's fresh store.
fn conv_like_rest<T: WithDType>(
    g: &Geom,
    m: usize,
    img: &[T],
    w: &[T],
    bias: &[T],
    start: std::time::Instant,
) -> Vec<T> {
    let (k, l) = (g.k(), g.l());
    if let Some(thin) = thin_conv(g, m, img, w, bias) {
        done(Counter::Conv, g, m, start);
        return thin;
    }
    let mut out = bias_filled(g.batch * m, l, bias);
    if direct_conv(g, m, false) {
        if let (Some(img), Some(w), Some(o)) = (as_f32(img), as_f32(w), as_f32_mut(&mut out)) {
            direct::conv(&direct_shape(g, m), img, w, o);
            done(Counter::Conv, g, m, start);
            return out;
        }
    }
    if tiny(g, m) {
        conv_direct(g, m, img, w, &mut out);
        done(Counter::Conv, g, m, start);
        return out;
    }
    let img_len = g.c * g.image_len();
    let small = m <= g.policy.small_m && !g.is_identity();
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
        done(Counter::Conv, g, m, start);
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
    done(Counter::Conv, g, m, start);
    out
}

/// Per image: `img_b = col2im(wᵀ [K, m] · src_b [m, L]) + bias` (a deconv; a conv's input grad).
pub(super) fn adjoint_like<T: WithDType>(
    g: &Geom,
    m: usize,
    src: &[T],
    w: &[T],
    bias: &[T],
) -> Vec<T> {
    let start = std::time::Instant::now();
    let (k, l) = (g.k(), g.l());
    let img_len = g.c * g.image_len();
    if let Some(out) = winograd_adjoint(g, m, src, w, bias) {
        done(Counter::Adjoint, g, m, start);
        return from_f32_vec(out);
    }
    if direct_conv(g, m, true) {
        if let (Some(src), Some(w), Some(b)) = (as_f32(src), as_f32(w), as_f32(bias)) {
            if let Some(out) = direct::adjoint_fresh(&direct_shape(g, m), src, w, b) {
                done(Counter::Adjoint, g, m, start);
                return from_f32_vec(out);
            }
        }
    }
    let mut out = bias_filled(g.batch * g.c, g.image_len(), bias);
    if direct_conv(g, m, true) {
        if let (Some(src), Some(w), Some(o)) = (as_f32(src), as_f32(w), as_f32_mut(&mut out)) {
            direct::adjoint(&direct_shape(g, m), src, w, o);
            done(Counter::Adjoint, g, m, start);
            return out;
        }
    }
    if tiny(g, m) {
        adjoint_direct(g, m, src, w, &mut out);
        done(Counter::Adjoint, g, m, start);
        return out;
    }
    if stream_adjoint(g, m, src, w, &mut out) || stream_adjoint_batch(g, m, src, w, &mut out) {
        done(Counter::Adjoint, g, m, start);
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
        done(Counter::Adjoint, g, m, start);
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
    done(Counter::Adjoint, g, m, start);
    out
}

/// `Σ_b src_b [m, L] · im2col(img_b)ᵀ [L, K]`: the weight gradient of both conv kinds.
pub(super) fn filter_like<T: WithDType>(g: &Geom, m: usize, src: &[T], img: &[T]) -> Vec<T> {
    let start = std::time::Instant::now();
    if direct_filter(g, m) {
        if let (Some(src), Some(img)) = (as_f32(src), as_f32(img)) {
            let dw = direct::filter(&direct_shape(g, m), src, img);
            let mut out = vec![T::zero(); dw.len()];
            if let Some(o) = as_f32_mut(&mut out) {
                o.copy_from_slice(&dw);
            }
            done(Counter::Filter, g, m, start);
            return out;
        }
    }
    if tiny(g, m) {
        let out = filter_direct(g, m, src, img);
        done(Counter::Filter, g, m, start);
        return out;
    }
    let (k, l) = (g.k(), g.l());
    // Few channels: accumulated transposed ([K, m], channels contiguous), 1.1–4× faster in
    // gemm; many: straight into [m, K], where gemm gains little and the transpose would cost
    // a pass over millions of weights.
    let transposed = m <= g.policy.small_m;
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
        done(Counter::Filter, g, m, start);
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
    done(Counter::Filter, g, m, start);
    out
}

/// Channels (in and out) from which a 3×3 s1 conv may run by Winograd: the fewest measured to
/// win (c128 → 128 at 16×52). At 16×52 with 32–64 channels it took 1.1–1.5× the direct
/// kernels' time (the transforms' share grows as the products shrink).
#[cfg(target_arch = "x86_64")]
const WINOGRAD_MIN_CH: usize = 128;

/// Pixels per image (`[lo, hi]`) of the convs whose forward and input gradient run by
/// Winograd, in a batch of two or more and alone: the paper's 8×26 and 16×52 layers in batches,
/// 16×52 alone. Calls alternating with the direct kernels / gemm in one process
/// (`winograd_timing`, medians of 21, in two phases of the VM's speed): in batches of 4 and 8,
/// 0.55–0.88× their time at 8×26 and 16×52; at 32×104 0.66–0.94× in one phase and 1.05–1.18×
/// in the other, at 64×208 0.72–1.44× (their transformed inputs are 4× the image, and memory
/// does not keep up when the cores run fast); alone, 0.58–0.93× at 16×52 but 1.0–1.4× at 8×26
/// (52 tiles do not repay the filters' transform).
#[cfg(target_arch = "x86_64")]
const WINOGRAD_PX: [(usize, usize); 2] = [(208, 832), (832, 832)];

/// The tiles when the forward and input gradient of conv `g` with `m` output channels run by
/// Winograd's F(2×2, 3×3) (`direct::winograd`; the weight gradient stays on the direct
/// kernels and gemm): a 3×3, stride-1, padding-1 conv of at least
/// [`WINOGRAD_MIN_CH`] channels each way, at the image sizes where it was measured to win
/// (which depend on whether the batch has one image), the policy allowing it, and the
/// weight-streaming tiles on AVX-512 registers (where it was measured).
#[cfg(target_arch = "x86_64")]
fn winograd(g: &Geom, m: usize) -> Option<direct::Isa> {
    let isa = g.policy.isa.usable_tiles()?;
    let shape = g.kh == 3 && g.kw == 3 && g.stride == 1 && g.padding == 1 && g.ho == g.h;
    let (lo, hi) = WINOGRAD_PX[usize::from(g.batch == 1)];
    (g.policy.winograd
        && g.policy.direct != DirectPolicy::Never
        && shape
        && direct::stream_runs_on(isa)
        && m.min(g.c) >= WINOGRAD_MIN_CH
        && (lo..=hi).contains(&g.image_len()))
    .then_some(isa)
}

/// The Winograd shape of conv `g` (3×3, stride 1, padding 1) with `m` output channels.
#[cfg(target_arch = "x86_64")]
fn conv3(g: &Geom, m: usize) -> direct::winograd::Conv3 {
    direct::winograd::Conv3 {
        batch: g.batch,
        c: g.c,
        h: g.h,
        w: g.w,
        m,
    }
}

/// The forward of conv `g` (`m` output channels, `bias [m]` or empty, the ReLU applied when
/// `relu`) by Winograd where [`winograd`] takes it (f32 only; x86-64 only).
fn winograd_conv<T: WithDType>(
    g: &Geom,
    m: usize,
    img: &[T],
    w: &[T],
    bias: &[T],
    relu: bool,
) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    {
        let isa = winograd(g, m)?;
        let (img, w, bias) = (as_f32(img)?, as_f32(w)?, as_f32(bias)?);
        let bias = if bias.len() == m { bias } else { &[] };
        #[cfg(test)]
        WINOGRAD_RUNS.with(|n| n.set(n.get() + 1));
        Some(direct::winograd::conv(
            isa,
            &conv3(g, m),
            img,
            w,
            bias,
            relu,
        ))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, m, img, w, bias, relu);
        None
    }
}

/// The input gradient of conv `g` from `src` (`bias [c]` or empty) by Winograd where
/// [`winograd`] takes it (f32 only; x86-64 only).
fn winograd_adjoint<T: WithDType>(
    g: &Geom,
    m: usize,
    src: &[T],
    w: &[T],
    bias: &[T],
) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    {
        let isa = winograd(g, m)?;
        let (src, w, bias) = (as_f32(src)?, as_f32(w)?, as_f32(bias)?);
        let bias = if bias.len() == g.c { bias } else { &[] };
        #[cfg(test)]
        WINOGRAD_RUNS.with(|n| n.set(n.get() + 1));
        Some(direct::winograd::adjoint(isa, &conv3(g, m), src, w, bias))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, m, src, w, bias);
        None
    }
}

/// Output pixels per image below which a product runs over the whole batch at once.
const BATCHED_L: usize = 256;

/// Whether a product runs batch-wide: several images, each with few output pixels (the deepest
/// layers have 4–52) whose columns fit one chunk. B thin products with an inner or outer
/// dimension of L ran at 3–20 GFLOP/s there.
fn batch_wide(g: &Geom) -> bool {
    g.batch > 1 && g.l() < BATCHED_L && !g.is_identity() && g.row_chunks().len() == 1
}

/// Adds the time since `start` to product counter `counter` and, when `VO_CONV_TRACE` is set,
/// prints the call's shape and time to stderr (for per-layer profiles of a whole training step).
fn done(counter: Counter, g: &Geom, m: usize, start: std::time::Instant) {
    profile::count(counter, start);
    if profile::conv_trace() {
        eprintln!(
            "conv-trace {} b={} c={} h={} w={} k={}x{} s={} p={} m={} ho={} wo={} ms={:.3}",
            counter.name(),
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
