//! `vo eval-depth`: the Eigen depth metrics of docs/protocols.md §7 for a trained model or a
//! SfMLearner-style prediction file (N×h×w float32 `.npy` in split order, §8), against GT
//! from the velodyne scans (cached).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use vo_data::calib::CamToCam;
use vo_data::image_io::image_size;
use vo_data::splits::read_test_files;
use vo_data::splits::TestFrame;
use vo_data::velodyne::gt_depths;
use vo_data::DepthMap;
use vo_eval::scale::{scale_depth_predictions, DepthScaling};
use vo_eval::ScaleMode;
use vo_eval::{
    predict_depth_files, score_depth, DepthReport, DepthScore, LoadedModel, PairSource, RunOptions,
};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::npy::read_npy;
use vo_kernels::device::{describe, DeviceSpec};
use vo_metrics::DepthEvalOptions;

use super::eval_model::{self, BUILTIN_WORLD};

/// Arguments of `vo eval-depth`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Test split: reads SPLITS/test_files_<SPLIT>.txt, where SPLITS is the `splits/` folder
    /// beside the raw folder (as `vo synth` and scripts/fetch_kitti.sh lay them out).
    #[arg(long, default_value = "eigen")]
    pub split: String,
    /// Test list to use instead of --split (lines `DATE/DRIVE/image_0X/data/NNNNNNNNNN.png`).
    #[arg(long, value_name = "FILE")]
    pub split_file: Option<PathBuf>,
    /// KITTI raw root (DATE/DATE_drive_DDDD_sync/…) or a synthetic world [default: the raw
    /// folder beside the model's training data, else data/synth/demo/raw].
    #[arg(long, value_name = "RAW_DIR")]
    pub data: Option<PathBuf>,
    /// Model to evaluate: run directory, checkpoint folder or .safetensors file [default: the
    /// latest run under runs/, unless --pred-depth is given].
    #[arg(long, value_name = "RUN_DIR|FILE", conflicts_with = "pred_depth")]
    pub checkpoint: Option<PathBuf>,
    /// Score a prediction file instead of a model: N×h×w float32 depth .npy in split order
    /// (SfMLearner's output format).
    #[arg(long, value_name = "PRED.npy")]
    pub pred_depth: Option<PathBuf>,
    /// Images per forward pass.
    #[arg(long, value_name = "B", default_value_t = 8)]
    pub batch_size: usize,
    /// Do not median-scale the prediction (for metric-scale predictions); the same as
    /// `--scale none`.
    #[arg(long, conflicts_with = "scale")]
    pub no_median_scaling: bool,
    /// How predictions are scaled before the metrics: median (each image by its median ratio to
    /// the GT, the Eigen protocol), gt (one factor for the split from the GT), camera-height:H
    /// (each image from the ground plane in its predicted depth, the camera H metres above it,
    /// e.g. camera-height:1.65 on KITTI) or none [default: median].
    #[arg(long, value_name = "MODE", value_parser = ScaleMode::parse)]
    pub scale: Option<ScaleMode>,
    /// Where the velodyne GT cache lives [default: RAW_DIR/.vo-cache].
    #[arg(long, value_name = "DIR")]
    pub cache_dir: Option<PathBuf>,
    /// Also write the metrics as JSON to this file.
    #[arg(long, value_name = "OUT")]
    pub json: Option<PathBuf>,
    /// The device the depth network runs on.
    #[arg(long, value_name = "DEVICE", default_value = "cpu", help = eval_model::DEVICE_HELP)]
    pub device: DeviceSpec,
}

/// A raw folder: a synthetic world's (or a fetch_kitti.sh target's) `raw/`, or the folder itself.
fn raw_of(dir: &Path) -> PathBuf {
    let raw = dir.join("raw");
    if raw.is_dir() && (dir.join("synth.json").is_file() || dir.join("splits").is_dir()) {
        raw
    } else {
        dir.to_path_buf()
    }
}

/// The raw folder for a model trained on `data_root` (an odometry root beside `raw/`).
fn raw_beside(data_root: &Path) -> Option<PathBuf> {
    let parent = data_root.parent()?;
    let raw = parent.join("raw");
    if raw.is_dir() {
        return Some(raw);
    }
    // fetch_kitti.sh puts the odometry root at TARGET/odometry/dataset.
    let up = parent.parent()?.join("raw");
    up.is_dir().then_some(up)
}

fn split_file(args: &Args, raw: &Path) -> Result<PathBuf> {
    if let Some(f) = &args.split_file {
        if !f.is_file() {
            bail!("split file {} does not exist", f.display());
        }
        return Ok(f.clone());
    }
    let base = raw.parent().unwrap_or(Path::new("."));
    let f = base
        .join("splits")
        .join(format!("test_files_{}.txt", args.split));
    if !f.is_file() {
        bail!(
            "no split file for --split {} at {} (pass --split-file FILE, or fetch the splits with \
             scripts/fetch_kitti.sh)",
            args.split,
            f.display()
        );
    }
    Ok(f)
}

