//! CUDA path of `finite::AllFinite` (docs/protocols.md §5's NaN/Inf guard): a device flag, 1.0
//! until a thread meets a non-finite value and writes 0.0 (every writer writes the same value,
//! so the race is benign). The flag stays on the device; only the caller's read syncs.

use super::{grid_1d, launch_err, view, KernelModule};
use candle_core::cuda::cudarc::driver::PushKernelArg;
use candle_core::{CudaStorage, Layout, Result, Shape};

/// The module's CUDA C source.
const SRC: &str = r#"
extern "C" __global__ void vo_flag_one(float* flag) { flag[0] = 1.0f; }

// Exponent bits all ones: NaN or ±Inf (no header needed for the test).
extern "C" __global__ void vo_all_finite(const float* x, unsigned long long n, float* flag) {
    unsigned long long stride = (unsigned long long)gridDim.x * blockDim.x;
    for (unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x; i < n;
         i += stride) {
        if ((__float_as_uint(x[i]) & 0x7f800000u) == 0x7f800000u) {
            flag[0] = 0.0f;
        }
    }
}
"#;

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
