//! Rigid transforms SE(3) in f64 (docs/protocols.md §1): `T = [[R, t], [0, 0, 0, 1]]`, acting on
//! column vectors, `X' = R·X + t`. Names follow the frame convention `t_dst_src`.
//! Implements eq. (14) (`chain_t_k_to_next`) of docs/protocols.md.
//!
//! `Se3` is the pose type every crate passes and stores: KITTI and TUM rows (docs/protocols.md §8),
//! trajectory chaining and the chordal mean (§7) live here once.

use crate::quat::rotation_to_quaternion;
use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3, Vector6};
use std::ops::Mul;

/// A rigid transform: rotation matrix and translation vector.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3 {
    /// Rotation part `R` (orthonormal, det +1).
    pub rotation: Matrix3<f64>,
    /// Translation part `t`.
    pub translation: Vector3<f64>,
}

/// Skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Below this angle the closed forms lose digits to cancellation: use Taylor series instead.
const SMALL_ANGLE: f64 = 0.03;

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// A transform from its rotation and translation.
    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// The transform in the top 3×4 block of a homogeneous 4×4 matrix (the last row is ignored).
    pub fn from_matrix4(m: &Matrix4<f64>) -> Self {
        Self {
            rotation: m.fixed_view::<3, 3>(0, 0).into_owned(),
            translation: m.fixed_view::<3, 1>(0, 3).into_owned(),
        }
    }

    /// The homogeneous 4×4 matrix `[[R, t], [0, 0, 0, 1]]`.
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// The transform of a KITTI pose line: 12 numbers, the 3×4 matrix `[R | t]` row-major.
    pub fn from_kitti_row(row: &[f64; 12]) -> Self {
        let rotation = Matrix3::new(
            row[0], row[1], row[2], row[4], row[5], row[6], row[8], row[9], row[10],
        );
        Self {
            rotation,
            translation: Vector3::new(row[3], row[7], row[11]),
        }
    }

    /// The same transform with its rotation replaced by the nearest proper rotation (polar
    /// factor `U·Vᵀ` of the SVD, in f64): long chains of float32-derived increments drift off
    /// SO(3), and a written trajectory must pass vo's own validator
    /// (`validate::ORTHONORMAL_TOL`, docs/protocols.md §8). A non-finite rotation is returned
    /// as it is, for the validator to name.
    pub fn orthonormalised(&self) -> Self {
        if !self.rotation.iter().all(|v| v.is_finite()) {
            return *self;
        }
        let svd = self.rotation.svd(true, true);
        let (Some(mut u), Some(v_t)) = (svd.u, svd.v_t) else {
            return *self;
        };
        if (u * v_t).determinant() < 0.0 {
            // The nearest matrix is a reflection: flip the axis of the smallest singular value.
            let k = svd.singular_values.imin();
            u.column_mut(k).neg_mut();
        }
        Self {
            rotation: u * v_t,
            translation: self.translation,
        }
    }

    /// The 12 numbers of a KITTI pose line (3×4 `[R | t]`, row-major).
    pub fn to_kitti_row(&self) -> [f64; 12] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z,
        ]
    }

    /// The transform of a TUM pose `tx ty tz qx qy qz qw` (the quaternion is normalised; callers
    /// check how far from unit it was).
    pub fn from_tum_row(row: &[f64; 7]) -> Self {
        let q = Quaternion::new(row[6], row[3], row[4], row[5]);
        let rotation = UnitQuaternion::from_quaternion(q)
            .to_rotation_matrix()
            .into_inner();
        Self {
            rotation,
            translation: Vector3::new(row[0], row[1], row[2]),
        }
    }

    /// The 7 numbers of a TUM pose: `tx ty tz qx qy qz qw`.
    pub fn to_tum_row(&self) -> [f64; 7] {
        let q =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.rotation));
        let t = &self.translation;
        [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
    }

    /// The mean of rigid transforms: translations averaged, the rotation the one nearest the
    /// mean rotation matrix (the chordal L2 mean). One transform is returned as it is; none gives
    /// the identity.
    pub fn chordal_mean(all: &[Se3]) -> Se3 {
        match all {
            [] => return Se3::identity(),
            [one] => return *one,
            _ => {}
        }
        let n = all.len() as f64;
        let mut t = Vector3::zeros();
        let mut r = Matrix3::zeros();
        for m in all {
            t += m.translation;
            r += m.rotation;
        }
        Se3 {
            rotation: Rotation3::from_matrix(&(r / n)).into_inner(),
            translation: t / n,
        }
    }

    /// The product `self · other` (apply `other` first): `t_a_c = t_a_b.compose(&t_b_c)`.
    pub fn compose(&self, other: &Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    /// The inverse transform `[[Rᵀ, −Rᵀt], [0, 1]]`.
    pub fn inverse(&self) -> Se3 {
        let rt = self.rotation.transpose();
        Se3 {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    /// The exponential map of a twist `ξ = (ρ, φ)`: translation part first, then rotation vector.
    pub fn exp(xi: &Vector6<f64>) -> Se3 {
        let rho = Vector3::new(xi[0], xi[1], xi[2]);
        let phi = Vector3::new(xi[3], xi[4], xi[5]);
        let theta = phi.norm();
        let w = hat(&phi);
        let w2 = w * w;
        let (a, b, c) = if theta < SMALL_ANGLE {
            let t2 = theta * theta;
            let t4 = t2 * t2;
            let t6 = t4 * t2;
            // sinθ/θ, (1−cosθ)/θ², (θ−sinθ)/θ³ to O(θ⁸).
            (
                1.0 - t2 / 6.0 + t4 / 120.0 - t6 / 5040.0,
                0.5 - t2 / 24.0 + t4 / 720.0 - t6 / 40320.0,
                1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0 - t6 / 362880.0,
            )
        } else {
            let (s, co) = theta.sin_cos();
            (
                s / theta,
                (1.0 - co) / (theta * theta),
                (theta - s) / (theta * theta * theta),
            )
        };
        let rotation = Matrix3::identity() + w * a + w2 * b;
        let v = Matrix3::identity() + w * b + w2 * c;
        Se3 {
            rotation,
            translation: v * rho,
        }
    }

    /// The logarithm map: the twist `(ρ, φ)` with `exp(log(T)) = T`, `|φ| ≤ π`.
    pub fn log(&self) -> Vector6<f64> {
        let phi = rotation_log(&self.rotation);
        let theta = phi.norm();
        let w = hat(&phi);
        let w2 = w * w;
        // V⁻¹ = I − ½[φ]× + k[φ]×², k = (1 − θ sinθ / (2(1 − cosθ))) / θ².
        let k = if theta < SMALL_ANGLE {
            let t2 = theta * theta;
            1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1209600.0
        } else {
            let (s, c) = theta.sin_cos();
            (1.0 - theta * s / (2.0 * (1.0 - c))) / (theta * theta)
        };
        let v_inv = Matrix3::identity() - w * 0.5 + w2 * k;
        let rho = v_inv * self.translation;
        Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z)
    }

    /// The largest absolute difference between any entry of the two `[R | t]` matrices (what
    /// tolerances on poses compare).
    pub fn max_abs_diff(&self, other: &Se3) -> f64 {
        let r = (self.rotation - other.rotation).abs().max();
        r.max((self.translation - other.translation).abs().max())
    }

    /// `R·p + t`.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// Euclidean length of the translation.
    pub fn translation_norm(&self) -> f64 {
        self.translation.norm()
    }

    /// Rotation angle in radians, `acos((trace(R) − 1)/2)` with the argument clamped to [−1, 1].
    pub fn rotation_angle(&self) -> f64 {
        let c = (self.rotation.trace() - 1.0) / 2.0;
        c.clamp(-1.0, 1.0).acos()
    }
}

/// Chains consecutive relative poses into a trajectory (docs/protocols.md §7): from
/// `t_k_to_next[k] = T_{k→k+1}` (frame k's points in frame k+1), `G_0 = I` and
/// `G_{k+1} = G_k · inv(T_{k→k+1})`; returns `t_world_cam`, one more than its input.
pub fn chain_t_k_to_next(t_k_to_next: &[Se3]) -> Vec<Se3> {
    let mut t_world_cam = Vec::with_capacity(t_k_to_next.len() + 1);
    let mut g = Se3::identity();
    t_world_cam.push(g);
    for t in t_k_to_next {
        g = g.compose(&t.inverse());
        t_world_cam.push(g);
    }
    t_world_cam
}

/// Rotation vector (axis · angle) of a rotation matrix, through the quaternion so it stays
/// accurate at both small angles and angles near π.
fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = rotation_to_quaternion(r);
    let v = Vector3::new(q[0], q[1], q[2]);
    let s = v.norm();
    if s < 1e-12 {
        // θ ≈ 2|v| and the axis is v/|v|: φ ≈ 2v (first order, exact to double precision here).
        return v * 2.0;
    }
    let theta = 2.0 * s.atan2(q[3]);
    v * (theta / s)
}

