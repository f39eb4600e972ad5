//! Batched, differentiable inverse warp on candle tensors (PROTOCOLS.md §1, §3): pose vectors to
//! 4×4 matrices, back-projection, projection, bilinear sampling and the full view synthesis.
//!
//! Every function works for `DType::F32` and `DType::F64` (the f64 path is what the
//! finite-difference tests use). The bilinear sampler is a fused `CustomOp2` with its own CPU
//! forward and backward; on any other device the stock-op reference is used instead, so only
//! the sampler needs a kernel for a CUDA build.

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Tensor,
};
use nalgebra::Matrix3;
use rayon::prelude::*;

/// The projection clamps camera depth to at least this, so points behind the camera stay finite.
pub const MIN_PROJECTED_DEPTH: f64 = 1e-3;

/// Sample points this far (in pixels) outside `[0, W−1] × [0, H−1]` still count as valid, so
/// f32 round-off in `K·K⁻¹` does not drop the border pixels of an identity warp.
pub const VALID_TOLERANCE_PX: f64 = 1e-3;

/// Output of `bilinear_sample`.
#[derive(Clone, Debug)]
pub struct SampleOutput {
    /// The sampled image, `[B, C, H, W]` (H, W of the coordinate grid).
    pub sampled: Tensor,
    /// `[B, 1, H, W]`: 1.0 where the sample point lies in `[0, W_img−1] × [0, H_img−1]` (within
    /// `VALID_TOLERANCE_PX`), else 0.0; a constant (no gradient).
    pub valid: Tensor,
}

/// What the bilinear sampler reads outside the image. The validity mask is the same for both:
/// 1 only where the sample point lies inside the image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Padding {
    /// Out-of-image neighbours are 0 (PROTOCOLS §3, SfMLearner). A sample within a pixel of the
    /// border blends toward black.
    #[default]
    Zeros,
    /// Out-of-image neighbours repeat the nearest edge pixel (monodepth2's `border` mode): no
    /// dark fringe whose gradient pushes peripheral depths away so that samples stay inside.
    Border,
}

/// Output of `inverse_warp`.
#[derive(Clone, Debug)]
pub struct WarpOutput {
    /// The source image resampled into the target view, `[B, C, H, W]`.
    pub warped: Tensor,
    /// `[B, 1, H, W]`: 1.0 where the target pixel projects inside the source image; a constant.
    pub valid: Tensor,
}

fn check_float(name: &str, t: &Tensor) -> Result<()> {
    match t.dtype() {
        DType::F32 | DType::F64 => Ok(()),
        other => bail!("{name}: expected dtype f32 or f64, got {other:?}"),
    }
}

fn check_same_dtype(name_a: &str, a: &Tensor, name_b: &str, b: &Tensor) -> Result<()> {
    if a.dtype() != b.dtype() {
        bail!(
            "{name_a} has dtype {:?} but {name_b} has dtype {:?}",
            a.dtype(),
            b.dtype()
        );
    }
    Ok(())
}

