//! The bilinear sampler of the inverse warp (docs/protocols.md §3): `image [B, C, Hi, Wi]` read at
//! real-valued pixel coordinates `coords [B, Ho, Wo, 2]` (x, y), as a fused CPU op with its own
//! backward to both the image and the coordinates (candle has no `grid_sample`).
//! [`bilinear_sample_reference`] is the same sampler in stock ops, the oracle of the tests and
//! the path on other devices.
//! Implements eq. (6) of docs/protocols.md.

use crate::common::{
    check_float, check_same_dtype, contiguous_part, dims4_of_layout, dims_n, Real,
};
use crate::project::{sample_validity, sample_validity_reference};
use crate::width::{by_width, Width};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The op name in kernel errors.
const OP: &str = "bilinear sampler";

/// What the bilinear sampler reads outside the image. The validity mask is the same for both:
/// 1 only where the sample point lies inside the image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Padding {
    /// Out-of-image neighbours are 0 (docs/protocols.md §3, SfMLearner). A sample within a pixel of
    /// the border blends toward black.
    #[default]
    Zeros,
    /// Out-of-image neighbours repeat the nearest edge pixel (monodepth2's `border` mode).
    Border,
}

/// Output of [`bilinear_sample`].
#[derive(Clone, Debug)]
pub struct SampleOutput {
    /// The sampled image, `[B, C, H, W]` (H, W of the coordinate grid).
    pub sampled: Tensor,
    /// `[B, 1, H, W]`: 1.0 where the sample point lies in `[0, W_img−1] × [0, H_img−1]` (within
    /// `VALID_TOLERANCE_PX`), else 0.0; a constant (no gradient).
    pub valid: Tensor,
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
/// Fused kernel on the CPU and on CUDA f32 (feature `cuda`); anything else falls back to
/// `bilinear_sample_reference`.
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
    if !image.device().is_cpu() && !crate::cuda::runs_fused(image) {
        return bilinear_sample_reference_padded(image, coords, padding);
    }
    let image = image.contiguous()?;
    let coords = coords.contiguous()?;
    let sampled = image.apply_op2(&coords, BilinearSample { padding })?;
    let valid = sample_validity(&coords, di[2], di[3])?;
    Ok(SampleOutput { sampled, valid })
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
    let valid = sample_validity_reference(coords, hi, wi)?;
    Ok(SampleOutput { sampled, valid })
}

// ---------------------------------------------------------------------------------------------
// Fused bilinear sampler (CPU).

/// The four neighbours of a sample point, in the order (x0,y0), (x0+1,y0), (x0,y0+1),
/// (x0+1,y0+1): flat index (None when outside the image) and bilinear weight.
struct Taps {
    index: [Option<usize>; 4],
    weight: [f64; 4],
    a: f64,
    b: f64,
}

#[inline(always)]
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

/// [`taps`] of point `p` of an `(x, y)`-interleaved coordinate slice.
#[inline(always)]
fn point_taps<T: Real>(
    coords: &[T],
    p: usize,
    height: usize,
    width: usize,
    padding: Padding,
) -> Option<Taps> {
    taps(
        Real::to_f64(coords[2 * p]),
        Real::to_f64(coords[2 * p + 1]),
        height,
        width,
        padding,
    )
}

/// Forward: `image [B,C,Hi,Wi]`, `coords [B,Ho,Wo,2]` → `[B,C,Ho,Wo]`.
struct BilinearSample {
    padding: Padding,
}

/// Output row `k` (batch item `k / Ho`, row `k % Ho`) of [`sample_fwd`], as a `[C, Wo]` block.
#[inline(always)]
fn fwd_row<T: Real>(
    img: &[T],
    coords: &[T],
    di: [usize; 4],
    dc: [usize; 4],
    padding: Padding,
    k: usize,
) -> Vec<T> {
    let [_, c, hi, wi] = di;
    let [_, ho, wo, _] = dc;
    let bi = k / ho;
    let crow = &coords[k * wo * 2..(k + 1) * wo * 2];
    let planes = &img[bi * c * hi * wi..(bi + 1) * c * hi * wi];
    let mut block = vec![<T as Real>::from_f64(0.0); c * wo];
    for col in 0..wo {
        let Some(t) = point_taps(crow, col, hi, wi, padding) else {
            continue;
        };
        for ci in 0..c {
            let plane = &planes[ci * hi * wi..(ci + 1) * hi * wi];
            let mut acc = 0.0;
            for j in 0..4 {
                if let Some(idx) = t.index[j] {
                    acc += t.weight[j] * Real::to_f64(plane[idx]);
                }
            }
            block[ci * wo + col] = <T as Real>::from_f64(acc);
        }
    }
    block
}

