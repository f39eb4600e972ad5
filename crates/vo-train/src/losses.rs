//! The view-synthesis losses of docs/protocols.md §5 on plain tensors.
//! Implements eqs. (7)–(11) of docs/protocols.md.
//!
//! Everything here uses only ops whose gradients are verified in docs/candle.md (narrow,
//! pad_with_zeros, broadcast arithmetic, abs, exp, log, clamp, matmul, means): no pooling and no
//! upsampling ops. All functions are dtype-generic so the gradient tests can run in f64.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use vo_geometry::PrincipalPoint;

/// SSIM stabilisers (images in [−1, 1], following the SfMLearner line).
const SSIM_C1: f64 = 0.01 * 0.01;
/// SSIM stabiliser for the (co)variance term.
const SSIM_C2: f64 = 0.03 * 0.03;
/// Lower bound on the mask before `log`, so BCE(E, 1) stays finite where E underflows to 0.
const MASK_EPS: f64 = 1e-7;

/// Errors of the loss functions.
#[derive(Debug, thiserror::Error)]
pub enum LossError {
    /// A tensor op failed (shape mismatch, device, ...).
    #[error("tensor op failed in the loss: {0}")]
    Candle(#[from] candle_core::Error),
    /// Inputs whose shapes do not fit together.
    #[error("loss input shapes: {0}")]
    Shape(String),
    /// The inverse warp failed.
    #[error("inverse warp in the loss: {0}")]
    Warp(String),
}

/// Result alias for the losses.
pub type Result<T> = std::result::Result<T, LossError>;

/// Weights of the loss terms (docs/protocols.md §5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    /// λ_ph: masked photometric L1.
    pub photometric: f64,
    /// λ_d: masked DSSIM.
    pub ssim: f64,
    /// λ_s: edge-aware disparity smoothness (divided by 2^s at scale s).
    pub smoothness: f64,
    /// λ_e: mask regularisation BCE(E, 1).
    pub mask: f64,
    /// At most this many loss scales, finest first (docs/protocols.md §5: all 4; fewer drops the
    /// coarsest, whose 1/8-size images are a few pixels tall at small input sizes).
    #[serde(default = "default_scales")]
    pub scales: usize,
}

/// The spec's four loss scales (1, 1/2, 1/4, 1/8); configs written before the field load as this.
pub const DEFAULT_LOSS_SCALES: usize = 4;

fn default_scales() -> usize {
    DEFAULT_LOSS_SCALES
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            photometric: 0.15,
            ssim: 0.85,
            smoothness: 0.1,
            mask: 0.1,
            scales: DEFAULT_LOSS_SCALES,
        }
    }
}

/// The loss terms of one step: weighted tensors (so `total` is their sum) for backprop.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// The sum of all weighted terms; call `backward` on this.
    pub total: Tensor,
    /// Σ λ_ph·mean(E·V·|I_t − Ŵ|) over scales and sources.
    pub photometric: Tensor,
    /// Σ λ_d·mean(E·V·DSSIM) over scales and sources.
    pub ssim: Tensor,
    /// Σ λ_s/2^s·(edge-aware smoothness) over scales.
    pub smoothness: Tensor,
    /// Σ λ_e·BCE(E, 1) over scales and sources (0 without masks).
    pub mask: Tensor,
}

/// The loss terms as plain numbers, for logging.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    /// Total loss.
    pub total: f64,
    /// Weighted photometric term.
    pub photometric: f64,
    /// Weighted DSSIM term.
    pub ssim: f64,
    /// Weighted smoothness term.
    pub smoothness: f64,
    /// Weighted mask regularisation term.
    pub mask: f64,
}

impl LossValues {
    /// True when every term is a finite number.
    pub fn is_finite(&self) -> bool {
        [
            self.total,
            self.photometric,
            self.ssim,
            self.smoothness,
            self.mask,
        ]
        .iter()
        .all(|x| x.is_finite())
    }
}

