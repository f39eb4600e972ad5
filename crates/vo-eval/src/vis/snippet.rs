//! The validation strip's content: one forward pass (depth, then the compositional
//! re-estimation with its final warp and masks, docs/protocols.md §2) on a few held-out snippets,
//! each row showing the target, its predicted disparity with a scale bar, the ground-truth
//! disparity when the world has it, every source warped by the FINAL step's pose, the
//! explainability masks when the pose network has them, and the photometric error.

use candle_core::{DType, Device, Tensor};
use vo_data::image_io::resize_planar;
use vo_data::{DepthMap, RgbImage};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::warp::Padding;
use vo_models::reestimation::{compositional_reestimation_with, ReestimationOptions};
use vo_models::VoModel;

use super::colormap::{colourise, quantile, ColourMap};
use super::strip::{compose, scale_bar, Panel};
use super::VisError;

/// The photometric error panel maps mean absolute error 0..ERROR_RANGE (images in [0, 1]) to
/// the colour map: fixed, so that strips of different steps compare.
pub const ERROR_RANGE: f32 = 0.3;

/// One held-out snippet at the network's input size.
#[derive(Debug, Clone)]
pub struct StripFrame {
    /// The target's frame number in its sequence (for the title).
    pub index: usize,
    /// The snippet's frames in temporal order (values in [0, 1]); the target is the middle one.
    pub frames: Vec<RgbImage>,
    /// Ground-truth depth of the target at the same size (0 = none), when the world has it.
    pub gt_depth: Option<DepthMap>,
}

/// The model and how to run it for a strip.
#[derive(Debug, Clone, Copy)]
pub struct StripNet<'a> {
    /// The networks.
    pub model: &'a VoModel,
    /// Intrinsics at the network's input size.
    pub k: Intrinsics,
    /// Re-estimation steps r.
    pub steps: usize,
    /// The warps' out-of-image rule (as in training).
    pub padding: Padding,
    /// Where to run.
    pub device: &'a Device,
}

fn to_tensor(img: &RgbImage, device: &Device) -> candle_core::Result<Tensor> {
    let data: Vec<f32> = img.data.iter().map(|v| 2.0 * v - 1.0).collect();
    Tensor::from_vec(data, (1, 3, img.height, img.width), device)
}

/// `[B, C, H, W]` as one `Vec<f32>` per batch item.
fn per_item(t: &Tensor) -> candle_core::Result<Vec<Vec<f32>>> {
    let b = t.dim(0)?;
    let flat = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let n = flat.len() / b.max(1);
    Ok(flat.chunks_exact(n.max(1)).map(<[f32]>::to_vec).collect())
}

/// The last step's masks on the host: per item `[N−1, h, w]`, with that `(h, w)`.
struct HostMasks {
    per_item: Vec<Vec<f32>>,
    size: (usize, usize),
}

/// What the forward pass gave for one batch, on the host.
struct Outputs {
    disp: Vec<Vec<f32>>,
    /// `[source][item]`, planar RGB in [−1, 1].
    warped: Vec<Vec<Vec<f32>>>,
    valid: Vec<Vec<Vec<f32>>>,
    /// The finest mask scale's masks, when the pose network has the decoder.
    masks: Option<HostMasks>,
}

fn forward(net: &StripNet, frames: &[StripFrame]) -> Result<Outputs, VisError> {
    let n = frames[0].frames.len();
    let half = n / 2;
    let stack = |j: usize| -> candle_core::Result<Tensor> {
        let items = frames
            .iter()
            .map(|f| to_tensor(&f.frames[j], net.device))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::cat(&items, 0)
    };
    let target = stack(half)?;
    let sources = (0..n)
        .filter(|&j| j != half)
        .map(stack)
        .collect::<candle_core::Result<Vec<_>>>()?;
    let depth = net.model.depth.forward(&target, false)?;
    let k = net
        .k
        .to_tensor(net.device)?
        .unsqueeze(0)?
        .repeat((frames.len(), 1, 1))?;
    let out = compositional_reestimation_with(
        &net.model.pose,
        &target,
        &sources,
        &depth.depth(0)?,
        &k,
        net.steps,
        ReestimationOptions {
            masks: true,
            final_warp: true,
            padding: net.padding,
        },
    )?;
    let disp = depth
        .disparities
        .first()
        .ok_or_else(|| VisError::Input("the depth network returned no disparity".into()))?;
    let masks = match out.masks.as_ref().and_then(|m| m.first()) {
        Some(m) => {
            let (_, _, h, w) = m.dims4()?;
            Some(HostMasks {
                per_item: per_item(m)?,
                size: (h, w),
            })
        }
        None => None,
    };
    Ok(Outputs {
        disp: per_item(disp)?,
        warped: out.warped.iter().map(per_item).collect::<Result<_, _>>()?,
        valid: out.valid.iter().map(per_item).collect::<Result<_, _>>()?,
        masks,
    })
}

