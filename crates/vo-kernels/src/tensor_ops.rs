//! Composite tensor ops whose candle 0.11.1 gradients are wrong or missing on CPU, rebuilt from
//! ops that train correctly (docs/candle.md): pooling, upsampling, padding, area resizing, the
//! SSIM window mean and cropping. The networks and losses call only these, so a faster
//! implementation can be swapped in at one place (the convolutions are in [`crate::conv`]).
//!
//! All ops take and return `[B, C, H, W]` tensors and report bad input as a candle error that
//! names the op.

use crate::common;
use candle_core::{bail, Result, Tensor};

/// The `(B, C, H, W)` sizes of `x`, or an error naming `op`.
#[inline]
fn dims4(op: &str, x: &Tensor) -> Result<(usize, usize, usize, usize)> {
    let [b, c, h, w] = common::dims4(x, op, "input")?;
    Ok((b, c, h, w))
}
/// Max pooling with a correct backward for any kernel, stride and padding (padding is −∞, as
/// PyTorch's `MaxPool2d`): the maximum over strided views, separably along W then H.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    const OP: &str = "max_pool2d";
    let (b, c, h, w) = dims4(OP, x)?;
    if kernel == 0 || stride == 0 {
        bail!("{OP}: kernel and stride must be at least 1");
    }
    if 2 * padding > kernel {
        bail!("{OP}: padding {padding} must be at most half the kernel {kernel}");
    }
    if h + 2 * padding < kernel || w + 2 * padding < kernel {
        bail!("{OP}: kernel {kernel} does not fit the input {h}x{w} padded by {padding}");
    }
    let xp = if padding > 0 {
        let dev = x.device();
        let neg_inf = |shape: (usize, usize, usize, usize)| -> Result<Tensor> {
            Tensor::ones(shape, x.dtype(), dev)?.affine(f64::NEG_INFINITY, 0.0)
        };
        let side = neg_inf((b, c, h, padding))?;
        let xw = Tensor::cat(&[&side, x, &side], 3)?;
        let wp = w + 2 * padding;
        let top = neg_inf((b, c, padding, wp))?;
        Tensor::cat(&[&top, &xw, &top], 2)?
    } else {
        x.clone()
    };
    let (hp, wp) = (h + 2 * padding, w + 2 * padding);
    let ho = (hp - kernel) / stride + 1;
    let wo = (wp - kernel) / stride + 1;
    let dev = x.device();
    let max_along = |t: &Tensor, dim: usize, n_out: usize| -> Result<Tensor> {
        let mut acc: Option<Tensor> = None;
        for k in 0..kernel {
            let idx: Vec<u32> = (0..n_out).map(|i| (k + i * stride) as u32).collect();
            let idx = Tensor::from_vec(idx, n_out, dev)?;
            let view = t.index_select(&idx, dim)?;
            acc = Some(match acc {
                None => view,
                Some(a) => a.maximum(&view)?,
            });
        }
        match acc {
            Some(a) => Ok(a),
            None => bail!("{OP}: empty kernel"),
        }
    };
    let cols = max_along(&xp, 3, wo)?;
    max_along(&cols, 2, ho)
}

/// Nearest-neighbour 2× upsampling (broadcast + reshape; the stock op overwrites gradients).
pub fn upsample_nearest2x(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = dims4("upsample_nearest2x", x)?;
    x.reshape((b, c, h, 1, w, 1))?
        .broadcast_as((b, c, h, 2, w, 2))?
        .reshape((b, c, 2 * h, 2 * w))
}

