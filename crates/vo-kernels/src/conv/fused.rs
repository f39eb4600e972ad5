//! The fused convolution ops: one `CustomOp3` on (input, weight, bias) per conv kind whose
//! backward runs the adjoint products, the ops of that backward (ReLU mask, weight gradient,
//! bias gradient), and the argument checks. ReLU can be fused into the forward (and its mask
//! into the backward), which saves the activation's pass and its autograd.

use super::dispatch::{adjoint_like, conv_like_relu, filter_like, ConvPolicy};
use super::Geom;
use crate::capture;
use crate::common::{contiguous_slice, dims4};
use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
    WithDType,
};
use rayon::prelude::*;

/// Independent partial sums per channel in [`channel_sum`].
const SUM_LANES: usize = 16;

/// Sum of `[B, C, N]` over B and N: the bias gradient.
fn channel_sum<T: WithDType>(batch: usize, c: usize, src: &[T]) -> Vec<T> {
    let n = src.len().checked_div(batch * c).unwrap_or(0);
    (0..c)
        .into_par_iter()
        .map(|ci| {
            // Sixteen running sums, not one: one sum is a chain of dependent adds that runs at
            // the adder's latency; sixteen vectorise and hide it.
            let mut lanes = [T::zero(); SUM_LANES];
            let mut tail = T::zero();
            for b in 0..batch {
                let plane = &src[(b * c + ci) * n..(b * c + ci + 1) * n];
                let mut chunks = plane.chunks_exact(SUM_LANES);
                for chunk in &mut chunks {
                    for (acc, &v) in lanes.iter_mut().zip(chunk) {
                        *acc += v;
                    }
                }
                for &v in chunks.remainder() {
                    tail += v;
                }
            }
            lanes.iter().fold(tail, |acc, &v| acc + v)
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
            let g = contiguous_slice::<T>(s1, l1, self.name(), "argument 1")?;
            let r = contiguous_slice::<T>(s2, l2, self.name(), "argument 2")?;
            let out = relu_mask(g, r);
            T::to_cpu_storage_owned(out)
        });
        Ok((out, l1.shape().clone()))
    }
}

/// Elements per parallel task of the ReLU passes.
const RELU_CHUNK: usize = 1 << 14;

/// `g` where `r > 0`, else 0.
fn relu_mask<T: WithDType>(g: &[T], r: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); g.len()];
    out.par_chunks_mut(RELU_CHUNK)
        .zip(g.par_chunks(RELU_CHUNK))
        .zip(r.par_chunks(RELU_CHUNK))
        .for_each(|((o, g), r)| {
            // A select over whole slices (no per-element closure, no branch) vectorises.
            for ((o, &g), &r) in o.iter_mut().zip(g).zip(r) {
                *o = if r > T::zero() { g } else { T::zero() };
            }
        });
    out
}

