//! The CUDA paths of this crate's custom ops (issue 23), behind the opt-in `cuda` feature: the
//! kernels are CUDA C sources of our own, compiled at run time with NVRTC (through candle's
//! cudarc), once per process and module, and loaded into each device on first use. No `nvcc` is
//! needed for them; only candle's own kernels need it to build the feature (scripts/cuda-env.sh).
//!
//! The kernels compute in f64 and write f32, in the CPU kernels' order of operations, and are
//! compiled with `--fmad=false` so that no multiply-add is contracted: forward values match the
//! CPU paths to the last bit or within a few ulps (each op's tests state the tolerance).
//! Only f32 storage runs these kernels; f64 CUDA tensors take the plain-candle references.
//!
//! The sources live in `kernels/*.cu`. What is checked without a GPU: every module compiles with
//! NVRTC (`tests::every_kernel_source_compiles_with_nvrtc`, feature `cuda`), and every kernel's
//! arithmetic, run on the CPU by the host C++ compiler through a shim that emulates the CUDA
//! launch (one thread per CUDA thread, a barrier per block), matches the CPU op (`emulate`,
//! in every build). The CUDA-vs-CPU comparisons need a device and skip
//! without one (they fail instead when `VO_REQUIRE_GPU=1`); scripts/gpu-check.sh runs them.
//!
//! Modules: `sampler` (bilinear sampler and its two gradients, validity), `project` (the fused
//! projection and its gradient), `photometric` (masked L1 + DSSIM and its gradient), `amsgrad`
//! (the in-place moment and parameter updates), `finite` (the NaN/Inf flag). Convolutions on
//! CUDA take `conv::reference` (candle's conv2d / conv_transpose2d with the stride-2 padding
//! workaround), whose gradients docs/candle.md lists as correct; no conv kernel of ours runs there.

use candle_core::Tensor;

#[cfg(feature = "cuda")]
pub(crate) mod amsgrad;
#[cfg(test)]
mod emulate;
#[cfg(feature = "cuda")]
pub(crate) mod finite;
#[cfg(feature = "cuda")]
pub(crate) mod photometric;
#[cfg(feature = "cuda")]
pub(crate) mod project;
#[cfg(feature = "cuda")]
pub(crate) mod sampler;
#[cfg(all(test, feature = "cuda"))]
mod tests;

#[cfg(feature = "cuda")]
pub use imp::*;

/// Whether `t` takes this crate's CUDA kernels: a CUDA f32 tensor in a build with `cuda`.
pub fn runs_fused(t: &Tensor) -> bool {
    #[cfg(feature = "cuda")]
    {
        t.device().is_cuda() && t.dtype() == candle_core::DType::F32
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = t;
        false
    }
}

/// Threads per block of the kernels' launches (their block reductions are written for it).
pub const BLOCK: u32 = 256;

/// The `#define`s of kernels/project.cu, from the CPU module's constants.
#[cfg(any(test, feature = "cuda"))]
pub(crate) fn project_prelude() -> String {
    use crate::project::{MIN_PROJECTED_DEPTH, VALID_TOLERANCE_PX};
    format!(
        "#define MIN_DEPTH {MIN_PROJECTED_DEPTH:e}\n#define TOL {VALID_TOLERANCE_PX:e}\n\
         #define BLOCK {BLOCK}\n"
    )
}

/// The `#define`s of kernels/photometric.cu, from the CPU module's constants.
#[cfg(any(test, feature = "cuda"))]
pub(crate) fn photometric_prelude() -> String {
    use crate::photometric::{SSIM_C1, SSIM_C2};
    format!("#define C1 {SSIM_C1:e}\n#define C2 {SSIM_C2:e}\n#define BLOCK {BLOCK}\n")
}

#[cfg(feature = "cuda")]
mod imp {
    use super::BLOCK;
    use candle_core::cuda::cudarc::driver::{CudaView, CudaViewMut, LaunchConfig};
    use candle_core::cuda::cudarc::nvrtc::{compile_ptx_with_opts, CompileOptions};
    use candle_core::{bail, Layout, Result};
    use candle_core::{CudaDevice, CudaStorage};
    use std::sync::OnceLock;

    /// The virtual architectures we emit PTX for; the driver JIT-compiles PTX of an older one
    /// on a newer GPU, so a device takes the newest that is not above its compute capability.
    const ARCHES: [(i32, &str); 7] = [
        (75, "compute_75"),
        (80, "compute_80"),
        (86, "compute_86"),
        (89, "compute_89"),
        (90, "compute_90"),
        (100, "compute_100"),
        (120, "compute_120"),
    ];

