//! vo-geometry: SE(3), the 6-vector pose convention, pinhole intrinsics, projection and the
//! differentiable inverse warp (PROTOCOLS.md §1–3), plus small shared utilities (`.npy` I/O,
//! a seedable RNG) that every other crate builds on.

pub mod npy;
pub mod rng;
