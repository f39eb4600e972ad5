//! Rotation ↔ unit quaternion, in the TUM file order (qx, qy, qz, qw) (docs/protocols.md §8).

use crate::error::GeometryError;
use nalgebra::Matrix3;

/// Unit quaternion `(qx, qy, qz, qw)` of a rotation matrix, with `qw ≥ 0`.
///
/// Shepperd's method: the largest of the four squared components is taken from the diagonal so
/// the division is never by a tiny number (stable near 180° too).
pub fn rotation_to_quaternion(r: &Matrix3<f64>) -> [f64; 4] {
    let trace = r[(0, 0)] + r[(1, 1)] + r[(2, 2)];
    let (x, y, z, w);
    if trace > r[(0, 0)] && trace > r[(1, 1)] && trace > r[(2, 2)] {
        let s = (1.0 + trace).max(0.0).sqrt() * 2.0; // 4·qw
        w = 0.25 * s;
        x = (r[(2, 1)] - r[(1, 2)]) / s;
        y = (r[(0, 2)] - r[(2, 0)]) / s;
        z = (r[(1, 0)] - r[(0, 1)]) / s;
    } else if r[(0, 0)] >= r[(1, 1)] && r[(0, 0)] >= r[(2, 2)] {
        let s = (1.0 + r[(0, 0)] - r[(1, 1)] - r[(2, 2)]).max(0.0).sqrt() * 2.0; // 4·qx
        w = (r[(2, 1)] - r[(1, 2)]) / s;
        x = 0.25 * s;
        y = (r[(0, 1)] + r[(1, 0)]) / s;
        z = (r[(0, 2)] + r[(2, 0)]) / s;
    } else if r[(1, 1)] >= r[(2, 2)] {
        let s = (1.0 + r[(1, 1)] - r[(0, 0)] - r[(2, 2)]).max(0.0).sqrt() * 2.0; // 4·qy
        w = (r[(0, 2)] - r[(2, 0)]) / s;
        x = (r[(0, 1)] + r[(1, 0)]) / s;
        y = 0.25 * s;
        z = (r[(1, 2)] + r[(2, 1)]) / s;
    } else {
        let s = (1.0 + r[(2, 2)] - r[(0, 0)] - r[(1, 1)]).max(0.0).sqrt() * 2.0; // 4·qz
        w = (r[(1, 0)] - r[(0, 1)]) / s;
        x = (r[(0, 2)] + r[(2, 0)]) / s;
        y = (r[(1, 2)] + r[(2, 1)]) / s;
        z = 0.25 * s;
    }
    let n = (x * x + y * y + z * z + w * w).sqrt();
    // q and −q are the same rotation: pick qw ≥ 0 so the output is unique.
    let sign = if w < 0.0 { -1.0 } else { 1.0 };
    [sign * x / n, sign * y / n, sign * z / n, sign * w / n]
}

/// Rotation matrix of a quaternion `(qx, qy, qz, qw)`; the quaternion is normalised first
/// (TUM files store 4–6 digits, so their norm is only approximately 1).
pub fn quaternion_to_rotation(q: &[f64; 4]) -> Result<Matrix3<f64>, GeometryError> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !n.is_finite() || n < 1e-12 {
        return Err(GeometryError::DegenerateQuaternion(*q));
    }
    let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    Ok(Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;
    use nalgebra::{Rotation3, Vector3};

    fn random_rotation(rng: &mut Pcg32) -> Matrix3<f64> {
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let angle = rng.range(-3.1, 3.1);
        Rotation3::new(axis.normalize() * angle).into_inner()
    }

    #[test]
    fn round_trip_random_rotations() {
        let mut rng = Pcg32::new(7, 1);
        for _ in 0..200 {
            let r = random_rotation(&mut rng);
            let q = rotation_to_quaternion(&r);
            let back = quaternion_to_rotation(&q).unwrap();
            assert!((back - r).abs().max() < 1e-12, "{r} vs {back}");
            let norm: f64 = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!((norm - 1.0).abs() < 1e-12);
            assert!(q[3] >= 0.0);
        }
    }

    #[test]
    fn round_trip_near_pi_and_identity() {
        for (axis, angle) in [
            (Vector3::x(), std::f64::consts::PI),
            (Vector3::y(), std::f64::consts::PI - 1e-9),
            (
                Vector3::new(1.0, 2.0, -3.0).normalize(),
                std::f64::consts::PI,
            ),
            (Vector3::z(), 0.0),
            (Vector3::z(), 1e-10),
        ] {
            let r = Rotation3::new(axis * angle).into_inner();
            let back = quaternion_to_rotation(&rotation_to_quaternion(&r)).unwrap();
            assert!((back - r).abs().max() < 1e-12);
        }
    }

    #[test]
    fn hand_computed_quarter_turn_about_z() {
        // 90° about z: q = (0, 0, sin 45°, cos 45°); R maps x to y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let r = quaternion_to_rotation(&[0.0, 0.0, h, h]).unwrap();
        let expected = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!((r - expected).abs().max() < 1e-15);
        let q = rotation_to_quaternion(&expected);
        assert!((q[2] - h).abs() < 1e-15 && (q[3] - h).abs() < 1e-15);
    }

    #[test]
    fn unnormalised_quaternion_is_normalised() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let a = quaternion_to_rotation(&[0.0, 0.0, 3.0 * h, 3.0 * h]).unwrap();
        let b = quaternion_to_rotation(&[0.0, 0.0, h, h]).unwrap();
        assert!((a - b).abs().max() < 1e-15);
    }

    #[test]
    fn degenerate_quaternion_is_an_error() {
        let err = quaternion_to_rotation(&[0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(err.to_string().contains("zero or non-finite norm"), "{err}");
        let err = quaternion_to_rotation(&[f64::NAN, 0.0, 0.0, 1.0]).unwrap_err();
        assert!(err.to_string().contains("quaternion"), "{err}");
    }
}
