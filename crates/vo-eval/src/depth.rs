//! Depth prediction (docs/protocols.md §2): depth maps of images or image files at the network's
//! input size, batched; and their Eigen scoring over a test split with its report (§7).

use std::path::PathBuf;

use candle_core::{DType, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use vo_data::image_io::FrameSource;
use vo_data::{DepthMap, RgbImage};
use vo_metrics::{
    depth_errors, resize_bilinear, DepthAccumulator, DepthErrors, DepthEvalOptions, MetricsError,
};

use crate::error::{EvalError, Result};
use crate::model::{check_input_size, image_tensor, progress_bar, LoadedModel, RunOptions};

/// Depth maps (metres, up to the monocular scale) of `images` at the network's input size.
pub fn predict_depth(model: &LoadedModel, images: &[RgbImage]) -> Result<Vec<DepthMap>> {
    if images.is_empty() {
        return Ok(Vec::new());
    }
    let (h, w) = model.input_size();
    check_input_size(h, w)?;
    let batch = images
        .iter()
        .map(|img| image_tensor(img, h, w, &model.device))
        .collect::<Result<Vec<_>>>()?;
    let x = Tensor::cat(&batch, 0)?;
    // Forward only (issue 24): the finest disparity, nothing kept for a backward.
    let depth = model.model.infer_depth(&x)?.depth()?;
    let flat = depth
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok(flat
        .chunks_exact(h * w)
        .map(|d| DepthMap {
            width: w,
            height: h,
            data: d.to_vec(),
        })
        .collect())
}

/// Depth maps of image files at the network's input size, `opts.batch_size` per pass.
pub fn predict_depth_files(
    model: &LoadedModel,
    paths: &[PathBuf],
    opts: &RunOptions,
) -> Result<Vec<DepthMap>> {
    predict_depth_frames(model, paths, opts)
}

/// [`predict_depth_files`] over any frame source (files, or a video's frames in memory).
pub fn predict_depth_frames<F: FrameSource + ?Sized>(
    model: &LoadedModel,
    frames: &F,
    opts: &RunOptions,
) -> Result<Vec<DepthMap>> {
    if opts.batch_size == 0 {
        return Err(EvalError::Input("batch size must be at least 1".into()));
    }
    let n = frames.frame_count();
    let pb = progress_bar(opts.progress, n, "images");
    let mut out = Vec::with_capacity(n);
    let indices: Vec<usize> = (0..n).collect();
    for chunk in indices.chunks(opts.batch_size) {
        let imgs = chunk
            .par_iter()
            .map(|&i| frames.frame(i).map_err(EvalError::from))
            .collect::<Result<Vec<_>>>()?;
        out.extend(predict_depth(model, &imgs)?);
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// The Eigen metrics over a test split (docs/protocols.md §7): the mean over scored images, and the
/// images that could not be scored.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthScore {
    /// Mean metrics over the scored images (its `scale` is the mean median-scaling factor).
    pub mean: DepthErrors,
    /// Images scored.
    pub count: usize,
    /// Names of the images skipped because their scan leaves no valid pixel in the crop.
    pub skipped: Vec<String>,
}

/// Scores predictions against GT maps, one pair per test image (`names` label them in errors):
/// each prediction is resized to its GT map bilinearly, images without a valid GT pixel are
/// skipped, and the metrics are averaged over the rest.
pub fn score_depth(
    gt: &[DepthMap],
    predictions: &[DepthMap],
    names: &[String],
    opts: &DepthEvalOptions,
) -> Result<DepthScore> {
    if gt.len() != predictions.len() || gt.len() != names.len() {
        return Err(EvalError::Input(format!(
            "{} GT maps, {} predictions and {} names: one of each per test image",
            gt.len(),
            predictions.len(),
            names.len()
        )));
    }
    let mut acc = DepthAccumulator::new();
    let mut skipped = Vec::new();
    for ((g, p), name) in gt.iter().zip(predictions).zip(names) {
        let resized = resize_bilinear(&p.data, p.height, p.width, g.height, g.width)?;
        match depth_errors(&g.data, &resized, g.height, g.width, opts) {
            Ok(e) => acc.add(&e),
            // An image whose scan leaves no valid pixel in the crop cannot be scored.
            Err(MetricsError::NoValidDepth { .. }) => skipped.push(name.clone()),
            Err(cause) => {
                return Err(EvalError::Scoring {
                    what: name.clone(),
                    cause,
                })
            }
        }
    }
    let mean = acc.mean().ok_or(EvalError::NoScorableDepth)?;
    Ok(DepthScore {
        mean,
        count: acc.images(),
        skipped,
    })
}

/// What `vo eval-depth --json` writes (and `vo report` reads back).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthReport {
    /// The `--split` name.
    pub split: String,
    /// The test list that was read.
    pub split_file: String,
    /// The weights or prediction file scored.
    pub prediction: String,
    /// Images scored.
    pub count: usize,
    /// Images skipped (no valid GT in the crop).
    pub skipped: usize,
    /// mean(|g − p| / g).
    pub abs_rel: f64,
    /// mean((g − p)² / g).
    pub sq_rel: f64,
    /// sqrt(mean((g − p)²)).
    pub rmse: f64,
    /// sqrt(mean((log g − log p)²)).
    pub rmse_log: f64,
    /// Fraction with max(g/p, p/g) < 1.25.
    pub a1: f64,
    /// … < 1.25².
    pub a2: f64,
    /// … < 1.25³.
    pub a3: f64,
    /// Whether predictions were median-scaled.
    pub median_scaling: bool,
    /// Mean scale factor: of the median scaling, or the one applied beforehand by `--scale`.
    pub mean_scale: f64,
    /// GT pixels evaluated.
    pub pixels: usize,
    /// The `--scale` mode (absent in reports from before issue 20, which used `median`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_mode: Option<String>,
    /// Units of the scaled predictions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub units: Option<String>,
    /// How the scale was found.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_how: Option<String>,
    /// The device the depth network ran on (issue 23; set by the caller); absent for a
    /// prediction file and in older reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
}

impl DepthReport {
    /// The report of `score` on the split `split` (read from `split_file`) for `prediction`.
    pub fn new(
        split: &str,
        split_file: &str,
        prediction: &str,
        score: &DepthScore,
        median_scaling: bool,
    ) -> Self {
        let m = &score.mean;
        DepthReport {
            split: split.to_string(),
            split_file: split_file.to_string(),
            prediction: prediction.to_string(),
            count: score.count,
            skipped: score.skipped.len(),
            abs_rel: m.abs_rel,
            sq_rel: m.sq_rel,
            rmse: m.rmse,
            rmse_log: m.rmse_log,
            a1: m.a1,
            a2: m.a2,
            a3: m.a3,
            median_scaling,
            mean_scale: m.scale,
            pixels: m.pixels,
            scale_mode: None,
            units: None,
            scale_how: None,
            device: None,
        }
    }

    /// Names the scale mode, and for modes that scale beforehand their mean factor.
    pub fn set_scale(
        &mut self,
        mode: crate::scale::ScaleMode,
        scaling: &crate::scale::DepthScaling,
    ) {
        self.scale_mode = Some(mode.to_string());
        self.units = Some(mode.units());
        self.scale_how = Some(scaling.how.clone());
        if let Some(f) = scaling.mean_factor() {
            self.mean_scale = f;
        }
    }
}
