//! Typed errors for the non-tensor parts of vo-geometry.

use thiserror::Error;

/// Errors raised by pose and rotation conversions on user-supplied numbers.
#[derive(Debug, Error, PartialEq)]
pub enum GeometryError {
    /// A quaternion with zero (or non-finite) norm cannot be normalised into a rotation.
    #[error(
        "quaternion (qx, qy, qz, qw) = {0:?} has zero or non-finite norm; it is not a rotation"
    )]
    DegenerateQuaternion([f64; 4]),
    /// A 3×3 intrinsics matrix that cannot be inverted.
    #[error("intrinsics matrix is singular or non-finite: {0:?}")]
    SingularIntrinsics([f64; 9]),
    /// A 3×3 rotation holds NaN or an infinity.
    #[error("rotation holds a non-finite number")]
    NonFiniteRotation,
    /// A number of a 3×4 pose row (0-based index) is NaN or an infinity.
    #[error("number {} of the 3×4 pose is not finite", index + 1)]
    NonFiniteEntry {
        /// 0-based index into the 12 row-major numbers.
        index: usize,
    },
    /// A rotation whose columns are not orthonormal within the stated tolerance.
    #[error("rotation is not orthonormal (max |RᵀR − I| = {deviation:.3e} > {tolerance:e})")]
    NotOrthonormal {
        /// `max |RᵀR − I|`.
        deviation: f64,
        /// The tolerance it exceeds.
        tolerance: f64,
    },
    /// An orthonormal matrix with determinant −1.
    #[error("rotation has determinant −1 (a reflection, not a rotation)")]
    Reflection,
}