by_width!(fwd_row_at, fwd_row, <T: Real>, (img: &[T], coords: &[T], di: [usize; 4], dc: [usize; 4], padding: Padding, k: usize) -> Vec<T>);

fn sample_fwd<T: Real>(
    img: &[T],
    coords: &[T],
    di: [usize; 4],
    dc: [usize; 4],
    padding: Padding,
) -> Vec<T> {
    let [b, c, _, _] = di;
    let [_, ho, wo, _] = dc;
    let width = Width::detect();
    // One task per (batch, output row): the taps are computed once and reused for every channel;
    // each task fills a [C, Wo] block that is then copied into the channel planes.
    let rows: Vec<Vec<T>> = (0..b * ho)
        .into_par_iter()
        .map(|k| fwd_row_at(width, img, coords, di, dc, padding, k))
        .collect();
    let mut out = vec![<T as Real>::from_f64(0.0); b * c * ho * wo];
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
        let di = dims4_of_layout(l1, OP, "image")?;
        let dc = dims4_of_layout(l2, OP, "coords")?;
        let out_shape = Shape::from((di[0], di[1], dc[1], dc[2]));
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => f32::into_storage(sample_fwd(
                contiguous_part(a, l1, OP, "image")?,
                contiguous_part(b, l2, OP, "coords")?,
                di,
                dc,
                self.padding,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(b)) => f64::into_storage(sample_fwd(
                contiguous_part(a, l1, OP, "image")?,
                contiguous_part(b, l2, OP, "coords")?,
                di,
                dc,
                self.padding,
            )),
            _ => bail!("bilinear sampler: image and coords must both be f32 or both f64"),
        };
        Ok((out, out_shape))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        crate::cuda::sampler::sample(self.padding, s1, l1, s2, l2)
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
        // The warp's image is a source frame (data) in training: no gradient to scatter, and
        // none for candle to zero-fill and add.
        let grad_image = if image.track_op() {
            Some(grad_res.apply_op2_no_bwd(
                coords,
                &BilinearGradImage {
                    height: hi,
                    width: wi,
                    padding: self.padding,
                },
            )?)
        } else {
            None
        };
        let grad_coords = image.apply_op3_no_bwd(
            coords,
            &grad_res,
            &BilinearGradCoords {
                padding: self.padding,
            },
        )?;
        Ok((grad_image, Some(grad_coords)))
    }
}

/// Backward to the image: `(grad_out [B,C,Ho,Wo], coords [B,Ho,Wo,2])` → `[B,C,Hi,Wi]`, the
/// transpose of the sampling (scatter-add of weighted output gradients).
struct BilinearGradImage {
    height: usize,
    width: usize,
    padding: Padding,
}

/// Batch item `bi`'s `C` image planes of [`grad_image`].
#[inline(always)]
fn grad_image_item<T: Real>(
    grad: &[T],
    coords: &[T],
    dg: [usize; 4],
    (hi, wi): (usize, usize),
    padding: Padding,
    bi: usize,
    planes: &mut [T],
) {
    let [_, c, ho, wo] = dg;
    let g = &grad[bi * c * ho * wo..(bi + 1) * c * ho * wo];
    let cb = &coords[bi * ho * wo * 2..(bi + 1) * ho * wo * 2];
    let mut acc = vec![0.0f64; c * hi * wi];
    for p in 0..ho * wo {
        let Some(t) = point_taps(cb, p, hi, wi, padding) else {
            continue;
        };
        for ci in 0..c {
            let gv = Real::to_f64(g[ci * ho * wo + p]);
            let plane = &mut acc[ci * hi * wi..(ci + 1) * hi * wi];
            for j in 0..4 {
                if let Some(idx) = t.index[j] {
                    plane[idx] += t.weight[j] * gv;
                }
            }
        }
    }
    for (o, v) in planes.iter_mut().zip(acc) {
        *o = <T as Real>::from_f64(v);
    }
}

by_width!(grad_image_item_at, grad_image_item, <T: Real>, (grad: &[T], coords: &[T], dg: [usize; 4], size: (usize, usize), padding: Padding, bi: usize, planes: &mut [T]) -> ());

