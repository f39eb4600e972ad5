//! The masked photometric L1 and DSSIM terms of docs/protocols.md §5 as one fused CPU op with a
//! hand-written backward, instead of ~40 allocating candle ops plus autograd's bookkeeping per
//! (scale, source). [`photometric_terms_reference`] is the same loss in plain candle ops (the
//! oracle of the tests and the path on other devices); vo-train's `losses` keeps its own
//! composite as the trainer's oracle. Sums run in f64 whatever the storage dtype; work is split
//! over (batch, channel) planes.
//! Implements eqs. (8)–(9) of docs/protocols.md.

use crate::common::{contiguous_part, dims4_of_layout, Real};
use crate::width::{by_width, Width};
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The op name in kernel errors.
const OP: &str = "fused photometric loss";

/// SSIM stabiliser of the means (same constant as vo-train's `losses`).
pub(crate) const SSIM_C1: f64 = 0.01 * 0.01;
/// SSIM stabiliser of the (co)variances.
pub(crate) const SSIM_C2: f64 = 0.03 * 0.03;

/// Errors of the fused photometric loss.
#[derive(Debug, thiserror::Error)]
pub enum PhotometricError {
    /// Inputs whose shapes do not fit together.
    #[error("fused photometric loss: {0}")]
    Shape(String),
    /// Inputs of a dtype the kernel does not handle, or of mixed dtypes.
    #[error("fused photometric loss: dtypes {0}")]
    DType(String),
    /// A tensor op failed.
    #[error("fused photometric loss: tensor op failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// The two photometric terms of one (scale, source), as differentiable scalars.
#[derive(Debug, Clone)]
pub struct PhotometricTerms {
    /// `mean(w·|x − y|)` over all B·C·h·w elements.
    pub l1: Tensor,
    /// `mean(w·DSSIM(x, y))` over all B·C·h·w elements.
    pub dssim: Tensor,
}

/// The masked L1 and DSSIM of `warped` [B,C,h,w] against the constant `target` [B,C,h,w],
/// weighted by `weight` = E·V [B,1,h,w]; gradients flow to `warped` and `weight`.
/// Off the CPU this runs [`photometric_terms_reference`], except CUDA f32 with the `cuda`
/// feature, which runs the same fused op on the GPU.
pub fn photometric_terms(
    target: &Tensor,
    warped: &Tensor,
    weight: &Tensor,
) -> std::result::Result<PhotometricTerms, PhotometricError> {
    check_inputs(target, warped, weight)?;
    if !target.device().is_cpu() && !crate::cuda::runs_fused(target) {
        return Ok(photometric_terms_reference(target, warped, weight)?);
    }
    let out = target.contiguous()?.apply_op3(
        &warped.contiguous()?,
        &weight.contiguous()?,
        PhotometricLoss,
    )?;
    Ok(PhotometricTerms {
        l1: out.narrow(0, 0, 1)?.squeeze(0)?,
        dssim: out.narrow(0, 1, 1)?.squeeze(0)?,
    })
}

/// [`photometric_terms`] in plain candle ops: `mean(w·|x − y|)` and `mean(w·DSSIM(x, y))` with
/// DSSIM = clamp((1 − SSIM)/2, 0, 1) over 3×3 windows that count only in-image pixels.
/// Inputs are not checked beyond what the ops themselves check.
pub fn photometric_terms_reference(
    target: &Tensor,
    warped: &Tensor,
    weight: &Tensor,
) -> Result<PhotometricTerms> {
    let l1 = (target - warped)?
        .abs()?
        .broadcast_mul(weight)?
        .mean_all()?;
    let dssim = dssim_map_reference(target, warped)?
        .broadcast_mul(weight)?
        .mean_all()?;
    Ok(PhotometricTerms { l1, dssim })
}

/// Per-pixel DSSIM = clamp((1 − SSIM)/2, 0, 1) of two [B, C, H, W] images, in candle ops.
fn dssim_map_reference(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    // 1/count of each pixel's in-image 3×3 window (TensorFlow's 'SAME' average pooling).
    let count = |n: usize, i: usize| ((i + 1).min(n - 1) - i.saturating_sub(1) + 1) as f64;
    let inv: Vec<f64> = (0..h * w)
        .map(|p| 1.0 / (count(h, p / w) * count(w, p % w)))
        .collect();
    let inv = Tensor::from_vec(inv, (1, 1, h, w), x.device())?.to_dtype(x.dtype())?;
    let mean = |t: &Tensor| -> Result<Tensor> {
        let tp = t.pad_with_zeros(3, 1, 1)?;
        let row = ((tp.narrow(3, 0, w)? + tp.narrow(3, 1, w)?)? + tp.narrow(3, 2, w)?)?;
        let rp = row.pad_with_zeros(2, 1, 1)?;
        let sum = ((rp.narrow(2, 0, h)? + rp.narrow(2, 1, h)?)? + rp.narrow(2, 2, h)?)?;
        sum.broadcast_mul(&inv)
    };
    let (mu_x, mu_y) = (mean(x)?, mean(y)?);
    let (mu_x2, mu_y2) = (mu_x.sqr()?, mu_y.sqr()?);
    let mu_xy = (&mu_x * &mu_y)?;
    let sigma_x = (mean(&x.sqr()?)? - &mu_x2)?;
    let sigma_y = (mean(&y.sqr()?)? - &mu_y2)?;
    let sigma_xy = (mean(&(x * y)?)? - &mu_xy)?;
    let num = (mu_xy.affine(2.0, SSIM_C1)? * sigma_xy.affine(2.0, SSIM_C2)?)?;
    let den =
        ((mu_x2 + mu_y2)?.affine(1.0, SSIM_C1)? * (sigma_x + sigma_y)?.affine(1.0, SSIM_C2)?)?;
    (num / den)?.affine(-0.5, 0.5)?.clamp(0.0, 1.0)
}

fn check_inputs(
    target: &Tensor,
    warped: &Tensor,
    weight: &Tensor,
) -> std::result::Result<(), PhotometricError> {
    let (dt, dw, dm) = (target.dtype(), warped.dtype(), weight.dtype());
    if dt != dw || dt != dm || !matches!(dt, DType::F32 | DType::F64) {
        return Err(PhotometricError::DType(format!(
            "target {dt:?}, warped {dw:?}, weight {dm:?}: all three must be f32 or all f64"
        )));
    }
    let (st, sw, sm) = (target.dims(), warped.dims(), weight.dims());
    if st.len() != 4 {
        return Err(PhotometricError::Shape(format!(
            "target must be [B, C, h, w], got {st:?}"
        )));
    }
    if sw != st {
        return Err(PhotometricError::Shape(format!(
            "target is {st:?} but warped is {sw:?}"
        )));
    }
    if sm != [st[0], 1, st[2], st[3]] {
        return Err(PhotometricError::Shape(format!(
            "weight is {sm:?}, expected [B, 1, h, w] = [{}, 1, {}, {}]",
            st[0], st[2], st[3]
        )));
    }
    if st.contains(&0) {
        return Err(PhotometricError::Shape(format!(
            "empty images {st:?}: the mean is undefined"
        )));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The kernel.

/// Plane geometry shared by every (b, c): size and 1/count of each pixel's in-image window.
struct Plane {
    h: usize,
    w: usize,
    inv_count: Vec<f64>,
}

impl Plane {
    fn new(h: usize, w: usize) -> Self {
        let count = |n: usize, i: usize| (i + 1).min(n - 1) - i.saturating_sub(1) + 1;
        let inv_count = (0..h * w)
            .map(|p| 1.0 / (count(h, p / w) * count(w, p % w)) as f64)
            .collect();
        Plane { h, w, inv_count }
    }

    fn len(&self) -> usize {
        self.h * self.w
    }

    /// 3×3 box sum with zeros outside the image; the box is symmetric, so this is also its
    /// own transpose (which the backward relies on).
    #[inline(always)]
    fn box_sum(&self, src: &[f64], tmp: &mut [f64], out: &mut [f64]) {
        let w = self.w;
        for (r, t) in src.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
            for j in 0..w {
                let left = if j > 0 { r[j - 1] } else { 0.0 };
                let right = if j + 1 < w { r[j + 1] } else { 0.0 };
                t[j] = left + r[j] + right;
            }
        }
        for i in 0..self.h {
            let o = &mut out[i * w..(i + 1) * w];
            o.copy_from_slice(&tmp[i * w..(i + 1) * w]);
            if i > 0 {
                for (o, u) in o.iter_mut().zip(&tmp[(i - 1) * w..i * w]) {
                    *o += u;
                }
            }
            if i + 1 < self.h {
                for (o, d) in o.iter_mut().zip(&tmp[(i + 1) * w..(i + 2) * w]) {
                    *o += d;
                }
            }
        }
    }

    /// The normalised 3×3 window mean M.
    #[inline(always)]
    fn mean(&self, src: &[f64], tmp: &mut [f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.len()];
        self.box_sum(src, tmp, &mut out);
        for (o, k) in out.iter_mut().zip(&self.inv_count) {
            *o *= k;
        }
        out
    }
}

/// One channel plane's inputs (in f64) and SSIM window statistics.
struct PlaneStats {
    x: Vec<f64>,
    y: Vec<f64>,
    mx: Vec<f64>,
    my: Vec<f64>,
    mxx: Vec<f64>,
    myy: Vec<f64>,
    mxy: Vec<f64>,
}

impl PlaneStats {
    #[inline(always)]
    fn new<T: Real>(geo: &Plane, x: &[T], y: &[T]) -> Self {
        let x: Vec<f64> = x.iter().map(|&v| Real::to_f64(v)).collect();
        let y: Vec<f64> = y.iter().map(|&v| Real::to_f64(v)).collect();
        let mut tmp = vec![0.0; geo.len()];
        let mut field: Vec<f64> = x.iter().map(|a| a * a).collect();
        let mxx = geo.mean(&field, &mut tmp);
        field.iter_mut().zip(&y).for_each(|(f, b)| *f = b * b);
        let myy = geo.mean(&field, &mut tmp);
        field
            .iter_mut()
            .zip(x.iter().zip(&y))
            .for_each(|(f, (a, b))| *f = a * b);
        let mxy = geo.mean(&field, &mut tmp);
        let mx = geo.mean(&x, &mut tmp);
        let my = geo.mean(&y, &mut tmp);
        PlaneStats {
            x,
            y,
            mx,
            my,
            mxx,
            myy,
            mxy,
        }
    }

    /// SSIM = A·B/(C·D) at pixel p, with its four factors.
    #[inline(always)]
    fn ssim(&self, p: usize) -> Ssim {
        let (mx, my) = (self.mx[p], self.my[p]);
        let sxx = self.mxx[p] - mx * mx;
        let syy = self.myy[p] - my * my;
        let sxy = self.mxy[p] - mx * my;
        let a = 2.0 * (mx * my) + SSIM_C1;
        let b = 2.0 * sxy + SSIM_C2;
        let c = mx * mx + my * my + SSIM_C1;
        let d = sxx + syy + SSIM_C2;
        Ssim {
            a,
            b,
            c,
            d,
            s: (a * b) / (c * d),
        }
    }
}

/// The factors of one pixel's SSIM.
struct Ssim {
    a: f64,
    b: f64,
    c: f64,
    d: f64,
    s: f64,
}

impl Ssim {
    /// (1 − S)/2 before the clamp.
    #[inline(always)]
    fn raw_dssim(&self) -> f64 {
        self.s * -0.5 + 0.5
    }
}

/// d clamp(r, 0, 1)/dr as candle's `clamp` (= maximum then minimum) backpropagates it: 1 inside,
/// ½ exactly on a bound (the tie rule of candle's maximum/minimum), 0 outside.
#[inline(always)]
fn clamp_slope(r: f64) -> f64 {
    if r > 0.0 && r < 1.0 {
        1.0
    } else if r == 0.0 || r == 1.0 {
        0.5
    } else {
        0.0
    }
}

/// d|x − y|/d(x − y) as candle's `abs` backpropagates it: +1 at 0.
#[inline(always)]
fn abs_slope(d: f64) -> f64 {
    if d >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

/// The inputs of the kernel: contiguous slices plus their [B, C, h, w] size.
struct Inputs<'a, T> {
    x: &'a [T],
    y: &'a [T],
    wt: &'a [T],
    dims: [usize; 4],
}

impl<T: Real> Inputs<'_, T> {
    fn nel(&self) -> f64 {
        self.dims.iter().product::<usize>() as f64
    }

    /// Plane k = b·C + c: its target, warped and (shared over c) weight slices.
    fn plane(&self, k: usize) -> (&[T], &[T], &[T]) {
        let [_, c, h, w] = self.dims;
        let n = h * w;
        let bi = k / c;
        (
            &self.x[k * n..(k + 1) * n],
            &self.y[k * n..(k + 1) * n],
            &self.wt[bi * n..(bi + 1) * n],
        )
    }
}

/// Plane `k`'s `(Σ w|x − y|, Σ w·DSSIM)` of [`forward`].
#[inline(always)]
fn fwd_plane<T: Real>(inp: &Inputs<'_, T>, geo: &Plane, k: usize) -> (f64, f64) {
    let (x, y, wt) = inp.plane(k);
    let st = PlaneStats::new(geo, x, y);
    let (mut l1, mut ds) = (0.0, 0.0);
    for (p, wv) in wt.iter().enumerate() {
        let wv = Real::to_f64(*wv);
        l1 += wv * (st.x[p] - st.y[p]).abs();
        ds += wv * st.ssim(p).raw_dssim().clamp(0.0, 1.0);
    }
    (l1, ds)
}

by_width!(fwd_plane_at, fwd_plane, <T: Real>, (inp: &Inputs<'_, T>, geo: &Plane, k: usize) -> (f64, f64));

/// Forward: `[Σ w|x − y| / Nel, Σ w·DSSIM / Nel]`.
fn forward<T: Real>(inp: &Inputs<'_, T>) -> Vec<T> {
    let [b, c, h, w] = inp.dims;
    let geo = Plane::new(h, w);
    let width = Width::detect();
    // Per-plane sums are collected and added in order, so the result does not depend on the
    // thread count.
    let sums: Vec<(f64, f64)> = (0..b * c)
        .into_par_iter()
        .map(|k| fwd_plane_at(width, inp, &geo, k))
        .collect();
    let (l1, ds) = sums
        .iter()
        .fold((0.0, 0.0), |(a, b), (l, d)| (a + l, b + d));
    let nel = inp.nel();
    vec![
        <T as Real>::from_f64(l1 / nel),
        <T as Real>::from_f64(ds / nel),
    ]
}

/// Plane `k` of [`backward`]: its gradient into `gy`, and its share of the weight gradient
/// (empty unless `with_weight`). `(grad_l1, grad_dssim, nel)` as there.
#[inline(always)]
fn bwd_plane<T: Real>(
    inp: &Inputs<'_, T>,
    geo: &Plane,
    (grad_l1, grad_dssim, nel): (f64, f64, f64),
    with_weight: bool,
    k: usize,
    gy: &mut [T],
) -> Vec<f64> {
    let n = geo.len();
    let (x, y, wt) = inp.plane(k);
    let st = PlaneStats::new(geo, x, y);
    let mut g_mu = vec![0.0; n];
    let mut g_yy = vec![0.0; n];
    let mut g_xy = vec![0.0; n];
    let mut share = if with_weight {
        vec![0.0; n]
    } else {
        Vec::new()
    };
    for p in 0..n {
        let wv = Real::to_f64(wt[p]);
        let q = st.ssim(p);
        let r = q.raw_dssim();
        if with_weight {
            share[p] = (grad_l1 * (st.x[p] - st.y[p]).abs() + grad_dssim * r.clamp(0.0, 1.0)) / nel;
        }
        let g = -0.5 * grad_dssim * wv / nel * clamp_slope(r);
        if g == 0.0 {
            continue;
        }
        let (mx, my) = (st.mx[p], st.my[p]);
        let cd = q.c * q.d;
        let ds_dmu =
            2.0 * mx * q.b / cd - 2.0 * my * q.s / q.c - 2.0 * mx * q.a / cd + 2.0 * my * q.s / q.d;
        let k = geo.inv_count[p];
        g_mu[p] = g * ds_dmu * k;
        g_yy[p] = g * (-q.s / q.d) * k;
        g_xy[p] = g * (2.0 * q.a / cd) * k;
    }
    let mut tmp = vec![0.0; n];
    let mut t_mu = vec![0.0; n];
    let mut t_yy = vec![0.0; n];
    let mut t_xy = vec![0.0; n];
    geo.box_sum(&g_mu, &mut tmp, &mut t_mu);
    geo.box_sum(&g_yy, &mut tmp, &mut t_yy);
    geo.box_sum(&g_xy, &mut tmp, &mut t_xy);
    for p in 0..n {
        let (xv, yv) = (st.x[p], st.y[p]);
        let l1 = -grad_l1 * Real::to_f64(wt[p]) * abs_slope(xv - yv) / nel;
        gy[p] = <T as Real>::from_f64(t_mu[p] + 2.0 * yv * t_yy[p] + xv * t_xy[p] + l1);
    }
    share
}

by_width!(bwd_plane_at, bwd_plane, <T: Real>, (inp: &Inputs<'_, T>, geo: &Plane, g: (f64, f64, f64), with_weight: bool, k: usize, gy: &mut [T]) -> Vec<f64>);

/// Backward: the gradient of `grad_l1·l1 + grad_dssim·dssim` w.r.t. warped (B·C·h·w values),
/// followed, when `with_weight`, by the gradient w.r.t. weight (B·h·w values).
///
/// Per plane, with g = ∂L/∂S, the SSIM chain rule goes through the five window means; M's
/// transpose is Mᵀ(G) = box_sum(G/count), and ∂M(y²)/∂y = 2y, ∂M(xy)/∂y = x.
fn backward<T: Real>(
    inp: &Inputs<'_, T>,
    grad_l1: f64,
    grad_dssim: f64,
    with_weight: bool,
) -> Vec<T> {
    let [b, c, h, w] = inp.dims;
    let n = h * w;
    let geo = Plane::new(h, w);
    let nel = inp.nel();
    let width = Width::detect();
    let mut out = vec![<T as Real>::from_f64(0.0); b * c * n + if with_weight { b * n } else { 0 }];
    let (gy_out, gw_out) = out.split_at_mut(b * c * n);
    // Each plane also returns its share of the weight gradient; the shares of one batch item's
    // C channels are added afterwards, in channel order.
    let shares: Vec<Vec<f64>> = gy_out
        .par_chunks_mut(n)
        .enumerate()
        .map(|(k, gy)| {
            let g = (grad_l1, grad_dssim, nel);
            bwd_plane_at(width, inp, &geo, g, with_weight, k, gy)
        })
        .collect();
    if with_weight {
        for (bi, gw) in gw_out.chunks_exact_mut(n).enumerate() {
            for (p, o) in gw.iter_mut().enumerate() {
                let s: f64 = (0..c).map(|ci| shares[bi * c + ci][p]).sum();
                *o = <T as Real>::from_f64(s);
            }
        }
    }
    out
}

fn with_inputs<R>(
    s: [(&CpuStorage, &Layout); 3],
    f32_fn: impl FnOnce(Inputs<'_, f32>) -> R,
    f64_fn: impl FnOnce(Inputs<'_, f64>) -> R,
) -> Result<R> {
    let dims = dims4_of_layout(s[0].1, OP, "target")?;
    let [(s1, l1), (s2, l2), (s3, l3)] = s;
    Ok(match (s1, s2, s3) {
        (CpuStorage::F32(x), CpuStorage::F32(y), CpuStorage::F32(wt)) => f32_fn(Inputs {
            x: contiguous_part(x, l1, OP, "target")?,
            y: contiguous_part(y, l2, OP, "warped")?,
            wt: contiguous_part(wt, l3, OP, "weight")?,
            dims,
        }),
        (CpuStorage::F64(x), CpuStorage::F64(y), CpuStorage::F64(wt)) => f64_fn(Inputs {
            x: contiguous_part(x, l1, OP, "target")?,
            y: contiguous_part(y, l2, OP, "warped")?,
            wt: contiguous_part(wt, l3, OP, "weight")?,
            dims,
        }),
        _ => bail!("fused photometric loss: target, warped and weight must all be f32 or all f64"),
    })
}

/// Forward op: (target, warped, weight) → [l1, dssim].
struct PhotometricLoss;

impl CustomOp3 for PhotometricLoss {
    fn name(&self) -> &'static str {
        "fused-photometric-loss"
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
        let out = with_inputs(
            [(s1, l1), (s2, l2), (s3, l3)],
            |i| f32::into_storage(forward(&i)),
            |i| f64::into_storage(forward(&i)),
        )?;
        Ok((out, Shape::from(2)))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
        s3: &candle_core::CudaStorage,
        l3: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        crate::cuda::photometric::forward((s1, l1), (s2, l2), (s3, l3))
    }

    fn bwd(
        &self,
        target: &Tensor,
        warped: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // On CUDA the upstream gradient stays on the device (no host read per step).
        #[cfg(feature = "cuda")]
        if crate::cuda::runs_fused(target) {
            return crate::cuda::photometric::backward(target, warped, weight, grad_res);
        }
        let g: Vec<f64> = grad_res.to_dtype(DType::F64)?.to_vec1()?;
        let with_weight = weight.track_op();
        let op = PhotometricGrad {
            grad_l1: g[0],
            grad_dssim: g[1],
            with_weight,
        };
        let flat = target.apply_op3_no_bwd(warped, weight, &op)?;
        let n_y = warped.elem_count();
        let grad_warped = flat.narrow(0, 0, n_y)?.reshape(warped.shape())?;
        let grad_weight = if with_weight {
            Some(
                flat.narrow(0, n_y, weight.elem_count())?
                    .reshape(weight.shape())?,
            )
        } else {
            None
        };
        Ok((None, Some(grad_warped), grad_weight))
    }
}

/// Backward op: (target, warped, weight) → flat [∂L/∂warped, ∂L/∂weight].
struct PhotometricGrad {
    grad_l1: f64,
    grad_dssim: f64,
    with_weight: bool,
}

impl CustomOp3 for PhotometricGrad {
    fn name(&self) -> &'static str {
        "fused-photometric-loss-grad"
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
        let (gl, gd, ww) = (self.grad_l1, self.grad_dssim, self.with_weight);
        let out = with_inputs(
            [(s1, l1), (s2, l2), (s3, l3)],
            |i| f32::into_storage(backward(&i, gl, gd, ww)),
            |i| f64::into_storage(backward(&i, gl, gd, ww)),
        )?;
        let [b, c, h, w] = dims4_of_layout(l1, OP, "target")?;
        let len = b * c * h * w + if ww { b * h * w } else { 0 };
        Ok((out, Shape::from(len)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::Pcg32;
    use candle_core::{Device, Var};

    /// `mean(E·V·|x − y|)` by the reference (the shape of vo-train's `losses::photometric_l1`).
    fn photometric_l1(x: &Tensor, y: &Tensor, v: &Tensor, e: Option<&Tensor>) -> Result<Tensor> {
        let w = match e {
            Some(e) => (e * v)?,
            None => v.clone(),
        };
        Ok(photometric_terms_reference(x, y, &w)?.l1)
    }

    /// `mean(E·V·DSSIM(x, y))` by the reference (as vo-train's `losses::masked_dssim`).
    fn masked_dssim(x: &Tensor, y: &Tensor, v: &Tensor, e: Option<&Tensor>) -> Result<Tensor> {
        let w = match e {
            Some(e) => (e * v)?,
            None => v.clone(),
        };
        Ok(photometric_terms_reference(x, y, &w)?.dssim)
    }

    fn rand_t(rng: &mut Pcg32, dims: &[usize], lo: f64, hi: f64) -> Tensor {
        let n = dims.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.range(lo, hi)).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    fn val(t: &Tensor) -> f64 {
        t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    fn flat(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// Images in [−1, 1], a smooth-ish warped copy, a validity with holes and a mask in (0, 1).
    struct Case {
        target: Tensor,
        warped: Tensor,
        valid: Tensor,
        mask: Tensor,
    }

    fn case(seed: u64, dims: [usize; 4]) -> Case {
        let mut rng = Pcg32::new(seed, 0);
        let [b, _, h, w] = dims;
        let target = rand_t(&mut rng, &dims, -1.0, 1.0);
        let noise = rand_t(&mut rng, &dims, -0.4, 0.4);
        let warped = (&target * 0.7).unwrap().add(&noise).unwrap();
        let valid = rand_t(&mut rng, &[b, 1, h, w], 0.0, 1.0)
            .ge(0.2)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let mask = rand_t(&mut rng, &[b, 1, h, w], 0.05, 0.95);
        Case {
            target,
            warped,
            valid,
            mask,
        }
    }

    const SIZES: [[usize; 4]; 6] = [
        [2, 3, 5, 7],
        [1, 3, 1, 6],
        [2, 1, 4, 1],
        [1, 1, 1, 1],
        [1, 2, 2, 3],
        [2, 3, 6, 9],
    ];

    #[test]
    fn fused_forward_matches_reference_in_f64_and_f32() {
        for (i, dims) in SIZES.iter().enumerate() {
            let c = case(10 + i as u64, *dims);
            for dt in [DType::F64, DType::F32] {
                let (x, y, v, e) = (
                    c.target.to_dtype(dt).unwrap(),
                    c.warped.to_dtype(dt).unwrap(),
                    c.valid.to_dtype(dt).unwrap(),
                    c.mask.to_dtype(dt).unwrap(),
                );
                let wt = (&e * &v).unwrap();
                let got = photometric_terms(&x, &y, &wt).unwrap();
                assert_eq!(got.l1.dims(), &[] as &[usize]);
                assert_eq!(got.l1.dtype(), dt);
                let want_l1 = val(&photometric_l1(&x, &y, &v, Some(&e)).unwrap());
                let want_ds = val(&masked_dssim(&x, &y, &v, Some(&e)).unwrap());
                let tol = if dt == DType::F64 { 1e-13 } else { 2e-6 };
                let (gl, gd) = (val(&got.l1), val(&got.dssim));
                assert!(
                    (gl - want_l1).abs() < tol * (1.0 + want_l1.abs()),
                    "{dims:?} {dt:?} l1 {gl} vs {want_l1}"
                );
                assert!(
                    (gd - want_ds).abs() < tol * (1.0 + want_ds.abs()),
                    "{dims:?} {dt:?} dssim {gd} vs {want_ds}"
                );
                assert!(want_ds > 0.0, "{dims:?}: the case should not be trivial");
            }
        }
    }

    /// Gradients of `λ_ph·l1 + λ_d·dssim` w.r.t. (warped, mask) by the kernel and by the reference.
    fn both_grads(c: &Case, dt: DType) -> [(Vec<f64>, Vec<f64>); 2] {
        let warped = Var::from_tensor(&c.warped.to_dtype(dt).unwrap()).unwrap();
        let mask = Var::from_tensor(&c.mask.to_dtype(dt).unwrap()).unwrap();
        let (x, v) = (
            c.target.to_dtype(dt).unwrap(),
            c.valid.to_dtype(dt).unwrap(),
        );
        let (lp, ld) = (0.15, 0.85);
        let wt = (mask.as_tensor() * &v).unwrap();
        let t = photometric_terms(&x, &warped, &wt).unwrap();
        let fused = (t.l1.affine(lp, 0.0).unwrap() + t.dssim.affine(ld, 0.0).unwrap()).unwrap();
        let r1 = photometric_l1(&x, &warped, &v, Some(&mask)).unwrap();
        let r2 = masked_dssim(&x, &warped, &v, Some(&mask)).unwrap();
        let reference = (r1.affine(lp, 0.0).unwrap() + r2.affine(ld, 0.0).unwrap()).unwrap();
        [fused, reference].map(|l| {
            let g = l.backward().unwrap();
            (flat(g.get(&warped).unwrap()), flat(g.get(&mask).unwrap()))
        })
    }

    fn assert_close(got: &[f64], want: &[f64], tol: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{what}: zero reference gradient");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * scale,
                "{what}[{i}]: fused {g} vs reference {w} (scale {scale})"
            );
        }
    }

    #[test]
    fn fused_gradients_match_reference_autograd() {
        for (i, dims) in SIZES.iter().enumerate() {
            let c = case(20 + i as u64, *dims);
            let [(fy, fw), (ry, rw)] = both_grads(&c, DType::F64);
            assert_close(&fy, &ry, 1e-12, &format!("{dims:?} f64 d/dwarped"));
            assert_close(&fw, &rw, 1e-12, &format!("{dims:?} f64 d/dmask"));
            let [(fy, fw), (ry, rw)] = both_grads(&c, DType::F32);
            assert_close(&fy, &ry, 1e-4, &format!("{dims:?} f32 d/dwarped"));
            assert_close(&fw, &rw, 1e-4, &format!("{dims:?} f32 d/dmask"));
        }
    }

    #[test]
    fn fused_gradients_match_finite_differences() {
        let dims = [2, 2, 4, 5];
        let c = case(30, dims);
        let (lp, ld) = (0.3, 0.7);
        let loss = |y: &Tensor, wt: &Tensor| -> Tensor {
            let t = photometric_terms(&c.target, y, wt).unwrap();
            (t.l1.affine(lp, 0.0).unwrap() + t.dssim.affine(ld, 0.0).unwrap()).unwrap()
        };
        let weight = (&c.mask * &c.valid).unwrap();
        let yv = Var::from_tensor(&c.warped).unwrap();
        let wv = Var::from_tensor(&weight).unwrap();
        let grads = loss(&yv, &wv).backward().unwrap();
        let h = 1e-6;
        for (var, is_y) in [(&yv, true), (&wv, false)] {
            let g = flat(grads.get(var).unwrap());
            let base = flat(var.as_tensor());
            let shape = var.shape().clone();
            for idx in 0..base.len() {
                let eval = |delta: f64| {
                    let mut p = base.clone();
                    p[idx] += delta;
                    let t = Tensor::from_vec(p, &shape, &Device::Cpu).unwrap();
                    let l = if is_y {
                        loss(&t, &weight)
                    } else {
                        loss(&c.warped, &t)
                    };
                    val(&l)
                };
                let fd = (eval(h) - eval(-h)) / (2.0 * h);
                assert!(
                    (fd - g[idx]).abs() < 1e-8 * (1.0 + fd.abs()),
                    "{} element {idx}: analytic {} vs numeric {fd}",
                    if is_y { "warped" } else { "weight" },
                    g[idx]
                );
            }
        }
    }

    #[test]
    fn fused_clamp_branch_matches_reference_on_identical_pixels() {
        let dims = [1, 2, 5, 8];
        let mut c = case(40, dims);
        // Fully identical: SSIM is exactly 1, (1 − S)/2 exactly 0 everywhere.
        c.warped = c.target.clone();
        let wt = (&c.mask * &c.valid).unwrap();
        let t = photometric_terms(&c.target, &c.warped, &wt).unwrap();
        assert_eq!(val(&t.l1), 0.0);
        assert_eq!(val(&t.dssim), 0.0);
        let [(fy, fw), (ry, rw)] = both_grads(&c, DType::F64);
        // Only the L1 subgradient (candle's abs slope is +1 at 0) is left on warped.
        assert_close(&fy, &ry, 1e-12, "identical d/dwarped");
        let l1_only = -0.15 / (2 * 5 * 8) as f64;
        let wt = flat(&wt);
        for (i, g) in fy.iter().enumerate() {
            let want = l1_only * wt[(i / 80) * 40 + i % 40];
            assert!(
                (g - want).abs() < 1e-15,
                "identical d/dwarped[{i}]: {g} vs {want}"
            );
        }
        // Both terms are 0 at every pixel, so is their derivative w.r.t. the weight.
        assert!(fw.iter().chain(&rw).all(|g| *g == 0.0), "{fw:?} {rw:?}");
        // Identical in the left half only: clamped and unclamped pixels side by side.
        let left = c.target.narrow(3, 0, 4).unwrap();
        let right = case(41, [1, 2, 5, 4]).warped;
        c.warped = Tensor::cat(&[left, right], 3).unwrap();
        // Windows centred in columns 0..3 see only identical pixels: clamped at exactly 0.
        let s = dssim_map_reference(&c.target, &c.warped).unwrap();
        assert!(flat(&s.narrow(3, 0, 3).unwrap()).iter().all(|v| *v == 0.0));
        assert!(flat(&s.narrow(3, 4, 4).unwrap()).iter().all(|v| *v > 0.0));
        let [(fy, fw), (ry, rw)] = both_grads(&c, DType::F64);
        assert_close(&fy, &ry, 1e-12, "half d/dwarped");
        assert_close(&fw, &rw, 1e-12, "half d/dmask");
    }

    #[test]
    fn fused_untracked_weight_gets_no_gradient() {
        let c = case(50, [1, 3, 4, 6]);
        let y = Var::from_tensor(&c.warped).unwrap();
        let t = photometric_terms(&c.target, &y, &c.valid).unwrap();
        let g = (t.l1 + t.dssim).unwrap().backward().unwrap();
        assert!(g.get(&c.valid).is_none());
        assert!(g.get(&c.target).is_none());
        let gy = flat(g.get(&y).unwrap());
        assert!(gy.iter().any(|v| *v != 0.0));
        // Non-contiguous inputs are made contiguous first.
        let xt = c.target.transpose(2, 3).unwrap();
        let yt = c.warped.transpose(2, 3).unwrap();
        let vt = c.valid.transpose(2, 3).unwrap();
        let got = photometric_terms(&xt, &yt, &vt).unwrap();
        let want = masked_dssim(&xt, &yt, &vt, None).unwrap();
        assert!((val(&got.dssim) - val(&want)).abs() < 1e-13);
    }

    #[test]
    fn fused_rejects_bad_inputs_with_clear_messages() {
        let dev = Device::Cpu;
        let img = Tensor::zeros((2, 3, 4, 5), DType::F64, &dev).unwrap();
        let wt = Tensor::ones((2, 1, 4, 5), DType::F64, &dev).unwrap();
        let err = |x: &Tensor, y: &Tensor, w: &Tensor| {
            photometric_terms(x, y, w).unwrap_err().to_string()
        };
        let other = Tensor::zeros((2, 3, 4, 6), DType::F64, &dev).unwrap();
        let e = err(&img, &other, &wt);
        assert!(
            e.contains("target is [2, 3, 4, 5] but warped is [2, 3, 4, 6]"),
            "{e}"
        );
        let e = err(&img, &img, &img);
        assert!(
            e.contains("weight is [2, 3, 4, 5], expected [B, 1, h, w] = [2, 1, 4, 5]"),
            "{e}"
        );
        let e = err(&img, &img, &wt.narrow(0, 0, 1).unwrap());
        assert!(e.contains("weight is [1, 1, 4, 5]"), "{e}");
        let flat3 = img.reshape((6, 4, 5)).unwrap();
        let e = err(&flat3, &flat3, &wt);
        assert!(
            e.contains("target must be [B, C, h, w], got [6, 4, 5]"),
            "{e}"
        );
        let f32img = img.to_dtype(DType::F32).unwrap();
        let e = err(&img, &f32img, &wt);
        assert!(
            e.contains(
                "dtypes target F64, warped F32, weight F64: all three must be f32 or all f64"
            ),
            "{e}"
        );
        let h = img.to_dtype(DType::F16).unwrap();
        let wh = wt.to_dtype(DType::F16).unwrap();
        let e = err(&h, &h, &wh);
        assert!(e.contains("target F16, warped F16, weight F16"), "{e}");
        let empty = Tensor::zeros((2, 3, 0, 5), DType::F64, &dev).unwrap();
        let we = Tensor::zeros((2, 1, 0, 5), DType::F64, &dev).unwrap();
        let e = err(&empty, &empty, &we);
        assert!(e.contains("empty images [2, 3, 0, 5]"), "{e}");
    }

    /// Forward + backward of the reference composite vs the kernel at the training size.
    /// Run: `cargo test --release -p vo-kernels fused_timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn fused_timing_against_reference() {
        let dims = [4, 3, 128, 416];
        let c = case(60, dims);
        let dt = DType::F32;
        let x = c.target.to_dtype(dt).unwrap();
        let y = Var::from_tensor(&c.warped.to_dtype(dt).unwrap()).unwrap();
        let e = Var::from_tensor(&c.mask.to_dtype(dt).unwrap()).unwrap();
        let v = c.valid.to_dtype(dt).unwrap();
        let time = |name: &str, f: &dyn Fn() -> Tensor| {
            let reps = 10;
            let (mut fwd, mut bwd) = (0.0, 0.0);
            for _ in 0..reps + 1 {
                let t0 = std::time::Instant::now();
                let l = f();
                let t1 = std::time::Instant::now();
                let g = l.backward().unwrap();
                let t2 = std::time::Instant::now();
                assert!(g.get(&y).is_some());
                fwd += (t1 - t0).as_secs_f64();
                bwd += (t2 - t1).as_secs_f64();
            }
            let k = 1e3 / (reps + 1) as f64;
            println!(
                "{name}: forward {:.1} ms, backward {:.1} ms",
                fwd * k,
                bwd * k
            );
        };
        time("reference", &|| {
            let a = photometric_l1(&x, &y, &v, Some(&e)).unwrap();
            let b = masked_dssim(&x, &y, &v, Some(&e)).unwrap();
            (a.affine(0.15, 0.0).unwrap() + b.affine(0.85, 0.0).unwrap()).unwrap()
        });
        time("fused", &|| {
            let wt = (e.as_tensor() * &v).unwrap();
            let t = photometric_terms(&x, &y, &wt).unwrap();
            (t.l1.affine(0.15, 0.0).unwrap() + t.dssim.affine(0.85, 0.0).unwrap()).unwrap()
        });
    }

    /// The per-plane bodies compiled for every vector width give the baseline's bits, forward
    /// and backward, with and without the weight's gradient.
    #[test]
    fn every_vector_width_gives_the_baselines_bits() {
        let mut rng = Pcg32::new(77, 1);
        let dims = [2, 3, 32, 104];
        let n: usize = dims.iter().product();
        let x: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let y: Vec<f32> = x.iter().map(|v| v + rng.range(-0.3, 0.3) as f32).collect();
        let wt: Vec<f32> = (0..dims[0] * dims[2] * dims[3])
            .map(|_| rng.range(0.0, 1.0) as f32)
            .collect();
        let inp = Inputs {
            x: &x,
            y: &y,
            wt: &wt,
            dims,
        };
        let geo = Plane::new(dims[2], dims[3]);
        let planes = dims[0] * dims[1];
        let run = |w: crate::width::Width, with_weight: bool| {
            let mut fwd = Vec::new();
            let mut bwd = Vec::new();
            for k in 0..planes {
                let (l1, ds) = fwd_plane_at(w, &inp, &geo, k);
                fwd.extend([l1.to_bits(), ds.to_bits()]);
                let mut gy = vec![0.0f32; geo.len()];
                let share = bwd_plane_at(
                    w,
                    &inp,
                    &geo,
                    (0.15, 0.85, n as f64),
                    with_weight,
                    k,
                    &mut gy,
                );
                bwd.extend(gy.iter().map(|v| v.to_bits() as u64));
                bwd.extend(share.iter().map(|v| v.to_bits()));
            }
            (fwd, bwd)
        };
        for with_weight in [false, true] {
            let base = run(crate::width::Width::Base, with_weight);
            for w in crate::width::available() {
                assert!(
                    run(w, with_weight) == base,
                    "{w:?} differs (with_weight {with_weight})"
                );
            }
        }
    }
}