fn scalar_f64(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

impl LossTerms {
    /// The values of every term (one device→host copy each).
    pub fn values(&self) -> Result<LossValues> {
        Ok(LossValues {
            total: scalar_f64(&self.total)?,
            photometric: scalar_f64(&self.photometric)?,
            ssim: scalar_f64(&self.ssim)?,
            smoothness: scalar_f64(&self.smoothness)?,
            mask: scalar_f64(&self.mask)?,
        })
    }
}

/// Sum of each 3×3 neighbourhood with zeros outside, same size as `x` ([B, C, H, W]).
fn box_sum3x3(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let xp = x.pad_with_zeros(3, 1, 1)?;
    let row = ((xp.narrow(3, 0, w)? + xp.narrow(3, 1, w)?)? + xp.narrow(3, 2, w)?)?;
    let rp = row.pad_with_zeros(2, 1, 1)?;
    Ok(((rp.narrow(2, 0, h)? + rp.narrow(2, 1, h)?)? + rp.narrow(2, 2, h)?)?)
}

/// Mean over each pixel's 3×3 window, counting only in-image pixels (TensorFlow's 'SAME'
/// average pooling, as in the SfMLearner-line SSIM): output has the input's size.
pub fn mean3x3(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let count = |n: usize| -> Vec<f64> {
        (0..n)
            .map(|i| {
                let lo = if i == 0 { 0 } else { i - 1 };
                let hi = (i + 1).min(n - 1);
                (hi - lo + 1) as f64
            })
            .collect()
    };
    let (ch, cw) = (count(h), count(w));
    let inv: Vec<f64> = ch
        .iter()
        .flat_map(|a| cw.iter().map(move |b| 1.0 / (a * b)))
        .collect();
    let inv = Tensor::from_vec(inv, (1, 1, h, w), x.device())?.to_dtype(x.dtype())?;
    Ok(box_sum3x3(x)?.broadcast_mul(&inv)?)
}

/// Per-pixel SSIM of two [B, C, H, W] images over 3×3 mean windows.
pub fn ssim_map(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let mu_x = mean3x3(x)?;
    let mu_y = mean3x3(y)?;
    let mu_x2 = mu_x.sqr()?;
    let mu_y2 = mu_y.sqr()?;
    let mu_xy = (&mu_x * &mu_y)?;
    let sigma_x = (mean3x3(&x.sqr()?)? - &mu_x2)?;
    let sigma_y = (mean3x3(&y.sqr()?)? - &mu_y2)?;
    let sigma_xy = (mean3x3(&(x * y)?)? - &mu_xy)?;
    let num = (mu_xy.affine(2.0, SSIM_C1)? * sigma_xy.affine(2.0, SSIM_C2)?)?;
    let den =
        ((mu_x2 + mu_y2)?.affine(1.0, SSIM_C1)? * (sigma_x + sigma_y)?.affine(1.0, SSIM_C2)?)?;
    Ok((num / den)?)
}

/// Per-pixel DSSIM = clamp((1 − SSIM)/2, 0, 1).
pub fn dssim_map(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    Ok(ssim_map(x, y)?.affine(-0.5, 0.5)?.clamp(0.0, 1.0)?)
}

/// Product of the optional mask `E` and the validity `V` (both [B, 1, H, W]).
fn weight_map(mask: Option<&Tensor>, valid: &Tensor) -> Result<Tensor> {
    Ok(match mask {
        Some(e) => (e * valid)?,
        None => valid.clone(),
    })
}

/// `mean(E·V·|I_t − Ŵ|)` over every element of the [B, C, H, W] images.
pub fn photometric_l1(
    target: &Tensor,
    warped: &Tensor,
    valid: &Tensor,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let w = weight_map(mask, valid)?;
    Ok((target - warped)?.abs()?.broadcast_mul(&w)?.mean_all()?)
}

/// `mean(E·V·DSSIM(I_t, Ŵ))` over every element of the [B, C, H, W] images.
pub fn masked_dssim(
    target: &Tensor,
    warped: &Tensor,
    valid: &Tensor,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let w = weight_map(mask, valid)?;
    Ok(dssim_map(target, warped)?.broadcast_mul(&w)?.mean_all()?)
}

/// Edge-aware smoothness of a [B, 1, H, W] disparity guided by the [B, C, H, W] image:
/// `mean(|∂x d|·e^{−mean_c|∂x I|}) + mean(|∂y d|·e^{−mean_c|∂y I|})` (forward differences).
pub fn edge_aware_smoothness(disp: &Tensor, image: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = disp.dims4()?;
    let (_, _, ih, iw) = image.dims4()?;
    if (h, w) != (ih, iw) {
        return Err(LossError::Shape(format!(
            "smoothness: disparity is {h}×{w} but its image is {ih}×{iw}"
        )));
    }
    let mut total = Tensor::zeros((), disp.dtype(), disp.device())?;
    if w > 1 {
        let dx = (disp.narrow(3, 1, w - 1)? - disp.narrow(3, 0, w - 1)?)?.abs()?;
        let ix = (image.narrow(3, 1, w - 1)? - image.narrow(3, 0, w - 1)?)?
            .abs()?
            .mean_keepdim(1)?;
        let term = (dx.broadcast_mul(&ix.neg()?.exp()?)?).mean_all()?;
        total = (total + term)?;
    }
    if h > 1 {
        let dy = (disp.narrow(2, 1, h - 1)? - disp.narrow(2, 0, h - 1)?)?.abs()?;
        let iy = (image.narrow(2, 1, h - 1)? - image.narrow(2, 0, h - 1)?)?
            .abs()?
            .mean_keepdim(1)?;
        let term = (dy.broadcast_mul(&iy.neg()?.exp()?)?).mean_all()?;
        total = (total + term)?;
    }
    Ok(total)
}

/// `BCE(E, 1) = mean(−log E)`, with E clamped away from 0.
pub fn mask_bce_ones(mask: &Tensor) -> Result<Tensor> {
    Ok(mask.clamp(MASK_EPS, 1.0)?.log()?.mean_all()?.neg()?)
}

/// Area-resizes a [B, C, H, W] tensor to `out_h × out_w` (any ratio), as the loss pyramid needs:
/// [`vo_kernels::tensor_ops::resize_area`] with the loss's shape errors.
pub fn area_resize(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    if out_h == 0 || out_w == 0 {
        return Err(LossError::Shape(format!(
            "area resize of {h}×{w} to an empty {out_h}×{out_w}"
        )));
    }
    // The depth network's resampler (exact overlaps, differentiable with verified ops).
    Ok(vo_kernels::tensor_ops::resize_area(x, out_h, out_w)?)
}

/// The inputs of one scale, already warped with the final pose: one entry per source.
#[derive(Debug, Clone)]
pub struct ScaleInputs<'a> {
    /// Scale index s (0 = full resolution); smoothness is divided by 2^s.
    pub scale: usize,
    /// Target image at this scale, [B, C, h, w].
    pub target: &'a Tensor,
    /// Disparity at this scale, [B, 1, h, w].
    pub disp: &'a Tensor,
    /// Warped sources Ŵ, each [B, C, h, w].
    pub warped: &'a [Tensor],
    /// Validity masks V, each [B, 1, h, w].
    pub valid: &'a [Tensor],
    /// Explainability masks E, each [B, 1, h, w], or `None` when the model has no mask decoder.
    pub masks: Option<&'a [Tensor]>,
}

