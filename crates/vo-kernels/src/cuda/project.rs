//! CUDA paths of the fused projection (eq. (5) of docs/protocols.md) and of `Validity`.
//!
//! On the CPU, `K_tgt⁻¹` is read to the host once per call; here it stays on the device: the op
//! takes `pk = [proj | K⁻¹]` (`[B, 21]`, the 12 values of `proj` then the 9 of `K⁻¹`, detached),
//! so one device tensor carries both and `cat`'s backward hands `proj` its part of the gradient
//! (the `K⁻¹` part is zero, as `k_inv` is a constant on the CPU path too). The `proj` gradient is
//! a sum over every pixel: each block adds its pixels' shares in a fixed tree, and a second
//! kernel adds the blocks' partial sums in block order, so it is the same on every run.

use super::{grid_1d, launch_err, view, KernelModule, BLOCK};
use crate::project::VALID_TOLERANCE_PX;
use candle_core::cuda::cudarc::driver::{LaunchConfig, PushKernelArg};
use candle_core::{
    bail, CpuStorage, CudaStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor,
};

/// The module's CUDA C source (`MIN_DEPTH`, `TOL` and `BLOCK` are prepended).
const SRC: &str = include_str!("kernels/project.cu");

/// The projection and validity kernels (constants from the CPU module, so both paths agree).
pub(crate) static MODULE: KernelModule =
    KernelModule::with_prelude("vo_project", SRC, super::project_prelude);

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