fn dims_n<const N: usize>(name: &str, t: &Tensor, layout: &str) -> Result<[usize; N]> {
    match <[usize; N]>::try_from(t.dims()) {
        Ok(d) => Ok(d),
        Err(_) => bail!("{name}: expected shape {layout}, got {:?}", t.dims()),
    }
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
    // R = Rx·Ry·Rz expanded (PROTOCOLS.md §1).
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

/// Homogeneous pixel grid `[3, H·W]`: rows u, v, 1 with integer pixel centres, row-major order.
fn pixel_grid(height: usize, width: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    let n = height * width;
    let mut data = vec![1.0f64; 3 * n];
    for v in 0..height {
        for u in 0..width {
            data[v * width + u] = u as f64;
            data[n + v * width + u] = v as f64;
        }
    }
    Tensor::from_vec(data, (3, n), device)?.to_dtype(dtype)
}

/// Back-projects every pixel: `X = D(p) · K⁻¹ p`, `depth [B, 1, H, W]`, `k_inv [B, 3, 3]`
/// → points `[B, 3, H·W]` (pixel order row-major).
pub fn pixel_to_cam(depth: &Tensor, k_inv: &Tensor) -> Result<Tensor> {
    check_float("depth", depth)?;
    check_same_dtype("depth", depth, "k_inv", k_inv)?;
    let [b, one, h, w] = dims_n::<4>("depth", depth, "[B, 1, H, W]")?;
    if one != 1 {
        bail!("depth: expected shape [B, 1, H, W], got {:?}", depth.dims());
    }
    let [bk, r, c] = dims_n::<3>("k_inv", k_inv, "[B, 3, 3]")?;
    if (bk, r, c) != (b, 3, 3) {
        bail!("k_inv: expected shape [{b}, 3, 3], got {:?}", k_inv.dims());
    }
    let grid = pixel_grid(h, w, depth.dtype(), depth.device())?;
    let rays = k_inv.contiguous()?.broadcast_matmul(&grid)?;
    rays.broadcast_mul(&depth.reshape((b, 1, h * w))?)
}

/// Projects points `[B, 3, N]` with `proj [B, 3, 4]` (`K·[R | t]`) to pixel coordinates
/// `[B, H, W, 2]` (x, y), `N = H·W`; camera depth is clamped to ≥ `MIN_PROJECTED_DEPTH`.
pub fn cam_to_pixel(points: &Tensor, proj: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    check_float("points", points)?;
    check_same_dtype("points", points, "proj", proj)?;
    let [b, three, n] = dims_n::<3>("points", points, "[B, 3, N]")?;
    if three != 3 || n != height * width {
        bail!(
            "points: expected shape [B, 3, {}] for a {height}×{width} grid, got {:?}",
            height * width,
            points.dims()
        );
    }
    let [bp, r, c] = dims_n::<3>("proj", proj, "[B, 3, 4]")?;
    if (bp, r, c) != (b, 3, 4) {
        bail!("proj: expected shape [{b}, 3, 4], got {:?}", proj.dims());
    }
    let rot = proj.narrow(2, 0, 3)?.contiguous()?;
    let trans = proj.narrow(2, 3, 1)?;
    let cam = rot.matmul(&points.contiguous()?)?.broadcast_add(&trans)?;
    let x = cam.narrow(1, 0, 1)?;
    let y = cam.narrow(1, 1, 1)?;
    let z = cam.narrow(1, 2, 1)?.maximum(MIN_PROJECTED_DEPTH)?;
    let uv = Tensor::cat(&[&(x / &z)?, &(y / &z)?], 1)?; // [B, 2, N]
    uv.transpose(1, 2)?
        .contiguous()?
        .reshape((b, height, width, 2))
}

/// `cam_to_pixel(pixel_to_cam(depth, k_inv), proj)` as one op (CPU, f32/f64): the per-pixel
/// back-projection, transform, division and clamp of §3 in one pass, and one pass back to the
/// depth and `proj` (`k_inv` is a constant, as in [`pixel_to_cam`]'s callers). The composite
/// was a dozen full-size tensor ops (and their gradients) per warp, 12 warps per training step.
pub fn project_pixels(depth: &Tensor, k_inv: &Tensor, proj: &Tensor) -> Result<Tensor> {
    check_float("depth", depth)?;
    check_same_dtype("depth", depth, "proj", proj)?;
    let [b, one, h, w] = dims_n::<4>("depth", depth, "[B, 1, H, W]")?;
    if one != 1 {
        bail!("depth: expected shape [B, 1, H, W], got {:?}", depth.dims());
    }
    let [bk, r, c] = dims_n::<3>("k_inv", k_inv, "[B, 3, 3]")?;
    if (bk, r, c) != (b, 3, 3) {
        bail!("k_inv: expected shape [{b}, 3, 3], got {:?}", k_inv.dims());
    }
    let [bp, r, c] = dims_n::<3>("proj", proj, "[B, 3, 4]")?;
    if (bp, r, c) != (b, 3, 4) {
        bail!("proj: expected shape [{b}, 3, 4], got {:?}", proj.dims());
    }
    if !matches!(depth.dtype(), DType::F32 | DType::F64) {
        bail!(
            "project_pixels: depth must be f32 or f64, got {:?}",
            depth.dtype()
        );
    }
    let k_inv: Vec<f64> = k_inv
        .detach()
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    let op = Project { k_inv, h, w };
    depth.contiguous()?.apply_op2(&proj.contiguous()?, op)
}

/// The fused projection: `(depth [B,1,H,W], proj [B,3,4])` → coords `[B,H,W,2]`.
struct Project {
    /// `K_tgt⁻¹` per batch item, row-major (a constant).
    k_inv: Vec<f64>,
    h: usize,
    w: usize,
}

impl Project {
    /// Camera ray `K⁻¹ (u, v, 1)` of pixel `(u, v)` in batch item `b`.
    #[inline]
    fn ray(&self, b: usize, u: usize, v: usize) -> [f64; 3] {
        let k = &self.k_inv[9 * b..9 * b + 9];
        let (u, v) = (u as f64, v as f64);
        [
            k[0] * u + k[1] * v + k[2],
            k[3] * u + k[4] * v + k[5],
            k[6] * u + k[7] * v + k[8],
        ]
    }

    /// `proj` of batch item `b` in f64.
    fn proj_of<T: Real>(proj: &[T], b: usize) -> [f64; 12] {
        std::array::from_fn(|k| proj[12 * b + k].to_f64())
    }

    /// Pixel `(u, v)` of batch item `b` at depth `d`: its ray, its point `X = d·ray` and
    /// `cam = P[:, :3] X + P[:, 3]` (before the depth clamp).
    #[inline]
    fn point(
        &self,
        p: &[f64; 12],
        b: usize,
        u: usize,
        v: usize,
        d: f64,
    ) -> ([f64; 3], [f64; 3], [f64; 3]) {
        let r = self.ray(b, u, v);
        let x = [d * r[0], d * r[1], d * r[2]];
        let cam = std::array::from_fn(|i| {
            p[4 * i] * x[0] + p[4 * i + 1] * x[1] + p[4 * i + 2] * x[2] + p[4 * i + 3]
        });
        (r, x, cam)
    }

    fn forward<T: Real>(&self, depth: &[T], proj: &[T]) -> Vec<T> {
        let (h, w) = (self.h, self.w);
        let mut out = vec![T::from_f64(0.0); depth.len() * 2];
        out.par_chunks_mut(2 * w).enumerate().for_each(|(row, o)| {
            let (b, v) = (row / h, row % h);
            let p = Self::proj_of(proj, b);
            for u in 0..w {
                let (_, _, cam) = self.point(&p, b, u, v, depth[row * w + u].to_f64());
                let z = cam[2].max(MIN_PROJECTED_DEPTH);
                o[2 * u] = T::from_f64(cam[0] / z);
                o[2 * u + 1] = T::from_f64(cam[1] / z);
            }
        });
        out
    }

    /// Gradients to the depth `[B,1,H,W]` and to `proj` `[B,3,4]` from the coords' gradient.
    fn backward<T: Real>(&self, depth: &[T], proj: &[T], grad: &[T]) -> (Vec<T>, Vec<T>) {
        let (h, w) = (self.h, self.w);
        let mut g_depth = vec![T::from_f64(0.0); depth.len()];
        // Per image row: its contribution to that image's proj gradient (summed in order).
        let rows: Vec<[f64; 12]> = g_depth
            .par_chunks_mut(w)
            .enumerate()
            .map(|(row, gd)| {
                let (b, v) = (row / h, row % h);
                let p = Self::proj_of(proj, b);
                let mut gp = [0.0f64; 12];
                for u in 0..w {
                    let (r, x, [cx, cy, cz]) = self.point(&p, b, u, v, depth[row * w + u].to_f64());
                    let clamped = cz < MIN_PROJECTED_DEPTH;
                    let z = if clamped { MIN_PROJECTED_DEPTH } else { cz };
                    let (gx, gy) = (
                        grad[2 * (row * w + u)].to_f64(),
                        grad[2 * (row * w + u) + 1].to_f64(),
                    );
                    let gc = [
                        gx / z,
                        gy / z,
                        if clamped {
                            0.0
                        } else {
                            -(gx * cx + gy * cy) / (z * z)
                        },
                    ];
                    // cam = P[:, :3] X + P[:, 3]; X = d · ray.
                    let mut gxv = [0.0f64; 3];
                    for i in 0..3 {
                        for j in 0..3 {
                            gp[4 * i + j] += gc[i] * x[j];
                            gxv[j] += p[4 * i + j] * gc[i];
                        }
                        gp[4 * i + 3] += gc[i];
                    }
                    gd[u] = T::from_f64(gxv[0] * r[0] + gxv[1] * r[1] + gxv[2] * r[2]);
                }
                gp
            })
            .collect();
        let batch = depth.len() / (h * w).max(1);
        let mut g_proj = vec![0.0f64; 12 * batch];
        for (row, gp) in rows.iter().enumerate() {
            let b = row / h;
            for k in 0..12 {
                g_proj[12 * b + k] += gp[k];
            }
        }
        (g_depth, g_proj.into_iter().map(T::from_f64).collect())
    }
}

impl CustomOp2 for Project {
    fn name(&self) -> &'static str {
        "project-pixels"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = dims4(l1, "depth")?;
        let shape = Shape::from((d[0], self.h, self.w, 2));
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(p)) => f32::into_storage(self.forward(
                contiguous_slice(a, l1, "depth")?,
                contiguous_slice(p, l2, "proj")?,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(p)) => f64::into_storage(self.forward(
                contiguous_slice(a, l1, "depth")?,
                contiguous_slice(p, l2, "proj")?,
            )),
            _ => bail!("project_pixels: depth and proj must both be f32 or both f64"),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        depth: &Tensor,
        proj: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (gd, gp) = match (depth.dtype(), proj.dtype()) {
            (DType::F32, DType::F32) => {
                let (d, p, g) = (
                    depth.flatten_all()?.to_vec1::<f32>()?,
                    proj.flatten_all()?.to_vec1::<f32>()?,
                    grad.flatten_all()?.to_vec1::<f32>()?,
                );
                let (a, b) = self.backward(&d, &p, &g);
                (
                    Tensor::from_vec(a, depth.shape(), depth.device())?,
                    Tensor::from_vec(b, proj.shape(), proj.device())?,
                )
            }
            (DType::F64, DType::F64) => {
                let (d, p, g) = (
                    depth.flatten_all()?.to_vec1::<f64>()?,
                    proj.flatten_all()?.to_vec1::<f64>()?,
                    grad.flatten_all()?.to_vec1::<f64>()?,
                );
                let (a, b) = self.backward(&d, &p, &g);
                (
                    Tensor::from_vec(a, depth.shape(), depth.device())?,
                    Tensor::from_vec(b, proj.shape(), proj.device())?,
                )
            }
            _ => bail!("project_pixels: depth and proj must both be f32 or both f64"),
        };
        Ok((Some(gd), Some(gp)))
    }
}

