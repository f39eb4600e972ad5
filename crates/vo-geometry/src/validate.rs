//! Checks of rigid transforms read from user files (docs/protocols.md §8), shared by the
//! file-mode trajectory reader (vo-metrics) and the dataset reader of `poses/XX.txt` (vo-data),
//! so both accept exactly the same rotations with the same stated tolerance.

use nalgebra::Matrix3;

use crate::error::GeometryError;
use crate::se3::Se3;

/// Largest tolerated `max |RᵀR − I|` entry of a rotation read from a file.
pub const ORTHONORMAL_TOL: f64 = 1e-6;

/// Checks that `r` is a finite proper rotation: `max |RᵀR − I| ≤ ORTHONORMAL_TOL` and `det R > 0`.
pub fn check_rotation(r: &Matrix3<f64>) -> Result<(), GeometryError> {
    // NaN compares false with everything, so finiteness must be tested before the tolerance.
    if r.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::NonFiniteRotation);
    }
    let deviation = (r.transpose() * r - Matrix3::identity()).abs().max();
    if deviation > ORTHONORMAL_TOL {
        return Err(GeometryError::NotOrthonormal {
            deviation,
            tolerance: ORTHONORMAL_TOL,
        });
    }
    if r.determinant() < 0.0 {
        return Err(GeometryError::Reflection);
    }
    Ok(())
}

/// A 3×4 row-major KITTI row as a pose `T`, after checking every number is finite and the
/// rotation passes [`check_rotation`].
pub fn checked_kitti_row(row: &[f64; 12]) -> Result<Se3, GeometryError> {
    if let Some(k) = row.iter().position(|v| !v.is_finite()) {
        return Err(GeometryError::NonFiniteEntry { index: k });
    }
    let t = Se3::from_kitti_row(row);
    check_rotation(&t.rotation)?;
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    const ID12: [f64; 12] = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];

    #[test]
    fn accepts_identity_and_names_each_failure() {
        checked_kitti_row(&ID12).unwrap();
        let mut scaled = ID12;
        scaled[0] = 1.00001;
        let e = checked_kitti_row(&scaled).unwrap_err().to_string();
        assert!(
            e.starts_with("rotation is not orthonormal (max |RᵀR − I| = 2.000e-5 > 1e-6)"),
            "{e}"
        );
        let mut flipped = ID12;
        flipped[0] = -1.0;
        assert_eq!(
            checked_kitti_row(&flipped).unwrap_err().to_string(),
            "rotation has determinant −1 (a reflection, not a rotation)"
        );
        let mut nan = ID12;
        nan[7] = f64::NAN;
        assert_eq!(
            checked_kitti_row(&nan).unwrap_err(),
            GeometryError::NonFiniteEntry { index: 7 }
        );
        assert_eq!(
            check_rotation(&Matrix3::from_element(f64::INFINITY)).unwrap_err(),
            GeometryError::NonFiniteRotation
        );
    }
}