/// Accumulates the weighted loss terms over scales.
#[derive(Debug)]
pub struct LossAccumulator {
    weights: LossWeights,
    photometric: Tensor,
    ssim: Tensor,
    smoothness: Tensor,
    mask: Tensor,
}

impl LossAccumulator {
    /// An empty accumulator (all terms 0) of the given dtype on `device`.
    pub fn new(weights: LossWeights, dtype: DType, device: &Device) -> Result<Self> {
        let zero = Tensor::zeros((), dtype, device)?;
        Ok(LossAccumulator {
            weights,
            photometric: zero.clone(),
            ssim: zero.clone(),
            smoothness: zero.clone(),
            mask: zero,
        })
    }

    /// Adds one scale's terms, summed over its sources.
    pub fn add_scale(&mut self, inp: &ScaleInputs<'_>) -> Result<()> {
        if inp.warped.len() != inp.valid.len() {
            return Err(LossError::Shape(format!(
                "scale {}: {} warped sources but {} validity masks",
                inp.scale,
                inp.warped.len(),
                inp.valid.len()
            )));
        }
        if let Some(m) = inp.masks {
            if m.len() != inp.warped.len() {
                return Err(LossError::Shape(format!(
                    "scale {}: {} warped sources but {} masks",
                    inp.scale,
                    inp.warped.len(),
                    m.len()
                )));
            }
        }
        let lw = self.weights;
        for (k, (warped, valid)) in inp.warped.iter().zip(inp.valid).enumerate() {
            let e = inp.masks.map(|m| &m[k]);
            // One fused kernel for both terms; `photometric_l1` / `masked_dssim` are its oracle.
            let terms =
                crate::fused_loss::photometric_terms(inp.target, warped, &weight_map(e, valid)?)?;
            self.photometric = (&self.photometric + terms.l1.affine(lw.photometric, 0.0)?)?;
            self.ssim = (&self.ssim + terms.dssim.affine(lw.ssim, 0.0)?)?;
            if let Some(e) = e {
                let bce = mask_bce_ones(e)?;
                self.mask = (&self.mask + bce.affine(lw.mask, 0.0)?)?;
            }
        }
        let sm = edge_aware_smoothness(inp.disp, inp.target)?;
        let factor = lw.smoothness / (1u64 << inp.scale) as f64;
        self.smoothness = (&self.smoothness + sm.affine(factor, 0.0)?)?;
        Ok(())
    }

    /// The terms and their total.
    pub fn finish(self) -> Result<LossTerms> {
        let total = (((&self.photometric + &self.ssim)? + &self.smoothness)? + &self.mask)?;
        Ok(LossTerms {
            total,
            photometric: self.photometric,
            ssim: self.ssim,
            smoothness: self.smoothness,
            mask: self.mask,
        })
    }
}

/// `K` at pyramid scale s: fx, fy, cx, cy divided by 2^s (`intrinsics` is [B, 3, 3]).
pub fn intrinsics_at_scale(intrinsics: &Tensor, scale: usize) -> Result<Tensor> {
    intrinsics_at_scale_with(intrinsics, scale, PrincipalPoint::Scaled)
}

/// `K` at pyramid scale s with the principal point moved by `pp`: under `PixelCentres`,
/// `c → (c + ½)/2^s − ½` (the area downsample's own map of pixel centres).
pub fn intrinsics_at_scale_with(
    intrinsics: &Tensor,
    scale: usize,
    pp: PrincipalPoint,
) -> Result<Tensor> {
    if scale == 0 {
        return Ok(intrinsics.clone());
    }
    let f = 0.5f64.powi(scale as i32);
    let m = Tensor::new(
        &[[f, f, f], [f, f, f], [1.0, 1.0, 1.0]],
        intrinsics.device(),
    )?
    .to_dtype(intrinsics.dtype())?
    .unsqueeze(0)?;
    let k = intrinsics.broadcast_mul(&m)?;
    Ok(match pp {
        PrincipalPoint::Scaled => k,
        PrincipalPoint::PixelCentres => {
            let shift = 0.5 * f - 0.5;
            let a = Tensor::new(
                &[[0.0, 0.0, shift], [0.0, 0.0, shift], [0.0, 0.0, 0.0]],
                intrinsics.device(),
            )?
            .to_dtype(intrinsics.dtype())?
            .unsqueeze(0)?;
            k.broadcast_add(&a)?
        }
    })
}