/// 1.0 where the sample point is inside `[0, W−1] × [0, H−1]`, as `[B, 1, Ho, Wo]` (constant).
fn validity_mask(coords: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let c = coords.detach();
    let x = c.narrow(3, 0, 1)?;
    let y = c.narrow(3, 1, 1)?;
    let tol = VALID_TOLERANCE_PX;
    let inside = (x.ge(-tol)? * x.le((width as f64) - 1.0 + tol)?)?;
    let inside = (inside * y.ge(-tol)?)?;
    let inside = (inside * y.le((height as f64) - 1.0 + tol)?)?;
    inside
        .to_dtype(coords.dtype())?
        .permute((0, 3, 1, 2))?
        .contiguous()
}

fn check_sample_inputs(image: &Tensor, coords: &Tensor) -> Result<([usize; 4], [usize; 4])> {
    check_float("image", image)?;
    check_same_dtype("image", image, "coords", coords)?;
    let di = dims_n::<4>("image", image, "[B, C, H, W]")?;
    let dc = dims_n::<4>("coords", coords, "[B, H, W, 2]")?;
    if dc[3] != 2 || dc[0] != di[0] {
        bail!(
            "coords: expected shape [{}, H, W, 2], got {:?}",
            di[0],
            coords.dims()
        );
    }
    if image.device().location() != coords.device().location() {
        bail!("image and coords are on different devices");
    }
    Ok((di, dc))
}