/// The raw folder: `--data`, else the one beside the model's training data, else the built-in
/// world's.
fn raw_folder(args: &Args, model: Option<&LoadedModel>) -> Result<PathBuf> {
    let raw = match &args.data {
        Some(d) => raw_of(d),
        None => model
            .and_then(|m| m.config.data_root.as_deref())
            .and_then(raw_beside)
            .unwrap_or_else(|| Path::new(BUILTIN_WORLD).join("raw")),
    };
    if !raw.is_dir() {
        bail!(
            "raw data folder {} does not exist (pass --data with a KITTI raw root or a world from \
             `vo synth`)",
            raw.display()
        );
    }
    Ok(raw)
}

/// The depth maps of a SfMLearner-style N×h×w float32 `.npy`, one per test image.
fn npy_predictions(npy: &Path, n_frames: usize, split_path: &Path) -> Result<Vec<DepthMap>> {
    let arr = read_npy(npy)?;
    if arr.shape.len() != 3 || arr.shape[0] != n_frames {
        bail!(
            "{}: shape {:?}, but the split {} has {} images: expected an N×h×w float32 \
             array with N = {} (one depth map per test image, in split order)",
            npy.display(),
            arr.shape,
            split_path.display(),
            n_frames,
            n_frames
        );
    }
    let (h, w) = (arr.shape[1], arr.shape[2]);
    if h == 0 || w == 0 {
        bail!(
            "{}: shape {:?} has an empty depth map",
            npy.display(),
            arr.shape
        );
    }
    Ok(arr
        .data
        .chunks_exact(h * w)
        .map(|c| DepthMap {
            width: w,
            height: h,
            data: c.to_vec(),
        })
        .collect())
}

/// Prints the one-line summary and the metrics table.
fn print_table(
    args: &Args,
    split_path: &Path,
    score: &DepthScore,
    opts: &DepthEvalOptions,
    (mode, scaling): (ScaleMode, &DepthScaling),
    device: Option<&str>,
) -> Result<()> {
    let m = &score.mean;
    outln!(
        "{} images ({}), {}Garg crop, {} < gt < {}",
        score.count,
        args.split_file
            .as_ref()
            .map(|_| split_path.display().to_string())
            .unwrap_or_else(|| format!("split {}", args.split)),
        if opts.median_scaling {
            format!("median scaling (mean factor {:.4}), ", m.scale)
        } else {
            String::new()
        },
        opts.min_depth,
        opts.max_depth
    )?;
    outln!(
        "scale: {mode}{}, {}; {}",
        scaling
            .mean_factor()
            .map(|f| format!(" (mean factor {f:.4})"))
            .unwrap_or_default(),
        mode.units(),
        scaling.how
    )?;
    if let Some(d) = device {
        outln!("device: {d}")?;
    }
    let names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];
    let vals = [m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3];
    outln!(
        "{}",
        names
            .iter()
            .map(|n| format!("{n:>9}"))
            .collect::<Vec<_>>()
            .join(" |")
    )?;
    outln!(
        "{}",
        vals.iter()
            .map(|v| format!("{v:>9.4}"))
            .collect::<Vec<_>>()
            .join(" |")
    )?;
    Ok(())
}

/// The scale mode: `--scale`, else `none` under `--no-median-scaling`, else the Eigen protocol's
/// per-image median.
fn scale_mode(args: &Args) -> ScaleMode {
    match (args.scale, args.no_median_scaling) {
        (Some(m), _) => m,
        (None, true) => ScaleMode::None,
        (None, false) => ScaleMode::Median,
    }
}

/// Each prediction's intrinsics at its own size, for `--scale camera-height:H`: `P_rect_02` of
/// the frame's date, scaled from the image's size to the prediction's.
fn prediction_intrinsics(
    raw: &Path,
    frames: &[TestFrame],
    preds: &[DepthMap],
) -> Result<Vec<Intrinsics>> {
    let mut by_date: std::collections::HashMap<String, Intrinsics> = Default::default();
    let mut out = Vec::with_capacity(frames.len());
    for (f, p) in frames.iter().zip(preds) {
        let k = match by_date.get(&f.date) {
            Some(k) => *k,
            None => {
                let calib = raw.join(&f.date).join("calib_cam_to_cam.txt");
                let c = CamToCam::read(&calib)
                    .with_context(|| format!("--scale camera-height needs {}", calib.display()))?;
                let k = Intrinsics::from_projection(&c.cams[f.camera.min(3)].p_rect);
                by_date.insert(f.date.clone(), k);
                k
            }
        };
        let (iw, ih) = image_size(&raw.join(f.image_path()))?;
        out.push(k.scaled(p.width as f64 / iw as f64, p.height as f64 / ih as f64));
    }
    Ok(out)
}