impl Mul for Se3 {
    type Output = Se3;
    /// `a * b = a.compose(&b)`.
    fn mul(self, rhs: Se3) -> Se3 {
        self.compose(&rhs)
    }
}

impl Mul<&Se3> for &Se3 {
    type Output = Se3;
    /// `&a * &b = a.compose(&b)`.
    fn mul(self, rhs: &Se3) -> Se3 {
        self.compose(rhs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;
    use std::f64::consts::PI;

    /// A float32 round trip of every increment's rotation, as a network's output has.
    fn through_f32(t: &Se3) -> Se3 {
        Se3::new(t.rotation.map(|v| v as f32 as f64), t.translation)
    }

    #[test]
    fn a_long_chain_drifts_off_so3_and_orthonormalised_brings_it_back() {
        use crate::validate::{check_rotation, ORTHONORMAL_TOL};
        let mut rng = Pcg32::new(21, 1);
        let mut t_world_cam = Se3::identity();
        for _ in 0..20_000 {
            let inc = through_f32(&Se3::exp(&random_twist(&mut rng, 0.05)));
            t_world_cam = t_world_cam.compose(&inc);
        }
        let deviation = |r: &Matrix3<f64>| (r.transpose() * r - Matrix3::identity()).amax();
        assert!(
            deviation(&t_world_cam.rotation) > ORTHONORMAL_TOL,
            "the premise: the chain drifted only {:e}",
            deviation(&t_world_cam.rotation)
        );
        assert!(check_rotation(&t_world_cam.rotation).is_err());
        let fixed = t_world_cam.orthonormalised();
        assert!(
            deviation(&fixed.rotation) < 1e-14,
            "{:e}",
            deviation(&fixed.rotation)
        );
        check_rotation(&fixed.rotation).unwrap();
        assert_eq!(fixed.translation, t_world_cam.translation);
        // The nearest rotation moves the matrix by about its deviation, no more.
        assert!(
            (fixed.rotation - t_world_cam.rotation).amax()
                < 10.0 * deviation(&t_world_cam.rotation)
        );
        // An exact rotation is kept (to rounding); a reflection becomes a proper rotation.
        let exact = Se3::exp(&random_twist(&mut rng, 1.0));
        assert!(exact.orthonormalised().max_abs_diff(&exact) < 1e-14);
        let flip = Se3::new(
            Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)),
            Vector3::zeros(),
        );
        assert!(flip.orthonormalised().rotation.determinant() > 0.0);
    }

