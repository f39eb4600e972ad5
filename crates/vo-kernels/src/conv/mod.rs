//! Convolutions with correct gradients at every stride and H/W parity (docs/candle.md), and
//! fast on the CPU (issue 8; docs/candle.md "Cost").
//!
//! The public functions ([`conv2d`], [`conv2d_relu`], [`conv_transpose2d`],
//! [`conv_transpose2d_relu`]) take CPU f32/f64 tensors through one fused `CustomOp3` on
//! (input, weight, bias) (`fused`), and anything else through the plain-candle composite of
//! [`reference`], which the tests also compare against. Their `*_with` variants take an
//! explicit [`ConvPolicy`] (tuning and test overrides); the plain ones use
//! [`ConvPolicy::DEFAULT`], the measured thresholds.
//!
//! A conv is, per image, `W · im2col(x)`; its input gradient is `col2im(Wᵀ · g)` (which is also
//! the transposed conv's forward) and its weight gradient `Σ_b g_b · im2col(x_b)ᵀ`. The files:
//! - `fused`: the op structs, their `CustomOp` impls (forward and backward) and argument checks;
//! - `dispatch`: [`ConvPolicy`] and which path a product takes (the measured thresholds);
//! - `gemm`: the im2col / im2row / col2im column builders and the gemm products;
//! - `small`: direct shifted multiply-adds for the 1–4 channel heads (portable);
//! - `direct`: register-blocked f32 kernels for the high-resolution layers, with the AVX2 + FMA
//!   tiles in `direct::avx2` and AVX-512 channel-vector tiles (issue 24, [`DirectIsa`]) behind
//!   runtime feature detection;
//! - `scratch`: the pool of recycled work buffers.
//!
//! Which layout each product uses was measured with gemm on this project's shapes: few output
//! channels multiply im2row columns into a channels-last tile, many multiply im2col columns
//! straight into the output; narrow weight gradients accumulate transposed; the deepest layers'
//! weight gradients run batch-wide; 1–4 channel stride-1 products (the disparity and mask heads)
//! skip gemm for direct shifted multiply-adds. ReLU can be fused into any of them.
//!
//! On x86-64 with AVX2 + FMA, f32 products of the high-resolution layers (at least 4 output
//! channels and 48-pixel rows; `direct_conv` and `direct_filter` hold the measured
//! thresholds) run in `direct`'s register-blocked kernels instead of im2col + gemm.

mod direct;
mod dispatch;
#[cfg(test)]
mod front_tests;
mod fused;
mod gemm;
pub mod reference;
mod scratch;
mod small;
#[cfg(test)]
mod tests;

pub use dispatch::{ConvPolicy, ConvPolicyError, DirectIsa, DirectPolicy};

use crate::common::dims4;
use candle_core::{bail, DType, Result, Shape, Tensor};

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
    /// The tuning this op runs with (column chunk size, path thresholds, test overrides).
    policy: ConvPolicy,
}

impl Geom {
    /// Pixels per image plane (`h·w`).
    #[inline]
    fn image_len(&self) -> usize {
        self.h * self.w
    }

    /// The image's `[B, c, h, w]` shape.
    #[inline]
    fn image_shape(&self) -> Shape {
        Shape::from((self.batch, self.c, self.h, self.w))
    }

    /// Output columns `[lo, hi)` whose input column `ow·s + j − p` lies inside `[0, w)`.
    #[inline]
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
    #[inline]
    fn input_row(&self, oh: usize, i: usize) -> Option<usize> {
        let r = oh * self.stride + i;
        (r >= self.padding && r - self.padding < self.h).then(|| r - self.padding)
    }

    /// 1x1, stride 1, no padding: the columns are the image itself.
    #[inline]
    fn is_identity(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.padding == 0
    }

    /// Rows of the column matrix (`c·kh·kw`).
    #[inline]
    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Output pixels per image (`ho·wo`).
    #[inline]
    fn l(&self) -> usize {
        self.ho * self.wo
    }
}

/// Whether the fused CPU f32/f64 op takes these tensors (else the [`reference`] composite).
fn fast_path(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> bool {
    let fits = |t: &Tensor| {
        t.device().is_cpu()
            && t.dtype() == x.dtype()
            && matches!(t.dtype(), DType::F32 | DType::F64)
    };
    fits(x) && fits(weight) && bias.into_iter().all(fits)
}

/// Whether this CPU runs the direct convolution tiles (AVX2 + FMA, detected once); without them
/// every convolution takes im2col + gemm.
pub fn direct_available() -> bool {
    direct::available()
}

/// Whether batch-1 deep layers run in the weight-streaming products under the default policy
/// (AVX-512 CPUs), rather than gemm.
pub fn deep_streams() -> bool {
    DirectIsa::Auto
        .effective()
        .is_ok_and(|isa| isa == DirectIsa::Avx512)
        && direct::stream_runs_on(direct::Isa::Avx512)
}

/// 2-D convolution (dilation 1, groups 1) with correct gradients at every stride and H/W parity.
///
/// `x [B,Cin,H,W]`, `weight [Cout,Cin,kh,kw]`, optional `bias [Cout]`; output
/// `(H + 2p − kh)/s + 1` rows, as PyTorch's `Conv2d`.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv2d_with(&ConvPolicy::DEFAULT, x, weight, bias, stride, padding)
}

