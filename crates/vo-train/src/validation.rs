//! Periodic validation: the snippet ATE (docs/protocols.md §7) on a held-out odometry sequence,
//! predicted and scored by vo-eval's pose predictor on the trainer's in-memory model
//! (`vo_eval::validation`), the depth network's collapse checks, and the image strip of a few
//! held-out snippets drawn at every validation (issue 19, `vo_eval::vis`). On an SfMLearner or
//! folders layout (issue 20) the held-out scenes need no GT poses: validation reports the
//! photometric loss on them, and the snippet ATE too where the first held-out scene has
//! `poses.txt`.

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use vo_data::image_io::{read_depth_png, resize_planar, save_rgb};
use vo_data::layout::{open_split, Layout};
use vo_data::loader::{batch_at, FrameSequence, LoaderConfig, SnippetDataset, StaticRemoval};
use vo_data::odometry::OdometrySequence;
use vo_data::DepthMap;
use vo_eval::validation::{validate_windows, window_starts, ValidationWindows};
use vo_eval::vis::{validation_strip, StripFrame, StripNet};
use vo_eval::PosePredictor;
use vo_metrics::SnippetAte;

use crate::trainer::{Result, TrainError, Trainer};

pub use vo_eval::validation::{ValidationMethod, ValidationRow};

/// The result of one validation pass.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidationResult {
    /// The sequence.
    pub sequence: String,
    /// How poses were obtained.
    pub method: ValidationMethod,
    /// The snippet ATE over the evaluated windows (no windows without GT poses).
    pub ate: SnippetAte,
    /// Mean photometric loss over the held-out snippets (layouts other than KITTI only).
    pub photometric: Option<f64>,
}

impl ValidationResult {
    /// The typed `validation.csv` row for `step`.
    pub fn row(&self, step: u64) -> ValidationRow {
        let mut row = ValidationRow::new(step, &self.sequence, self.method, &self.ate);
        row.photometric = self.photometric;
        row
    }

    /// The `validation.csv` line for `step` (see [`crate::rundir::VALIDATION_HEADER`]).
    pub fn csv_line(&self, step: u64) -> String {
        self.row(step).to_csv_line()
    }
}

fn vinvalid(msg: String) -> TrainError {
    TrainError::Validation(msg)
}

/// Checks that the validation sequence exists and has GT poses (before a run starts); on a
/// scene layout, that there is a held-out scene with at least one snippet.
pub fn check_validation_data(data_root: &Path, cfg: &crate::config::TrainConfig) -> Result<()> {
    if cfg.layout != Layout::Kitti {
        held_out_scenes(data_root, cfg)?;
        return Ok(());
    }
    let seq = OdometrySequence::open(data_root, &cfg.validation.sequence)?;
    if seq.gt_poses().is_none() {
        return Err(vinvalid(format!(
            "sequence {} has no ground-truth poses ({}); choose another --validation-seq or \
             --validate-every 0",
            cfg.validation.sequence,
            seq.poses_path().display()
        )));
    }
    Ok(())
}

/// The held-out scenes of a scene layout and their snippets (an error when there are none).
fn held_out_scenes(
    data_root: &Path,
    cfg: &crate::config::TrainConfig,
) -> Result<(Vec<FrameSequence>, SnippetDataset)> {
    let split = open_split(data_root, cfg.layout)?;
    let none = || {
        vinvalid(format!(
            "{}: no held-out scene with {} or more frames to validate on ({} layout: list scenes \
             in val.txt, or give two or more sequence folders); or train with --validate-every 0",
            data_root.display(),
            cfg.loader.num_frames,
            cfg.layout.name()
        ))
    };
    if split.val.is_empty() {
        return Err(none());
    }
    let snippets = SnippetDataset::from_sequences(
        split.val.clone(),
        cfg.loader.num_frames,
        &StaticRemoval::None,
    )?;
    if snippets.is_empty() {
        return Err(none());
    }
    Ok((split.val, snippets))
}

