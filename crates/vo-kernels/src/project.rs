//! Projection of a depth map into another view (docs/protocols.md §3) and the validity of sample
//! points: `X = D(p)·K_tgt⁻¹ p`, `p_s ~ P·X` with `P = K_src·[R | t]` and the camera depth
//! clamped to `MIN_PROJECTED_DEPTH`, as one fused CPU op with its own backward
//! ([`project_pixels`]); [`pixel_to_cam`] and [`cam_to_pixel`] are the same steps in plain
//! candle ops, its reference and the path on other devices. [`sample_validity`] marks the sample
//! points inside the source image.
//! Implements eq. (5) of docs/protocols.md.

use crate::common::{
    check_float, check_same_dtype, contiguous_part, dims4_of_layout, dims_n, Real,
};
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, DType, Device, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

/// The projection clamps camera depth to at least this, so points behind the camera stay finite.
pub const MIN_PROJECTED_DEPTH: f64 = 1e-3;

/// Sample points this far (in pixels) outside `[0, W−1] × [0, H−1]` still count as valid, so
/// f32 round-off in `K·K⁻¹` does not drop the border pixels of an identity warp.
pub const VALID_TOLERANCE_PX: f64 = 1e-3;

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
/// CUDA f32 (feature `cuda`) runs the same op on the GPU; other devices run
/// [`project_pixels_reference`].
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
    #[cfg(feature = "cuda")]
    if crate::cuda::runs_fused(depth) {
        return crate::cuda::project::project_pixels(depth, k_inv, proj);
    }
    if !depth.device().is_cpu() {
        return project_pixels_reference(depth, k_inv, proj);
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

/// [`project_pixels`] in plain candle ops: `cam_to_pixel(pixel_to_cam(depth, k_inv), proj)`.
pub fn project_pixels_reference(depth: &Tensor, k_inv: &Tensor, proj: &Tensor) -> Result<Tensor> {
    let [_, _, h, w] = dims_n::<4>("depth", depth, "[B, 1, H, W]")?;
    cam_to_pixel(&pixel_to_cam(depth, k_inv)?, proj, h, w)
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
        std::array::from_fn(|k| Real::to_f64(proj[12 * b + k]))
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
        let mut out = vec![<T as Real>::from_f64(0.0); depth.len() * 2];
        out.par_chunks_mut(2 * w).enumerate().for_each(|(row, o)| {
            let (b, v) = (row / h, row % h);
            let p = Self::proj_of(proj, b);
            for u in 0..w {
                let (_, _, cam) = self.point(&p, b, u, v, Real::to_f64(depth[row * w + u]));
                let z = cam[2].max(MIN_PROJECTED_DEPTH);
                o[2 * u] = <T as Real>::from_f64(cam[0] / z);
                o[2 * u + 1] = <T as Real>::from_f64(cam[1] / z);
            }
        });
        out
    }

    /// Gradients to the depth `[B,1,H,W]` and to `proj` `[B,3,4]` from the coords' gradient.
    fn backward<T: Real>(&self, depth: &[T], proj: &[T], grad: &[T]) -> (Vec<T>, Vec<T>) {
        let (h, w) = (self.h, self.w);
        let mut g_depth = vec![<T as Real>::from_f64(0.0); depth.len()];
        // Per image row: its contribution to that image's proj gradient (summed in order).
        let rows: Vec<[f64; 12]> = g_depth
            .par_chunks_mut(w)
            .enumerate()
            .map(|(row, gd)| {
                let (b, v) = (row / h, row % h);
                let p = Self::proj_of(proj, b);
                let mut gp = [0.0f64; 12];
                for u in 0..w {
                    let (r, x, [cx, cy, cz]) =
                        self.point(&p, b, u, v, Real::to_f64(depth[row * w + u]));
                    let clamped = cz < MIN_PROJECTED_DEPTH;
                    let z = if clamped { MIN_PROJECTED_DEPTH } else { cz };
                    let (gx, gy) = (
                        Real::to_f64(grad[2 * (row * w + u)]),
                        Real::to_f64(grad[2 * (row * w + u) + 1]),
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
                    gd[u] = <T as Real>::from_f64(gxv[0] * r[0] + gxv[1] * r[1] + gxv[2] * r[2]);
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
        (
            g_depth,
            g_proj.into_iter().map(<T as Real>::from_f64).collect(),
        )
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
        let d = dims4_of_layout(l1, "project_pixels", "depth")?;
        let shape = Shape::from((d[0], self.h, self.w, 2));
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(p)) => f32::into_storage(self.forward(
                contiguous_part(a, l1, "project_pixels", "depth")?,
                contiguous_part(p, l2, "project_pixels", "proj")?,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(p)) => f64::into_storage(self.forward(
                contiguous_part(a, l1, "project_pixels", "depth")?,
                contiguous_part(p, l2, "project_pixels", "proj")?,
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

/// 1.0 where the sample point `coords [B, Ho, Wo, 2]` (x, y) is inside `[0, W−1] × [0, H−1]`
/// (within `VALID_TOLERANCE_PX`), as `[B, 1, Ho, Wo]` (a constant). CPU f32/f64 runs one fused
/// pass; anything else runs [`sample_validity_reference`].
pub fn sample_validity(coords: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let fused = coords.device().is_cpu() && matches!(coords.dtype(), DType::F32 | DType::F64);
    if !fused && !crate::cuda::runs_fused(coords) {
        return sample_validity_reference(coords, height, width);
    }
    coords
        .contiguous()?
        .apply_op1_no_bwd(&Validity { height, width })
}

/// [`sample_validity`] in plain candle ops.
pub fn sample_validity_reference(coords: &Tensor, height: usize, width: usize) -> Result<Tensor> {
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

/// [`sample_validity_reference`] in one pass over the coords (CPU): `[B,Ho,Wo,2]` → `[B,1,Ho,Wo]`.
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
                    let (x, y) = (Real::to_f64(p[0]), Real::to_f64(p[1]));
                    let inside = x >= -tol && x <= xmax && y >= -tol && y <= ymax;
                    <T as Real>::from_f64(if inside { 1.0 } else { 0.0 })
                })
            })
            .collect()
    }
}

impl CustomOp1 for Validity {
    fn name(&self) -> &'static str {
        "sample-validity"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = dims4_of_layout(layout, "sample validity", "coords")?;
        let shape = Shape::from((d[0], 1, d[1], d[2]));
        let out = match storage {
            CpuStorage::F32(c) => f32::into_storage(self.run(contiguous_part(
                c,
                layout,
                "sample validity",
                "coords",
            )?)),
            CpuStorage::F64(c) => f64::into_storage(self.run(contiguous_part(
                c,
                layout,
                "sample validity",
                "coords",
            )?)),
            _ => bail!("sample validity: coords must be f32 or f64"),
        };
        Ok((out, shape))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        crate::cuda::project::validity((self.height, self.width), s, l)
    }
}

#[cfg(test)]
mod tests;
