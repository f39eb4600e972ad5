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
}
