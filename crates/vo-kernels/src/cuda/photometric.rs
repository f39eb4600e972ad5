//! CUDA paths of the fused photometric loss (eqs. (8)–(9) of docs/protocols.md):
//! `PhotometricLoss` and its gradient. The same arithmetic as the CPU kernel, in f64: each pixel's
//! 3×3 window statistics are summed row by row in the CPU's order, the loss sums reduce per block
//! in a fixed tree and then over blocks in block order (deterministic). The backward keeps the
//! two upstream gradient scalars on the device (no host read per step, unlike the CPU path):
//! they travel appended to the weight, `wg = [weight (B·h·w) | ∂L/∂l1, ∂L/∂dssim]`.

use super::{grid_1d, launch_err, view, KernelModule, BLOCK};
use crate::photometric::{SSIM_C1, SSIM_C2};
use candle_core::cuda::cudarc::driver::{CudaSlice, PushKernelArg};
use candle_core::{bail, CpuStorage, CudaStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// The module's CUDA C source (`C1`, `C2`, `BLOCK` are prepended).
const SRC: &str = r#"
typedef long long i64;

struct Field {            // one of x, y, x², y², xy of a plane, read in f64
    const float* x; const float* y; int kind;
    __device__ double operator()(i64 q) const {
        double a = (double)x[q], b = (double)y[q];
        switch (kind) { case 0: return a; case 1: return b; case 2: return a * a;
                        case 3: return b * b; default: return a * b; }
    }
};
struct Buf {              // a plane of an f64 buffer
    const double* v;
    __device__ double operator()(i64 q) const { return v[q]; }
};

// 3x3 box sum at (i, j) with zeros outside, in the CPU's order: each row left + centre + right,
// then centre row + row above + row below.
template <class F> __device__ double box3(F f, int i, int j, int h, int w) {
    double o = 0.0;
    for (int t = 0; t < 3; ++t) {
        int r = t == 0 ? i : (t == 1 ? i - 1 : i + 1);
        if (r < 0 || r >= h) continue;
        i64 q = (i64)r * w + j;
        double left = j > 0 ? f(q - 1) : 0.0;
        double right = j + 1 < w ? f(q + 1) : 0.0;
        double s = left + f(q) + right;
        o = t == 0 ? s : o + s;
    }
    return o;
}

__device__ double inv_count(int i, int j, int h, int w) {
    int ch = (i + 1 < h - 1 ? i + 1 : h - 1) - (i > 0 ? i - 1 : 0) + 1;
    int cw = (j + 1 < w - 1 ? j + 1 : w - 1) - (j > 0 ? j - 1 : 0) + 1;
    return 1.0 / (double)(ch * cw);
}

struct Ssim { double x, y, mx, my, a, b, c, d, s; };

__device__ Ssim ssim_at(const float* xp, const float* yp, int i, int j, int h, int w) {
    double k = inv_count(i, j, h, w);
    Ssim q;
    i64 p = (i64)i * w + j;
    q.x = (double)xp[p]; q.y = (double)yp[p];
    double mxx = box3(Field{xp, yp, 2}, i, j, h, w) * k;
    double myy = box3(Field{xp, yp, 3}, i, j, h, w) * k;
    double mxy = box3(Field{xp, yp, 4}, i, j, h, w) * k;
    double mx = box3(Field{xp, yp, 0}, i, j, h, w) * k;
    double my = box3(Field{xp, yp, 1}, i, j, h, w) * k;
    double sxx = mxx - mx * mx, syy = myy - my * my, sxy = mxy - mx * my;
    q.mx = mx; q.my = my;
    q.a = 2.0 * (mx * my) + C1;
    q.b = 2.0 * sxy + C2;
    q.c = mx * mx + my * my + C1;
    q.d = sxx + syy + C2;
    q.s = (q.a * q.b) / (q.c * q.d);
    return q;
}

__device__ double clamp01(double r) { return r < 0.0 ? 0.0 : (r > 1.0 ? 1.0 : r); }

// Block-wide sum of v (BLOCK threads, fixed tree); the result is valid in thread 0.
__device__ double block_sum(double v, double* sh) {
    sh[threadIdx.x] = v;
    __syncthreads();
    for (int s = BLOCK / 2; s > 0; s >>= 1) {
        if (threadIdx.x < s) sh[threadIdx.x] += sh[threadIdx.x + s];
        __syncthreads();
    }
    double r = sh[0];
    __syncthreads();
    return r;
}

// x, y [B,C,h,w], wt [B,1,h,w] -> partial[2 * block] = (sum w|x-y|, sum w DSSIM) of its pixels.
extern "C" __global__ void vo_photo_fwd(const float* x, const float* y, const float* wt,
                                        double* partial, int b, int c, int h, int w) {
    __shared__ double sh[BLOCK];
    i64 n = (i64)h * w, k = (i64)blockIdx.x * BLOCK + threadIdx.x;
    double l1 = 0.0, ds = 0.0;
    if (k < (i64)b * c * n) {
        i64 plane = k / n, p = k % n, bi = plane / c;
        Ssim q = ssim_at(x + plane * n, y + plane * n, (int)(p / w), (int)(p % w), h, w);
        double wv = (double)wt[bi * n + p];
        l1 = wv * fabs(q.x - q.y);
        ds = wv * clamp01(q.s * -0.5 + 0.5);
    }
    double s1 = block_sum(l1, sh), s2 = block_sum(ds, sh);
    if (threadIdx.x == 0) { partial[2 * blockIdx.x] = s1; partial[2 * blockIdx.x + 1] = s2; }
}

// One block: the partials added in block order (strided per thread, then the fixed tree).
extern "C" __global__ void vo_photo_fwd_sum(const double* partial, int nblk, double nel,
                                            float* out) {
    __shared__ double sh[BLOCK];
    double l1 = 0.0, ds = 0.0;
    for (int k = threadIdx.x; k < nblk; k += BLOCK) { l1 += partial[2 * k]; ds += partial[2 * k + 1]; }
    double s1 = block_sum(l1, sh), s2 = block_sum(ds, sh);
    if (threadIdx.x == 0) { out[0] = (float)(s1 / nel); out[1] = (float)(s2 / nel); }
}

// Backward, pass 1 per (plane, pixel): g times dS/d(M x, M y², M xy) over count into gmu, gyy,
// gxy, and (with_weight) the pixel's weight-gradient share. gs = [dL/dl1, dL/ddssim].
extern "C" __global__ void vo_photo_bwd1(const float* x, const float* y, const float* wt,
                                         const float* gs, double* gmu, double* gyy, double* gxy,
                                         double* share, int b, int c, int h, int w,
                                         int with_weight, double nel) {
    i64 n = (i64)h * w, k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * c * n) return;
    i64 plane = k / n, p = k % n, bi = plane / c;
    int i = (int)(p / w), j = (int)(p % w);
    double gl = (double)gs[0], gd = (double)gs[1];
    double wv = (double)wt[bi * n + p];
    Ssim q = ssim_at(x + plane * n, y + plane * n, i, j, h, w);
    double r = q.s * -0.5 + 0.5;
    if (with_weight) share[k] = (gl * fabs(q.x - q.y) + gd * clamp01(r)) / nel;
    double slope = (r > 0.0 && r < 1.0) ? 1.0 : ((r == 0.0 || r == 1.0) ? 0.5 : 0.0);
    double g = -0.5 * gd * wv / nel * slope;
    if (g == 0.0) { gmu[k] = 0.0; gyy[k] = 0.0; gxy[k] = 0.0; return; }
    double cd = q.c * q.d;
    double ds_dmu = 2.0 * q.mx * q.b / cd - 2.0 * q.my * q.s / q.c - 2.0 * q.mx * q.a / cd
                    + 2.0 * q.my * q.s / q.d;
    double kc = inv_count(i, j, h, w);
    gmu[k] = g * ds_dmu * kc;
    gyy[k] = g * (-q.s / q.d) * kc;
    gxy[k] = g * (2.0 * q.a / cd) * kc;
}

