//! CUDA paths of the fused projection (eq. (5) of docs/protocols.md) and of `Validity`.
//!
//! On the CPU, `K_tgt⁻¹` is read to the host once per call; here it stays on the device: the op
//! takes `pk = [proj | K⁻¹]` (`[B, 21]`, the 12 values of `proj` then the 9 of `K⁻¹`, detached),
//! so one device tensor carries both and `cat`'s backward hands `proj` its part of the gradient
//! (the `K⁻¹` part is zero, as `k_inv` is a constant on the CPU path too). The `proj` gradient is
//! a sum over every pixel: each block adds its pixels' shares in a fixed tree, and a second
//! kernel adds the blocks' partial sums in block order, so it is the same on every run.

use super::{grid_1d, launch_err, view, KernelModule, BLOCK};
use crate::project::{MIN_PROJECTED_DEPTH, VALID_TOLERANCE_PX};
use candle_core::cuda::cudarc::driver::{LaunchConfig, PushKernelArg};
use candle_core::{
    bail, CpuStorage, CudaStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor,
};

/// The module's CUDA C source (`MIN_DEPTH`, `TOL` and `BLOCK` are prepended).
const SRC: &str = r#"
typedef long long i64;

// Pixel (u, v) of batch item b at depth d: ray = K^-1 (u, v, 1), X = d ray, cam = P[:, :3] X + P[:, 3].
__device__ void point(const float* pk, double u, double v, double d, double r[3], double x[3],
                      double cam[3]) {
    double p[12], k[9];
    for (int i = 0; i < 12; ++i) p[i] = (double)pk[i];
    for (int i = 0; i < 9; ++i) k[i] = (double)pk[12 + i];
    r[0] = k[0] * u + k[1] * v + k[2];
    r[1] = k[3] * u + k[4] * v + k[5];
    r[2] = k[6] * u + k[7] * v + k[8];
    for (int i = 0; i < 3; ++i) x[i] = d * r[i];
    for (int i = 0; i < 3; ++i)
        cam[i] = p[4 * i] * x[0] + p[4 * i + 1] * x[1] + p[4 * i + 2] * x[2] + p[4 * i + 3];
}

// depth [B,1,H,W], pk [B,21] -> coords [B,H,W,2].
extern "C" __global__ void vo_project_fwd(const float* depth, const float* pk, float* out,
                                          int b, int h, int w) {
    i64 k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    i64 n = (i64)h * w;
    if (k >= (i64)b * n) return;
    i64 bi = k / n, pix = k % n;
    double r[3], x[3], cam[3];
    point(pk + 21 * bi, (double)(pix % w), (double)(pix / w), (double)depth[k], r, x, cam);
    double z = fmax(cam[2], MIN_DEPTH);
    out[2 * k] = (float)(cam[0] / z);
    out[2 * k + 1] = (float)(cam[1] / z);
}

// Gradients: depth part written per pixel into gd; each block's sum of the 12 proj shares into
// partial[(bi * nblk + blockIdx.x) * 12 + j]. Grid (nblk, B), BLOCK threads.
extern "C" __global__ void vo_project_bwd(const float* depth, const float* pk, const float* grad,
                                          float* gd, double* partial, int h, int w) {
    __shared__ double sh[BLOCK];
    i64 n = (i64)h * w;
    i64 bi = blockIdx.y, pix = (i64)blockIdx.x * BLOCK + threadIdx.x;
    double gp[12];
    for (int j = 0; j < 12; ++j) gp[j] = 0.0;
    if (pix < n) {
        i64 k = bi * n + pix;
        double r[3], x[3], cam[3];
        const float* pkb = pk + 21 * bi;
        point(pkb, (double)(pix % w), (double)(pix / w), (double)depth[k], r, x, cam);
        bool clamped = cam[2] < MIN_DEPTH;
        double z = clamped ? MIN_DEPTH : cam[2];
        double gx = (double)grad[2 * k], gy = (double)grad[2 * k + 1];
        double gc[3] = {gx / z, gy / z, clamped ? 0.0 : -(gx * cam[0] + gy * cam[1]) / (z * z)};
        double gxv[3] = {0.0, 0.0, 0.0};
        for (int i = 0; i < 3; ++i) {
            for (int j = 0; j < 3; ++j) {
                gp[4 * i + j] += gc[i] * x[j];
                gxv[j] += (double)pkb[4 * i + j] * gc[i];
            }
            gp[4 * i + 3] += gc[i];
        }
        gd[k] = (float)(gxv[0] * r[0] + gxv[1] * r[1] + gxv[2] * r[2]);
    }
    for (int j = 0; j < 12; ++j) {
        sh[threadIdx.x] = gp[j];
        __syncthreads();
        for (int s = BLOCK / 2; s > 0; s >>= 1) {
            if (threadIdx.x < s) sh[threadIdx.x] += sh[threadIdx.x + s];
            __syncthreads();
        }
        if (threadIdx.x == 0) partial[(bi * gridDim.x + blockIdx.x) * 12 + j] = sh[0];
        __syncthreads();
    }
}