/// Everything the multi-scale loss needs from one forward pass.
#[derive(Debug, Clone, Copy)]
pub struct MultiScaleInputs<'a> {
    /// Target frames, [B, 3, H, W] in [−1, 1].
    pub target: &'a Tensor,
    /// Source frames in temporal order, each [B, 3, H, W].
    pub sources: &'a [Tensor],
    /// Intrinsics of the full-resolution frames, [B, 3, 3].
    pub intrinsics: &'a Tensor,
    /// Disparities, finest first, each [B, 1, h_s, w_s].
    pub disparities: &'a [Tensor],
    /// Final re-estimated `T_{t→s}` per source, each [B, 4, 4].
    pub t_tgt_to_src: &'a [Tensor],
    /// Explainability masks, finest first, each [B, N−1, h_s, w_s] (channel k = source k).
    pub masks: Option<&'a [Tensor]>,
    /// What the sampler reads outside the source images (`model.warp_padding`).
    pub padding: vo_geometry::warp::Padding,
    /// How the principal point follows the pyramid (`loader.principal_point`).
    pub principal_point: PrincipalPoint,
}

/// The loss of docs/protocols.md §5: at every disparity scale, the frames are area-downsampled to
/// the disparity's size, K is divided by 2^s and each source is warped with the final pose.
pub fn multiscale_loss(weights: LossWeights, inp: &MultiScaleInputs<'_>) -> Result<LossTerms> {
    if inp.sources.len() != inp.t_tgt_to_src.len() {
        return Err(LossError::Shape(format!(
            "{} sources but {} poses",
            inp.sources.len(),
            inp.t_tgt_to_src.len()
        )));
    }
    if let Some(m) = inp.masks {
        if m.len() < inp.disparities.len() {
            return Err(LossError::Shape(format!(
                "{} disparity scales but only {} mask scales",
                inp.disparities.len(),
                m.len()
            )));
        }
    }
    if weights.scales == 0 {
        return Err(LossError::Shape(
            "loss.scales is 0: at least one scale is needed".into(),
        ));
    }
    let mut acc = LossAccumulator::new(weights, inp.target.dtype(), inp.target.device())?;
    for (s, disp) in inp.disparities.iter().take(weights.scales).enumerate() {
        let (_, _, h, w) = disp.dims4()?;
        let target = area_resize(inp.target, h, w)?;
        let k = intrinsics_at_scale_with(inp.intrinsics, s, inp.principal_point)?;
        let depth = disp.recip()?;
        let mut warped = Vec::with_capacity(inp.sources.len());
        let mut valid = Vec::with_capacity(inp.sources.len());
        for (src, t) in inp.sources.iter().zip(inp.t_tgt_to_src) {
            let src_s = area_resize(src, h, w)?;
            let out = vo_geometry::warp::inverse_warp_padded(&src_s, &depth, t, &k, inp.padding)
                .map_err(|e| LossError::Warp(format!("scale {s}: {e}")))?;
            warped.push(out.warped);
            valid.push(out.valid);
        }
        let masks = match inp.masks {
            Some(m) => {
                let ms = &m[s];
                let (_, n, mh, mw) = ms.dims4()?;
                if n != inp.sources.len() || (mh, mw) != (h, w) {
                    return Err(LossError::Shape(format!(
                        "scale {s}: mask is {:?}, expected [B, {}, {h}, {w}]",
                        ms.dims(),
                        inp.sources.len()
                    )));
                }
                Some(
                    (0..n)
                        .map(|k| ms.narrow(1, k, 1))
                        .collect::<candle_core::Result<Vec<_>>>()?,
                )
            }
            None => None,
        };
        acc.add_scale(&ScaleInputs {
            scale: s,
            target: &target,
            disp,
            warped: &warped,
            valid: &valid,
            masks: masks.as_deref(),
        })?;
    }
    acc.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use vo_geometry::rng::Pcg32;

    fn rand_t(rng: &mut Pcg32, shape: &[usize], lo: f64, hi: f64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.range(lo, hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn val(t: &Tensor) -> f64 {
        t.to_scalar::<f64>().unwrap()
    }

    #[test]
    fn identical_images_give_zero_photometric_and_unit_ssim() {
        let mut rng = Pcg32::new(1, 0);
        let img = rand_t(&mut rng, &[2, 3, 5, 7], -1.0, 1.0);
        let valid = Tensor::ones((2, 1, 5, 7), DType::F64, &Device::Cpu).unwrap();
        assert_eq!(val(&photometric_l1(&img, &img, &valid, None).unwrap()), 0.0);
        let ssim = ssim_map(&img, &img).unwrap();
        let v: Vec<f64> = ssim.flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|s| (s - 1.0).abs() < 1e-12), "{v:?}");
        assert!(val(&masked_dssim(&img, &img, &valid, None).unwrap()).abs() < 1e-12);
    }

    #[test]
    fn photometric_matches_hand_computation() {
        // 1×1×1×2 images: |0.5−0.1| = 0.4 and |−0.2−0.3| = 0.5; masks weight them 1·0.5 and 0·1.
        let dev = Device::Cpu;
        let t = Tensor::new(&[[[[0.5f64, -0.2]]]], &dev).unwrap();
        let w = Tensor::new(&[[[[0.1f64, 0.3]]]], &dev).unwrap();
        let v = Tensor::new(&[[[[1.0f64, 0.0]]]], &dev).unwrap();
        let e = Tensor::new(&[[[[0.5f64, 1.0]]]], &dev).unwrap();
        let got = val(&photometric_l1(&t, &w, &v, Some(&e)).unwrap());
        assert!((got - (0.4 * 0.5 + 0.0) / 2.0).abs() < 1e-15);
    }

    #[test]
    fn mean3x3_counts_only_in_image_pixels() {
        // 1×1×2×3 image [[1,2,3],[4,5,6]]: corner (0,0) averages {1,2,4,5} = 3,
        // centre-top (0,1) averages all six = 3.5.
        let x = Tensor::new(&[[[[1f64, 2., 3.], [4., 5., 6.]]]], &Device::Cpu).unwrap();
        let m: Vec<f64> = mean3x3(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want = [3.0, 3.5, 4.0, 3.0, 3.5, 4.0];
        for (a, b) in m.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{m:?}");
        }
    }

    #[test]
    fn ssim_matches_hand_computation_on_constant_patches() {
        // Constant images a and b: σ = 0, so SSIM = (2ab + C1)/(a² + b² + C1) everywhere.
        let (a, b) = (0.3f64, -0.1f64);
        let x = Tensor::full(a, (1, 1, 3, 4), &Device::Cpu).unwrap();
        let y = Tensor::full(b, (1, 1, 3, 4), &Device::Cpu).unwrap();
        let want = (2.0 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1);
        let v: Vec<f64> = ssim_map(&x, &y)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            v.iter().all(|s| (s - want).abs() < 1e-12),
            "{v:?} vs {want}"
        );
        let d: Vec<f64> = dssim_map(&x, &y)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let dwant = ((1.0 - want) / 2.0).clamp(0.0, 1.0);
        assert!(d.iter().all(|s| (s - dwant).abs() < 1e-12));
    }

    #[test]
    fn constant_disparity_has_zero_smoothness_and_ramp_is_hand_computed() {
        let mut rng = Pcg32::new(2, 0);
        let img = rand_t(&mut rng, &[1, 3, 4, 5], -1.0, 1.0);
        let d = Tensor::full(0.7f64, (1, 1, 4, 5), &Device::Cpu).unwrap();
        assert_eq!(val(&edge_aware_smoothness(&d, &img).unwrap()), 0.0);
        // Flat image (weights e^0 = 1), disparity ramp in x with slope 0.2: x term 0.2, y term 0.
        let flat = Tensor::zeros((1, 3, 4, 5), DType::F64, &Device::Cpu).unwrap();
        let ramp: Vec<f64> = (0..20).map(|i| 0.2 * (i % 5) as f64).collect();
        let ramp = Tensor::from_vec(ramp, (1, 1, 4, 5), &Device::Cpu).unwrap();
        let s = val(&edge_aware_smoothness(&ramp, &flat).unwrap());
        assert!((s - 0.2).abs() < 1e-12, "{s}");
    }

    #[test]
    fn smoothness_rejects_mismatched_sizes() {
        let d = Tensor::zeros((1, 1, 4, 5), DType::F64, &Device::Cpu).unwrap();
        let img = Tensor::zeros((1, 3, 4, 6), DType::F64, &Device::Cpu).unwrap();
        let err = edge_aware_smoothness(&d, &img).unwrap_err().to_string();
        assert!(
            err.contains("disparity is 4×5 but its image is 4×6"),
            "{err}"
        );
    }

    #[test]
    fn mask_bce_is_minus_log() {
        let e = Tensor::new(&[[[[0.5f64, 1.0]]]], &Device::Cpu).unwrap();
        let got = val(&mask_bce_ones(&e).unwrap());
        assert!((got - (-(0.5f64.ln()) / 2.0)).abs() < 1e-12);
        let zero = Tensor::zeros((1, 1, 1, 1), DType::F64, &Device::Cpu).unwrap();
        assert!(val(&mask_bce_ones(&zero).unwrap()).is_finite());
    }

    #[test]
    fn area_resize_averages_blocks_and_handles_odd_ratios() {
        let x: Vec<f64> = (0..16).map(|i| i as f64).collect();
        let x = Tensor::from_vec(x, (1, 1, 4, 4), &Device::Cpu).unwrap();
        let y: Vec<f64> = area_resize(&x, 2, 2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(y, vec![2.5, 4.5, 10.5, 12.5]);
        // 3 → 2 samples: [a, b, c] → [(a + b/2)/1.5, (b/2 + c)/1.5].
        let r = Tensor::new(&[[[[3f64, 6., 9.]]]], &Device::Cpu).unwrap();
        let y: Vec<f64> = area_resize(&r, 1, 2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            (y[0] - 4.0).abs() < 1e-12 && (y[1] - 8.0).abs() < 1e-12,
            "{y:?}"
        );
        let err = area_resize(&r, 0, 2).unwrap_err().to_string();
        assert!(err.contains("to an empty 0×2"), "{err}");
    }

    #[test]
    fn accumulator_checks_source_counts() {
        let dev = Device::Cpu;
        let t = Tensor::zeros((1, 3, 2, 2), DType::F64, &dev).unwrap();
        let d = Tensor::ones((1, 1, 2, 2), DType::F64, &dev).unwrap();
        let mut acc = LossAccumulator::new(LossWeights::default(), DType::F64, &dev).unwrap();
        let warped = vec![t.clone(), t.clone()];
        let valid = vec![d.clone()];
        let err = acc
            .add_scale(&ScaleInputs {
                scale: 0,
                target: &t,
                disp: &d,
                warped: &warped,
                valid: &valid,
                masks: None,
            })
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("2 warped sources but 1 validity masks"),
            "{err}"
        );
    }

    /// Total loss over two scales as a function of (warped, disp, mask) leaves.
    fn total_of(
        target: &Tensor,
        warped: &Tensor,
        disp: &Tensor,
        mask: &Tensor,
        valid: &Tensor,
    ) -> Tensor {
        let dev = Device::Cpu;
        let mut acc = LossAccumulator::new(LossWeights::default(), DType::F64, &dev).unwrap();
        for s in 0..2usize {
            let (h, w) = (6 >> s, 8 >> s);
            let t = area_resize(target, h, w).unwrap();
            let wp = vec![area_resize(warped, h, w).unwrap()];
            let v = vec![area_resize(valid, h, w).unwrap()];
            let m = vec![area_resize(mask, h, w).unwrap()];
            let d = area_resize(disp, h, w).unwrap();
            acc.add_scale(&ScaleInputs {
                scale: s,
                target: &t,
                disp: &d,
                warped: &wp,
                valid: &v,
                masks: Some(&m),
            })
            .unwrap();
        }
        acc.finish().unwrap().total
    }

    #[test]
    fn total_loss_gradient_matches_finite_differences() {
        use candle_core::Var;
        let mut rng = Pcg32::new(3, 0);
        let target = rand_t(&mut rng, &[1, 3, 6, 8], -1.0, 1.0);
        let valid = rand_t(&mut rng, &[1, 1, 6, 8], 0.0, 1.0)
            .ge(0.2)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let warped = Var::from_tensor(&rand_t(&mut rng, &[1, 3, 6, 8], -1.0, 1.0)).unwrap();
        let disp = Var::from_tensor(&rand_t(&mut rng, &[1, 1, 6, 8], 0.1, 2.0)).unwrap();
        let mask = Var::from_tensor(&rand_t(&mut rng, &[1, 1, 6, 8], 0.2, 0.9)).unwrap();
        let loss = total_of(&target, &warped, &disp, &mask, &valid);
        let grads = loss.backward().unwrap();
        let h = 1e-6;
        for var in [&warped, &disp, &mask] {
            let g: Vec<f64> = grads
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f64> = var.flatten_all().unwrap().to_vec1().unwrap();
            let shape = var.shape().clone();
            // A spread of elements keeps the test fast while touching borders and the interior.
            for idx in (0..base.len()).step_by(5) {
                let eval = |delta: f64| {
                    let mut p = base.clone();
                    p[idx] += delta;
                    let t = Tensor::from_vec(p, &shape, &Device::Cpu).unwrap();
                    let l = if std::ptr::eq(var, &warped) {
                        total_of(&target, &t, &disp, &mask, &valid)
                    } else if std::ptr::eq(var, &disp) {
                        total_of(&target, &warped, &t, &mask, &valid)
                    } else {
                        total_of(&target, &warped, &disp, &t, &valid)
                    };
                    l.to_scalar::<f64>().unwrap()
                };
                let fd = (eval(h) - eval(-h)) / (2.0 * h);
                assert!(
                    (fd - g[idx]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "element {idx}: analytic {} vs numeric {fd}",
                    g[idx]
                );
            }
        }
    }

    fn eye4(b: usize) -> Tensor {
        Tensor::eye(4, DType::F64, &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap()
            .repeat((b, 1, 1))
            .unwrap()
    }

    fn kmat(b: usize, w: f64, h: f64) -> Tensor {
        let k = Tensor::new(
            &[[w, 0.0, w / 2.0], [0.0, w, h / 2.0], [0.0, 0.0, 1.0]],
            &Device::Cpu,
        )
        .unwrap();
        k.unsqueeze(0).unwrap().repeat((b, 1, 1)).unwrap()
    }

    #[test]
    fn intrinsics_scale_by_powers_of_two() {
        let k = kmat(1, 8.0, 6.0);
        let k2: Vec<Vec<Vec<f64>>> = intrinsics_at_scale(&k, 2).unwrap().to_vec3().unwrap();
        assert_eq!(
            k2[0],
            vec![
                vec![2.0, 0.0, 1.0],
                vec![0.0, 2.0, 0.75],
                vec![0.0, 0.0, 1.0]
            ]
        );
        // Pixel centres: c → (c + ½)/4 − ½, the same as vo_geometry's rule; scale 0 is K itself.
        let pp = PrincipalPoint::PixelCentres;
        let k2: Vec<Vec<Vec<f64>>> = intrinsics_at_scale_with(&k, 2, pp)
            .unwrap()
            .to_vec3()
            .unwrap();
        assert_eq!(
            k2[0],
            vec![
                vec![2.0, 0.0, 0.625],
                vec![0.0, 2.0, 0.375],
                vec![0.0, 0.0, 1.0]
            ]
        );
        let g = vo_geometry::Intrinsics::new(8.0, 8.0, 4.0, 3.0).at_scale_with(2, pp);
        assert_eq!((g.cx, g.cy), (k2[0][0][2], k2[0][1][2]));
        let k0: Vec<Vec<Vec<f64>>> = intrinsics_at_scale_with(&k, 0, pp)
            .unwrap()
            .to_vec3()
            .unwrap();
        assert_eq!(k0, k.to_vec3::<f64>().unwrap());
    }

    #[test]
    fn identity_pose_on_identical_frames_leaves_only_mask_and_smoothness() {
        let dev = Device::Cpu;
        let mut rng = Pcg32::new(4, 0);
        let img = rand_t(&mut rng, &[2, 3, 8, 12], -1.0, 1.0);
        let disps = vec![
            Tensor::full(0.5f64, (2, 1, 8, 12), &dev).unwrap(),
            Tensor::full(0.5f64, (2, 1, 4, 6), &dev).unwrap(),
        ];
        let masks = vec![
            Tensor::full(0.5f64, (2, 2, 8, 12), &dev).unwrap(),
            Tensor::full(0.25f64, (2, 2, 4, 6), &dev).unwrap(),
        ];
        let sources = vec![img.clone(), img.clone()];
        let poses = vec![eye4(2), eye4(2)];
        let k = kmat(2, 12.0, 8.0);
        let terms = multiscale_loss(
            LossWeights::default(),
            &MultiScaleInputs {
                target: &img,
                sources: &sources,
                intrinsics: &k,
                disparities: &disps,
                t_tgt_to_src: &poses,
                masks: Some(&masks),
                padding: vo_geometry::warp::Padding::Zeros,
                principal_point: PrincipalPoint::Scaled,
            },
        )
        .unwrap();
        let v = terms.values().unwrap();
        assert!(v.photometric.abs() < 1e-9, "{v:?}");
        assert!(v.ssim.abs() < 1e-9, "{v:?}");
        assert_eq!(v.smoothness, 0.0);
        // Two sources at each scale: 0.1·2·(−ln 0.5 − ln 0.25).
        let want = 0.1 * 2.0 * (-(0.5f64.ln()) - 0.25f64.ln());
        assert!((v.mask - want).abs() < 1e-12, "{} vs {want}", v.mask);
        assert!((v.total - want).abs() < 1e-9);
        let err = multiscale_loss(
            LossWeights::default(),
            &MultiScaleInputs {
                target: &img,
                sources: &sources,
                intrinsics: &k,
                disparities: &disps,
                t_tgt_to_src: &poses[..1],
                masks: None,
                padding: vo_geometry::warp::Padding::Zeros,
                principal_point: PrincipalPoint::Scaled,
            },
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("2 sources but 1 poses"), "{err}");
    }

    #[test]
    fn loss_scales_drop_the_coarsest_scales() {
        let mut rng = Pcg32::new(8, 0);
        let target = rand_t(&mut rng, &[1, 3, 8, 12], -1.0, 1.0);
        let sources = vec![rand_t(&mut rng, &[1, 3, 8, 12], -1.0, 1.0)];
        let disps = vec![
            rand_t(&mut rng, &[1, 1, 8, 12], 0.3, 0.6),
            rand_t(&mut rng, &[1, 1, 4, 6], 0.3, 0.6),
        ];
        let poses = vec![eye4(1)];
        let k = kmat(1, 12.0, 8.0);
        let run = |scales: usize, disparities: &[Tensor]| {
            multiscale_loss(
                LossWeights {
                    scales,
                    ..LossWeights::default()
                },
                &MultiScaleInputs {
                    target: &target,
                    sources: &sources,
                    intrinsics: &k,
                    disparities,
                    t_tgt_to_src: &poses,
                    masks: None,
                    padding: vo_geometry::warp::Padding::Zeros,
                    principal_point: PrincipalPoint::Scaled,
                },
            )
        };
        let one = run(1, &disps).unwrap().values().unwrap();
        let finest_only = run(4, &disps[..1]).unwrap().values().unwrap();
        let both = run(2, &disps).unwrap().values().unwrap();
        assert_eq!(one, finest_only);
        assert!(both.total > one.total + 1e-6, "{both:?} vs {one:?}");
        // More scales than the network gives: all of them.
        assert_eq!(run(4, &disps).unwrap().values().unwrap(), both);
        let err = run(0, &disps)
            .expect_err("0 scales is an error")
            .to_string();
        assert!(err.contains("loss.scales is 0"), "{err}");
    }

    #[test]
    fn multiscale_gradient_reaches_the_pose() {
        use candle_core::Var;
        let dev = Device::Cpu;
        let mut rng = Pcg32::new(5, 0);
        // Smooth images (sums of sinusoids) keep the bilinear warp's kinks small.
        let mk = |phase: f64| {
            let v: Vec<f64> = (0..3 * 8 * 12)
                .map(|i| {
                    let (c, y, x) = (i / 96, (i / 12) % 8, i % 12);
                    (0.5 * x as f64 + 0.3 * y as f64 + phase + c as f64).sin() * 0.8
                })
                .collect();
            Tensor::from_vec(v, (1, 3, 8, 12), &dev).unwrap()
        };
        let target = mk(0.0);
        let sources = vec![mk(0.3)];
        let disps = vec![
            rand_t(&mut rng, &[1, 1, 8, 12], 0.3, 0.6),
            rand_t(&mut rng, &[1, 1, 4, 6], 0.3, 0.6),
        ];
        let k = kmat(1, 12.0, 8.0);
        let t0 = [0.013f64, -0.021, 0.017];
        let loss_at = |tr: &Tensor| -> Tensor {
            let mut rows = eye4(1).narrow(2, 0, 3).unwrap();
            rows = Tensor::cat(&[rows, tr.reshape((1, 4, 1)).unwrap()], 2).unwrap();
            let poses = vec![rows];
            multiscale_loss(
                LossWeights::default(),
                &MultiScaleInputs {
                    target: &target,
                    sources: &sources,
                    intrinsics: &k,
                    disparities: &disps,
                    t_tgt_to_src: &poses,
                    masks: None,
                    padding: vo_geometry::warp::Padding::Zeros,
                    principal_point: PrincipalPoint::Scaled,
                },
            )
            .unwrap()
            .total
        };
        let tvec = |t: [f64; 3]| Tensor::new(&[t[0], t[1], t[2], 1.0], &dev).unwrap();
        let var = Var::from_tensor(&tvec(t0)).unwrap();
        let grads = loss_at(var.as_tensor()).backward().unwrap();
        let g: Vec<f64> = grads.get(&var).unwrap().to_vec1().unwrap();
        let h = 1e-6;
        for i in 0..3 {
            let (mut a, mut b) = (t0, t0);
            a[i] += h;
            b[i] -= h;
            let fd = (loss_at(&tvec(a)).to_scalar::<f64>().unwrap()
                - loss_at(&tvec(b)).to_scalar::<f64>().unwrap())
                / (2.0 * h);
            assert!(g[i].abs() > 1e-6, "no gradient on t[{i}]");
            assert!(
                (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "t[{i}]: {} vs {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn add_scale_photometric_terms_equal_the_reference_functions() {
        let dev = Device::Cpu;
        let mut rng = Pcg32::new(6, 0);
        let t = rand_t(&mut rng, &[2, 3, 5, 7], -1.0, 1.0);
        let d = rand_t(&mut rng, &[2, 1, 5, 7], 0.1, 1.0);
        let warped = [
            rand_t(&mut rng, &[2, 3, 5, 7], -1.0, 1.0),
            rand_t(&mut rng, &[2, 3, 5, 7], -1.0, 1.0),
        ];
        let valid = [
            rand_t(&mut rng, &[2, 1, 5, 7], 0.0, 1.0),
            rand_t(&mut rng, &[2, 1, 5, 7], 0.0, 1.0),
        ];
        let masks = [
            rand_t(&mut rng, &[2, 1, 5, 7], 0.1, 0.9),
            rand_t(&mut rng, &[2, 1, 5, 7], 0.1, 0.9),
        ];
        for m in [None, Some(&masks[..])] {
            let lw = LossWeights::default();
            let mut acc = LossAccumulator::new(lw, DType::F64, &dev).unwrap();
            acc.add_scale(&ScaleInputs {
                scale: 0,
                target: &t,
                disp: &d,
                warped: &warped,
                valid: &valid,
                masks: m,
            })
            .unwrap();
            let v = acc.finish().unwrap().values().unwrap();
            let (mut ph, mut ds) = (0.0, 0.0);
            for k in 0..2 {
                let e = m.map(|m| &m[k]);
                ph += lw.photometric * val(&photometric_l1(&t, &warped[k], &valid[k], e).unwrap());
                ds += lw.ssim * val(&masked_dssim(&t, &warped[k], &valid[k], e).unwrap());
            }
            assert!(
                (v.photometric - ph).abs() < 1e-14,
                "{} vs {ph}",
                v.photometric
            );
            assert!((v.ssim - ds).abs() < 1e-14, "{} vs {ds}", v.ssim);
        }
    }
}