fn grad_image<T: Real>(
    grad: &[T],
    coords: &[T],
    dg: [usize; 4],
    (hi, wi): (usize, usize),
    padding: Padding,
) -> Vec<T> {
    let [b, c, _, _] = dg;
    let width = Width::detect();
    let mut out = vec![<T as Real>::from_f64(0.0); b * c * hi * wi];
    // One task per batch item: each owns its C output planes, so the scatter needs no locks,
    // and the taps of a pixel are computed once for all channels.
    out.par_chunks_mut((c * hi * wi).max(1))
        .enumerate()
        .for_each(|(bi, planes)| {
            grad_image_item_at(width, grad, coords, dg, (hi, wi), padding, bi, planes)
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
        let dg = dims4_of_layout(l1, OP, "output gradient")?;
        let shape = Shape::from((dg[0], dg[1], self.height, self.width));
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(c)) => f32::into_storage(grad_image(
                contiguous_part(g, l1, OP, "output gradient")?,
                contiguous_part(c, l2, OP, "coords")?,
                dg,
                (self.height, self.width),
                self.padding,
            )),
            (CpuStorage::F64(g), CpuStorage::F64(c)) => f64::into_storage(grad_image(
                contiguous_part(g, l1, OP, "output gradient")?,
                contiguous_part(c, l2, OP, "coords")?,
                dg,
                (self.height, self.width),
                self.padding,
            )),
            _ => bail!("bilinear sampler backward: mixed dtypes"),
        };
        Ok((out, shape))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        crate::cuda::sampler::grad_image((self.height, self.width, self.padding), s1, l1, s2, l2)
    }
}

/// Backward to the coordinates: `(image, coords, grad_out)` → `[B,Ho,Wo,2]`.
struct BilinearGradCoords {
    padding: Padding,
}

/// Output row `k` (batch item `k / Ho`, row `k % Ho`) of [`grad_coords`].
#[inline(always)]
fn grad_coords_row<T: Real>(
    img: &[T],
    coords: &[T],
    grad: &[T],
    (di, dc): ([usize; 4], [usize; 4]),
    padding: Padding,
    k: usize,
    row_out: &mut [T],
) {
    let [_, c, hi, wi] = di;
    let [_, ho, wo, _] = dc;
    let bi = k / ho;
    let row = k % ho;
    let crow = &coords[k * wo * 2..(k + 1) * wo * 2];
    for col in 0..wo {
        let Some(t) = point_taps(crow, col, hi, wi, padding) else {
            continue;
        };
        let (mut gx, mut gy) = (0.0, 0.0);
        for ci in 0..c {
            let plane = &img[(bi * c + ci) * hi * wi..(bi * c + ci + 1) * hi * wi];
            let g = Real::to_f64(grad[((bi * c + ci) * ho + row) * wo + col]);
            let v: [f64; 4] =
                std::array::from_fn(|j| t.index[j].map_or(0.0, |i| Real::to_f64(plane[i])));
            gx += g * ((1.0 - t.b) * (v[1] - v[0]) + t.b * (v[3] - v[2]));
            gy += g * ((1.0 - t.a) * (v[2] - v[0]) + t.a * (v[3] - v[1]));
        }
        row_out[2 * col] = <T as Real>::from_f64(gx);
        row_out[2 * col + 1] = <T as Real>::from_f64(gy);
    }
}

by_width!(grad_coords_row_at, grad_coords_row, <T: Real>, (img: &[T], coords: &[T], grad: &[T], dims: ([usize; 4], [usize; 4]), padding: Padding, k: usize, row_out: &mut [T]) -> ());

fn grad_coords<T: Real>(
    img: &[T],
    coords: &[T],
    grad: &[T],
    (di, dc): ([usize; 4], [usize; 4]),
    padding: Padding,
) -> Vec<T> {
    let [b, ho, wo, _] = dc;
    let width = Width::detect();
    let mut out = vec![<T as Real>::from_f64(0.0); b * ho * wo * 2];
    out.par_chunks_mut((wo * 2).max(1))
        .enumerate()
        .for_each(|(k, row_out)| {
            grad_coords_row_at(width, img, coords, grad, (di, dc), padding, k, row_out)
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
        let di = dims4_of_layout(l1, OP, "image")?;
        let dc = dims4_of_layout(l2, OP, "coords")?;
        let shape = Shape::from((dc[0], dc[1], dc[2], 2));
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(i), CpuStorage::F32(c), CpuStorage::F32(g)) => {
                f32::into_storage(grad_coords(
                    contiguous_part(i, l1, OP, "image")?,
                    contiguous_part(c, l2, OP, "coords")?,
                    contiguous_part(g, l3, OP, "output gradient")?,
                    (di, dc),
                    self.padding,
                ))
            }
            (CpuStorage::F64(i), CpuStorage::F64(c), CpuStorage::F64(g)) => {
                f64::into_storage(grad_coords(
                    contiguous_part(i, l1, OP, "image")?,
                    contiguous_part(c, l2, OP, "coords")?,
                    contiguous_part(g, l3, OP, "output gradient")?,
                    (di, dc),
                    self.padding,
                ))
            }
            _ => bail!("bilinear sampler backward: mixed dtypes"),
        };
        Ok((out, shape))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
        s3: &candle_core::CudaStorage,
        l3: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        crate::cuda::sampler::grad_coords(self.padding, (s1, l1), (s2, l2), (s3, l3))
    }
}

#[cfg(test)]
mod tests;