// One thread per (b, j of 21): the proj gradient (block partials added in order), 0 for K^-1.
extern "C" __global__ void vo_project_bwd_sum(const double* partial, float* gpk, int b, int nblk) {
    int t = blockIdx.x * blockDim.x + threadIdx.x;
    if (t >= b * 21) return;
    int bi = t / 21, j = t % 21;
    double s = 0.0;
    if (j < 12) {
        for (int k = 0; k < nblk; ++k) s += partial[((i64)bi * nblk + k) * 12 + j];
    }
    gpk[t] = (float)s;
}

// coords [B,Ho,Wo,2] -> [B,1,Ho,Wo]: 1 inside [0, W-1] x [0, H-1] within TOL, else 0.
extern "C" __global__ void vo_validity(const float* coords, float* out, unsigned long long n,
                                       double xmax, double ymax) {
    unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= n) return;
    double x = (double)coords[2 * i], y = (double)coords[2 * i + 1];
    out[i] = (x >= -TOL && x <= xmax && y >= -TOL && y <= ymax) ? 1.0f : 0.0f;
}
"#;

/// The projection and validity kernels (constants from the CPU module, so both paths agree).
pub(crate) static MODULE: KernelModule = KernelModule::with_prelude("vo_project", SRC, prelude);

/// The `#define`s the source needs, from the Rust constants.
fn prelude() -> String {
    format!(
        "#define MIN_DEPTH {MIN_PROJECTED_DEPTH:e}\n#define TOL {VALID_TOLERANCE_PX:e}\n\
         #define BLOCK {BLOCK}\n"
    )
}

/// The op name in kernel errors.
const OP: &str = "project_pixels";

/// [`crate::project::project_pixels`] on a CUDA f32 device (inputs already checked).
pub(crate) fn project_pixels(depth: &Tensor, k_inv: &Tensor, proj: &Tensor) -> Result<Tensor> {
    let b = depth.dim(0)?;
    let pk = Tensor::cat(
        &[proj.reshape((b, 12))?, k_inv.detach().reshape((b, 9))?],
        1,
    )?;
    depth
        .contiguous()?
        .apply_op2(&pk.contiguous()?, ProjectCuda)
}

/// `(depth [B,1,H,W], pk [B,21])` → coords `[B,H,W,2]` (CUDA only).
struct ProjectCuda;

impl CustomOp2 for ProjectCuda {
    fn name(&self) -> &'static str {
        "project-pixels-cuda"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        bail!("{OP}: the CUDA op got CPU tensors (the CPU path is `Project`)")
    }

    fn cuda_fwd(
        &self,
        s1: &CudaStorage,
        l1: &Layout,
        s2: &CudaStorage,
        l2: &Layout,
    ) -> Result<(CudaStorage, Shape)> {
        let [b, _, h, w] = crate::common::dims4_of_layout(l1, OP, "depth")?;
        let dev = &s1.device;
        let (depth, pk) = (view(s1, l1, OP, "depth")?, view(s2, l2, OP, "proj")?);
        // SAFETY: every element is written by the kernel below.
        let mut out = unsafe { dev.alloc::<f32>(b * h * w * 2)? };
        let f = dev.get_or_load_custom_func("vo_project_fwd", MODULE.name, MODULE.ptx_for(dev)?)?;
        let (bb, hh, ww) = (b as i32, h as i32, w as i32);
        let mut a = f.builder();
        a.arg(&depth)
            .arg(&pk)
            .arg(&mut out)
            .arg(&bb)
            .arg(&hh)
            .arg(&ww);
        // SAFETY: thread k reads depth[k] and its batch item's 21 values, writes 2 coords.
        unsafe { a.launch(grid_1d(b * h * w)) }.map_err(launch_err)?;
        Ok((
            CudaStorage::wrap_cuda_slice(out, dev.clone()),
            Shape::from((b, h, w, 2)),
        ))
    }

    fn bwd(
        &self,
        depth: &Tensor,
        pk: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let flat = depth.apply_op3_no_bwd(pk, &grad.contiguous()?, &ProjectGradCuda)?;
        let nd = depth.elem_count();
        let gd = flat.narrow(0, 0, nd)?.reshape(depth.shape())?;
        let gpk = flat.narrow(0, nd, pk.elem_count())?.reshape(pk.shape())?;
        Ok((Some(gd), Some(gpk)))
    }
}