/// Brings the predictions to `mode`'s scale; returns how, and the metric options that go with it.
fn apply_scale(
    mode: ScaleMode,
    raw: &Path,
    frames: &[TestFrame],
    (gt, preds): (&[DepthMap], &mut [DepthMap]),
    names: &[String],
) -> Result<(DepthScaling, DepthEvalOptions)> {
    let k_pred = match mode {
        ScaleMode::CameraHeight(_) => Some(prediction_intrinsics(raw, frames, preds)?),
        _ => None,
    };
    let scaling = scale_depth_predictions(
        mode,
        gt,
        preds,
        k_pred.as_deref(),
        names,
        &DepthEvalOptions::default(),
    )?;
    let opts = DepthEvalOptions {
        median_scaling: scaling.per_image_median,
        ..DepthEvalOptions::default()
    };
    Ok((scaling, opts))
}

/// Runs `vo eval-depth`.
pub fn run(args: Args) -> Result<()> {
    let device = eval_model::open_device(args.device)?;
    if args.batch_size == 0 {
        bail!("--batch-size must be at least 1");
    }
    let model = match &args.pred_depth {
        Some(_) => None,
        None => Some(eval_model::load(
            &eval_model::ModelSource {
                checkpoint: args.checkpoint.clone(),
                steps: None,
                batch_size: args.batch_size,
                pairs: PairSource::default(),
                device: args.device,
            },
            &device,
        )?),
    };
    let raw = raw_folder(&args, model.as_ref())?;
    let split_path = split_file(&args, &raw)?;
    vo_geometry::io::refuse_overwriting_inputs(
        &[("--json", args.json.as_deref())],
        &[
            ("predicted depth (--pred-depth)", args.pred_depth.as_deref()),
            ("split file", Some(&split_path)),
            (
                "checkpoint weights",
                model.as_ref().map(|m| m.weights.as_path()),
            ),
        ],
    )?;
    let frames = read_test_files(&split_path)?;
    if frames.is_empty() {
        bail!("{}: the split lists no images", split_path.display());
    }
    eprintln!(
        "split {}: {} images; GT from velodyne scans under {}",
        split_path.display(),
        frames.len(),
        raw.display()
    );
    let gt = gt_depths(&raw, &frames, args.cache_dir.as_deref())
        .context("computing GT depth from the velodyne scans")?;
    eprintln!(
        "GT depth {} {}",
        if gt.from_cache {
            "read from"
        } else {
            "cached in"
        },
        gt.cache_file.display()
    );
    let (preds, source) = match (&args.pred_depth, &model) {
        (Some(npy), _) => (
            npy_predictions(npy, frames.len(), &split_path)?,
            npy.display().to_string(),
        ),
        (None, Some(m)) => {
            // Test lists name KITTI's .png; a raw tree stored as JPEG is read as such (issue 20).
            let paths: Vec<PathBuf> = frames
                .iter()
                .map(|f| vo_data::image_io::existing_frame_path(raw.join(f.image_path())))
                .collect();
            let opts = RunOptions {
                steps: 1,
                batch_size: args.batch_size,
                progress: true,
                pairs: PairSource::default(),
            };
            (
                predict_depth_files(m, &paths, &opts)?,
                m.weights.display().to_string(),
            )
        }
        (None, None) => bail!("give --checkpoint or --pred-depth"),
    };
    let names: Vec<String> = frames
        .iter()
        .map(|f| f.image_path().display().to_string())
        .collect();
    let mode = scale_mode(&args);
    let mut preds = preds;
    let (scaling, opts) = apply_scale(mode, &raw, &frames, (&gt.maps, &mut preds), &names)?;
    let score = score_depth(&gt.maps, &preds, &names, &opts)?;
    if !score.skipped.is_empty() {
        eprintln!(
            "note: {} image(s) without valid GT in the crop were skipped (first: {})",
            score.skipped.len(),
            score.skipped[0]
        );
    }
    let device_name = model.as_ref().map(|m| describe(&m.device));
    print_table(
        &args,
        &split_path,
        &score,
        &opts,
        (mode, &scaling),
        device_name.as_deref(),
    )?;
    if let Some(out) = &args.json {
        let mut report = DepthReport::new(
            &args.split,
            &split_path.display().to_string(),
            &source,
            &score,
            opts.median_scaling,
        );
        report.set_scale(mode, &scaling);
        report.device = device_name;
        let text = serde_json::to_string_pretty(&report)? + "\n";
        vo_geometry::io::write_atomic(out, text.as_bytes())?;
        outln!("wrote {}", out.display())?;
    }
    Ok(())
}
