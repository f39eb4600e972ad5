//! vo-geometry: SE(3), the 6-vector pose convention, pinhole intrinsics, projection and the
//! differentiable inverse warp (docs/protocols.md §1–3), plus small shared utilities (`.npy` I/O,
//! a seedable RNG) that every other crate builds on.
//!
//! - `se3`: `Se3`, the pose type every crate passes: compose, inverse, exp/log, KITTI and TUM
//!   rows, trajectory chaining, the chordal mean — §1, §7, §8.
//! - `pose_vec`: the network's `(tx, ty, tz, rx, ry, rz)` vector, `R = Rx·Ry·Rz` — §1.
//! - `quat`: rotation ↔ quaternion `(qx, qy, qz, qw)` for TUM files — §8.
//! - `io`: `write_atomic`, the temp-file + fsync + rename writer every output goes through.
//! - `intrinsics`: `Intrinsics` and its resize / crop / flip / pyramid updates — §3, §5, §6.
//! - `validate`: the finiteness and orthonormality check every pose-file reader shares — §8.
//! - `warp`: batched candle ops (f32 and f64): `pose_vec_to_mat`, `compose_mats`, projection,
//!   a fused bilinear sampler with its own backward, and `inverse_warp` — §2, §3.

pub mod error;
pub mod intrinsics;
pub mod io;
pub mod npy;
pub mod pose_vec;
pub mod quat;
pub use vo_kernels::rng;
pub mod se3;
pub mod validate;
pub mod warp;

pub use error::GeometryError;
pub use intrinsics::{Intrinsics, PrincipalPoint};
pub use se3::{chain_t_k_to_next, Se3};