/// Per pixel, the mean over sources (where the warp is valid) of the channel-mean |target −
/// warped|, in [0, 1] image units; 0 where no source sees the pixel.
fn photometric_error(target: &RgbImage, warped: &[&[f32]], valid: &[&[f32]]) -> Vec<f32> {
    let n = target.width * target.height;
    let mut sum = vec![0.0f32; n];
    let mut count = vec![0u32; n];
    for (w, v) in warped.iter().zip(valid) {
        for i in 0..n {
            if v[i] > 0.5 {
                let e: f32 = (0..3)
                    .map(|c| (target.data[c * n + i] - (w[c * n + i] + 1.0) / 2.0).abs())
                    .sum();
                sum[i] += e / 3.0;
                count[i] += 1;
            }
        }
    }
    sum.iter()
        .zip(&count)
        .map(|(s, &c)| if c > 0 { s / c as f32 } else { 0.0 })
        .collect()
}

fn source_label(j: usize, half: usize) -> String {
    let off = j as i64 - half as i64;
    format!("t{off:+}")
}

/// The panels of one row (see the module doc).
fn row(f: &StripFrame, out: &Outputs, b: usize) -> Vec<Panel> {
    let target = &f.frames[f.frames.len() / 2];
    let (w, h) = (target.width, target.height);
    let half = f.frames.len() / 2;
    let disp = &out.disp[b];
    let range = (quantile(disp, 0.01), quantile(disp, 0.99));
    let mut panels = vec![
        Panel::new(format!("target {:06}", f.index), target.clone()),
        Panel::new("disparity", colourise(disp, w, h, range, ColourMap::Magma)),
        scale_bar(h, range, ColourMap::Magma),
    ];
    if let Some(gt) = &f.gt_depth {
        // Metric GT and the up-to-scale prediction share one colour scale after matching medians.
        let gt_disp: Vec<f32> = gt
            .data
            .iter()
            .map(|&d| if d > 0.0 { 1.0 / d } else { 0.0 })
            .collect();
        let valid: Vec<f32> = gt_disp.iter().copied().filter(|&d| d > 0.0).collect();
        let pred: Vec<f32> = disp
            .iter()
            .zip(&gt_disp)
            .filter(|(_, g)| **g > 0.0)
            .map(|(&p, _)| p)
            .collect();
        let ratio = quantile(&pred, 0.5) / quantile(&valid, 0.5).max(1e-12);
        let scaled: Vec<f32> = gt_disp.iter().map(|d| d * ratio).collect();
        panels.push(Panel::new(
            "GT disp (median-scaled)",
            colourise(&scaled, w, h, range, ColourMap::Magma),
        ));
    }
    let sources: Vec<usize> = (0..f.frames.len()).filter(|&j| j != half).collect();
    for (s, &j) in sources.iter().enumerate() {
        let data = out.warped[s][b].iter().map(|v| (v + 1.0) / 2.0).collect();
        let img = RgbImage {
            width: w,
            height: h,
            data,
        };
        panels.push(Panel::new(
            format!("{} warped (final)", source_label(j, half)),
            img,
        ));
    }
    if let Some(masks) = &out.masks {
        let (mh, mw) = masks.size;
        let per = mh * mw;
        for (s, &j) in sources.iter().enumerate() {
            let m = &masks.per_item[b][s * per..(s + 1) * per];
            let m = resize_planar(m, 1, mh, mw, h, w);
            panels.push(Panel::new(
                format!("{} mask", source_label(j, half)),
                colourise(&m, w, h, (0.0, 1.0), ColourMap::Grey),
            ));
        }
    }
    let warped: Vec<&[f32]> = out.warped.iter().map(|s| s[b].as_slice()).collect();
    let valid: Vec<&[f32]> = out.valid.iter().map(|s| s[b].as_slice()).collect();
    let err = photometric_error(target, &warped, &valid);
    panels.push(Panel::new(
        format!("photometric L1 0-{ERROR_RANGE}"),
        colourise(&err, w, h, (0.0, ERROR_RANGE), ColourMap::Magma),
    ));
    panels
}

/// One row of panels per snippet of `frames` (all the same length, an odd number ≥ 3 matching
/// the model, every image at the network's input size).
pub fn strip_rows(net: &StripNet, frames: &[StripFrame]) -> Result<Vec<Vec<Panel>>, VisError> {
    let Some(first) = frames.first() else {
        return Err(VisError::Empty);
    };
    let n = net.model.config.pose.num_frames;
    let size = (first.frames[0].width, first.frames[0].height);
    for f in frames {
        if f.frames.len() != n {
            return Err(VisError::Input(format!(
                "snippet at frame {} has {} frames, the model takes {n}",
                f.index,
                f.frames.len()
            )));
        }
        let sizes_ok = f.frames.iter().all(|i| (i.width, i.height) == size)
            && f.gt_depth
                .as_ref()
                .is_none_or(|d| (d.width, d.height) == size);
        if !sizes_ok {
            return Err(VisError::Input(format!(
                "snippet at frame {}: every image must be {}×{}",
                f.index, size.0, size.1
            )));
        }
    }
    let out = forward(net, frames)?;
    Ok(frames
        .iter()
        .enumerate()
        .map(|(b, f)| row(f, &out, b))
        .collect())
}

/// The composed strip of [`strip_rows`].
pub fn validation_strip(net: &StripNet, frames: &[StripFrame]) -> Result<RgbImage, VisError> {
    compose(&strip_rows(net, frames)?)
}