// Pass 2 per (plane, pixel): the box sums (M's transpose) and the L1 term -> dL/dwarped.
extern "C" __global__ void vo_photo_bwd2(const float* x, const float* y, const float* wt,
                                         const float* gs, const double* gmu, const double* gyy,
                                         const double* gxy, float* out, int b, int c, int h,
                                         int w, double nel) {
    i64 n = (i64)h * w, k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * c * n) return;
    i64 plane = k / n, p = k % n, bi = plane / c;
    int i = (int)(p / w), j = (int)(p % w);
    double t_mu = box3(Buf{gmu + plane * n}, i, j, h, w);
    double t_yy = box3(Buf{gyy + plane * n}, i, j, h, w);
    double t_xy = box3(Buf{gxy + plane * n}, i, j, h, w);
    double xv = (double)x[k], yv = (double)y[k];
    double sl = (xv - yv) >= 0.0 ? 1.0 : -1.0;
    double l1 = -(double)gs[0] * (double)wt[bi * n + p] * sl / nel;
    out[k] = (float)(t_mu + 2.0 * yv * t_yy + xv * t_xy + l1);
}

// Pass 3 per (b, pixel): the weight gradient, the channels' shares added in channel order.
extern "C" __global__ void vo_photo_bwd3(const double* share, float* out, int b, int c, int h,
                                         int w) {
    i64 n = (i64)h * w, k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * n) return;
    i64 bi = k / n, p = k % n;
    double s = 0.0;
    for (int ci = 0; ci < c; ++ci) s += share[(bi * c + ci) * n + p];
    out[k] = (float)s;
}
"#;

