//! The network's 6-vector pose `(tx, ty, tz, rx, ry, rz)` and its Euler convention
//! `R = Rx(rx)·Ry(ry)·Rz(rz)` (docs/protocols.md §1), in f64 for evaluation and file I/O.
//! The batched, differentiable tensor version is `warp::pose_vec_to_mat`.
//! Implements eq. (1) of docs/protocols.md.

use crate::se3::Se3;
use nalgebra::{Matrix3, Vector3};

/// `R = Rx(rx) · Ry(ry) · Rz(rz)` (z acts first on a column vector), angles in radians.
pub fn euler_to_rotation(rx: f64, ry: f64, rz: f64) -> Matrix3<f64> {
    let (sx, cx) = rx.sin_cos();
    let (sy, cy) = ry.sin_cos();
    let (sz, cz) = rz.sin_cos();
    let rot_x = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
    let rot_y = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
    let rot_z = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
    rot_x * rot_y * rot_z
}

/// Angles `[rx, ry, rz]` with `euler_to_rotation(rx, ry, rz) = r` ("mat2euler", zyx order),
/// `ry ∈ [−π/2, π/2]`. At gimbal lock (`|ry| = π/2`) only `rx ± rz` is defined: `rz = 0` is chosen.
pub fn rotation_to_euler(r: &Matrix3<f64>) -> [f64; 3] {
    // R = [[cy·cz, −cy·sz, sy], [·, ·, −sx·cy], [·, ·, cx·cy]].
    let cy = (r[(0, 0)] * r[(0, 0)] + r[(0, 1)] * r[(0, 1)]).sqrt();
    if cy > 1e-9 {
        let rz = (-r[(0, 1)]).atan2(r[(0, 0)]);
        let ry = r[(0, 2)].atan2(cy);
        let rx = (-r[(1, 2)]).atan2(r[(2, 2)]);
        [rx, ry, rz]
    } else {
        // With rz = 0, R = Rx·Ry: R[1,0] = sx·sy, R[1,1] = cx, and sy = ±1.
        let sy = r[(0, 2)].signum();
        let ry = sy * std::f64::consts::FRAC_PI_2;
        let rx = (r[(1, 0)] * sy).atan2(r[(1, 1)]);
        [rx, ry, 0.0]
    }
}

/// The transform of a pose vector `(tx, ty, tz, rx, ry, rz)`.
pub fn pose_vec_to_se3(pose_vec: &[f64; 6]) -> Se3 {
    Se3::new(
        euler_to_rotation(pose_vec[3], pose_vec[4], pose_vec[5]),
        Vector3::new(pose_vec[0], pose_vec[1], pose_vec[2]),
    )
}

/// The pose vector `(tx, ty, tz, rx, ry, rz)` of a transform (inverse of `pose_vec_to_se3`).
pub fn se3_to_pose_vec(t: &Se3) -> [f64; 6] {
    let [rx, ry, rz] = rotation_to_euler(&t.rotation);
    [
        t.translation.x,
        t.translation.y,
        t.translation.z,
        rx,
        ry,
        rz,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn single_axis_rotations_match_protocol_matrices() {
        let a: f64 = 0.3;
        let (s, c) = a.sin_cos();
        let rz = euler_to_rotation(0.0, 0.0, a);
        assert!(
            (rz - Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
                .abs()
                .max()
                < 1e-15
        );
        let ry = euler_to_rotation(0.0, a, 0.0);
        assert!(
            (ry - Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c))
                .abs()
                .max()
                < 1e-15
        );
        let rx = euler_to_rotation(a, 0.0, 0.0);
        assert!(
            (rx - Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c))
                .abs()
                .max()
                < 1e-15
        );
    }

    #[test]
    fn order_is_x_then_y_then_z_on_the_left() {
        let r = euler_to_rotation(0.1, 0.2, 0.3);
        let expected = euler_to_rotation(0.1, 0.0, 0.0)
            * euler_to_rotation(0.0, 0.2, 0.0)
            * euler_to_rotation(0.0, 0.0, 0.3);
        assert!((r - expected).abs().max() < 1e-15);
        // Hand-computed entry: R[0,2] = sin(ry).
        assert!((r[(0, 2)] - 0.2f64.sin()).abs() < 1e-15);
        // R[1,2] = −sin(rx)·cos(ry).
        assert!((r[(1, 2)] + 0.1f64.sin() * 0.2f64.cos()).abs() < 1e-15);
    }

    #[test]
    fn euler_round_trip() {
        let mut rng = Pcg32::new(11, 3);
        for _ in 0..500 {
            let e = [
                rng.range(-3.1, 3.1),
                rng.range(-1.55, 1.55),
                rng.range(-3.1, 3.1),
            ];
            let r = euler_to_rotation(e[0], e[1], e[2]);
            let back = rotation_to_euler(&r);
            for k in 0..3 {
                assert!((back[k] - e[k]).abs() < 1e-9, "{e:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn gimbal_lock_reproduces_the_matrix() {
        for ry in [FRAC_PI_2, -FRAC_PI_2] {
            for (rx, rz) in [(0.4, 0.0), (0.4, -0.7), (-2.0, 1.0)] {
                let r = euler_to_rotation(rx, ry, rz);
                let e = rotation_to_euler(&r);
                assert_eq!(e[2], 0.0);
                let back = euler_to_rotation(e[0], e[1], e[2]);
                assert!((back - r).abs().max() < 1e-9, "{rx} {ry} {rz}: {e:?}");
            }
        }
    }

    #[test]
    fn pose_vec_round_trip() {
        let mut rng = Pcg32::new(5, 9);
        for _ in 0..100 {
            let v = [
                rng.normal(),
                rng.normal(),
                rng.normal(),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            ];
            let t = pose_vec_to_se3(&v);
            assert_eq!(t.translation, Vector3::new(v[0], v[1], v[2]));
            let back = se3_to_pose_vec(&t);
            for k in 0..6 {
                assert!((back[k] - v[k]).abs() < 1e-12);
            }
        }
    }
}