/// Doubles one dim with linear interpolation, align_corners = false (edge samples clamp).
fn upsample_linear2x_dim(x: &Tensor, dim: usize) -> Result<Tensor> {
    let n = x.dim(dim)?;
    let (prev, next) = if n > 1 {
        (
            Tensor::cat(&[x.narrow(dim, 0, 1)?, x.narrow(dim, 0, n - 1)?], dim)?,
            Tensor::cat(&[x.narrow(dim, 1, n - 1)?, x.narrow(dim, n - 1, 1)?], dim)?,
        )
    } else {
        (x.clone(), x.clone())
    };
    // Output 2i samples source i − 1/4 and 2i+1 samples i + 1/4.
    let even = ((x * 0.75)? + (prev * 0.25)?)?;
    let odd = ((x * 0.75)? + (next * 0.25)?)?;
    let mut dims = x.dims().to_vec();
    dims[dim] = 2 * n;
    Tensor::stack(&[even, odd], dim + 1)?.reshape(dims)
}

/// Bilinear 2× upsampling with align_corners = false (PyTorch's default), differentiable.
pub fn upsample_bilinear2x(x: &Tensor) -> Result<Tensor> {
    dims4("upsample_bilinear2x", x)?;
    let y = upsample_linear2x_dim(x, 2)?;
    upsample_linear2x_dim(&y, 3)
}

/// Border handling of [`mean3x3`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeanPadding {
    /// No padding: the output is `(H−2)×(W−2)`.
    Valid,
    /// Reflection padding by one pixel: the output keeps `H×W`.
    Reflect,
}

/// 3×3 box mean (SSIM's window) as sums of shifted narrows, separably.
pub fn mean3x3(x: &Tensor, padding: MeanPadding) -> Result<Tensor> {
    const OP: &str = "mean3x3";
    let (_, _, h, w) = dims4(OP, x)?;
    let xp = match padding {
        MeanPadding::Valid => {
            if h < 3 || w < 3 {
                bail!("{OP}: input {h}x{w} is smaller than the 3x3 window");
            }
            x.clone()
        }
        MeanPadding::Reflect => reflection_pad2d(x, 1)?,
    };
    let (hp, wp) = (xp.dim(2)?, xp.dim(3)?);
    let sw = ((xp.narrow(3, 0, wp - 2)? + xp.narrow(3, 1, wp - 2)?)? + xp.narrow(3, 2, wp - 2)?)?;
    let s = ((sw.narrow(2, 0, hp - 2)? + sw.narrow(2, 1, hp - 2)?)? + sw.narrow(2, 2, hp - 2)?)?;
    s * (1.0 / 9.0)
}

/// Indices of a reflection padding (edge pixel not repeated) of `n` samples by `pad` each side.
fn reflect_indices(n: usize, pad: usize) -> Vec<u32> {
    let n = n as i64;
    (-(pad as i64)..n + pad as i64)
        .map(|i| {
            let r = if i < 0 {
                -i
            } else if i >= n {
                2 * (n - 1) - i
            } else {
                i
            };
            r as u32
        })
        .collect()
}

/// Reflection padding by `pad` pixels on all four sides (as PyTorch's `ReflectionPad2d`).
pub fn reflection_pad2d(x: &Tensor, pad: usize) -> Result<Tensor> {
    const OP: &str = "reflection_pad2d";
    let (_, _, h, w) = dims4(OP, x)?;
    if pad == 0 {
        return Ok(x.clone());
    }
    if pad >= h || pad >= w {
        bail!("{OP}: padding {pad} must be smaller than the input size {h}x{w}");
    }
    let dev = x.device();
    let ih = reflect_indices(h, pad);
    let iw = reflect_indices(w, pad);
    let ih = Tensor::from_vec(ih, h + 2 * pad, dev)?;
    let iw = Tensor::from_vec(iw, w + 2 * pad, dev)?;
    x.index_select(&ih, 2)?.index_select(&iw, 3)
}

