//! CUDA paths of the bilinear sampler (eq. (6) of docs/protocols.md): `BilinearSample`,
//! `BilinearGradImage`, `BilinearGradCoords`. One thread per output pixel, its four taps computed
//! once for every channel as on the CPU, in f64 from the f32 inputs. The image gradient is a
//! scatter: it adds into an f64 buffer with `atomicAdd` (sm_60 and newer) and is rounded to f32
//! afterwards, so only the order of the f64 additions differs from the CPU's.

use super::{grid_1d, launch_err, view, KernelModule};
use crate::sampler::Padding;
use candle_core::cuda::cudarc::driver::PushKernelArg;
use candle_core::{CudaStorage, Layout, Result, Shape};

/// The module's CUDA C source.
const SRC: &str = include_str!("kernels/sampler.cu");

/// The sampler kernels.
pub(crate) static MODULE: KernelModule = KernelModule::new("vo_sampler", SRC);

/// The op name in kernel errors.
const OP: &str = "bilinear sampler";

fn dims4(l: &Layout, what: &str) -> Result<[usize; 4]> {
    crate::common::dims4_of_layout(l, OP, what)
}

/// Sizes as the kernels' `int` arguments (the sampler's tensors are far below 2³¹ per plane).
fn int(v: usize) -> i32 {
    v as i32
}

/// Forward: `image [B,C,Hi,Wi]`, `coords [B,Ho,Wo,2]` → `[B,C,Ho,Wo]`.
pub(crate) fn sample(
    padding: Padding,
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> Result<(CudaStorage, Shape)> {
    let ([b, c, hi, wi], [_, ho, wo, _]) = (dims4(l1, "image")?, dims4(l2, "coords")?);
    let dev = &s1.device;
    let (img, coords) = (view(s1, l1, OP, "image")?, view(s2, l2, OP, "coords")?);
    let npix = ho * wo;
    // SAFETY: every element is written by the kernel below.
    let mut out = unsafe { dev.alloc::<f32>(b * c * npix)? };
    let f = dev.get_or_load_custom_func("vo_sample_fwd", MODULE.name, MODULE.ptx_for(dev)?)?;
    let border = i32::from(padding == Padding::Border);
    let (bb, cc, h, w, np) = (int(b), int(c), int(hi), int(wi), int(npix));
    let mut a = f.builder();
    a.arg(&img).arg(&coords).arg(&mut out);
    a.arg(&bb).arg(&cc).arg(&h).arg(&w).arg(&np).arg(&border);
    // SAFETY: thread k reads its point and the image planes of its batch item, writes its pixel.
    unsafe { a.launch(grid_1d(b * npix)) }.map_err(launch_err)?;
    Ok((
        CudaStorage::wrap_cuda_slice(out, dev.clone()),
        Shape::from((b, c, ho, wo)),
    ))
}

/// Backward to the image: `(grad [B,C,Ho,Wo], coords)` → `[B,C,height,width]`.
pub(crate) fn grad_image(
    (height, width, padding): (usize, usize, Padding),
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> Result<(CudaStorage, Shape)> {
    let [b, c, ho, wo] = dims4(l1, "output gradient")?;
    let dev = &s1.device;
    let (grad, coords) = (
        view(s1, l1, OP, "output gradient")?,
        view(s2, l2, OP, "coords")?,
    );
    let (npix, n_out) = (ho * wo, b * c * height * width);
    let mut acc = dev.alloc_zeros::<f64>(n_out)?;
    let ptx = MODULE.ptx_for(dev)?;
    let f = dev.get_or_load_custom_func("vo_sample_grad_image", MODULE.name, ptx)?;
    let border = i32::from(padding == Padding::Border);
    let (bb, cc, h, w, np) = (int(b), int(c), int(height), int(width), int(npix));
    let mut a = f.builder();
    a.arg(&grad).arg(&coords).arg(&mut acc);
    a.arg(&bb).arg(&cc).arg(&h).arg(&w).arg(&np).arg(&border);
    // SAFETY: the scatter adds atomically into `acc`, which holds B·C·height·width values.
    unsafe { a.launch(grid_1d(b * npix)) }.map_err(launch_err)?;
    let out = f64_to_f32(dev, &acc, n_out)?;
    Ok((
        CudaStorage::wrap_cuda_slice(out, dev.clone()),
        Shape::from((b, c, height, width)),
    ))
}

/// `acc` (f64, `n` values) rounded to a new f32 buffer.
pub(crate) fn f64_to_f32(
    dev: &candle_core::CudaDevice,
    acc: &candle_core::cuda::cudarc::driver::CudaSlice<f64>,
    n: usize,
) -> Result<candle_core::cuda::cudarc::driver::CudaSlice<f32>> {
    // SAFETY: every element is written by the kernel below.
    let mut out = unsafe { dev.alloc::<f32>(n)? };
    let f = dev.get_or_load_custom_func("vo_f64_to_f32", MODULE.name, MODULE.ptx_for(dev)?)?;
    let n64 = n as u64;
    let mut a = f.builder();
    a.arg(acc).arg(&mut out).arg(&n64);
    // SAFETY: thread i reads acc[i] and writes out[i].
    unsafe { a.launch(grid_1d(n)) }.map_err(launch_err)?;
    Ok(out)
}

/// Backward to the coordinates: `(image, coords, grad)` → `[B,Ho,Wo,2]`.
pub(crate) fn grad_coords(
    padding: Padding,
    (s1, l1): (&CudaStorage, &Layout),
    (s2, l2): (&CudaStorage, &Layout),
    (s3, l3): (&CudaStorage, &Layout),
) -> Result<(CudaStorage, Shape)> {
    let ([_, c, hi, wi], [b, ho, wo, _]) = (dims4(l1, "image")?, dims4(l2, "coords")?);
    let dev = &s1.device;
    let img = view(s1, l1, OP, "image")?;
    let coords = view(s2, l2, OP, "coords")?;
    let grad = view(s3, l3, OP, "output gradient")?;
    let npix = ho * wo;
    // SAFETY: every element is written by the kernel below.
    let mut out = unsafe { dev.alloc::<f32>(b * npix * 2)? };
    let ptx = MODULE.ptx_for(dev)?;
    let f = dev.get_or_load_custom_func("vo_sample_grad_coords", MODULE.name, ptx)?;
    let border = i32::from(padding == Padding::Border);
    let (bb, cc, h, w, np) = (int(b), int(c), int(hi), int(wi), int(npix));
    let mut a = f.builder();
    a.arg(&img).arg(&coords).arg(&grad).arg(&mut out);
    a.arg(&bb).arg(&cc).arg(&h).arg(&w).arg(&np).arg(&border);
    // SAFETY: thread k reads its point, the planes of its batch item and its gradient column.
    unsafe { a.launch(grid_1d(b * npix)) }.map_err(launch_err)?;
    Ok((
        CudaStorage::wrap_cuda_slice(out, dev.clone()),
        Shape::from((b, ho, wo, 2)),
    ))
}
