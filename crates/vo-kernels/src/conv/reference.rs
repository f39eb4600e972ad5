//! Plain-candle convolutions built only from ops whose gradients are right (docs/candle.md):
//! the path [`super::conv2d`] and [`super::conv_transpose2d`] take off the CPU or for other
//! dtypes, and the definition the fused kernels are tested against.

use crate::common::dims4;
use candle_core::{bail, Result, Tensor};

/// Adds `bias [C]` (if any) to `y [B, C, H, W]`.
fn add_bias(op: &str, y: Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        None => Ok(y),
        Some(b) => {
            let c = y.dim(1)?;
            if b.dims() != [c] {
                bail!("{op}: bias must have shape [{c}], got {:?}", b.dims());
            }
            y.broadcast_add(&b.reshape((1, c, 1, 1))?)
        }
    }
}

/// `conv2d` from candle's own conv: stride 1 as it is, other strides with explicit zero padding
/// and the rows / columns the kernel never reaches dropped, because candle's backward derives
/// one output_padding from H alone and gets mixed H/W parities wrong.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    const OP: &str = "conv2d";
    let [_, _, h, w] = dims4(x, OP, "input")?;
    let [_, _, kh, kw] = dims4(weight, OP, "weight")?;
    if stride == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
        bail!("{OP}: kernel {kh}x{kw} stride {stride} does not fit the input {h}x{w} padded by {padding}");
    }
    let y = if stride == 1 {
        x.conv2d(weight, padding, 1, 1, 1)?
    } else {
        let xp = if padding > 0 {
            x.pad_with_zeros(2, padding, padding)?
                .pad_with_zeros(3, padding, padding)?
        } else {
            x.clone()
        };
        let (hp, wp) = (h + 2 * padding, w + 2 * padding);
        let used_h = (hp - kh) / stride * stride + kh;
        let used_w = (wp - kw) / stride * stride + kw;
        let xp = if used_h < hp {
            xp.narrow(2, 0, used_h)?
        } else {
            xp
        };
        let xp = if used_w < wp {
            xp.narrow(3, 0, used_w)?
        } else {
            xp
        };
        xp.conv2d(weight, 0, stride, 1, 1)?
    };
    add_bias(OP, y, bias)
}

/// `conv_transpose2d` from candle's own (dilation 1), whose gradients are right for every
/// shape the networks use.
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    let y = x.conv_transpose2d(weight, padding, output_padding, stride, 1)?;
    add_bias("conv_transpose2d", y, bias)
}