/// ReLU in place; NaN stays NaN.
fn relu_in_place<T: WithDType>(v: &mut [T]) {
    v.par_chunks_mut(RELU_CHUNK).for_each(|c| {
        for x in c {
            // Stored unconditionally: a conditional store neither vectorises nor predicts (about
            // half the pre-activations are negative), and it cost 4 % of a `paper` step.
            *x = if *x <= T::zero() { T::zero() } else { *x };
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
            let x = contiguous_slice::<T>(s1, l1, self.name(), "argument 1")?;
            let w = contiguous_slice::<T>(s2, l2, self.name(), "argument 2")?;
            let b = contiguous_slice::<T>(s3, l3, self.name(), "argument 3")?;
            let (mut out, relu_done) = match self.kind {
                Kind::Conv => conv_like_relu(g, m, x, w, b, self.relu),
                Kind::Adjoint => (adjoint_like(g, m, x, w, b), false),
            };
            if self.relu && !relu_done {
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
            capture::stash_param_grad(w, gw.reshape(w.shape())?)?
        } else {
            None
        };
        let gb = if bias.track_op() {
            capture::stash_param_grad(bias, grad.apply_op1_no_bwd(&ChannelSum)?)?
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
            let src = contiguous_slice::<T>(s1, l1, self.name(), "argument 1")?;
            let img = contiguous_slice::<T>(s2, l2, self.name(), "argument 2")?;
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
            let src = contiguous_slice::<T>(storage, layout, self.name(), "argument")?;
            T::to_cpu_storage_owned(channel_sum(batch, c, src))
        });
        Ok((out, Shape::from(c)))
    }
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

/// The fused conv2d (optionally with its ReLU) on CPU f32/f64 tensors: `x [B,Cin,H,W]` *
/// `weight [Cout,Cin,kh,kw]` (+ `bias [Cout]`), as candle's `conv2d`; other devices and dtypes
/// are errors (the public [`super::conv2d`] sends them to the reference instead).
pub(super) fn conv2d(
    policy: &ConvPolicy,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    const OP: &str = "fastconv conv2d";
    check_device_dtype(OP, x, weight, bias)?;
    let [batch, cin, h, w] = dims4(x, OP, "input")?;
    let [cout, wcin, kh, kw] = dims4(weight, OP, "weight")?;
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
        policy: *policy,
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

/// The fused transposed conv (optionally with its ReLU) on CPU f32/f64 tensors:
/// `x [B,Cin,H,W]`, `weight [Cin,Cout,kh,kw]` (+ `bias [Cout]`), as candle's `conv_transpose2d`
/// (dilation 1): output `(H−1)·s − 2p + kh + output_padding`.
#[allow(clippy::too_many_arguments)]
pub(super) fn conv_transpose2d(
    policy: &ConvPolicy,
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
    let [batch, cin, h, w] = dims4(x, OP, "input")?;
    let [wcin, cout, kh, kw] = dims4(weight, OP, "weight")?;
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
        policy: *policy,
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
mod elementwise_tests {
    use super::*;

    /// Values around zero, NaN and infinities, over a length that is not a multiple of the
    /// chunk or of the sum lanes.
    fn samples(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| match i % 11 {
                0 => f32::NAN,
                1 => -0.0,
                2 => f32::INFINITY,
                3 => f32::NEG_INFINITY,
                _ => ((i * 37 % 101) as f32 - 50.0) / 7.0,
            })
            .collect()
    }

    #[test]
    fn relu_in_place_keeps_nan_and_clamps_the_rest() {
        let x = samples(RELU_CHUNK + 13);
        let mut y = x.clone();
        relu_in_place(&mut y);
        for (a, b) in x.iter().zip(&y) {
            if a.is_nan() {
                assert!(b.is_nan(), "NaN must stay NaN");
            } else {
                assert_eq!(*b, if *a <= 0.0 { 0.0 } else { *a });
            }
        }
    }

    #[test]
    fn relu_mask_passes_gradients_where_the_output_is_positive() {
        let r = samples(2 * RELU_CHUNK + 5);
        let g: Vec<f32> = (0..r.len()).map(|i| i as f32 * 0.25 - 3.0).collect();
        let out = relu_mask(&g, &r);
        assert_eq!(out.len(), g.len());
        for ((o, g), r) in out.iter().zip(&g).zip(&r) {
            assert_eq!(*o, if *r > 0.0 { *g } else { 0.0 });
        }
    }

    #[test]
    fn channel_sum_matches_a_sum_in_f64() {
        let (batch, c, n) = (3, 5, 4 * SUM_LANES + 7);
        let src: Vec<f32> = (0..batch * c * n)
            .map(|i| ((i * 7919 % 1000) as f32 - 500.0) / 97.0)
            .collect();
        let sums = channel_sum(batch, c, &src);
        for (ci, s) in sums.iter().enumerate() {
            let want: f64 = (0..batch)
                .flat_map(|b| src[(b * c + ci) * n..(b * c + ci + 1) * n].iter())
                .map(|&v| v as f64)
                .sum();
            assert!(
                (*s as f64 - want).abs() <= 1e-5 * want.abs().max(1.0),
                "channel {ci}: {s} against {want}"
            );
        }
        assert!(channel_sum::<f32>(2, 3, &[]).iter().all(|&v| v == 0.0));
    }
}
