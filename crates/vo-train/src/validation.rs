//! Periodic validation: the snippet ATE (docs/protocols.md §7) on a held-out odometry sequence.
//!
//! A model whose snippet length equals the window is evaluated natively (one snippet centred in
//! each window). A 3-frame model covers an odd window by chaining its pairwise poses from the
//! snippets centred at the window's 2nd, 4th, … frames: with `T_{c→k}` the final re-estimated
//! pose, `T_{first←c} = T_{first←c−1}·T_{c→c−1}` and `T_{first←c+1} = T_{first←c}·T_{c→c+1}⁻¹`.

use std::path::Path;

use candle_core::{DType, Tensor};
use nalgebra::{Matrix4, Vector3};
use vo_data::odometry::OdometrySequence;
use vo_geometry::Se3;
use vo_metrics::{
    snippet_ate_window, window_positions, window_positions_from_pose_tgt_to_src, SnippetAte,
};

use crate::trainer::{Result, TrainError, Trainer};

/// How a window's poses were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValidationMethod {
    /// One snippet as long as the window.
    Native,
    /// Chained pairwise poses of a 3-frame model.
    Chained,
}

impl ValidationMethod {
    /// The name written to `validation.csv`.
    pub fn name(self) -> &'static str {
        match self {
            ValidationMethod::Native => "native",
            ValidationMethod::Chained => "chained-3frame",
        }
    }
}

/// The result of one validation pass.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidationResult {
    /// The sequence.
    pub sequence: String,
    /// How poses were obtained.
    pub method: ValidationMethod,
    /// The snippet ATE over the evaluated windows.
    pub ate: SnippetAte,
}

impl ValidationResult {
    /// The `validation.csv` line for `step` (see [`crate::rundir::VALIDATION_HEADER`]).
    pub fn csv_line(&self, step: u64) -> String {
        format!(
            "{step},{},{},{},{},{},{}",
            self.sequence,
            self.ate.count(),
            self.ate.len,
            self.method.name(),
            self.ate.mean.unwrap_or(f64::NAN),
            self.ate.std.unwrap_or(f64::NAN)
        )
    }
}

fn vinvalid(msg: String) -> TrainError {
    TrainError::Validation(msg)
}

/// First frames of the windows to evaluate: all, or `max` evenly spaced.
fn window_starts(n_frames: usize, window: usize, max: usize) -> Vec<usize> {
    if n_frames < window {
        return Vec::new();
    }
    let all = n_frames - window + 1;
    if max == 0 || all <= max {
        return (0..all).collect();
    }
    (0..max).map(|i| i * (all - 1) / (max - 1).max(1)).collect()
}

