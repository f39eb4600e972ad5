//! Pinhole intrinsics and how they follow image resizing, cropping, flipping and the loss
//! pyramid (docs/protocols.md §3, §5, §6).

use crate::error::GeometryError;
use candle_core::{Device, Tensor};
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

/// Where the principal point goes when an image is resized, flipped or downsampled.
///
/// Pixel centres are integers (docs/protocols.md §3). A resize by `s` that keeps the image's edges
/// (area or half-pixel bilinear, as every resize here does) maps a centre `u` to `(u + ½)·s − ½`,
/// so `cx·s` (the spec's and SfMLearner's rule) puts the principal point `(1 − s)/2` pixels off:
/// 0.375 px at 416 → 104, 0.33 px at 1242 → 416. The photometric loss then prefers a translation
/// tilted by that offset over the focal length (about 0.006 rad at 32×104).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrincipalPoint {
    /// `cx·s`, `cx → W − cx` on a flip, `cx / 2^s` in the pyramid (docs/protocols.md §5, §6).
    #[default]
    Scaled,
    /// `(cx + ½)·s − ½`, `cx → W − 1 − cx`: exactly where the resize moves the optical axis.
    PixelCentres,
}

impl PrincipalPoint {
    /// Parses `scaled` or `pixel_centres` (the CLI's spelling).
    pub fn parse(text: &str) -> Result<Self, String> {
        match text {
            "scaled" => Ok(PrincipalPoint::Scaled),
            "pixel_centres" | "pixel-centres" => Ok(PrincipalPoint::PixelCentres),
            other => Err(format!(
                "principal point '{other}': expected scaled or pixel_centres"
            )),
        }
    }

    /// The principal-point coordinate `c` after a resize by `s` along its axis.
    pub fn resize(self, c: f64, s: f64) -> f64 {
        match self {
            PrincipalPoint::Scaled => c * s,
            PrincipalPoint::PixelCentres => (c + 0.5) * s - 0.5,
        }
    }
}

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

    /// After resizing the image by `sx` along x and `sy` along y, the principal point moved
    /// by `pp` (`PrincipalPoint::Scaled` is [`Intrinsics::scaled`]).
    pub fn resized(&self, sx: f64, sy: f64, pp: PrincipalPoint) -> Self {
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: pp.resize(self.cx, sx),
            cy: pp.resize(self.cy, sy),
        }
    }

    /// After a horizontal flip of an image `width` pixels wide, under `pp`.
    pub fn flipped_with(&self, width: f64, pp: PrincipalPoint) -> Self {
        match pp {
            PrincipalPoint::Scaled => self.flipped(width),
            PrincipalPoint::PixelCentres => Self {
                cx: width - 1.0 - self.cx,
                ..*self
            },
        }
    }

    /// At pyramid scale `s` (image area-downsampled by 2^s), under `pp`.
    pub fn at_scale_with(&self, s: u32, pp: PrincipalPoint) -> Self {
        let f = 0.5f64.powi(s as i32);
        self.resized(f, f, pp)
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
    /// (the SfMLearner convention of docs/protocols.md §5).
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
    fn pixel_centre_principal_point_follows_the_resize() {
        let pp = PrincipalPoint::PixelCentres;
        // The synthetic world: 416×128 with the axis at the image centre (207.5, 63.5).
        let k = Intrinsics::new(243.568, 243.568, 207.5, 63.5);
        let r = k.resized(0.25, 0.25, pp);
        // The centre of a 104×32 image is (51.5, 15.5); `scaled` puts it at (51.875, 15.875).
        assert_eq!((r.cx, r.cy), (51.5, 15.5));
        let naive = k.resized(0.25, 0.25, PrincipalPoint::Scaled);
        assert_eq!(naive, k.scaled(0.25, 0.25));
        assert_eq!((naive.cx, naive.cy), (51.875, 15.875));
        assert_eq!(r.fx, naive.fx);
        // Pyramid: 104×32 → 52×16 keeps the axis at the centre (25.5, 7.5).
        let p = r.at_scale_with(1, pp);
        assert_eq!((p.cx, p.cy), (25.5, 7.5));
        assert_eq!(r.at_scale_with(2, PrincipalPoint::Scaled), r.at_scale(2));
        // A flip mirrors about the centre: the centre stays put, 10 → W − 1 − 10.
        assert_eq!(r.flipped_with(104.0, pp).cx, 51.5);
        assert_eq!(
            Intrinsics::new(1.0, 1.0, 10.0, 5.0)
                .flipped_with(104.0, pp)
                .cx,
            93.0
        );
        assert_eq!(
            r.flipped_with(104.0, PrincipalPoint::Scaled),
            r.flipped(104.0)
        );
        // Round trip: enlarging back restores the original.
        let back = r.resized(4.0, 4.0, pp);
        assert!((back.cx - 207.5).abs() < 1e-12 && (back.cy - 63.5).abs() < 1e-12);
        assert_eq!(PrincipalPoint::parse("pixel_centres"), Ok(pp));
        assert_eq!(PrincipalPoint::parse("scaled"), Ok(PrincipalPoint::Scaled));
        assert!(PrincipalPoint::parse("centre")
            .unwrap_err()
            .contains("expected scaled"));
        assert_eq!(serde_json::to_string(&pp).unwrap(), "\"pixel_centres\"");
    }

    /// Where a 1-D area resize moves a pixel-centre coordinate, measured on the resampled
    /// image itself: the centroid of a single bright source pixel.
    #[test]
    fn pixel_centre_rule_matches_a_box_filter_centroid() {
        let (n_in, n_out) = (16usize, 4usize);
        let s = n_out as f64 / n_in as f64;
        for src in 0..n_in {
            // Box filter: output o averages inputs [o/s, (o+1)/s).
            let w: Vec<f64> = (0..n_out)
                .map(|o| {
                    if (src as f64 * s).floor() as usize == o {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            let centroid: f64 = w.iter().enumerate().map(|(o, v)| o as f64 * v).sum::<f64>();
            // The pixel's own centre lands within the output pixel whose centre the rule gives
            // for the middle of its 4-pixel block.
            let block_mid = (src / 4) as f64 * 4.0 + 1.5;
            assert_eq!(PrincipalPoint::PixelCentres.resize(block_mid, s), centroid);
        }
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