/// Samples `image [B, C, Hi, Wi]` bilinearly at pixel coordinates `coords [B, Ho, Wo, 2]` (x, y);
/// out-of-image neighbours contribute 0. Gradients reach the image and the coordinates.
/// Fused CPU kernel; other devices fall back to `bilinear_sample_reference`.
pub fn bilinear_sample(image: &Tensor, coords: &Tensor) -> Result<SampleOutput> {
    bilinear_sample_padded(image, coords, Padding::Zeros)
}

/// [`bilinear_sample`] with the out-of-image rule `padding`.
pub fn bilinear_sample_padded(
    image: &Tensor,
    coords: &Tensor,
    padding: Padding,
) -> Result<SampleOutput> {
    let (di, _) = check_sample_inputs(image, coords)?;
    if !image.device().is_cpu() {
        return bilinear_sample_reference_padded(image, coords, padding);
    }
    let image = image.contiguous()?;
    let coords = coords.contiguous()?;
    let sampled = image.apply_op2(&coords, BilinearSample { padding })?;
    let valid = coords.apply_op1_no_bwd(&Validity {
        height: di[2],
        width: di[3],
    })?;
    Ok(SampleOutput { sampled, valid })
}

/// [`validity_mask`] in one pass over the coords (CPU): `[B,Ho,Wo,2]` → `[B,1,Ho,Wo]`.
struct Validity {
    height: usize,
    width: usize,
}