/// Validation on a scene layout: the mean photometric loss (the training loss's photometric and
/// DSSIM terms, as weighted there) over at most `max_windows` held-out snippets, unaugmented;
/// plus the snippet ATE on the first held-out scene when it has GT poses.
fn validate_scenes(trainer: &Trainer, data_root: &Path) -> Result<ValidationResult> {
    let cfg = trainer.config();
    let (val, snippets) = held_out_scenes(data_root, cfg)?;
    let batch = cfg.loader.batch_size.min(snippets.len());
    let loader_cfg = LoaderConfig {
        batch_size: batch,
        augment: false,
        flip: false,
        prefetch: 0,
        workers: 0,
        ..cfg.loader.clone()
    };
    let cap = match cfg.validation.max_windows {
        0 => usize::MAX,
        m => m.div_ceil(batch),
    };
    let batches = (snippets.len() / batch).clamp(1, cap.max(1));
    let mut sum = 0.0;
    for k in 0..batches {
        let b = batch_at(&snippets, &loader_cfg, cfg.seed, k as u64, trainer.device())?;
        let v = trainer.loss(&b)?.values()?;
        sum += v.photometric + v.ssim;
    }
    let photometric = Some(sum / batches as f64);
    let first = &val[0];
    let method = ValidationMethod::for_window(cfg.model.pose.num_frames, cfg.validation.window)
        .map_err(|e| vinvalid(e.to_string()))?;
    let ate = match &first.t_world_cam {
        Some(gt) => scene_ate(trainer, first, gt, method)?,
        None => SnippetAte::from_window_errors(cfg.validation.window, Vec::new()),
    };
    let names: Vec<&str> = val.iter().map(|s| s.name.as_str()).collect();
    Ok(ValidationResult {
        sequence: names.join("+"),
        method,
        ate,
        photometric,
    })
}

/// The snippet ATE of a held-out scene with GT poses.
fn scene_ate(
    trainer: &Trainer,
    seq: &FrameSequence,
    gt: &[vo_geometry::Se3],
    method: ValidationMethod,
) -> Result<SnippetAte> {
    let cfg = trainer.config();
    let window = cfg.validation.window;
    let starts = window_starts(seq.image_paths.len(), window, cfg.validation.max_windows);
    if starts.is_empty() {
        return Ok(SnippetAte::from_window_errors(window, Vec::new()));
    }
    let windows = ValidationWindows {
        starts,
        window,
        method,
    };
    validate_windows(
        &predictor(trainer),
        &seq.image_paths,
        &seq.intrinsics,
        gt,
        &windows,
    )
    .map_err(|e| vinvalid(e.to_string()))
}

/// vo-eval's pose predictor on the trainer's in-memory model, run as it trains.
fn predictor(trainer: &Trainer) -> PosePredictor<'_> {
    let cfg = trainer.config();
    PosePredictor {
        model: trainer.model(),
        height: cfg.loader.height,
        width: cfg.loader.width,
        principal_point: cfg.loader.principal_point,
        // Validation runs the model as it trains, warps between steps included.
        padding: cfg.model.warp_padding,
        device: trainer.device(),
    }
}

/// Computes the snippet ATE of the trainer's current model on `data_root/sequences/<seq>`
/// (KITTI), or the held-out scenes' photometric loss (other layouts).
pub fn validate(trainer: &Trainer, data_root: &Path) -> Result<ValidationResult> {
    let cfg = trainer.config();
    if cfg.layout != Layout::Kitti {
        return validate_scenes(trainer, data_root);
    }
    let vcfg = &cfg.validation;
    let seq = OdometrySequence::open(data_root, &vcfg.sequence)?;
    let gt = seq.gt_poses().ok_or_else(|| {
        vinvalid(format!(
            "sequence {} has no ground-truth poses ({})",
            vcfg.sequence,
            seq.poses_path().display()
        ))
    })?;
    let eval_err = |e: vo_eval::EvalError| vinvalid(e.to_string());
    let window = vcfg.window;
    let method =
        ValidationMethod::for_window(cfg.model.pose.num_frames, window).map_err(eval_err)?;
    let starts = window_starts(seq.len(), window, vcfg.max_windows);
    if starts.is_empty() {
        return Err(vinvalid(format!(
            "sequence {} has {} frames, fewer than one {window}-frame window",
            vcfg.sequence,
            seq.len()
        )));
    }
    let predictor = predictor(trainer);
    let paths: Vec<PathBuf> = (0..seq.len()).map(|i| seq.image_path(i)).collect();
    let windows = ValidationWindows {
        starts,
        window,
        method,
    };
    let ate =
        validate_windows(&predictor, &paths, &seq.intrinsics(), &gt, &windows).map_err(eval_err)?;
    Ok(ValidationResult {
        sequence: vcfg.sequence.clone(),
        method,
        ate,
        photometric: None,
    })
}

