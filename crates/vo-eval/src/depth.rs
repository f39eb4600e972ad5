//! Depth prediction (PROTOCOLS.md §2): depth maps of images or image files at the network's
//! input size, batched.

use std::path::PathBuf;

use candle_core::{DType, Tensor};
use rayon::prelude::*;
use vo_data::image_io::load_rgb;
use vo_data::{DepthMap, RgbImage};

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
    let depth = model.model.depth.forward(&x, false)?.depth(0)?;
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
    if opts.batch_size == 0 {
        return Err(EvalError::Input("batch size must be at least 1".into()));
    }
    let pb = progress_bar(opts.progress, paths.len(), "images");
    let mut out = Vec::with_capacity(paths.len());
    for chunk in paths.chunks(opts.batch_size) {
        let imgs = chunk
            .par_iter()
            .map(|p| load_rgb(p).map_err(EvalError::from))
            .collect::<Result<Vec<_>>>()?;
        out.extend(predict_depth(model, &imgs)?);
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    Ok(out)
}