impl Validity {
    fn run<T: Real>(&self, coords: &[T]) -> Vec<T> {
        let tol = VALID_TOLERANCE_PX;
        let (xmax, ymax) = (
            self.width as f64 - 1.0 + tol,
            self.height as f64 - 1.0 + tol,
        );
        coords
            .par_chunks(2 * 4096)
            .flat_map_iter(|c| {
                c.chunks_exact(2).map(move |p| {
                    let (x, y) = (p[0].to_f64(), p[1].to_f64());
                    let inside = x >= -tol && x <= xmax && y >= -tol && y <= ymax;
                    T::from_f64(if inside { 1.0 } else { 0.0 })
                })
            })
            .collect()
    }
}

impl candle_core::CustomOp1 for Validity {
    fn name(&self) -> &'static str {
        "sample-validity"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = dims4(layout, "coords")?;
        let shape = Shape::from((d[0], 1, d[1], d[2]));
        let out = match storage {
            CpuStorage::F32(c) => {
                f32::into_storage(self.run(contiguous_slice(c, layout, "coords")?))
            }
            CpuStorage::F64(c) => {
                f64::into_storage(self.run(contiguous_slice(c, layout, "coords")?))
            }
            _ => bail!("sample validity: coords must be f32 or f64"),
        };
        Ok((out, shape))
    }
}

/// Stock-op bilinear sampler (floor as a constant, weights from the fractional parts, gather of
/// the four neighbours, `where_cond` for out-of-image ones): the oracle for the fused kernel.
pub fn bilinear_sample_reference(image: &Tensor, coords: &Tensor) -> Result<SampleOutput> {
    bilinear_sample_reference_padded(image, coords, Padding::Zeros)
}

/// [`bilinear_sample_reference`] with the out-of-image rule `padding` (border: the neighbour
/// indices are clamped to the image).
pub fn bilinear_sample_reference_padded(
    image: &Tensor,
    coords: &Tensor,
    padding: Padding,
) -> Result<SampleOutput> {
    let ([b, c, hi, wi], [_, ho, wo, _]) = check_sample_inputs(image, coords)?;
    let n = ho * wo;
    let x = coords.narrow(3, 0, 1)?.reshape((b, 1, n))?;
    let y = coords.narrow(3, 1, 1)?.reshape((b, 1, n))?;
    let x0 = x.detach().floor()?;
    let y0 = y.detach().floor()?;
    let a = (&x - &x0)?;
    let bw = (&y - &y0)?;
    let one_minus_a = a.affine(-1.0, 1.0)?;
    let one_minus_b = bw.affine(-1.0, 1.0)?;
    let flat = image.contiguous()?.reshape((b, c, hi * wi))?;
    let zeros = a.zeros_like()?;
    let mut acc: Option<Tensor> = None;
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let mut xi = (&x0 + dx)?;
        let mut yi = (&y0 + dy)?;
        if padding == Padding::Border {
            xi = xi.clamp(0.0, (wi as f64) - 1.0)?;
            yi = yi.clamp(0.0, (hi as f64) - 1.0)?;
        }
        let inside = (xi.ge(0.0)? * xi.le((wi as f64) - 1.0)?)?;
        let inside = (inside * yi.ge(0.0)?)?;
        let inside = (inside * yi.le((hi as f64) - 1.0)?)?;
        let lin = ((yi * (wi as f64))? + xi)?;
        let lin = inside.where_cond(&lin, &zeros)?.to_dtype(DType::U32)?;
        let idx = lin.broadcast_as((b, c, n))?.contiguous()?;
        let gathered = flat.gather(&idx, 2)?;
        let wx = if dx == 0.0 { &one_minus_a } else { &a };
        let wy = if dy == 0.0 { &one_minus_b } else { &bw };
        let weight = inside.where_cond(&(wx * wy)?, &zeros)?;
        let term = gathered.broadcast_mul(&weight)?;
        acc = Some(match acc {
            None => term,
            Some(s) => (s + term)?,
        });
    }
    let sampled = acc.expect("four taps").reshape((b, c, ho, wo))?;
    let valid = validity_mask(coords, hi, wi)?;
    Ok(SampleOutput { sampled, valid })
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
    let [bd, one, h, w] = dims_n::<4>("target_depth", target_depth, "[B, 1, H, W]")?;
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
    let coords = if target_depth.device().is_cpu() {
        project_pixels(target_depth, &k_inv, &proj)?
    } else {
        cam_to_pixel(&pixel_to_cam(target_depth, &k_inv)?, &proj, h, w)?
    };
    let s = bilinear_sample_padded(source, &coords, padding)?;
    Ok(WarpOutput {
        warped: s.sampled,
        valid: s.valid,
    })
}

