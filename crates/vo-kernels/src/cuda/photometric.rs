//! CUDA paths of the fused photometric loss (eqs. (8)–(9) of docs/protocols.md):
//! `PhotometricLoss` and its gradient. The same arithmetic as the CPU kernel, in f64: each pixel's
//! 3×3 window statistics are summed row by row in the CPU's order, the loss sums reduce per block
//! in a fixed tree and then over blocks in block order (deterministic). The backward keeps the
//! two upstream gradient scalars on the device (no host read per step, unlike the CPU path):
//! they travel appended to the weight, `wg = [weight (B·h·w) | ∂L/∂l1, ∂L/∂dssim]`.

use super::{grid_1d, launch_err, view, KernelModule, BLOCK};
use candle_core::cuda::cudarc::driver::{CudaSlice, PushKernelArg};
use candle_core::{bail, CpuStorage, CudaStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// The module's CUDA C source (`C1`, `C2`, `BLOCK` are prepended).
const SRC: &str = include_str!("kernels/photometric.cu");

/// The photometric kernels (SSIM constants from the CPU module, so both paths agree).
pub(crate) static MODULE: KernelModule =
    KernelModule::with_prelude("vo_photometric", SRC, super::photometric_prelude);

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