/// [`conv2d`] with the fused op's tuning taken from `policy`.
pub fn conv2d_with(
    policy: &ConvPolicy,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    policy.validate().map_err(candle_core::Error::wrap)?;
    const OP: &str = "conv2d";
    let [_, cin, h, w] = dims4(x, OP, "input")?;
    let (_, wcin, kh, kw) = match weight.dims() {
        &[o, i, kh, kw] => (o, i, kh, kw),
        d => bail!("{OP}: weight must be [Cout, Cin, kh, kw], got {d:?}"),
    };
    if stride == 0 {
        bail!("{OP}: stride must be at least 1");
    }
    if wcin != cin {
        bail!("{OP}: weight expects {wcin} input channels but the input has {cin}");
    }
    if h + 2 * padding < kh || w + 2 * padding < kw {
        bail!("{OP}: kernel {kh}x{kw} does not fit the input {h}x{w} padded by {padding}");
    }
    // im2col + gemm kernels (CPU, f32/f64): the stock CPU conv backward is 4–7× its forward.
    if fast_path(x, weight, bias) {
        let c = weight.dim(0)?;
        if let Some(b) = bias.filter(|b| b.dims() != [c]) {
            bail!("{OP}: bias must have shape [{c}], got {:?}", b.dims());
        }
        return fused::conv2d(policy, x, weight, bias, stride, padding, false);
    }
    reference::conv2d(x, weight, bias, stride, padding)
}

/// `relu(conv2d(…))`: one fused op on the CPU kernels, the composite elsewhere.
pub fn conv2d_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv2d_relu_with(&ConvPolicy::DEFAULT, x, weight, bias, stride, padding)
}

/// [`conv2d_relu`] with the fused op's tuning taken from `policy`.
pub fn conv2d_relu_with(
    policy: &ConvPolicy,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    policy.validate().map_err(candle_core::Error::wrap)?;
    if fast_path(x, weight, bias) {
        // Shapes are checked by the kernel with the same messages as `conv2d`.
        return fused::conv2d(policy, x, weight, bias, stride, padding, true);
    }
    conv2d_with(policy, x, weight, bias, stride, padding)?.relu()
}

/// Transposed 2-D convolution (dilation 1): `x [B,Cin,H,W]`, `weight [Cin,Cout,kh,kw]`, optional
/// `bias [Cout]`; output `(H−1)·s − 2p + kh + output_padding` rows.
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    let p = &ConvPolicy::DEFAULT;
    conv_transpose2d_with(p, x, weight, bias, stride, padding, output_padding)
}

/// [`conv_transpose2d`] with the fused op's tuning taken from `policy`.
pub fn conv_transpose2d_with(
    policy: &ConvPolicy,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    policy.validate().map_err(candle_core::Error::wrap)?;
    const OP: &str = "conv_transpose2d";
    let [_, cin, h, w] = dims4(x, OP, "input")?;
    let (wcin, kh, kw) = match weight.dims() {
        &[i, _, kh, kw] => (i, kh, kw),
        d => bail!("{OP}: weight must be [Cin, Cout, kh, kw], got {d:?}"),
    };
    if stride == 0 {
        bail!("{OP}: stride must be at least 1");
    }
    if wcin != cin {
        bail!("{OP}: weight expects {wcin} input channels but the input has {cin}");
    }
    if output_padding >= stride {
        bail!("{OP}: output_padding {output_padding} must be smaller than stride {stride}");
    }
    if h == 0 || w == 0 {
        bail!("{OP}: empty input {h}x{w}");
    }
    if (h - 1) * stride + kh + output_padding <= 2 * padding
        || (w - 1) * stride + kw + output_padding <= 2 * padding
    {
        bail!("{OP}: padding {padding} leaves no output for input {h}x{w}");
    }
    // im2col + gemm kernels (CPU, f32/f64): the stock CPU conv backward is 4–7× its forward.
    if fast_path(x, weight, bias) {
        let c = weight.dim(1)?;
        if let Some(b) = bias.filter(|b| b.dims() != [c]) {
            bail!("{OP}: bias must have shape [{c}], got {:?}", b.dims());
        }
        let (s, p, op) = (stride, padding, output_padding);
        return fused::conv_transpose2d(policy, x, weight, bias, s, p, op, false);
    }
    reference::conv_transpose2d(x, weight, bias, stride, padding, output_padding)
}

/// `relu(conv_transpose2d(…))`: one fused op on the CPU kernels, the composite elsewhere.
pub fn conv_transpose2d_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    let p = &ConvPolicy::DEFAULT;
    conv_transpose2d_relu_with(p, x, weight, bias, stride, padding, output_padding)
}

/// [`conv_transpose2d_relu`] with the fused op's tuning taken from `policy`.
pub fn conv_transpose2d_relu_with(
    policy: &ConvPolicy,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    policy.validate().map_err(candle_core::Error::wrap)?;
    let (s, p, op) = (stride, padding, output_padding);
    if fast_path(x, weight, bias) {
        return fused::conv_transpose2d(policy, x, weight, bias, s, p, op, true);
    }
    conv_transpose2d_with(policy, x, weight, bias, s, p, op)?.relu()
}

/// Tests only: `out (m×n) = w (m×k) · cols (k×n)` through the gemm path conv uses.
#[cfg(test)]
pub(crate) fn gemm_probe(m: usize, n: usize, k: usize, w: &[f32], cols: &[f32], out: &mut [f32]) {
    gemm::gemm_into(
        out,
        n,
        false,
        gemm::MatRef::row_major(w, m, k),
        gemm::MatRef::row_major(cols, k, n),
    )
}
