//! vo-kernels: every candle custom op `vo` uses and its CPU kernels (later also CUDA), one module
//! per op, each shaped like candle's own custom ops: a private op struct, `impl CustomOpN` with a
//! CPU path, a public function, and a plain-candle reference that its tests compare against.
//!
//! - `common`: the helpers every op shares (element trait, contiguous slices, rank-4 shapes).
//! - `amsgrad`: the in-place AMSGrad moment and parameter updates (the optimiser is vo-train's).
//! - `sampler`: the bilinear sampler (zeros or border padding) and both of its gradients.
//! - `project`: depth-map projection into another view and the validity of sample points.
//! - `photometric`: the fused masked L1 + DSSIM loss and its gradient.
//! - `finite`: `all_finite`, the trainer's NaN/Inf guard over every gradient.

pub mod amsgrad;
pub mod common;
pub mod finite;
pub mod photometric;
pub mod project;
pub mod sampler;