// ---------------------------------------------------------------------------------------------
// Fused bilinear sampler (CPU).

/// Element types the fused kernel runs on; arithmetic is done in f64.
trait Real: Copy + Send + Sync + 'static {
    fn to_f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
    fn into_storage(v: Vec<Self>) -> CpuStorage;
}

impl Real for f32 {
    fn to_f64(self) -> f64 {
        self as f64
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn into_storage(v: Vec<Self>) -> CpuStorage {
        CpuStorage::F32(v)
    }
}

impl Real for f64 {
    fn to_f64(self) -> f64 {
        self
    }
    fn from_f64(v: f64) -> Self {
        v
    }
    fn into_storage(v: Vec<Self>) -> CpuStorage {
        CpuStorage::F64(v)
    }
}

/// The four neighbours of a sample point, in the order (x0,y0), (x0+1,y0), (x0,y0+1),
/// (x0+1,y0+1): flat index (None when outside the image) and bilinear weight.
struct Taps {
    index: [Option<usize>; 4],
    weight: [f64; 4],
    a: f64,
    b: f64,
}

#[inline]
fn taps(x: f64, y: f64, height: usize, width: usize, padding: Padding) -> Option<Taps> {
    if !x.is_finite() || !y.is_finite() {
        return None;
    }
    let x0 = x.floor();
    let y0 = y.floor();
    let a = x - x0;
    let b = y - y0;
    let (xi, yi) = (x0 as i64, y0 as i64);
    let border = padding == Padding::Border && height > 0 && width > 0;
    let at = |dx: i64, dy: i64| {
        let (mut u, mut v) = (xi.saturating_add(dx), yi.saturating_add(dy));
        if border {
            u = u.clamp(0, width as i64 - 1);
            v = v.clamp(0, height as i64 - 1);
        }
        (u >= 0 && v >= 0 && (u as u64) < width as u64 && (v as u64) < height as u64)
            .then(|| v as usize * width + u as usize)
    };
    Some(Taps {
        index: [at(0, 0), at(1, 0), at(0, 1), at(1, 1)],
        weight: [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b],
        a,
        b,
    })
}

fn contiguous_slice<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("bilinear sampler: {what} must be contiguous"),
    }
}

fn dims4(layout: &Layout, what: &str) -> Result<[usize; 4]> {
    match <[usize; 4]>::try_from(layout.shape().dims()) {
        Ok(d) => Ok(d),
        Err(_) => bail!(
            "bilinear sampler: {what} must have rank 4, got {:?}",
            layout.shape()
        ),
    }
}

/// Forward: `image [B,C,Hi,Wi]`, `coords [B,Ho,Wo,2]` → `[B,C,Ho,Wo]`.
struct BilinearSample {
    padding: Padding,
}