/// Row-major `[n_out, n_in]` weights of area resampling: each output sample averages the input
/// interval `[o·n_in/n_out, (o+1)·n_in/n_out)`, partial pixels weighted by their overlap.
fn area_weights(n_in: usize, n_out: usize) -> Vec<f64> {
    let scale = n_in as f64 / n_out as f64;
    let mut wts = vec![0.0; n_out * n_in];
    for o in 0..n_out {
        let start = o as f64 * scale;
        let end = (o + 1) as f64 * scale;
        let first = start.floor() as usize;
        let last = (end.ceil() as usize).min(n_in);
        for i in first..last {
            let overlap = end.min(i as f64 + 1.0) - start.max(i as f64);
            if overlap > 0.0 {
                wts[o * n_in + i] = overlap / scale;
            }
        }
    }
    wts
}

/// Area resampling to `h×w` (box filter, exact pixel overlaps, as TensorFlow's `resize_area`):
/// any size ratio, odd sizes included; an exact 2× reduction is the 2×2 mean.
pub fn resize_area(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    const OP: &str = "resize_area";
    let (b, c, hi, wi) = dims4(OP, x)?;
    if h == 0 || w == 0 || hi == 0 || wi == 0 {
        bail!("{OP}: cannot resize {hi}x{wi} to {h}x{w}");
    }
    if h == hi && w == wi {
        return Ok(x.clone());
    }
    let dev = x.device();
    let dtype = x.dtype();
    // [W_in, w] and [H_in, h]: both passes are plain 2-D matmuls over flattened rows.
    let ww_t = Tensor::from_vec(area_weights(wi, w), (w, wi), dev)?
        .to_dtype(dtype)?
        .t()?
        .contiguous()?;
    let wh_t = Tensor::from_vec(area_weights(hi, h), (h, hi), dev)?
        .to_dtype(dtype)?
        .t()?
        .contiguous()?;
    let y = x.contiguous()?.reshape((b * c * hi, wi))?.matmul(&ww_t)?;
    let y = y
        .reshape((b * c, hi, w))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b * c * w, hi))?
        .matmul(&wh_t)?;
    y.reshape((b * c, w, h))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, c, h, w))
}

/// Area 2× downsampling to `ceil(H/2)×ceil(W/2)`: the sizes of a stride-2 "same" conv chain, so
/// images match the disparity scales at any parity.
pub fn downsample_area2x(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = dims4("downsample_area2x", x)?;
    resize_area(x, h.div_ceil(2), w.div_ceil(2))
}