/// The photometric kernels (SSIM constants from the CPU module, so both paths agree).
pub(crate) static MODULE: KernelModule = KernelModule::with_prelude("vo_photometric", SRC, prelude);

/// The `#define`s the source needs, from the Rust constants.
fn prelude() -> String {
    format!("#define C1 {SSIM_C1:e}\n#define C2 {SSIM_C2:e}\n#define BLOCK {BLOCK}\n")
}

/// The op name in kernel errors.
const OP: &str = "fused photometric loss";

/// The sizes as the kernels' `int` arguments and the element count as f64.
fn sizes(l: &Layout) -> Result<([i32; 4], usize, f64)> {
    let d = crate::common::dims4_of_layout(l, OP, "target")?;
    let nel = d.iter().product::<usize>();
    Ok((d.map(|v| v as i32), nel, nel as f64))
}

/// Forward: `(target, warped, weight)` → `[l1, dssim]`.
pub(crate) fn forward(
    (s1, l1): (&CudaStorage, &Layout),
    (s2, l2): (&CudaStorage, &Layout),
    (s3, l3): (&CudaStorage, &Layout),
) -> Result<(CudaStorage, Shape)> {
    let ([b, c, h, w], nel, nel_f) = sizes(l1)?;
    let dev = &s1.device;
    let x = view(s1, l1, OP, "target")?;
    let y = view(s2, l2, OP, "warped")?;
    let wt = view(s3, l3, OP, "weight")?;
    let nblk = nel.div_ceil(BLOCK as usize);
    // SAFETY: every element is written by the kernels below.
    let mut partial = unsafe { dev.alloc::<f64>(2 * nblk)? };
    let mut out = unsafe { dev.alloc::<f32>(2)? };
    let ptx = MODULE.ptx_for(dev)?;
    let f = dev.get_or_load_custom_func("vo_photo_fwd", MODULE.name, ptx)?;
    let mut a = f.builder();
    a.arg(&x)
        .arg(&y)
        .arg(&wt)
        .arg(&mut partial)
        .arg(&b)
        .arg(&c)
        .arg(&h)
        .arg(&w);
    // SAFETY: block k writes partial[2k], partial[2k+1]; threads read their 3×3 windows.
    unsafe { a.launch(grid_1d(nel)) }.map_err(launch_err)?;
    let f = dev.get_or_load_custom_func("vo_photo_fwd_sum", MODULE.name, ptx)?;
    let nb = nblk as i32;
    let mut a = f.builder();
    a.arg(&partial).arg(&nb).arg(&nel_f).arg(&mut out);
    // SAFETY: one block reads the nblk partials and writes out[0], out[1].
    unsafe { a.launch(grid_1d(BLOCK as usize)) }.map_err(launch_err)?;
    Ok((
        CudaStorage::wrap_cuda_slice(out, dev.clone()),
        Shape::from(2),
    ))
}

