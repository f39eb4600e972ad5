//! vo-kernels: every candle custom op `vo` uses and its CPU kernels (later also CUDA), one module
//! per op, each shaped like candle's own custom ops: a private op struct, `impl CustomOpN` with a
//! CPU path, a public function, and a plain-candle reference that its tests compare against.
//!
//! - `common`: the helpers every op shares (element trait, contiguous slices, rank-4 shapes).
//! - `conv`: conv2d / conv_transpose2d (optionally with a fused ReLU) with correct gradients at
//!   every stride and parity, on im2col + gemm and register-blocked AVX2 kernels (issue 8), tuned
//!   by an explicit `ConvPolicy`; `conv::reference` is the plain-candle definition.
//! - `tensor_ops`: the composite ops of docs/candle.md (pooling, upsampling, padding, area
//!   resizing, the SSIM window mean, cropping) rebuilt from ops that train correctly.
//! - `capture`: `backward_capturing`, the trainer's backward pass that keeps the convolutions'
//!   parameter gradients out of candle's zero-filled gradient store.
//! - `profile`: the kernels' wall-time counters (`take_kernel_times`) and the `VO_CONV_TRACE`
//!   switch, the only environment switch the crate reads.
//! - `amsgrad`: the in-place AMSGrad moment and parameter updates (the optimiser is vo-train's).
//! - `sampler`: the bilinear sampler (zeros or border padding) and both of its gradients.
//! - `project`: depth-map projection into another view and the validity of sample points.
//! - `photometric`: the fused masked L1 + DSSIM loss and its gradient.
//! - `finite`: `all_finite`, the trainer's NaN/Inf guard over every gradient.
//! - `pool`: `on_pool`, which runs a step or a forward on a worker of rayon's pool so its
//!   kernels fork and join there (docs/performance.md, 2026-12-25 later).
//! - `cuda`: the CUDA paths of the ops above (feature `cuda`, issue 23): NVRTC-compiled kernels
//!   of our own; `cuda::runs_fused` says which tensors take them.
//! - `device`: `DeviceSpec` (`--device cpu|cuda|cuda:N`, issue 23): parsing, opening, and the
//!   name reports record.
//! - `isa`: which instruction set each kernel family runs with here, and the CPU's name
//!   (`vo bench`'s JSON, issue 24).
//! - `rng`: the seedable PCG32 generator every random choice in vo draws from (re-exported as
//!   `vo_geometry::rng`); `testutil` (feature `testutil`): seeded tensors, closeness and
//!   finite-difference gradient checks for the tests of this crate and the crates above.

pub mod amsgrad;
pub mod capture;
pub mod common;
pub mod conv;
pub mod cuda;
pub mod device;
pub mod finite;
pub mod isa;
pub mod photometric;
pub mod pool;
pub mod profile;
pub mod project;
pub mod rng;
pub mod sampler;
pub mod tensor_ops;
#[cfg(any(test, feature = "testutil"))]
pub mod testutil;
mod width;