    /// The PTX architecture for a device of compute capability `major.minor` (none below 7.5).
    pub fn arch_for(major: i32, minor: i32) -> Option<&'static str> {
        let cap = major * 10 + minor;
        ARCHES
            .iter()
            .rev()
            .find(|(c, _)| *c <= cap)
            .map(|(_, a)| *a)
    }

    /// One CUDA C module: its name, its source and its PTX once compiled (per process; every
    /// device of the process shares the architecture of the first one that asked).
    pub struct KernelModule {
        /// The module name candle caches the loaded module under.
        pub name: &'static str,
        /// The CUDA C source.
        pub src: &'static str,
        /// `#define`s put before the source (constants shared with the CPU code).
        prelude: fn() -> String,
        ptx: OnceLock<std::result::Result<String, String>>,
    }

    impl KernelModule {
        /// A module not compiled yet.
        pub const fn new(name: &'static str, src: &'static str) -> Self {
            Self::with_prelude(name, src, String::new)
        }

        /// A module whose source is `prelude()` followed by `src`.
        pub const fn with_prelude(
            name: &'static str,
            src: &'static str,
            prelude: fn() -> String,
        ) -> Self {
            KernelModule {
                name,
                src,
                prelude,
                ptx: OnceLock::new(),
            }
        }

        /// The whole source the compiler sees.
        pub fn source(&self) -> String {
            format!("{}{}", (self.prelude)(), self.src)
        }

        /// The module's PTX for `dev` (compiled on first use); load a kernel of it with
        /// `dev.get_or_load_custom_func(kernel, self.name, ptx)`.
        pub fn ptx_for(&self, dev: &CudaDevice) -> Result<&str> {
            let arch = device_arch(dev)?;
            match self
                .ptx
                .get_or_init(|| compile(&self.source(), self.name, arch))
            {
                Ok(p) => Ok(p),
                Err(e) => bail!("{e}"),
            }
        }
    }

    /// Compiles `src` to PTX for `arch` without contracting multiply-adds (`--fmad=false`) and
    /// with IEEE division and square root, so the kernels round as the CPU code does.
    pub fn compile(
        src: &str,
        name: &str,
        arch: &'static str,
    ) -> std::result::Result<String, String> {
        let opts = CompileOptions {
            arch: Some(arch),
            fmad: Some(false),
            prec_div: Some(true),
            prec_sqrt: Some(true),
            ftz: Some(false),
            name: Some(format!("{name}.cu")),
            ..Default::default()
        };
        compile_ptx_with_opts(src, opts)
            .map(|p| p.to_src())
            .map_err(|e| format!("NVRTC could not compile the `{name}` kernels for {arch}: {e}"))
    }

    /// The PTX architecture of `dev`.
    fn device_arch(dev: &CudaDevice) -> Result<&'static str> {
        let (major, minor) = dev
            .cuda_stream()
            .context()
            .compute_capability()
            .map_err(|e| candle_core::Error::Cuda(Box::new(e)))?;
        match arch_for(major, minor) {
            Some(a) => Ok(a),
            None => {
                bail!("CUDA device of compute capability {major}.{minor}: vo needs 7.5 or newer")
            }
        }
    }

    /// Every module of the crate, for the NVRTC compile check.
    pub fn all_modules() -> [&'static KernelModule; 5] {
        [
            &super::sampler::MODULE,
            &super::project::MODULE,
            &super::photometric::MODULE,
            &super::amsgrad::MODULE,
            &super::finite::MODULE,
        ]
    }

    /// A one-dimensional launch over `n` threads.
    pub fn grid_1d(n: usize) -> LaunchConfig {
        LaunchConfig {
            grid_dim: ((n as u32).div_ceil(BLOCK).max(1), 1, 1),
            block_dim: (BLOCK, 1, 1),
            shared_mem_bytes: 0,
        }
    }

    /// The f32 elements of `s` that `l` covers, which must be one contiguous run.
    pub fn view<'a>(
        s: &'a CudaStorage,
        l: &Layout,
        op: &str,
        what: &str,
    ) -> Result<CudaView<'a, f32>> {
        let Some((a, b)) = l.contiguous_offsets() else {
            bail!("{op}: {what} must be contiguous");
        };
        Ok(s.as_cuda_slice::<f32>()?.slice(a..b))
    }

    /// As [`view`], writable (for the in-place ops).
    pub fn view_mut<'a>(
        s: &'a mut CudaStorage,
        l: &Layout,
        op: &str,
        what: &str,
    ) -> Result<CudaViewMut<'a, f32>> {
        let Some((a, b)) = l.contiguous_offsets() else {
            bail!("{op}: {what} must be contiguous");
        };
        Ok(s.as_cuda_slice_mut::<f32>()?.slice_mut(a..b))
    }

    /// A launch error as a candle error.
    pub fn launch_err(e: candle_core::cuda::cudarc::driver::DriverError) -> candle_core::Error {
        candle_core::Error::Cuda(Box::new(e))
    }
}