fn sample_fwd<T: Real>(
    img: &[T],
    coords: &[T],
    di: [usize; 4],
    dc: [usize; 4],
    padding: Padding,
) -> Vec<T> {
    let [b, c, hi, wi] = di;
    let [_, ho, wo, _] = dc;
    // One task per (batch, output row): the taps are computed once and reused for every channel;
    // each task fills a [C, Wo] block that is then copied into the channel planes.
    let rows: Vec<Vec<T>> = (0..b * ho)
        .into_par_iter()
        .map(|k| {
            let bi = k / ho;
            let crow = &coords[k * wo * 2..(k + 1) * wo * 2];
            let planes = &img[bi * c * hi * wi..(bi + 1) * c * hi * wi];
            let mut block = vec![T::from_f64(0.0); c * wo];
            for col in 0..wo {
                let Some(t) = taps(
                    crow[2 * col].to_f64(),
                    crow[2 * col + 1].to_f64(),
                    hi,
                    wi,
                    padding,
                ) else {
                    continue;
                };
                for ci in 0..c {
                    let plane = &planes[ci * hi * wi..(ci + 1) * hi * wi];
                    let mut acc = 0.0;
                    for j in 0..4 {
                        if let Some(idx) = t.index[j] {
                            acc += t.weight[j] * plane[idx].to_f64();
                        }
                    }
                    block[ci * wo + col] = T::from_f64(acc);
                }
            }
            block
        })
        .collect();
    let mut out = vec![T::from_f64(0.0); b * c * ho * wo];
    for (k, block) in rows.iter().enumerate() {
        let (bi, row) = (k / ho, k % ho);
        for ci in 0..c {
            let dst = ((bi * c + ci) * ho + row) * wo;
            out[dst..dst + wo].copy_from_slice(&block[ci * wo..(ci + 1) * wo]);
        }
    }
    out
}

impl CustomOp2 for BilinearSample {
    fn name(&self) -> &'static str {
        "bilinear-sample"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let di = dims4(l1, "image")?;
        let dc = dims4(l2, "coords")?;
        let out_shape = Shape::from((di[0], di[1], dc[1], dc[2]));
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => f32::into_storage(sample_fwd(
                contiguous_slice(a, l1, "image")?,
                contiguous_slice(b, l2, "coords")?,
                di,
                dc,
                self.padding,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(b)) => f64::into_storage(sample_fwd(
                contiguous_slice(a, l1, "image")?,
                contiguous_slice(b, l2, "coords")?,
                di,
                dc,
                self.padding,
            )),
            _ => bail!("bilinear sampler: image and coords must both be f32 or both f64"),
        };
        Ok((out, out_shape))
    }

    fn bwd(
        &self,
        image: &Tensor,
        coords: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [_, _, hi, wi] = dims_n::<4>("image", image, "[B, C, H, W]")?;
        let grad_res = grad_res.contiguous()?;
        let grad_image = grad_res.apply_op2_no_bwd(
            coords,
            &BilinearGradImage {
                height: hi,
                width: wi,
                padding: self.padding,
            },
        )?;
        let grad_coords = image.apply_op3_no_bwd(
            coords,
            &grad_res,
            &BilinearGradCoords {
                padding: self.padding,
            },
        )?;
        Ok((Some(grad_image), Some(grad_coords)))
    }
}

/// Backward to the image: `(grad_out [B,C,Ho,Wo], coords [B,Ho,Wo,2])` → `[B,C,Hi,Wi]`, the
/// transpose of the sampling (scatter-add of weighted output gradients).
struct BilinearGradImage {
    height: usize,
    width: usize,
    padding: Padding,
}

fn grad_image<T: Real>(
    grad: &[T],
    coords: &[T],
    dg: [usize; 4],
    (hi, wi): (usize, usize),
    padding: Padding,
) -> Vec<T> {
    let [b, c, ho, wo] = dg;
    let mut out = vec![T::from_f64(0.0); b * c * hi * wi];
    // One task per batch item: each owns its C output planes, so the scatter needs no locks,
    // and the taps of a pixel are computed once for all channels.
    out.par_chunks_mut((c * hi * wi).max(1))
        .enumerate()
        .for_each(|(bi, planes)| {
            let g = &grad[bi * c * ho * wo..(bi + 1) * c * ho * wo];
            let cb = &coords[bi * ho * wo * 2..(bi + 1) * ho * wo * 2];
            let mut acc = vec![0.0f64; c * hi * wi];
            for p in 0..ho * wo {
                let Some(t) = taps(cb[2 * p].to_f64(), cb[2 * p + 1].to_f64(), hi, wi, padding)
                else {
                    continue;
                };
                for ci in 0..c {
                    let gv = g[ci * ho * wo + p].to_f64();
                    let plane = &mut acc[ci * hi * wi..(ci + 1) * hi * wi];
                    for j in 0..4 {
                        if let Some(idx) = t.index[j] {
                            plane[idx] += t.weight[j] * gv;
                        }
                    }
                }
            }
            for (o, v) in planes.iter_mut().zip(acc) {
                *o = T::from_f64(v);
            }
        });
    out
}