/// `(depth, pk, grad [B,H,W,2])` → flat `[∂L/∂depth (B·H·W) | ∂L/∂pk (B·21)]` (CUDA only).
struct ProjectGradCuda;

impl CustomOp3 for ProjectGradCuda {
    fn name(&self) -> &'static str {
        "project-pixels-grad-cuda"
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
        let [b, _, h, w] = crate::common::dims4_of_layout(l1, OP, "depth")?;
        let dev = &s1.device;
        let depth = view(s1, l1, OP, "depth")?;
        let pk = view(s2, l2, OP, "proj")?;
        let grad = view(s3, l3, OP, "coords gradient")?;
        let n = h * w;
        let nblk = n.div_ceil(BLOCK as usize).max(1);
        // SAFETY: every element is written by the kernels below.
        let mut out = unsafe { dev.alloc::<f32>(b * n + b * 21)? };
        let mut partial = unsafe { dev.alloc::<f64>(b * nblk * 12)? };
        let ptx = MODULE.ptx_for(dev)?;
        let (hh, ww, bb, nb) = (h as i32, w as i32, b as i32, nblk as i32);
        {
            let mut gd = out.slice_mut(0..b * n);
            let f = dev.get_or_load_custom_func("vo_project_bwd", MODULE.name, ptx)?;
            let cfg = LaunchConfig {
                grid_dim: (nblk as u32, b as u32, 1),
                block_dim: (BLOCK, 1, 1),
                shared_mem_bytes: 0,
            };
            let mut a = f.builder();
            a.arg(&depth)
                .arg(&pk)
                .arg(&grad)
                .arg(&mut gd)
                .arg(&mut partial);
            a.arg(&hh).arg(&ww);
            // SAFETY: each thread writes its pixel's depth gradient; block (x, y) writes its 12
            // partial sums; the grid covers B·nblk blocks exactly.
            unsafe { a.launch(cfg) }.map_err(launch_err)?;
        }
        {
            let mut gpk = out.slice_mut(b * n..);
            let f = dev.get_or_load_custom_func("vo_project_bwd_sum", MODULE.name, ptx)?;
            let mut a = f.builder();
            a.arg(&partial).arg(&mut gpk).arg(&bb).arg(&nb);
            // SAFETY: thread t < 21·B writes gpk[t] from its batch item's partials.
            unsafe { a.launch(grid_1d(b * 21)) }.map_err(launch_err)?;
        }
        let len = b * n + b * 21;
        Ok((
            CudaStorage::wrap_cuda_slice(out, dev.clone()),
            Shape::from(len),
        ))
    }
}

/// [`crate::project::sample_validity`]'s kernel: `coords [B,Ho,Wo,2]` → `[B,1,Ho,Wo]`.
pub(crate) fn validity(
    (height, width): (usize, usize),
    s: &CudaStorage,
    l: &Layout,
) -> Result<(CudaStorage, Shape)> {
    let d = crate::common::dims4_of_layout(l, "sample validity", "coords")?;
    let dev = &s.device;
    let coords = view(s, l, "sample validity", "coords")?;
    let n = d[0] * d[1] * d[2];
    // SAFETY: every element is written by the kernel below.
    let mut out = unsafe { dev.alloc::<f32>(n)? };
    let tol = VALID_TOLERANCE_PX;
    let (xmax, ymax) = (width as f64 - 1.0 + tol, height as f64 - 1.0 + tol);
    let n64 = n as u64;
    let f = dev.get_or_load_custom_func("vo_validity", MODULE.name, MODULE.ptx_for(dev)?)?;
    let mut a = f.builder();
    a.arg(&coords).arg(&mut out).arg(&n64).arg(&xmax).arg(&ymax);
    // SAFETY: thread i reads point i and writes out[i].
    unsafe { a.launch(grid_1d(n)) }.map_err(launch_err)?;
    Ok((
        CudaStorage::wrap_cuda_slice(out, dev.clone()),
        Shape::from((d[0], 1, d[1], d[2])),
    ))
}