    fn random_twist(rng: &mut Pcg32, max_angle: f64) -> Vector6<f64> {
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
        let phi = axis * rng.range(0.0, max_angle);
        Vector6::new(
            rng.normal(),
            rng.normal(),
            rng.normal(),
            phi.x,
            phi.y,
            phi.z,
        )
    }

    fn max_diff(a: &Se3, b: &Se3) -> f64 {
        (a.to_matrix4() - b.to_matrix4()).abs().max()
    }

    #[test]
    #[allow(clippy::op_ref)] // the by-reference `Mul` impl is under test
    fn group_axioms() {
        let mut rng = Pcg32::new(1, 2);
        for _ in 0..100 {
            let a = Se3::exp(&random_twist(&mut rng, 3.0));
            let b = Se3::exp(&random_twist(&mut rng, 3.0));
            let c = Se3::exp(&random_twist(&mut rng, 3.0));
            assert!(max_diff(&((a * b) * c), &(a * (b * c))) < 1e-12);
            assert!(max_diff(&(a * Se3::identity()), &a) < 1e-15);
            assert!(max_diff(&(Se3::identity() * a), &a) < 1e-15);
            assert!(max_diff(&(a * a.inverse()), &Se3::identity()) < 1e-12);
            assert!(max_diff(&(a.inverse() * a), &Se3::identity()) < 1e-12);
            assert!(
                ((a * b).to_matrix4() - a.to_matrix4() * b.to_matrix4())
                    .abs()
                    .max()
                    < 1e-12
            );
            assert!(max_diff(&(&a * &b), &a.compose(&b)) < 1e-15);
        }
    }