/// The CUDA backward of `PhotometricLoss`: `(None, ∂L/∂warped, ∂L/∂weight if it is tracked)`.
pub(crate) fn backward(
    target: &Tensor,
    warped: &Tensor,
    weight: &Tensor,
    grad_res: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let with_weight = weight.track_op();
    let wg = Tensor::cat(
        &[
            weight.detach().flatten_all()?,
            grad_res.detach().flatten_all()?,
        ],
        0,
    )?;
    let op = PhotometricGradCuda { with_weight };
    let flat = target.apply_op3_no_bwd(&warped.contiguous()?, &wg, &op)?;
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

/// `(target, warped, wg)` → flat `[∂L/∂warped, ∂L/∂weight]` (CUDA only).
struct PhotometricGradCuda {
    with_weight: bool,
}

impl CustomOp3 for PhotometricGradCuda {
    fn name(&self) -> &'static str {
        "fused-photometric-loss-grad-cuda"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        bail!("{OP}: the CUDA gradient op got CPU tensors")
    }

    fn cuda_fwd(
        &self,
        s1: &CudaStorage,
        l1: &Layout,
        s2: &CudaStorage,
        l2: &Layout,
        s3: &CudaStorage,
        l3: &Layout,
    ) -> Result<(CudaStorage, Shape)> {
        let ([b, c, h, w], nel, nel_f) = sizes(l1)?;
        let dev = &s1.device;
        let x = view(s1, l1, OP, "target")?;
        let y = view(s2, l2, OP, "warped")?;
        let wg = view(s3, l3, OP, "weight")?;
        let nw = (b * h * w) as usize;
        if wg.len() != nw + 2 {
            bail!(
                "{OP}: weight and gradient of {} values, expected {}",
                wg.len(),
                nw + 2
            );
        }
        let (wt, gs) = (wg.slice(0..nw), wg.slice(nw..));
        let ww = i32::from(self.with_weight);
        let buf = || -> Result<CudaSlice<f64>> { Ok(unsafe { dev.alloc::<f64>(nel)? }) };
        // SAFETY (all four): pass 1 writes every element of gmu/gyy/gxy, and of share when it is
        // read (with_weight).
        let (mut gmu, mut gyy, mut gxy) = (buf()?, buf()?, buf()?);
        let mut share = if self.with_weight {
            buf()?
        } else {
            unsafe { dev.alloc::<f64>(1)? }
        };
        let len = nel + if self.with_weight { nw } else { 0 };
        // SAFETY: passes 2 and 3 write every element.
        let mut out = unsafe { dev.alloc::<f32>(len)? };
        let ptx = MODULE.ptx_for(dev)?;
        let f = dev.get_or_load_custom_func("vo_photo_bwd1", MODULE.name, ptx)?;
        let mut a = f.builder();
        a.arg(&x).arg(&y).arg(&wt).arg(&gs);
        a.arg(&mut gmu).arg(&mut gyy).arg(&mut gxy).arg(&mut share);
        a.arg(&b).arg(&c).arg(&h).arg(&w).arg(&ww).arg(&nel_f);
        // SAFETY: thread k writes element k of the four buffers, reads its 3×3 windows.
        unsafe { a.launch(grid_1d(nel)) }.map_err(launch_err)?;
        {
            let mut gy = out.slice_mut(0..nel);
            let f = dev.get_or_load_custom_func("vo_photo_bwd2", MODULE.name, ptx)?;
            let mut a = f.builder();
            a.arg(&x)
                .arg(&y)
                .arg(&wt)
                .arg(&gs)
                .arg(&gmu)
                .arg(&gyy)
                .arg(&gxy)
                .arg(&mut gy);
            a.arg(&b).arg(&c).arg(&h).arg(&w).arg(&nel_f);
            // SAFETY: thread k writes gy[k] from the 3×3 windows of the pass-1 buffers.
            unsafe { a.launch(grid_1d(nel)) }.map_err(launch_err)?;
        }
        if self.with_weight {
            let mut gw = out.slice_mut(nel..);
            let f = dev.get_or_load_custom_func("vo_photo_bwd3", MODULE.name, ptx)?;
            let mut a = f.builder();
            a.arg(&share).arg(&mut gw).arg(&b).arg(&c).arg(&h).arg(&w);
            // SAFETY: thread k < B·h·w writes gw[k] from its C shares.
            unsafe { a.launch(grid_1d(nw)) }.map_err(launch_err)?;
        }
        Ok((
            CudaStorage::wrap_cuda_slice(out, dev.clone()),
            Shape::from(len),
        ))
    }
}