/// Checks that the validation sequence exists and has GT poses (before a run starts).
pub fn check_validation_data(data_root: &Path, cfg: &crate::config::TrainConfig) -> Result<()> {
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

/// How windows of `window` frames are covered by an `n_model`-frame pose network.
fn validation_method(n_model: usize, window: usize) -> Result<ValidationMethod> {
    if n_model == window {
        Ok(ValidationMethod::Native)
    } else if n_model == 3 && window % 2 == 1 && window >= 3 {
        Ok(ValidationMethod::Chained)
    } else {
        Err(vinvalid(format!(
            "a {n_model}-frame model cannot give {window}-frame windows (use window {n_model}, \
             or an odd window with a 3-frame model)"
        )))
    }
}

/// Every snippet the windows need: (window index, centre frame).
fn snippet_centres(
    starts: &[usize],
    method: ValidationMethod,
    window: usize,
) -> Vec<(usize, usize)> {
    let mut snippets: Vec<(usize, usize)> = Vec::new();
    for (wi, &a) in starts.iter().enumerate() {
        match method {
            ValidationMethod::Native => snippets.push((wi, a + window / 2)),
            ValidationMethod::Chained => {
                for c in (a + 1..a + window - 1).step_by(2) {
                    snippets.push((wi, c));
                }
            }
        }
    }
    snippets
}

/// The final re-estimated `T_{c→k}` for every source k of every snippet (network input
/// frames cached, 8 snippets per forward pass).
fn predict_snippets(
    trainer: &Trainer,
    seq: &OdometrySequence,
    snippets: &[(usize, usize)],
) -> Result<Vec<Vec<Se3>>> {
    let cfg = trainer.config();
    let n_model = cfg.model.pose.num_frames;
    let half = n_model / 2;
    let (h, w) = (cfg.loader.height, cfg.loader.width);
    let device = trainer.device();
    let k_full = seq.intrinsics();
    let mut frame_cache: std::collections::HashMap<usize, Tensor> = Default::default();
    let mut load = |i: usize| -> Result<Tensor> {
        if let Some(t) = frame_cache.get(&i) {
            return Ok(t.clone());
        }
        let img = seq.load_image(i)?.resized(h, w);
        let data: Vec<f32> = img.data.iter().map(|v| 2.0 * v - 1.0).collect();
        let t = Tensor::from_vec(data, (1, 3, h, w), device)?;
        frame_cache.insert(i, t.clone());
        Ok(t)
    };
    // T_{c→k} for every source k of every snippet, as f64 matrices.
    let mut poses: Vec<Vec<Se3>> = Vec::with_capacity(snippets.len());
    const CHUNK: usize = 8;
    for chunk in snippets.chunks(CHUNK) {
        let mut targets = Vec::with_capacity(chunk.len());
        let mut sources: Vec<Vec<Tensor>> = vec![Vec::with_capacity(chunk.len()); n_model - 1];
        for &(_, c) in chunk {
            targets.push(load(c)?);
            let mut j = 0;
            for f in c - half..=c + half {
                if f != c {
                    sources[j].push(load(f)?);
                    j += 1;
                }
            }
        }
        let target = Tensor::cat(&targets, 0)?;
        let sources: Vec<Tensor> = sources
            .iter()
            .map(|s| Tensor::cat(s, 0))
            .collect::<candle_core::Result<_>>()?;
        let sx = w as f64 / seq_width(seq)? as f64;
        let sy = h as f64 / seq_height(seq)? as f64;
        let k = k_full
            .resized(sx, sy, trainer.config().loader.principal_point)
            .to_tensor(device)?;
        let k = k.unsqueeze(0)?.repeat((chunk.len(), 1, 1))?;
        let out = trainer.model().forward(&target, &sources, &k, false)?;
        let last = out.reestimation.final_t_tgt_to_src();
        let mats: Vec<Vec<Vec<Vec<f64>>>> = last
            .iter()
            .map(|t| t.to_dtype(DType::F64)?.to_vec3::<f64>())
            .collect::<candle_core::Result<_>>()?;
        for b in 0..chunk.len() {
            let per_src: Vec<Se3> = mats
                .iter()
                .map(|m| Se3::from_matrix4(&Matrix4::from_fn(|r, c| m[b][r][c])))
                .collect();
            poses.push(per_src);
        }
    }
    Ok(poses)
}

/// The snippet ATE of each window from the snippets' poses.
fn score_windows(
    gt: &[[f64; 12]],
    starts: &[usize],
    window: usize,
    method: ValidationMethod,
    snippets: &[(usize, usize)],
    poses: &[Vec<Se3>],
) -> Result<Vec<f64>> {
    let half = window / 2;
    let mut errors = Vec::with_capacity(starts.len());
    let mut cursor = 0;
    for (wi, &a) in starts.iter().enumerate() {
        let gt_w: Vec<Se3> = (a..a + window)
            .map(|i| Se3::from_kitti_row(&gt[i]))
            .collect();
        let g = window_positions(&gt_w);
        let p: Vec<Vector3<f64>> = match method {
            ValidationMethod::Native => {
                let src = &poses[cursor];
                cursor += 1;
                // Window order with the identity at the target (middle).
                let mut all = Vec::with_capacity(window);
                all.extend_from_slice(&src[..half]);
                all.push(Se3::identity());
                all.extend_from_slice(&src[half..]);
                window_positions_from_pose_tgt_to_src(&all)
            }
            ValidationMethod::Chained => {
                let mut t_first_k = vec![Se3::identity()];
                while cursor < snippets.len() && snippets[cursor].0 == wi {
                    let src = &poses[cursor];
                    let (t_c_prev, t_c_next) = (src[0], src[1]);
                    let prev = *t_first_k.last().expect("starts with the identity");
                    let t_first_c = prev * t_c_prev;
                    // The general inverse, not the rigid one: the predicted rotation is
                    // orthonormal only to f32 precision, and validation numbers must not move.
                    let inv_next = t_c_next
                        .to_matrix4()
                        .try_inverse()
                        .map(|m| Se3::from_matrix4(&m))
                        .ok_or_else(|| {
                            vinvalid("the model predicted a singular transform".into())
                        })?;
                    t_first_k.push(t_first_c);
                    t_first_k.push(t_first_c * inv_next);
                    cursor += 1;
                }
                t_first_k.iter().map(|m| m.translation).collect()
            }
        };
        let e = snippet_ate_window(&g, &p).map_err(|e| vinvalid(e.to_string()))?;
        errors.push(e);
    }
    Ok(errors)
}

/// Computes the snippet ATE of the trainer's current model on `data_root/sequences/<seq>`.
pub fn validate(trainer: &Trainer, data_root: &Path) -> Result<ValidationResult> {
    let cfg = trainer.config();
    let vcfg = &cfg.validation;
    let seq = OdometrySequence::open(data_root, &vcfg.sequence)?;
    let gt = seq.gt_poses().ok_or_else(|| {
        vinvalid(format!(
            "sequence {} has no ground-truth poses ({})",
            vcfg.sequence,
            seq.poses_path().display()
        ))
    })?;
    let n_model = cfg.model.pose.num_frames;
    let window = vcfg.window;
    let method = validation_method(n_model, window)?;
    let starts = window_starts(seq.len(), window, vcfg.max_windows);
    if starts.is_empty() {
        return Err(vinvalid(format!(
            "sequence {} has {} frames, fewer than one {window}-frame window",
            vcfg.sequence,
            seq.len()
        )));
    }
    let snippets = snippet_centres(&starts, method, window);
    let poses = predict_snippets(trainer, &seq, &snippets)?;
    let errors = score_windows(&gt, &starts, window, method, &snippets, &poses)?;
    Ok(ValidationResult {
        sequence: vcfg.sequence.clone(),
        method,
        ate: SnippetAte::from_window_errors(window, errors),
    })
}

fn seq_width(seq: &OdometrySequence) -> Result<usize> {
    Ok(vo_data::image_io::image_size(&seq.image_path(0))?.0)
}

fn seq_height(seq: &OdometrySequence) -> Result<usize> {
    Ok(vo_data::image_io::image_size(&seq.image_path(0))?.1)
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
             model.depth.min_channels, or lower --lr (README, results)"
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
    fn window_starts_cover_or_subsample() {
        assert_eq!(window_starts(7, 5, 0), vec![0, 1, 2]);
        assert_eq!(window_starts(4, 5, 0), Vec::<usize>::new());
        assert_eq!(window_starts(105, 5, 3), vec![0, 50, 100]);
        assert_eq!(window_starts(6, 5, 10), vec![0, 1]);
    }
}

#[cfg(test)]
mod world_tests {
    use super::*;
    use crate::run::tests::{tiny_config, tiny_world};
    use candle_core::Device;

    fn img_of_tiny_world() -> Tensor {
        let seq = OdometrySequence::open(tiny_world(), "00").unwrap();
        crate::inference::image_tensor(&seq.load_image(0).unwrap(), 32, 104, &Device::Cpu).unwrap()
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
        let img =
            crate::inference::image_tensor(&seq.load_image(0).unwrap(), 32, 104, &Device::Cpu)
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
    fn chained_and_native_validation_on_the_tiny_world() {
        let mut cfg = tiny_config(1);
        cfg.validation.max_windows = 4;
        let t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let v = validate(&t, tiny_world()).unwrap();
        assert_eq!(v.method, ValidationMethod::Chained);
        assert_eq!((v.ate.count(), v.ate.len), (4, 5));
        assert!(v.ate.per_window.iter().all(|e| e.is_finite() && *e >= 0.0));
        assert!(v.csv_line(7).starts_with("7,09,4,5,chained-3frame,"));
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