/// Keeps the top-left `h×w` of `x` (decoder outputs that overshoot their skip's size).
pub fn crop_to(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    const OP: &str = "crop_to";
    let (_, _, hi, wi) = dims4(OP, x)?;
    if h > hi || w > wi {
        bail!("{OP}: cannot crop {hi}x{wi} to the larger {h}x{w}");
    }
    let y = if h < hi {
        x.narrow(2, 0, h)?
    } else {
        x.clone()
    };
    if w < wi {
        y.narrow(3, 0, w)
    } else {
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, grad_check, rand_tensor};
    use candle_core::Device;

    const DEV: Device = Device::Cpu;

    /// Direct-loop reference max pool with −∞ padding.
    fn naive_max_pool(x: &Tensor, k: usize, s: usize, p: usize) -> Tensor {
        let (b, c, h, w) = x.dims4().unwrap();
        let v = x.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let ho = (h + 2 * p - k) / s + 1;
        let wo = (w + 2 * p - k) / s + 1;
        let mut out = vec![f64::NEG_INFINITY; b * c * ho * wo];
        for n in 0..b * c {
            for oy in 0..ho {
                for ox in 0..wo {
                    let o = &mut out[(n * ho + oy) * wo + ox];
                    for dy in 0..k {
                        for dx in 0..k {
                            let iy = (oy * s + dy) as i64 - p as i64;
                            let ix = (ox * s + dx) as i64 - p as i64;
                            if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                *o = o.max(v[(n * h + iy as usize) * w + ix as usize]);
                            }
                        }
                    }
                }
            }
        }
        Tensor::from_vec(out, (b, c, ho, wo), &DEV).unwrap()
    }

    #[test]
    fn max_pool2d_forward_and_gradient() {
        let x = rand_tensor(&[2, 2, 7, 6], 12, &DEV);
        // Same as the stock op where that one is defined (no padding).
        let stock = x.max_pool2d_with_stride(2, 2).unwrap();
        assert_close(&max_pool2d(&x, 2, 2, 0).unwrap(), &stock, 0.0);
        for &(k, s, p) in &[(3usize, 2usize, 1usize), (2, 2, 0), (3, 1, 1)] {
            let ours = max_pool2d(&x, k, s, p).unwrap();
            assert_close(&ours, &naive_max_pool(&x, k, s, p), 0.0);
            grad_check(
                std::slice::from_ref(&x),
                |v| max_pool2d(&v[0], k, s, p),
                1e-6,
            );
        }
        let e = max_pool2d(&x, 3, 2, 2).unwrap_err().to_string();
        assert!(e.contains("max_pool2d") && e.contains("padding"), "{e}");
        let e = max_pool2d(&x, 0, 2, 0).unwrap_err().to_string();
        assert!(e.contains("at least 1"), "{e}");
    }

    #[test]
    fn upsample_nearest2x_forward_and_gradient() {
        let x = rand_tensor(&[2, 2, 3, 5], 13, &DEV);
        let ours = upsample_nearest2x(&x).unwrap();
        assert_close(&ours, &x.upsample_nearest2d(6, 10).unwrap(), 0.0);
        // Used twice: the stock op would overwrite the first use's gradient.
        grad_check(
            &[x],
            |v| {
                let u = upsample_nearest2x(&v[0])?;
                let d = v[0].sqr()?.sum_all()?;
                u.broadcast_add(&d)
            },
            1e-6,
        );
    }

    #[test]
    fn upsample_bilinear2x_forward_and_gradient() {
        for &(h, w) in &[(3usize, 5usize), (1, 4), (4, 1)] {
            let x = rand_tensor(&[2, 2, h, w], 14, &DEV);
            let ours = upsample_bilinear2x(&x).unwrap();
            let stock = x.upsample_bilinear2d(2 * h, 2 * w, false).unwrap();
            assert_close(&ours, &stock, 1e-12);
        }
        let x = rand_tensor(&[1, 2, 3, 4], 15, &DEV);
        grad_check(&[x], |v| upsample_bilinear2x(&v[0]), 1e-6);
    }

    #[test]
    fn reflection_pad2d_forward_and_gradient() {
        let x = Tensor::arange(0f64, 12.0, &DEV)
            .unwrap()
            .reshape((1, 1, 3, 4))
            .unwrap();
        let y = reflection_pad2d(&x, 2).unwrap();
        assert_eq!(y.dims(), &[1, 1, 7, 8]);
        let rows = y.squeeze(0).unwrap().squeeze(0).unwrap();
        let rows = rows.to_vec2::<f64>().unwrap();
        // Row −2 mirrors row 2 and column −2 mirrors column 2 (PyTorch ReflectionPad2d).
        assert_eq!(rows[0], vec![10., 9., 8., 9., 10., 11., 10., 9.]);
        assert_eq!(rows[2], vec![2., 1., 0., 1., 2., 3., 2., 1.]);
        assert_eq!(rows[6], vec![2., 1., 0., 1., 2., 3., 2., 1.]);
        let x = rand_tensor(&[1, 2, 3, 4], 16, &DEV);
        grad_check(
            std::slice::from_ref(&x),
            |v| reflection_pad2d(&v[0], 2),
            1e-6,
        );
        let e = reflection_pad2d(&x, 3).unwrap_err().to_string();
        assert!(
            e.contains("reflection_pad2d") && e.contains("smaller"),
            "{e}"
        );
    }

    #[test]
    fn mean3x3_forward_and_gradient() {
        let x = rand_tensor(&[2, 2, 5, 6], 17, &DEV);
        let valid = mean3x3(&x, MeanPadding::Valid).unwrap();
        let stock = x.avg_pool2d_with_stride(3, 1).unwrap();
        assert_close(&valid, &stock, 1e-12);
        let refl = mean3x3(&x, MeanPadding::Reflect).unwrap();
        let stock = reflection_pad2d(&x, 1)
            .unwrap()
            .avg_pool2d_with_stride(3, 1)
            .unwrap();
        assert_eq!(refl.dims(), x.dims());
        assert_close(&refl, &stock, 1e-12);
        let x = rand_tensor(&[1, 1, 4, 5], 18, &DEV);
        grad_check(
            std::slice::from_ref(&x),
            |v| mean3x3(&v[0], MeanPadding::Valid),
            1e-6,
        );
        grad_check(&[x], |v| mean3x3(&v[0], MeanPadding::Reflect), 1e-6);
        let small = rand_tensor(&[1, 1, 2, 5], 18, &DEV);
        let e = mean3x3(&small, MeanPadding::Valid).unwrap_err().to_string();
        assert!(e.contains("mean3x3") && e.contains("smaller"), "{e}");
    }

    #[test]
    fn resize_area_matches_box_means() {
        let x = rand_tensor(&[2, 3, 6, 8], 19, &DEV);
        // Exact 2x: the 2x2 mean, i.e. the stock avg pool (kernel == stride).
        let ours = downsample_area2x(&x).unwrap();
        assert_close(&ours, &x.avg_pool2d(2).unwrap(), 1e-12);
        // Odd 5 -> 3: each output covers 5/3 input pixels.
        let x = Tensor::arange(0f64, 5.0, &DEV)
            .unwrap()
            .reshape((1, 1, 1, 5))
            .unwrap();
        let y = resize_area(&x, 1, 3).unwrap().flatten_all().unwrap();
        let y = y.to_vec1::<f64>().unwrap();
        let s = 5.0 / 3.0;
        let expect = [
            (0.0 + (s - 1.0) * 1.0) / s,
            ((2.0 - s) * 1.0 + 1.0 * 2.0 + (2.0 * s - 3.0) * 3.0) / s,
            ((4.0 - 2.0 * s) * 3.0 + 4.0) / s,
        ];
        for (a, b) in y.iter().zip(expect) {
            assert!((a - b).abs() < 1e-12, "{y:?} vs {expect:?}");
        }
        // Mean preserved at any ratio (weights of each output sum to 1 and cover the input).
        let x = rand_tensor(&[1, 2, 7, 9], 20, &DEV);
        let y = downsample_area2x(&x).unwrap();
        assert_eq!(y.dims(), &[1, 2, 4, 5]);
        let x = rand_tensor(&[1, 1, 5, 7], 21, &DEV);
        grad_check(std::slice::from_ref(&x), |v| resize_area(&v[0], 3, 4), 1e-6);
        let e = resize_area(&x, 0, 4).unwrap_err().to_string();
        assert!(e.contains("resize_area"), "{e}");
    }

    #[test]
    fn area_weights_rows_sum_to_one() {
        for &(i, o) in &[(5usize, 3usize), (7, 4), (416, 208), (13, 7), (3, 5)] {
            let w = area_weights(i, o);
            for r in 0..o {
                let s: f64 = w[r * i..(r + 1) * i].iter().sum();
                assert!((s - 1.0).abs() < 1e-12, "{i}->{o} row {r}: {s}");
            }
        }
    }

    #[test]
    fn crop_to_keeps_top_left() {
        let x = rand_tensor(&[1, 2, 5, 6], 22, &DEV);
        let y = crop_to(&x, 4, 3).unwrap();
        assert_close(
            &y,
            &x.narrow(2, 0, 4).unwrap().narrow(3, 0, 3).unwrap(),
            0.0,
        );
        grad_check(std::slice::from_ref(&x), |v| crop_to(&v[0], 4, 3), 1e-6);
        let e = crop_to(&x, 6, 3).unwrap_err().to_string();
        assert!(e.contains("crop_to") && e.contains("larger"), "{e}");
    }
}