/// The run directory's folder of image strips.
pub const IMAGES_DIR: &str = "images";

/// Where the image strip of validation `step` goes: `RUN/images/val_stepSSSSSSS.png` (the name
/// `vo report --html` looks for).
pub fn strip_path(run_dir: &Path, step: u64) -> PathBuf {
    run_dir
        .join(IMAGES_DIR)
        .join(format!("val_step{step:07}.png"))
}

/// `count` snippet targets spread evenly over a `len`-frame sequence (first and last full
/// snippet included), for a `num_frames`-frame model; the same frames at every validation.
pub fn strip_targets(len: usize, num_frames: usize, count: usize) -> Vec<usize> {
    let half = num_frames / 2;
    if count == 0 || len < num_frames {
        return Vec::new();
    }
    let (lo, hi) = (half, len - 1 - half);
    let mut t: Vec<usize> = (0..count)
        .map(|k| {
            if count == 1 {
                (lo + hi) / 2
            } else {
                lo + ((hi - lo) as f64 * k as f64 / (count - 1) as f64).round() as usize
            }
        })
        .collect();
    t.dedup();
    t
}

/// The synthetic world's dense GT depth of frame `i` (`depth_2/`), resized to `h`×`w` as
/// disparity (so sky, 0, stays infinitely far), or `None` for data without it (KITTI).
fn strip_gt_depth(image_path: &Path, i: usize, h: usize, w: usize) -> Result<Option<DepthMap>> {
    let Some(seq_dir) = image_path.parent().and_then(Path::parent) else {
        return Ok(None);
    };
    let p = seq_dir.join("depth_2").join(format!("{i:06}.png"));
    if !p.is_file() {
        return Ok(None);
    }
    let d = read_depth_png(&p)?;
    let disp: Vec<f32> = d
        .data
        .iter()
        .map(|&z| if z > 0.0 { 1.0 / z } else { 0.0 })
        .collect();
    let disp = resize_planar(&disp, 1, d.height, d.width, h, w);
    Ok(Some(DepthMap {
        width: w,
        height: h,
        data: disp
            .iter()
            .map(|&v| if v > 1e-6 { 1.0 / v } else { 0.0 })
            .collect(),
    }))
}

