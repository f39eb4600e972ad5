//! Pinhole intrinsics and how they follow image resizing, cropping, flipping and the loss
//! pyramid (PROTOCOLS.md §3, §5, §6).

use crate::error::GeometryError;
use candle_core::{Device, Tensor};
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

/// Pinhole camera intrinsics in pixels, zero skew: `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel centres are integers).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// Intrinsics from their four values.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// `K = P[:3, :3]` of a KITTI 3×4 projection matrix given row-major (skew is dropped).
    pub fn from_projection(p: &[f64; 12]) -> Self {
        Self {
            fx: p[0],
            fy: p[5],
            cx: p[2],
            cy: p[6],
        }
    }

    /// After resizing the image by `sx` along x and `sy` along y: `fx·sx, fy·sy, cx·sx, cy·sy`.
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
        }
    }

    /// After cropping `off_x` columns from the left and `off_y` rows from the top.
    pub fn cropped(&self, off_x: f64, off_y: f64) -> Self {
        Self {
            cx: self.cx - off_x,
            cy: self.cy - off_y,
            ..*self
        }
    }

    /// After a horizontal flip of an image `width` pixels wide: `cx → width − cx`
    /// (the SfMLearner convention of PROTOCOLS.md §5).
    pub fn flipped(&self, width: f64) -> Self {
        Self {
            cx: width - self.cx,
            ..*self
        }
    }

    /// At pyramid scale `s` (image downsampled by 2^s): all four values divided by 2^s.
    pub fn at_scale(&self, s: u32) -> Self {
        let f = 0.5f64.powi(s as i32);
        self.scaled(f, f)
    }

    /// The 3×3 matrix `K`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// `K⁻¹ = [[1/fx, 0, −cx/fx], [0, 1/fy, −cy/fy], [0, 0, 1]]`; an error if a focal length is
    /// zero or a value is not finite.
    pub fn inverse_matrix(&self) -> Result<Matrix3<f64>, GeometryError> {
        let ok = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite())
            && self.fx != 0.0
            && self.fy != 0.0;
        if !ok {
            let m = self.matrix();
            return Err(GeometryError::SingularIntrinsics(
                m.transpose().as_slice().try_into().expect("9 values"),
            ));
        }
        Ok(Matrix3::new(
            1.0 / self.fx,
            0.0,
            -self.cx / self.fx,
            0.0,
            1.0 / self.fy,
            -self.cy / self.fy,
            0.0,
            0.0,
            1.0,
        ))
    }

    /// `K` as an f32 tensor of shape [3, 3] on `device` (stack per batch item for `[B, 3, 3]`).
    pub fn to_tensor(&self, device: &Device) -> candle_core::Result<Tensor> {
        let m = self.matrix();
        let rows: Vec<f32> = (0..3)
            .flat_map(|r| (0..3).map(move |c| m[(r, c)] as f32))
            .collect();
        Tensor::from_vec(rows, (3, 3), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti_p2() -> [f64; 12] {
        // KITTI odometry sequence 00, P2.
        [
            718.856,
            0.0,
            607.1928,
            45.38225,
            0.0,
            718.856,
            185.2157,
            -0.1130887,
            0.0,
            0.0,
            1.0,
            0.003779761,
        ]
    }

    #[test]
    fn from_projection_takes_the_left_3x3() {
        let k = Intrinsics::from_projection(&kitti_p2());
        assert_eq!(k, Intrinsics::new(718.856, 718.856, 607.1928, 185.2157));
    }

    #[test]
    fn resize_crop_flip_scale_by_hand() {
        let k = Intrinsics::new(700.0, 710.0, 600.0, 180.0);
        // 1241×376 → 416×128.
        let s = k.scaled(416.0 / 1241.0, 128.0 / 376.0);
        assert!((s.fx - 700.0 * 416.0 / 1241.0).abs() < 1e-12);
        assert!((s.fy - 710.0 * 128.0 / 376.0).abs() < 1e-12);
        assert!((s.cx - 600.0 * 416.0 / 1241.0).abs() < 1e-12);
        assert!((s.cy - 180.0 * 128.0 / 376.0).abs() < 1e-12);
        let c = k.cropped(10.0, 4.0);
        assert_eq!(c, Intrinsics::new(700.0, 710.0, 590.0, 176.0));
        let f = k.flipped(1241.0);
        assert_eq!(f, Intrinsics::new(700.0, 710.0, 641.0, 180.0));
        assert_eq!(k.at_scale(0), k);
        assert_eq!(k.at_scale(3), Intrinsics::new(87.5, 88.75, 75.0, 22.5));
    }

    #[test]
    fn matrix_and_inverse() {
        let k = Intrinsics::new(500.0, 400.0, 320.0, 240.0);
        let m = k.matrix();
        assert_eq!(m[(0, 0)], 500.0);
        assert_eq!(m[(1, 2)], 240.0);
        assert_eq!(m[(2, 2)], 1.0);
        assert_eq!(m[(1, 0)], 0.0);
        let prod = m * k.inverse_matrix().unwrap();
        assert!((prod - Matrix3::identity()).abs().max() < 1e-15);
    }

    #[test]
    fn singular_intrinsics_is_an_error() {
        let err = Intrinsics::new(0.0, 400.0, 320.0, 240.0)
            .inverse_matrix()
            .unwrap_err();
        assert!(err.to_string().contains("singular"), "{err}");
        let err = Intrinsics::new(f64::NAN, 400.0, 320.0, 240.0)
            .inverse_matrix()
            .unwrap_err();
        assert!(err.to_string().contains("non-finite"), "{err}");
    }

    #[test]
    fn tensor_is_row_major_f32() {
        let k = Intrinsics::new(500.0, 400.0, 320.0, 240.0);
        let t = k.to_tensor(&Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[3, 3]);
        assert_eq!(t.dtype(), candle_core::DType::F32);
        let v: Vec<Vec<f32>> = t.to_vec2().unwrap();
        assert_eq!(
            v,
            vec![
                vec![500.0, 0.0, 320.0],
                vec![0.0, 400.0, 240.0],
                vec![0.0, 0.0, 1.0]
            ]
        );
    }
}
