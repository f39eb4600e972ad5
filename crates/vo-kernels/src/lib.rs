//! vo-kernels: every candle custom op `vo` uses and its CPU kernels (later also CUDA), one module
//! per op, each shaped like candle's own custom ops: a private op struct, `impl CustomOpN` with a
//! CPU path, a public function, and a plain-candle reference that its tests compare against.
//!
//! - `common`: the helpers every op shares (element trait, contiguous slices, rank-4 shapes).
//! - `conv`: conv2d / conv_transpose2d (optionally with a fused ReLU) with correct gradients at
//!   every stride and parity, on im2col + gemm and register-blocked AVX2 kernels (issue 8), tuned
//!   by an explicit `ConvPolicy`; `conv::reference` is the plain-candle definition.
//! - `tensor_ops`: the composite ops of CANDLE_NOTES.md (pooling, upsampling, padding, area
//!   resizing, the SSIM window mean, cropping) rebuilt from ops that train correctly.
//! - `capture`: `backward_capturing`, the trainer's backward pass that keeps the convolutions'
//!   parameter gradients out of candle's zero-filled gradient store.
//! - `profile`: the kernels' wall-time counters (`take_kernel_times`) and the `VO_CONV_TRACE`
//!   switch, the only environment switch the crate reads.

pub mod capture;
pub mod common;
pub mod conv;
pub mod profile;
pub mod tensor_ops;
#[cfg(test)]
pub(crate) mod testutil;
