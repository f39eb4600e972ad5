//! vo-kernels: every candle custom op `vo` uses and its CPU kernels (later also CUDA), one module
//! per op, each shaped like candle's own custom ops: a private op struct, `impl CustomOpN` with a
//! CPU path, a public function, and a plain-candle reference that its tests compare against.
//!
//! - `common`: the helpers every op shares (element trait, contiguous slices, rank-4 shapes).

pub mod common;
