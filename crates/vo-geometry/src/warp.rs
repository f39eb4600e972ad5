//! Batched, differentiable inverse warp on candle tensors (docs/protocols.md §1, §3): pose vectors
//! to 4×4 matrices, back-projection, projection, bilinear sampling and the full view synthesis.
//! Implements eqs. (1), (4)–(6) of docs/protocols.md.
//!
//! Every function works for `DType::F32` and `DType::F64` (the f64 path is what the
//! finite-difference tests use). The projection and the bilinear sampler are fused custom ops of
//! `vo_kernels` (`project`, `sampler`) with their own CPU forward and backward; on any other
//! device their stock-op references run instead, so only those ops need a kernel for a CUDA
//! build.

use candle_core::{bail, DType, Result, Tensor};
use nalgebra::Matrix3;
use vo_kernels::common::{check_float, check_same_dtype, dims_n};
use vo_kernels::sampler;

pub use vo_kernels::project::{
    cam_to_pixel, pixel_to_cam, project_pixels, MIN_PROJECTED_DEPTH, VALID_TOLERANCE_PX,
};
pub use vo_kernels::sampler::{bilinear_sample, bilinear_sample_reference, SampleOutput};

/// What the bilinear sampler reads outside the image. The validity mask is the same for both:
/// 1 only where the sample point lies inside the image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Padding {
    /// Out-of-image neighbours are 0 (docs/protocols.md §3, SfMLearner). A sample within a pixel of
    /// the border blends toward black.
    #[default]
    Zeros,
    /// Out-of-image neighbours repeat the nearest edge pixel (monodepth2's `border` mode): no
    /// dark fringe whose gradient pushes peripheral depths away so that samples stay inside.
    Border,
}

// The config value (serde, in run configs) maps onto the kernel's own rule: vo-kernels stays
// free of serde.
impl From<Padding> for sampler::Padding {
    #[inline]
    fn from(p: Padding) -> Self {
        match p {
            Padding::Zeros => sampler::Padding::Zeros,
            Padding::Border => sampler::Padding::Border,
        }
    }
}

/// Output of `inverse_warp`.
#[derive(Clone, Debug)]
pub struct WarpOutput {
    /// The source image resampled into the target view, `[B, C, H, W]`.
    pub warped: Tensor,
    /// `[B, 1, H, W]`: 1.0 where the target pixel projects inside the source image; a constant.
    pub valid: Tensor,
}

/// `[B, 6]` pose vectors `(tx, ty, tz, rx, ry, rz)` to `[B, 4, 4]` matrices with
/// `R = Rx·Ry·Rz` (differentiable; stock ops only).
pub fn pose_vec_to_mat(pose_vec: &Tensor) -> Result<Tensor> {
    check_float("pose_vec", pose_vec)?;
    let [b, six] = dims_n::<2>("pose_vec", pose_vec, "[B, 6]")?;
    if six != 6 {
        bail!("pose_vec: expected shape [B, 6], got {:?}", pose_vec.dims());
    }
    let col = |i: usize| pose_vec.narrow(1, i, 1);
    let (tx, ty, tz) = (col(0)?, col(1)?, col(2)?);
    let (rx, ry, rz) = (col(3)?, col(4)?, col(5)?);
    let (sx, cx) = (rx.sin()?, rx.cos()?);
    let (sy, cy) = (ry.sin()?, ry.cos()?);
    let (sz, cz) = (rz.sin()?, rz.cos()?);
    // R = Rx·Ry·Rz expanded (docs/protocols.md §1).
    let sx_sy = (&sx * &sy)?;
    let cx_sy = (&cx * &sy)?;
    let r00 = (&cy * &cz)?;
    let r01 = (&cy * &sz)?.neg()?;
    let r02 = sy.clone();
    let r10 = ((&cx * &sz)? + (&sx_sy * &cz)?)?;
    let r11 = ((&cx * &cz)? - (&sx_sy * &sz)?)?;
    let r12 = (&sx * &cy)?.neg()?;
    let r20 = ((&sx * &sz)? - (&cx_sy * &cz)?)?;
    let r21 = ((&sx * &cz)? + (&cx_sy * &sz)?)?;
    let r22 = (&cx * &cy)?;
    let zero = Tensor::zeros((b, 1), pose_vec.dtype(), pose_vec.device())?;
    let one = Tensor::ones((b, 1), pose_vec.dtype(), pose_vec.device())?;
    let row0 = Tensor::cat(&[&r00, &r01, &r02, &tx], 1)?;
    let row1 = Tensor::cat(&[&r10, &r11, &r12, &ty], 1)?;
    let row2 = Tensor::cat(&[&r20, &r21, &r22, &tz], 1)?;
    let row3 = Tensor::cat(&[&zero, &zero, &zero, &one], 1)?;
    Tensor::stack(&[&row0, &row1, &row2, &row3], 1)
}

/// Batched product `a · b` of `[B, 4, 4]` transforms (apply `b` first).
pub fn compose_mats(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let [ba, ra, ca] = dims_n::<3>("compose_mats lhs", a, "[B, 4, 4]")?;
    let [bb, rb, cb] = dims_n::<3>("compose_mats rhs", b, "[B, 4, 4]")?;
    if (ra, ca, rb, cb) != (4, 4, 4, 4) || ba != bb {
        bail!(
            "compose_mats: expected two [B, 4, 4] tensors, got {:?} and {:?}",
            a.dims(),
            b.dims()
        );
    }
    check_same_dtype("compose_mats lhs", a, "compose_mats rhs", b)?;
    a.contiguous()?.matmul(&b.contiguous()?)
}

