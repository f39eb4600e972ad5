//! CUDA path of `finite::AllFinite` (docs/protocols.md §5's NaN/Inf guard): a device flag, 1.0
//! until a thread meets a non-finite value and writes 0.0 (every writer writes the same value,
//! so the race is benign). The flag stays on the device; only the caller's read syncs.

use super::{grid_1d, launch_err, view, KernelModule};
use candle_core::cuda::cudarc::driver::PushKernelArg;
use candle_core::{CudaStorage, Layout, Result, Shape};

/// The module's CUDA C source.
const SRC: &str = include_str!("kernels/finite.cu");

/// The finiteness kernels.
pub(crate) static MODULE: KernelModule = KernelModule::new("vo_finite", SRC);

/// `[1.0]` if every element `s`/`l` covers is finite, else `[0.0]`, as a device scalar.
pub(crate) fn all_finite(s: &CudaStorage, l: &Layout) -> Result<(CudaStorage, Shape)> {
    let dev = &s.device;
    let x = view(s, l, "all-finite", "the input")?;
    let n = l.shape().elem_count() as u64;
    let ptx = MODULE.ptx_for(dev)?;
    let mut flag = dev.alloc_zeros::<f32>(1)?;
    let one = dev.get_or_load_custom_func("vo_flag_one", MODULE.name, ptx)?;
    let mut b = one.builder();
    b.arg(&mut flag);
    // SAFETY: one thread writes the one element of `flag`.
    unsafe { b.launch(grid_1d(1)) }.map_err(launch_err)?;
    let check = dev.get_or_load_custom_func("vo_all_finite", MODULE.name, ptx)?;
    let mut cfg = grid_1d(n as usize);
    // A grid-stride loop: enough blocks to fill the GPU, no more.
    cfg.grid_dim.0 = cfg.grid_dim.0.min(4096);
    let mut b = check.builder();
    b.arg(&x).arg(&n).arg(&mut flag);
    // SAFETY: reads `n` elements of `x`, writes only `flag[0]`.
    unsafe { b.launch(cfg) }.map_err(launch_err)?;
    Ok((
        CudaStorage::wrap_cuda_slice(flag, dev.clone()),
        Shape::from(()),
    ))
}