impl CustomOp2 for BilinearGradImage {
    fn name(&self) -> &'static str {
        "bilinear-sample-grad-image"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dg = dims4(l1, "output gradient")?;
        let shape = Shape::from((dg[0], dg[1], self.height, self.width));
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(c)) => f32::into_storage(grad_image(
                contiguous_slice(g, l1, "output gradient")?,
                contiguous_slice(c, l2, "coords")?,
                dg,
                (self.height, self.width),
                self.padding,
            )),
            (CpuStorage::F64(g), CpuStorage::F64(c)) => f64::into_storage(grad_image(
                contiguous_slice(g, l1, "output gradient")?,
                contiguous_slice(c, l2, "coords")?,
                dg,
                (self.height, self.width),
                self.padding,
            )),
            _ => bail!("bilinear sampler backward: mixed dtypes"),
        };
        Ok((out, shape))
    }
}

/// Backward to the coordinates: `(image, coords, grad_out)` → `[B,Ho,Wo,2]`.
struct BilinearGradCoords {
    padding: Padding,
}

fn grad_coords<T: Real>(
    img: &[T],
    coords: &[T],
    grad: &[T],
    (di, dc): ([usize; 4], [usize; 4]),
    padding: Padding,
) -> Vec<T> {
    let [_, c, hi, wi] = di;
    let [b, ho, wo, _] = dc;
    let mut out = vec![T::from_f64(0.0); b * ho * wo * 2];
    out.par_chunks_mut((wo * 2).max(1))
        .enumerate()
        .for_each(|(k, row_out)| {
            let bi = k / ho;
            let row = k % ho;
            let crow = &coords[k * wo * 2..(k + 1) * wo * 2];
            for col in 0..wo {
                let Some(t) = taps(
                    crow[2 * col].to_f64(),
                    crow[2 * col + 1].to_f64(),
                    hi,
                    wi,
                    padding,
                ) else {
                    continue;
                };
                let (mut gx, mut gy) = (0.0, 0.0);
                for ci in 0..c {
                    let plane = &img[(bi * c + ci) * hi * wi..(bi * c + ci + 1) * hi * wi];
                    let g = grad[((bi * c + ci) * ho + row) * wo + col].to_f64();
                    let v: [f64; 4] =
                        std::array::from_fn(|j| t.index[j].map_or(0.0, |i| plane[i].to_f64()));
                    gx += g * ((1.0 - t.b) * (v[1] - v[0]) + t.b * (v[3] - v[2]));
                    gy += g * ((1.0 - t.a) * (v[2] - v[0]) + t.a * (v[3] - v[1]));
                }
                row_out[2 * col] = T::from_f64(gx);
                row_out[2 * col + 1] = T::from_f64(gy);
            }
        });
    out
}

impl CustomOp3 for BilinearGradCoords {
    fn name(&self) -> &'static str {
        "bilinear-sample-grad-coords"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let di = dims4(l1, "image")?;
        let dc = dims4(l2, "coords")?;
        let shape = Shape::from((dc[0], dc[1], dc[2], 2));
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(i), CpuStorage::F32(c), CpuStorage::F32(g)) => {
                f32::into_storage(grad_coords(
                    contiguous_slice(i, l1, "image")?,
                    contiguous_slice(c, l2, "coords")?,
                    contiguous_slice(g, l3, "output gradient")?,
                    (di, dc),
                    self.padding,
                ))
            }
            (CpuStorage::F64(i), CpuStorage::F64(c), CpuStorage::F64(g)) => {
                f64::into_storage(grad_coords(
                    contiguous_slice(i, l1, "image")?,
                    contiguous_slice(c, l2, "coords")?,
                    contiguous_slice(g, l3, "output gradient")?,
                    (di, dc),
                    self.padding,
                ))
            }
            _ => bail!("bilinear sampler backward: mixed dtypes"),
        };
        Ok((out, shape))
    }
}

#[cfg(test)]
mod tests;