    #[test]
    fn exp_log_round_trip_general_small_and_near_pi() {
        let mut rng = Pcg32::new(3, 4);
        let mut twists: Vec<Vector6<f64>> = (0..100).map(|_| random_twist(&mut rng, 3.0)).collect();
        twists.extend((0..20).map(|_| random_twist(&mut rng, 1e-6)));
        twists.extend((0..20).map(|_| random_twist(&mut rng, 2e-4)));
        for _ in 0..20 {
            let mut xi = random_twist(&mut rng, 1.0);
            let phi = Vector3::new(xi[3], xi[4], xi[5]).normalize() * (PI - rng.range(1e-9, 1e-3));
            xi[3] = phi.x;
            xi[4] = phi.y;
            xi[5] = phi.z;
            twists.push(xi);
        }
        twists.push(Vector6::zeros());
        twists.push(Vector6::new(1.0, -2.0, 3.0, 0.0, 0.0, 0.0));
        for xi in twists {
            let t = Se3::exp(&xi);
            let back = t.log();
            assert!(
                (back - xi).abs().max() < 1e-9,
                "twist {xi:?} came back as {back:?}"
            );
            let d = max_diff(&Se3::exp(&back), &t);
            assert!(d < 1e-12, "exp(log(T)) differs by {d:e} for {xi:?}");
            let r = t.rotation;
            assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
            assert!((r.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn log_exactly_pi_gives_a_valid_twist() {
        let t = Se3::new(
            Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
            Vector3::new(0.5, 1.0, 2.0),
        );
        let xi = t.log();
        assert!((Vector3::new(xi[3], xi[4], xi[5]).norm() - PI).abs() < 1e-12);
        assert!(max_diff(&Se3::exp(&xi), &t) < 1e-12);
    }

    #[test]
    fn exp_matches_hand_computation() {
        // 90° about z with ρ = (1, 0, 0): R maps x → y; V·ρ = (sinθ/θ, (1−cosθ)/θ, 0) = (2/π, 2/π,
        // 0).
        let t = Se3::exp(&Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, PI / 2.0));
        let p = t.transform_point(&Vector3::new(1.0, 0.0, 0.0));
        let expected = Vector3::new(2.0 / PI, 2.0 / PI + 1.0, 0.0);
        assert!((p - expected).norm() < 1e-12, "{p}");
        assert!((t.rotation_angle() - PI / 2.0).abs() < 1e-12);
        assert!((t.translation_norm() - (2.0f64.sqrt() * 2.0 / PI)).abs() < 1e-12);
    }

    #[test]
    fn kitti_row_and_matrix4_round_trip() {
        let row = [
            1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0,
        ];
        let t = Se3::from_kitti_row(&row);
        assert_eq!(t.translation, Vector3::new(4.0, 8.0, 12.0));
        assert_eq!(t.rotation[(1, 0)], 5.0);
        assert_eq!(t.rotation[(0, 2)], 3.0);
        assert_eq!(t.to_kitti_row(), row);
        let m = t.to_matrix4();
        assert_eq!(m[(2, 3)], 12.0);
        assert_eq!(m[(3, 3)], 1.0);
        assert_eq!(m[(3, 0)], 0.0);
        assert_eq!(Se3::from_matrix4(&m), t);
    }

    #[test]
    fn chain_and_tum_rows_and_chordal_mean() {
        let mut rng = Pcg32::new(3, 4);
        let rel: Vec<Se3> = (0..5)
            .map(|_| Se3::exp(&random_twist(&mut rng, 0.5)))
            .collect();
        let traj = chain_t_k_to_next(&rel);
        assert_eq!(traj.len(), 6);
        assert_eq!(traj[0], Se3::identity());
        for k in 0..5 {
            // T_{k→k+1} = inv(G_{k+1})·G_k.
            let back = traj[k + 1].inverse().compose(&traj[k]);
            assert!(max_diff(&back, &rel[k]) < 1e-12);
        }
        for t in &traj {
            let again = Se3::from_tum_row(&t.to_tum_row());
            assert!(max_diff(&again, t) < 1e-12);
            assert!(t.to_tum_row()[6].abs() <= 1.0);
        }
        assert_eq!(Se3::chordal_mean(&rel[..1]), rel[0]);
        assert_eq!(Se3::chordal_mean(&[]), Se3::identity());
        let m = Se3::chordal_mean(&[rel[0], rel[0]]);
        assert!(max_diff(&m, &rel[0]) < 1e-12);
        let m = Se3::chordal_mean(&rel);
        let rtr = m.rotation.transpose() * m.rotation;
        assert!((rtr - Matrix3::identity()).abs().max() < 1e-12);
        assert!(m.rotation.determinant() > 0.0);
    }

    #[test]
    fn rotation_angle_is_clamped() {
        // A slightly non-orthonormal identity: (trace − 1)/2 > 1 must not give NaN.
        let t = Se3::new(Matrix3::identity() * (1.0 + 1e-12), Vector3::zeros());
        assert_eq!(t.rotation_angle(), 0.0);
        let flip = Se3::new(
            Matrix3::new(-1.0 - 1e-12, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0),
            Vector3::zeros(),
        );
        assert!((flip.rotation_angle() - PI).abs() < 1e-12);
    }
}