/// [`bilinear_sample`] with the out-of-image rule `padding`.
pub fn bilinear_sample_padded(
    image: &Tensor,
    coords: &Tensor,
    padding: Padding,
) -> Result<SampleOutput> {
    sampler::bilinear_sample_padded(image, coords, padding.into())
}

/// [`bilinear_sample_reference`] with the out-of-image rule `padding` (border: the neighbour
/// indices are clamped to the image).
pub fn bilinear_sample_reference_padded(
    image: &Tensor,
    coords: &Tensor,
    padding: Padding,
) -> Result<SampleOutput> {
    sampler::bilinear_sample_reference_padded(image, coords, padding.into())
}

/// Inverse 3×3 of each `[B, 3, 3]` matrix, as a constant tensor of the same dtype and device.
fn batched_inverse_3x3(k: &Tensor) -> Result<Tensor> {
    let rows: Vec<Vec<Vec<f64>>> = k.detach().to_dtype(DType::F64)?.to_vec3()?;
    let mut out = Vec::with_capacity(rows.len() * 9);
    for (i, m) in rows.iter().enumerate() {
        let mat = Matrix3::from_fn(|r, c| m[r][c]);
        let inv = match mat.try_inverse() {
            Some(inv) if inv.iter().all(|v| v.is_finite()) => inv,
            _ => bail!("intrinsics[{i}] is singular or non-finite: {m:?}"),
        };
        out.extend((0..3).flat_map(|r| (0..3).map(move |c| inv[(r, c)])));
    }
    Tensor::from_vec(out, (rows.len(), 3, 3), k.device())?.to_dtype(k.dtype())
}

/// Synthesises the target view from `source [B, C, Hs, Ws]`, with `target_depth [B, 1, H, W]`,
/// `t_tgt_to_src [B, 4, 4]` (`X_s = R·X_t + t`) and one intrinsics `[B, 3, 3]` for both views.
pub fn inverse_warp(
    source: &Tensor,
    target_depth: &Tensor,
    t_tgt_to_src: &Tensor,
    intrinsics: &Tensor,
) -> Result<WarpOutput> {
    inverse_warp_padded(
        source,
        target_depth,
        t_tgt_to_src,
        intrinsics,
        Padding::Zeros,
    )
}

/// [`inverse_warp`] with the sampler's out-of-image rule `padding`.
pub fn inverse_warp_padded(
    source: &Tensor,
    target_depth: &Tensor,
    t_tgt_to_src: &Tensor,
    intrinsics: &Tensor,
    padding: Padding,
) -> Result<WarpOutput> {
    warp_impl(
        source,
        target_depth,
        t_tgt_to_src,
        intrinsics,
        intrinsics,
        padding,
    )
}

/// As `inverse_warp`, with separate target and source intrinsics (e.g. a stereo pair whose
/// principal points differ): `X_t = D·K_tgt⁻¹ p_t`, `p_s ~ K_src (R X_t + t)`.
/// Gradients reach the source, the depth, the pose and `k_src`; `k_tgt` is treated as a constant.
pub fn inverse_warp_with_source_k(
    source: &Tensor,
    target_depth: &Tensor,
    t_tgt_to_src: &Tensor,
    k_tgt: &Tensor,
    k_src: &Tensor,
) -> Result<WarpOutput> {
    warp_impl(
        source,
        target_depth,
        t_tgt_to_src,
        k_tgt,
        k_src,
        Padding::Zeros,
    )
}

fn warp_impl(
    source: &Tensor,
    target_depth: &Tensor,
    t_tgt_to_src: &Tensor,
    k_tgt: &Tensor,
    k_src: &Tensor,
    padding: Padding,
) -> Result<WarpOutput> {
    check_float("source", source)?;
    let [b, _, _, _] = dims_n::<4>("source", source, "[B, C, H, W]")?;
    let [bd, one, _, _] = dims_n::<4>("target_depth", target_depth, "[B, 1, H, W]")?;
    if bd != b || one != 1 {
        bail!(
            "target_depth: expected shape [{b}, 1, H, W], got {:?}",
            target_depth.dims()
        );
    }
    let [bt, r, c] = dims_n::<3>("t_tgt_to_src", t_tgt_to_src, "[B, 4, 4]")?;
    if (bt, r, c) != (b, 4, 4) {
        bail!(
            "t_tgt_to_src: expected shape [{b}, 4, 4], got {:?}",
            t_tgt_to_src.dims()
        );
    }
    for (name, k) in [("k_tgt", k_tgt), ("k_src", k_src)] {
        let [bk, r, c] = dims_n::<3>(name, k, "[B, 3, 3]")?;
        if (bk, r, c) != (b, 3, 3) {
            bail!("{name}: expected shape [{b}, 3, 3], got {:?}", k.dims());
        }
    }
    check_same_dtype("source", source, "target_depth", target_depth)?;
    check_same_dtype("source", source, "t_tgt_to_src", t_tgt_to_src)?;
    check_same_dtype("source", source, "k_tgt", k_tgt)?;
    check_same_dtype("source", source, "k_src", k_src)?;
    let k_inv = batched_inverse_3x3(k_tgt)?;
    let rt = t_tgt_to_src.narrow(1, 0, 3)?.contiguous()?;
    let proj = k_src.contiguous()?.matmul(&rt)?;
    // Fused on CPU, the stock-op composite elsewhere.
    let coords = project_pixels(target_depth, &k_inv, &proj)?;
    let s = bilinear_sample_padded(source, &coords, padding)?;
    Ok(WarpOutput {
        warped: s.sampled,
        valid: s.valid,
    })
}

#[cfg(test)]
mod tests;