/// Draws the image strip of the trainer's current model on `validation.image_strips` fixed
/// snippets of the validation sequence and writes it to [`strip_path`]; `None` when the config
/// asks for no strip or the sequence is shorter than one snippet. Forward passes only.
pub fn write_image_strip(
    trainer: &Trainer,
    data_root: &Path,
    run_dir: &Path,
    step: u64,
) -> Result<Option<PathBuf>> {
    let cfg = trainer.config();
    // The held-out frames: the validation sequence of a KITTI-style root, else the first
    // held-out scene of an SfMLearner / folders layout (which has no GT depth).
    let (paths, k_full): (Vec<PathBuf>, _) = if cfg.layout == Layout::Kitti {
        let seq = OdometrySequence::open(data_root, &cfg.validation.sequence)?;
        (
            (0..seq.len()).map(|i| seq.image_path(i)).collect(),
            seq.intrinsics(),
        )
    } else {
        let split = open_split(data_root, cfg.layout)?;
        match split.val.into_iter().next() {
            Some(scene) => (scene.image_paths, scene.intrinsics),
            None => return Ok(None),
        }
    };
    let n = cfg.model.pose.num_frames;
    let targets = strip_targets(paths.len(), n, cfg.validation.image_strips);
    if targets.is_empty() {
        return Ok(None);
    }
    let (h, w) = (cfg.loader.height, cfg.loader.width);
    let load = |i: usize| vo_data::image_io::load_rgb(&paths[i]);
    let first = load(0)?;
    let k = k_full.resized(
        w as f64 / first.width as f64,
        h as f64 / first.height as f64,
        cfg.loader.principal_point,
    );
    let mut frames = Vec::with_capacity(targets.len());
    for &t in &targets {
        let imgs = (t - n / 2..=t + n / 2)
            .map(|i| load(i).map(|img| img.resized(h, w)))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let gt_depth = if cfg.layout == Layout::Kitti {
            strip_gt_depth(&paths[t], t, h, w)?
        } else {
            None
        };
        frames.push(StripFrame {
            index: t,
            frames: imgs,
            gt_depth,
        });
    }
    let net = StripNet {
        model: trainer.model(),
        k,
        steps: cfg.model.steps,
        padding: cfg.model.warp_padding,
        device: trainer.device(),
    };
    let img = validation_strip(&net, &frames).map_err(|e| vinvalid(format!("image strip: {e}")))?;
    let path = strip_path(run_dir, step);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| vinvalid(format!("creating {}: {e}", dir.display())))?;
    }
    save_rgb(&path, &img)?;
    Ok(Some(path))
}

/// Below this coefficient of variation a disparity map counts as collapsed to a constant: the
/// collapsed tiny runs measured ≤ 0.001, healthy ones 0.36–0.85 after 2000 steps, and a fresh
/// tiny network starts near 0.017. A healthy run dipped to 0.0030 at step 500 and recovered, so
/// the line sits below that (0.003 before, a false alarm).
pub const COLLAPSED_DISPARITY_CV: f64 = 0.0015;

/// The spread check starts at this step: the healthy ReLU seed 0 of the previous tiny preset
/// measured a spread of 0.0003 at step 250 (and 0.0030 at 500) before its depth took shape.
pub const COLLAPSE_CHECK_FROM_STEP: u64 = 500;

/// Whether the constant-map check runs at `step` (see [`COLLAPSE_CHECK_FROM_STEP`]).
pub fn collapse_check_due(step: u64) -> bool {
    step >= COLLAPSE_CHECK_FROM_STEP
}

/// Mean over the batch of each `[B, 1, H, W]` disparity map's std / mean (its relative spread).
pub fn disparity_spread(disp: &Tensor) -> Result<f64> {
    let (b, _, _, _) = disp.dims4()?;
    let flat = disp.to_dtype(DType::F64)?.flatten_from(1)?;
    let mean = flat.mean_keepdim(1)?;
    let std = flat.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?.sqrt()?;
    let cv: Vec<f64> = (std / mean)?.flatten_all()?.to_vec1()?;
    Ok(cv.iter().sum::<f64>() / b.max(1) as f64)
}

/// The warning to print when the depth network's finest disparity on `target` (`[B, 3, H, W]`)
/// has collapsed to a constant map, or `None` while it still varies.
pub fn disparity_collapse_warning(trainer: &Trainer, target: &Tensor) -> Result<Option<String>> {
    let out = trainer.model().depth.forward(target, false)?;
    let finest = out
        .disparities
        .first()
        .ok_or_else(|| vinvalid("the depth network returned no disparity".into()))?;
    Ok(collapse_message(disparity_spread(finest)?))
}

