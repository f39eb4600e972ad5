//! CUDA paths of `amsgrad::MomentsUpdate` and `amsgrad::ParamUpdate` (eq. (12) of
//! docs/protocols.md), in place on the device: one thread per element, f32 arithmetic in the CPU
//! kernels' order with the coefficients rounded to f32 as they are there, and no contracted
//! multiply-adds, so both paths give the same bits.

use super::{grid_1d, launch_err, view, view_mut, KernelModule};
use crate::amsgrad::AmsGradCoeffs;
use candle_core::cuda::cudarc::driver::PushKernelArg;
use candle_core::{bail, CudaStorage, Layout, Result};

/// The module's CUDA C source.
const SRC: &str = include_str!("kernels/amsgrad.cu");

/// The AMSGrad kernels.
pub(crate) static MODULE: KernelModule = KernelModule::new("vo_amsgrad", SRC);

/// The moments update in place on `state` (contiguous from offset 0, 3·n) from `grad` (n).
pub(crate) fn moments(
    c: &AmsGradCoeffs,
    state: &mut CudaStorage,
    ls: &Layout,
    grad: &CudaStorage,
    lg: &Layout,
) -> Result<()> {
    if ls.contiguous_offsets() != Some((0, ls.shape().elem_count())) {
        bail!("amsgrad: the state must be contiguous from offset 0");
    }
    let n = lg.shape().elem_count();
    if ls.shape().elem_count() != 3 * n {
        bail!(
            "amsgrad: state of {} for a gradient of {n}",
            ls.shape().elem_count()
        );
    }
    let dev = state.device.clone();
    let g = view(grad, lg, "amsgrad", "grad")?;
    let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
    let (c1, c2) = (1.0f32 - b1, 1.0f32 - b2);
    let n64 = n as u64;
    let f =
        dev.get_or_load_custom_func("vo_amsgrad_moments", MODULE.name, MODULE.ptx_for(&dev)?)?;
    let mut st = view_mut(state, ls, "amsgrad", "state")?;
    let mut b = f.builder();
    b.arg(&mut st)
        .arg(&g)
        .arg(&n64)
        .arg(&b1)
        .arg(&b2)
        .arg(&c1)
        .arg(&c2);
    // SAFETY: thread i touches element i of each of the three moments and of `g`.
    unsafe { b.launch(grid_1d(n)) }.map_err(launch_err)?;
    Ok(())
}

/// The parameter step in place on `param` (n, contiguous) from `state` (3·n).
pub(crate) fn param(
    c: &AmsGradCoeffs,
    param: &mut CudaStorage,
    lp: &Layout,
    state: &CudaStorage,
    ls: &Layout,
) -> Result<()> {
    let n = lp.shape().elem_count();
    if ls.shape().elem_count() != 3 * n {
        bail!(
            "amsgrad: state of {} for a variable of {n}",
            ls.shape().elem_count()
        );
    }
    let dev = param.device.clone();
    let st = view(state, ls, "amsgrad", "state")?;
    let (step, ib2, eps) = (c.step_size as f32, c.inv_sqrt_bias2 as f32, c.eps as f32);
    let n64 = n as u64;
    let f = dev.get_or_load_custom_func("vo_amsgrad_param", MODULE.name, MODULE.ptx_for(&dev)?)?;
    let mut p = view_mut(param, lp, "amsgrad", "the variable")?;
    let mut b = f.builder();
    b.arg(&mut p)
        .arg(&st)
        .arg(&n64)
        .arg(&step)
        .arg(&ib2)
        .arg(&eps);
    // SAFETY: thread i writes p[i] and reads element i of m and v_max.
    unsafe { b.launch(grid_1d(n)) }.map_err(launch_err)?;
    Ok(())
}