/// The warning to print when a ReLU DispNet's decoder (levels 4..1, the ones that feed the
/// disparity heads) has a layer with every channel dead on `target`, or `None`.
///
/// The failing tiny runs had such layers by step 1000 (iconv2 4/4, upconv1 4/4) while their
/// disparity spread (0.004–0.015) stayed above [`COLLAPSED_DISPARITY_CV`]; healthy runs had none.
pub fn dead_decoder_warning(trainer: &Trainer, target: &Tensor) -> Result<Option<String>> {
    let vo_models::DepthNet::DispNet(net) = &trainer.model().depth else {
        return Ok(None);
    };
    if net.activation() != vo_models::layers::Activation::Relu {
        return Ok(None);
    }
    let layers = net.relu_activity(target)?;
    Ok(dead_decoder_message(&layers))
}

/// The dead-decoder warning for per-layer activity, or `None` when no decoder layer of levels
/// 4..1 is entirely dead.
fn dead_decoder_message(layers: &[vo_models::dispnet::LayerActivity]) -> Option<String> {
    let dead: Vec<String> = layers
        .iter()
        .filter(|l| {
            let level = l
                .layer
                .trim_start_matches(|c: char| c.is_ascii_alphabetic());
            (l.layer.starts_with("upconv") || l.layer.starts_with("iconv"))
                && matches!(level, "1" | "2" | "3" | "4")
                && l.channels > 0
                && l.dead == l.channels
        })
        .map(|l| format!("{} ({}/{})", l.layer, l.dead, l.channels))
        .collect();
    (!dead.is_empty()).then(|| {
        format!(
            "warning: depth decoder layers with every ReLU channel dead: {}. Nothing passes them \
             and no gradient reaches them again, so the disparities after them stay flat. \
             Restart with --depth-activation elu (the tiny preset's) or a wider depth network",
            dead.join(", ")
        )
    })
}

/// The collapse warning for a disparity spread `cv`, or `None` above [`COLLAPSED_DISPARITY_CV`].
fn collapse_message(cv: f64) -> Option<String> {
    (cv < COLLAPSED_DISPARITY_CV).then(|| {
        format!(
            "warning: the disparity has collapsed to a constant map (relative spread {cv:.4} < \
             {COLLAPSED_DISPARITY_CV}); depth and poses will not improve. Thin networks do this \
             when every ReLU channel of a decoder layer dies: use --depth-activation elu, raise \
             model.depth.min_channels, or lower --lr (docs/experiments/2026-12-14-relu-dead-layers.md)"
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disparity_spread_is_zero_only_for_constant_maps() {
        let dev = candle_core::Device::Cpu;
        let flat = Tensor::full(0.22f32, (2, 1, 4, 6), &dev).unwrap();
        assert!(disparity_spread(&flat).unwrap().abs() < 1e-9);
        // Half the pixels at 0.1, half at 0.3: std 0.1 over mean 0.2.
        let v: Vec<f32> = (0..24)
            .map(|i| if i % 2 == 0 { 0.1 } else { 0.3 })
            .collect();
        let two = Tensor::from_vec(v, (1, 1, 4, 6), &dev).unwrap();
        assert!((disparity_spread(&two).unwrap() - 0.5).abs() < 1e-6);
        let both = Tensor::cat(&[flat.narrow(0, 0, 1).unwrap(), two], 0).unwrap();
        assert!((disparity_spread(&both).unwrap() - 0.25).abs() < 1e-6);
        assert!(disparity_spread(&Tensor::zeros((3, 4), DType::F32, &dev).unwrap()).is_err());
    }

    #[test]
    fn the_csv_header_is_the_typed_rows() {
        assert_eq!(
            crate::rundir::VALIDATION_HEADER,
            vo_eval::validation::VALIDATION_CSV_HEADER
        );
    }
}

#[cfg(test)]
mod world_tests {
    use super::*;
    use crate::run::tests::{tiny_config, tiny_world};
    use candle_core::Device;

    fn img_of_tiny_world() -> Tensor {
        let seq = OdometrySequence::open(tiny_world(), "00").unwrap();
        vo_eval::model::image_tensor(&seq.load_image(0).unwrap(), 32, 104, &Device::Cpu).unwrap()
    }

    #[test]
    fn collapse_threshold_spares_a_healthy_early_dip() {
        // Regression: a healthy run (pose width 0.5) measured 0.0030 at step 500 and recovered;
        // the collapsed runs measured ≤ 0.001.
        assert_eq!(collapse_message(0.0030), None);
        // Regression: a healthy run validated every 250 steps warned at step 250 (spread 0.0003).
        assert!(!collapse_check_due(250) && collapse_check_due(500) && collapse_check_due(6000));
        assert_eq!(collapse_message(0.017), None);
        let w = collapse_message(0.001).expect("a collapsed spread warns");
        assert!(w.contains("relative spread 0.0010 < 0.0015"), "{w}");
    }

    #[test]
    fn dead_decoder_message_names_only_fully_dead_head_levels() {
        use vo_models::dispnet::LayerActivity;
        let l = |layer: &str, channels, dead| LayerActivity {
            layer: layer.into(),
            channels,
            dead,
        };
        // The healthy seed at step 1000: deep layers mostly dead, no head level fully dead.
        let healthy = [
            l("enc7b", 64, 58),
            l("iconv5", 32, 32),
            l("iconv3", 8, 4),
            l("iconv1", 4, 1),
        ];
        assert_eq!(dead_decoder_message(&healthy), None);
        // The failed seed 1 at step 1000.
        let failed = [
            l("enc7b", 64, 38),
            l("iconv2", 4, 4),
            l("upconv1", 4, 4),
            l("iconv1", 4, 1),
        ];
        let w = dead_decoder_message(&failed).expect("a warning");
        assert!(
            w.contains("iconv2 (4/4), upconv1 (4/4)") && w.contains("--depth-activation elu"),
            "{w}"
        );
        assert!(!w.contains("enc7b") && !w.contains("  "), "{w}");
    }

    #[test]
    fn collapse_warning_fires_only_on_a_constant_disparity() {
        let mut cfg = tiny_config(1);
        // The dead-layer check applies to ReLU networks only (the tiny preset's ELU cannot die).
        cfg.model.depth.activation = vo_models::layers::Activation::Relu;
        let t = Trainer::new(cfg, Device::Cpu).unwrap();
        assert_eq!(
            dead_decoder_warning(&t, &img_of_tiny_world()).unwrap(),
            None
        );
        let seq = OdometrySequence::open(tiny_world(), "00").unwrap();
        let img = vo_eval::model::image_tensor(&seq.load_image(0).unwrap(), 32, 104, &Device::Cpu)
            .unwrap();
        assert_eq!(disparity_collapse_warning(&t, &img).unwrap(), None);
        // Dead last decoder layer: the finest head sees only zeros and outputs its bias everywhere.
        {
            let vars = t.varmap().data().lock().unwrap();
            for name in ["depth.iconv1.weight", "depth.iconv1.bias"] {
                let v = vars
                    .get(name)
                    .unwrap_or_else(|| panic!("no variable {name}"));
                v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
            }
        }
        let w = disparity_collapse_warning(&t, &img)
            .unwrap()
            .expect("a warning");
        assert!(
            w.contains("collapsed to a constant map") && w.contains("min_channels"),
            "{w}"
        );
        // The zeroed layer is also reported as dead, by name.
        let w = dead_decoder_warning(&t, &img)
            .unwrap()
            .expect("a dead-layer warning");
        assert!(w.contains("iconv1 (4/4)"), "{w}");
    }

    #[test]
    fn strip_targets_are_spread_over_the_full_snippets() {
        assert_eq!(strip_targets(14, 3, 3), [1, 7, 12]);
        assert_eq!(strip_targets(14, 5, 2), [2, 11]);
        assert_eq!(strip_targets(14, 3, 1), [6]);
        assert_eq!(strip_targets(3, 3, 5), [1]);
        assert!(strip_targets(2, 3, 3).is_empty() && strip_targets(14, 3, 0).is_empty());
    }

    #[test]
    fn the_image_strip_has_one_row_per_frame_and_shows_the_frames_themselves() {
        use vo_eval::vis::strip::{GAP, SCALE_BAR_W, TITLE_H};
        let mut cfg = tiny_config(1);
        cfg.validation.image_strips = 2;
        let t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = write_image_strip(&t, tiny_world(), dir.path(), 5)
            .unwrap()
            .expect("a strip");
        assert_eq!(path, dir.path().join("images/val_step0000005.png"));
        let img = vo_data::image_io::load_rgb(&path).unwrap();
        let (h, w) = (cfg.loader.height, cfg.loader.width);
        // target, disparity, GT disparity, 2 warped sources, 2 masks, error; and the scale bar.
        assert!(t.model().pose.has_mask());
        let panels = 8;
        assert_eq!(
            (img.width, img.height),
            (
                panels * w + SCALE_BAR_W + panels * GAP,
                2 * (TITLE_H + h) + GAP
            )
        );
        // Row 2's target panel is frame 12 of sequence 09 (8-bit rounding apart).
        let seq = OdometrySequence::open(tiny_world(), "09").unwrap();
        let frame = seq.load_image(12).unwrap().resized(h, w);
        let y0 = 2 * TITLE_H + h + GAP;
        let mut worst = 0.0f32;
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    worst = worst.max((img.get(c, y0 + y, x) - frame.get(c, y, x)).abs());
                }
            }
        }
        assert!(
            worst <= 0.5 / 255.0 + 1e-6,
            "target panel differs by {worst}"
        );
        // The mask panels (after disparity, scale, GT and two warps) are grey: r = g = b.
        let x_mask = 3 * (w + GAP) + SCALE_BAR_W + GAP + 2 * (w + GAP);
        for y in TITLE_H..TITLE_H + h {
            for x in x_mask..x_mask + 2 * w + GAP {
                let (r, g, b) = (img.get(0, y, x), img.get(1, y, x), img.get(2, y, x));
                assert!(r == g && g == b, "mask pixel ({x}, {y}) is not grey");
            }
        }
        // The GT panel exists only where the world has GT depth.
        assert!(strip_gt_depth(&seq.image_path(0), 0, h, w)
            .unwrap()
            .is_some());
        let none = strip_gt_depth(&dir.path().join("a/b/000000.png"), 0, h, w).unwrap();
        assert!(none.is_none());
        cfg.validation.image_strips = 0;
        let t = Trainer::new(cfg, Device::Cpu).unwrap();
        assert_eq!(
            write_image_strip(&t, tiny_world(), dir.path(), 6).unwrap(),
            None
        );
    }

    #[test]
    fn chained_and_native_validation_on_the_tiny_world() {
        let mut cfg = tiny_config(1);
        cfg.validation.max_windows = 4;
        let t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let v = validate(&t, tiny_world()).unwrap();
        assert_eq!(v.method, ValidationMethod::Chained);
        assert_eq!((v.ate.count(), v.ate.len), (4, 5));
        assert!(v.ate.per_window.iter().all(|e| e.is_finite() && *e >= 0.0));
        assert!(v.csv_line(7).starts_with("7,09,4,5,chained-3frame,"));
        assert_eq!(ValidationRow::parse_csv_line(&v.csv_line(7)), Ok(v.row(7)));
        cfg.model.pose.num_frames = 5;
        cfg.loader.num_frames = 5;
        let t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let v = validate(&t, tiny_world()).unwrap();
        assert_eq!(v.method, ValidationMethod::Native);
        assert_eq!(v.ate.count(), 4);
        cfg.validation.window = 3;
        let t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let err = validate(&t, tiny_world()).unwrap_err().to_string();
        assert!(
            err.contains("5-frame model cannot give 3-frame windows"),
            "{err}"
        );
        cfg.validation.sequence = "77".into();
        let t = Trainer::new(cfg, Device::Cpu).unwrap();
        let err = validate(&t, tiny_world()).unwrap_err().to_string();
        assert!(err.contains("77"), "{err}");
    }
}
