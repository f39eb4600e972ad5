//! Inference with a trained model (PROTOCOLS.md §2, §7): loading weights with their
//! configuration, depth + r re-estimation steps over every snippet of a sequence (batched, with a
//! progress bar) keeping every step's `T_{t→s}`, pairwise relative poses and the chained
//! trajectory `G_{k+1} = G_k·inv(T_{k→k+1})`, the snippet ATE (native or chained), the
//! constant-velocity baseline, depth prediction for images, and the model-mode report of
//! `vo eval-pose` (the file-mode report of vo-metrics plus per-step and baseline sections).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use nalgebra::Matrix4;
use rayon::prelude::*;
use serde::Serialize;
use vo_data::image_io::{image_size, load_rgb};
use vo_data::{DepthMap, RgbImage};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::{chain_t_k_to_next, Se3};
use vo_metrics::report::{AteReport, SnippetAteReport};
use vo_metrics::{
    evaluate, median, snippet_ate, snippet_ate_window, window_positions,
    window_positions_from_pose_tgt_to_src, Associated, EvalOptions, PoseReport, SnippetAte,
};
use vo_models::{compositional_reestimation_with, ReestimationOptions, VoModel};

use crate::checkpoint::{has_checkpoint, load_checkpoint, CHECKPOINT_DIR, MODEL_FILE, STATE_FILE};
use crate::config::TrainConfig;
use crate::rundir::CONFIG_FILE;
use crate::trainer::TrainState;

/// Errors of loading a model and running it.
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    /// A checkpoint, weights file or configuration could not be used.
    #[error("{path}: {msg}")]
    Checkpoint {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// The networks failed.
    #[error("model: {0}")]
    Model(#[from] vo_models::ModelError),
    /// A tensor op failed.
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// Images or sequences could not be read.
    #[error(transparent)]
    Data(#[from] vo_data::DataError),
    /// A metric could not be computed.
    #[error(transparent)]
    Metrics(#[from] vo_metrics::MetricsError),
    /// The request does not fit the model or the data.
    #[error("{0}")]
    Input(String),
    /// No run directory with a checkpoint exists under the runs folder.
    #[error(
        "{}: no trained run found (train one with `vo train`, or pass --checkpoint RUN_DIR|FILE)",
        runs_root.display()
    )]
    NoTrainedRun {
        /// The folder that was searched.
        runs_root: PathBuf,
    },
}

/// Result alias for inference.
pub type Result<T> = std::result::Result<T, InferenceError>;

fn ck_err(path: &Path, msg: impl Into<String>) -> InferenceError {
    InferenceError::Checkpoint {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// A trained model ready for inference.
#[derive(Debug)]
pub struct LoadedModel {
    /// The networks.
    pub model: VoModel,
    /// The training configuration it came with (input size, frames, steps).
    pub config: TrainConfig,
    /// The weights file that was loaded.
    pub weights: PathBuf,
    /// The training step of the checkpoint, when known.
    pub step: Option<u64>,
    /// Where the networks live.
    pub device: Device,
}

impl LoadedModel {
    /// Network input size `(height, width)`: the training resolution.
    pub fn input_size(&self) -> (usize, usize) {
        (self.config.loader.height, self.config.loader.width)
    }

    /// Frames per snippet of the pose network (3 or 5).
    pub fn num_frames(&self) -> usize {
        self.config.model.pose.num_frames
    }

    /// Re-estimation steps the model was trained with.
    pub fn trained_steps(&self) -> usize {
        self.config.model.steps
    }
}

/// How deep [`latest_run`] looks under the runs folder: deep enough for any layout a person
/// makes (`runs/demo_*/train`, `runs/sweep/a/b/run`), shallow enough that a symlink loop ends.
const MAX_RUN_DEPTH: usize = 16;

/// When a run's checkpoint was last written (the newest `state.json` of its checkpoint folders).
fn checkpoint_stamp(run_dir: &Path) -> std::time::SystemTime {
    [CHECKPOINT_DIR, crate::checkpoint::OLD_CHECKPOINT_DIR]
        .iter()
        .filter_map(|d| std::fs::metadata(run_dir.join(d).join(STATE_FILE)).ok())
        .filter_map(|m| m.modified().ok())
        .max()
        .unwrap_or(std::time::UNIX_EPOCH)
}

/// Every run directory at any depth under `dir` (a run's own folder is not searched further:
/// runs do not nest).
fn collect_runs(dir: &Path, depth: usize, found: &mut Vec<PathBuf>) {
    if depth > MAX_RUN_DEPTH {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let sub = entry.path();
        if !sub.is_dir() {
            continue;
        }
        if has_checkpoint(&sub) {
            found.push(sub);
        } else {
            collect_runs(&sub, depth + 1, found);
        }
    }
}

/// The run directory at any depth under `runs_root` whose checkpoint was written last.
pub fn latest_run(runs_root: &Path) -> Result<PathBuf> {
    let mut runs = Vec::new();
    collect_runs(runs_root, 1, &mut runs);
    let mut best: Option<(std::time::SystemTime, PathBuf)> = None;
    for dir in runs {
        let stamp = checkpoint_stamp(&dir);
        // Ties (same mtime) go to the lexicographically larger path: run names are timestamps.
        if best.as_ref().is_none_or(|(t, p)| (stamp, &dir) > (*t, p)) {
            best = Some((stamp, dir));
        }
    }
    best.map(|(_, p)| p)
        .ok_or_else(|| InferenceError::NoTrainedRun {
            runs_root: runs_root.to_path_buf(),
        })
}

/// The `state` object of a checkpoint's `state.json` (without verifying the digests).
fn state_of(state_json: &Path) -> Result<TrainState> {
    let text =
        std::fs::read_to_string(state_json).map_err(|e| ck_err(state_json, e.to_string()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ck_err(state_json, format!("malformed: {e}")))?;
    let state = value
        .get("state")
        .cloned()
        .ok_or_else(|| ck_err(state_json, "malformed: no `state` object"))?;
    serde_json::from_value(state).map_err(|e| ck_err(state_json, format!("malformed: {e}")))
}

fn config_file(path: &Path) -> Result<TrainConfig> {
    let text = std::fs::read_to_string(path).map_err(|e| ck_err(path, e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| ck_err(path, format!("malformed configuration: {e}")))
}

/// Finds the weights file and its configuration for a run directory, a checkpoint folder or a
/// `.safetensors` file (configuration from `state.json` or `config.json` beside it, or
/// `config.json` one folder up).
fn locate(path: &Path) -> Result<(PathBuf, TrainConfig, Option<u64>)> {
    if !path.exists() {
        return Err(ck_err(
            path,
            "no such checkpoint (give a run directory of `vo train`, its checkpoint folder, or a \
             model .safetensors file)",
        ));
    }
    if path.is_dir() {
        if has_checkpoint(path) {
            let ck =
                load_checkpoint::<TrainState>(path).map_err(|e| ck_err(path, e.to_string()))?;
            return Ok((ck.model_path(), ck.state.config, Some(ck.state.step)));
        }
        let state = path.join(STATE_FILE);
        if state.is_file() && path.join(MODEL_FILE).is_file() {
            let st = state_of(&state)?;
            return Ok((path.join(MODEL_FILE), st.config, Some(st.step)));
        }
        return Err(ck_err(
            path,
            format!(
                "holds no checkpoint (no {CHECKPOINT_DIR}/ folder, no {STATE_FILE} + {MODEL_FILE}): \
                 is it a run directory of `vo train`?"
            ),
        ));
    }
    if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(ck_err(
            path,
            "not a .safetensors weights file (give a run directory or a model .safetensors file)",
        ));
    }
    let dir = path.parent().unwrap_or(Path::new("."));
    let beside_state = dir.join(STATE_FILE);
    if beside_state.is_file() {
        let st = state_of(&beside_state)?;
        return Ok((path.to_path_buf(), st.config, Some(st.step)));
    }
    for cfg in [dir.join(CONFIG_FILE), dir.join("..").join(CONFIG_FILE)] {
        if cfg.is_file() {
            return Ok((path.to_path_buf(), config_file(&cfg)?, None));
        }
    }
    Err(ck_err(
        path,
        format!(
            "no model configuration found for it ({STATE_FILE} or {CONFIG_FILE} in its folder, or \
             {CONFIG_FILE} one folder up)"
        ),
    ))
}

/// Loads a trained model from a run directory, a checkpoint folder or a `.safetensors` file.
pub fn load_model(path: &Path, device: &Device) -> Result<LoadedModel> {
    let (weights, config, step) = locate(path)?;
    let tensors = candle_core::safetensors::load(&weights, device)
        .map_err(|e| ck_err(&weights, format!("cannot read weights: {e}")))?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let model = VoModel::new(&config.model, vb).map_err(|e| {
        ck_err(
            &weights,
            format!("weights do not fit the configured model: {e}"),
        )
    })?;
    Ok(LoadedModel {
        model,
        config,
        weights,
        step,
        device: device.clone(),
    })
}

/// How to run the networks over many inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunOptions {
    /// Re-estimation steps r (may differ from training).
    pub steps: usize,
    /// Snippets (or images) per forward pass.
    pub batch_size: usize,
    /// Draw a progress bar on stderr.
    pub progress: bool,
    /// Which snippets make a chained pair's relative pose.
    pub pairs: PairSource,
}

fn progress_bar(show: bool, len: usize, what: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::with_draw_target(Some(len as u64), ProgressDrawTarget::stderr());
    let template = format!("{{bar:30}} {{pos}}/{{len}} {what}  {{per_sec}}  eta {{eta}}");
    pb.set_style(
        ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb
}

/// An image as the networks take it: resized to `height`×`width`, values in [−1, 1], `[1,3,H,W]`.
pub fn image_tensor(
    img: &RgbImage,
    height: usize,
    width: usize,
    device: &Device,
) -> Result<Tensor> {
    let r = img.resized(height, width);
    let data: Vec<f32> = r.data.iter().map(|v| 2.0 * v - 1.0).collect();
    Ok(Tensor::from_vec(data, (1, 3, height, width), device)?)
}

/// Checks that the network can take a `height`×`width` input, explaining why not otherwise.
pub fn check_input_size(height: usize, width: usize) -> Result<()> {
    // The loss pyramid and the pose network's seven stride-2 convolutions need at least
    // 16 pixels per side; training enforces the same bound.
    if height < 16 || width < 16 {
        return Err(InferenceError::Input(format!(
            "the networks cannot take a {height}×{width} input: both sides must be at least 16 pixels"
        )));
    }
    Ok(())
}

fn load_checked(path: &Path, size: (usize, usize)) -> Result<RgbImage> {
    let img = load_rgb(path)?;
    if (img.width, img.height) != size {
        return Err(InferenceError::Input(format!(
            "{}: image is {}×{} but the first frame is {}×{} (every frame of a sequence must have \
             one size)",
            path.display(),
            img.width,
            img.height,
            size.0,
            size.1
        )));
    }
    Ok(img)
}

/// One snippet's poses: every step's `T_{t→s}` for its sources.
#[derive(Debug, Clone, PartialEq)]
pub struct SnippetPoses {
    /// The target (middle) frame.
    pub target: usize,
    /// `[step][source]`: accumulated `Tⁱ_{t→s}` after step i+1, sources in temporal order.
    pub t_tgt_to_src: Vec<Vec<Se3>>,
}

/// The poses of every full snippet of a sequence (targets `half..frames−half`, in order).
#[derive(Debug, Clone, PartialEq)]
pub struct SequencePoses {
    /// Frames in the sequence.
    pub frames: usize,
    /// Frames per snippet (the pose network's N).
    pub snippet_len: usize,
    /// Re-estimation steps that were run.
    pub steps: usize,
    /// Which snippets' estimates make each consecutive pair's relative pose.
    pub pairs: PairSource,
    /// One entry per target frame, in order.
    pub snippets: Vec<SnippetPoses>,
}

/// Which network snippets give the relative pose of two consecutive frames when a 3-frame
/// model's poses are chained (PROTOCOLS.md §7 leaves the choice open and asks that it be named).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairSource {
    /// The snippet centred on the pair's first frame (the last snippet at the end).
    Nearest,
    /// The mean over every snippet that holds both frames (two for a 3-frame model):
    /// translations averaged, rotations by their chordal mean. Each pair is seen from two
    /// targets whose depth maps differ, so independent errors partly cancel.
    #[default]
    Mean,
}

impl PairSource {
    /// Parses `nearest` or `mean` (the `--pairs` flag).
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        match text {
            "nearest" => Ok(PairSource::Nearest),
            "mean" => Ok(PairSource::Mean),
            other => Err(format!("pair source '{other}': expected nearest or mean")),
        }
    }

    /// How reports name it.
    pub fn describe(self) -> &'static str {
        match self {
            PairSource::Nearest => "each pair from the snippet centred on its first frame",
            PairSource::Mean => "each pair the mean of every snippet holding it",
        }
    }
}

/// How the snippet-ATE windows were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SnippetMethod {
    /// One network snippet as long as the window.
    Native,
    /// Windows chained from pairwise relative poses.
    Chained,
}

impl SequencePoses {
    fn check_step(&self, step: usize) -> Result<()> {
        if step == 0 || step > self.steps {
            return Err(InferenceError::Input(format!(
                "step {step} requested but steps 1..={} were run",
                self.steps
            )));
        }
        if self.snippets.len() + self.snippet_len != self.frames + 1 {
            return Err(InferenceError::Input(format!(
                "{} snippets of {} frames do not cover a {}-frame sequence",
                self.snippets.len(),
                self.snippet_len,
                self.frames
            )));
        }
        Ok(())
    }

    /// `T_{t→k}` for every frame k of snippet `s` after `step` (1-based), identity at the target.
    pub fn window_t_tgt_to_src(&self, s: &SnippetPoses, step: usize) -> Vec<Se3> {
        let half = self.snippet_len / 2;
        let src = &s.t_tgt_to_src[step - 1];
        let mut all = Vec::with_capacity(self.snippet_len);
        all.extend_from_slice(&src[..half]);
        all.push(Se3::identity());
        all.extend_from_slice(&src[half..]);
        all
    }

    /// `T_{k→k+1}` for k = 0..frames−2 after `step`, from the snippets `self.pairs` names:
    /// the one centred nearest k (`T_{k→k+1} = T_{c→k+1}·inv(T_{c→k})`), or the mean over every
    /// snippet that holds both frames.
    pub fn relative_t_k_to_next(&self, step: usize) -> Result<Vec<Se3>> {
        self.check_step(step)?;
        let half = self.snippet_len / 2;
        // One window per snippet, built once: each is read by up to snippet_len − 1 pairs.
        let windows: Vec<Vec<Se3>> = self
            .snippets
            .iter()
            .map(|s| self.window_t_tgt_to_src(s, step))
            .collect();
        let estimate = |c: usize, k: usize| {
            let (w, first) = (&windows[c - half], c - half);
            w[k + 1 - first].compose(&w[k - first].inverse())
        };
        let mut out = Vec::with_capacity(self.frames - 1);
        for k in 0..self.frames - 1 {
            match self.pairs {
                PairSource::Nearest => out.push(estimate(k.clamp(half, self.frames - 1 - half), k)),
                PairSource::Mean => {
                    // Centres c with c − half ≤ k and k + 1 ≤ c + half, among the full snippets.
                    let lo = (k + 1).saturating_sub(half).max(half);
                    let hi = (k + half).min(self.frames - 1 - half);
                    let all: Vec<Se3> = (lo..=hi).map(|c| estimate(c, k)).collect();
                    out.push(Se3::chordal_mean(&all));
                }
            }
        }
        Ok(out)
    }

    /// The chained trajectory `t_world_cam` after `step` (frame 0 at the origin).
    pub fn trajectory(&self, step: usize) -> Result<Vec<Se3>> {
        Ok(chain_t_k_to_next(&self.relative_t_k_to_next(step)?))
    }

    /// Snippet ATE after `step` over windows of `len` frames against `gt` (`t_world_cam`, one per
    /// frame): native when `len` equals the snippet length, else chained pairwise poses.
    pub fn snippet_ate(
        &self,
        step: usize,
        gt: &[Se3],
        len: usize,
    ) -> Result<(SnippetAte, SnippetMethod)> {
        self.check_step(step)?;
        if gt.len() != self.frames {
            return Err(InferenceError::Input(format!(
                "{} ground-truth poses for a {}-frame sequence",
                gt.len(),
                self.frames
            )));
        }
        if len == self.snippet_len {
            let half = len / 2;
            let errors = self
                .snippets
                .iter()
                .map(|s| {
                    let g = window_positions(&gt[s.target - half..=s.target + half]);
                    let p =
                        window_positions_from_pose_tgt_to_src(&self.window_t_tgt_to_src(s, step));
                    snippet_ate_window(&g, &p)
                })
                .collect::<vo_metrics::Result<Vec<f64>>>()?;
            return Ok((
                SnippetAte::from_window_errors(len, errors),
                SnippetMethod::Native,
            ));
        }
        let assoc = Associated::from_poses(gt.to_vec(), self.trajectory(step)?)?;
        Ok((snippet_ate(&assoc, len)?, SnippetMethod::Chained))
    }

    /// How the snippet ATE of `len`-frame windows is labelled in reports.
    pub fn snippet_source(&self, len: usize) -> String {
        if len == self.snippet_len {
            format!("native {len}-frame snippets of a {len}-frame pose model")
        } else {
            format!(
                "chained pairwise poses of a {}-frame pose model, {}",
                self.snippet_len,
                self.pairs.describe()
            )
        }
    }
}

/// Runs depth + `opts.steps` re-estimation steps on every full snippet of the frames in
/// `paths` (one sequence, all the same size); `k_full` are the intrinsics at the images' size.
pub fn predict_sequence_poses(
    model: &LoadedModel,
    paths: &[PathBuf],
    k_full: &Intrinsics,
    opts: &RunOptions,
) -> Result<SequencePoses> {
    let n_model = model.num_frames();
    let half = n_model / 2;
    let n = paths.len();
    if n < n_model {
        return Err(InferenceError::Input(format!(
            "{n} frame(s): the {n_model}-frame pose model needs at least {n_model}"
        )));
    }
    if opts.steps == 0 || opts.batch_size == 0 {
        return Err(InferenceError::Input(format!(
            "steps ({}) and batch size ({}) must be at least 1",
            opts.steps, opts.batch_size
        )));
    }
    let (h, w) = model.input_size();
    check_input_size(h, w)?;
    let size = image_size(&paths[0])?;
    let k = k_full.resized(
        w as f64 / size.0 as f64,
        h as f64 / size.1 as f64,
        model.config.loader.principal_point,
    );
    let dev = &model.device;
    let k_t = k.to_tensor(dev)?.unsqueeze(0)?;
    let targets: Vec<usize> = (half..n - half).collect();
    let pb = progress_bar(opts.progress, targets.len(), "snippets");
    let mut cache: BTreeMap<usize, Tensor> = BTreeMap::new();
    let mut snippets = Vec::with_capacity(targets.len());
    for chunk in targets.chunks(opts.batch_size) {
        let lo = chunk[0] - half;
        let hi = chunk[chunk.len() - 1] + half;
        cache.retain(|&i, _| i >= lo);
        let missing: Vec<usize> = (lo..=hi).filter(|i| !cache.contains_key(i)).collect();
        let imgs = missing
            .par_iter()
            .map(|&i| load_checked(&paths[i], size))
            .collect::<Result<Vec<_>>>()?;
        for (i, img) in missing.into_iter().zip(&imgs) {
            cache.insert(i, image_tensor(img, h, w, dev)?);
        }
        let b = chunk.len();
        let target = Tensor::cat(
            &chunk.iter().map(|c| cache[c].clone()).collect::<Vec<_>>(),
            0,
        )?;
        let mut sources = Vec::with_capacity(n_model - 1);
        for off in 0..n_model {
            if off == half {
                continue;
            }
            let frames: Vec<Tensor> = chunk
                .iter()
                .map(|c| cache[&(c - half + off)].clone())
                .collect();
            sources.push(Tensor::cat(&frames, 0)?);
        }
        let depth = model.model.depth.forward(&target, false)?.depth(0)?;
        let k_b = k_t.repeat((b, 1, 1))?;
        let out = compositional_reestimation_with(
            &model.model.pose,
            &target,
            &sources,
            &depth,
            &k_b,
            opts.steps,
            ReestimationOptions::POSES_ONLY,
        )?;
        // [step][source] → per batch item 4×4 matrices.
        let mats: Vec<Vec<Vec<Vec<Vec<f64>>>>> = out
            .t_tgt_to_src
            .iter()
            .map(|per_src| {
                per_src
                    .iter()
                    .map(|t| t.to_dtype(DType::F64)?.to_vec3::<f64>())
                    .collect::<candle_core::Result<Vec<_>>>()
            })
            .collect::<candle_core::Result<_>>()?;
        for (bi, &c) in chunk.iter().enumerate() {
            let t_tgt_to_src = mats
                .iter()
                .map(|per_src| {
                    per_src
                        .iter()
                        .map(|m| Se3::from_matrix4(&Matrix4::from_fn(|r, col| m[bi][r][col])))
                        .collect()
                })
                .collect();
            snippets.push(SnippetPoses {
                target: c,
                t_tgt_to_src,
            });
        }
        pb.inc(b as u64);
    }
    pb.finish_and_clear();
    Ok(SequencePoses {
        frames: n,
        snippet_len: n_model,
        steps: opts.steps,
        pairs: opts.pairs,
        snippets,
    })
}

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
        return Err(InferenceError::Input(
            "batch size must be at least 1".into(),
        ));
    }
    let pb = progress_bar(opts.progress, paths.len(), "images");
    let mut out = Vec::with_capacity(paths.len());
    for chunk in paths.chunks(opts.batch_size) {
        let imgs = chunk
            .par_iter()
            .map(|p| load_rgb(p).map_err(InferenceError::from))
            .collect::<Result<Vec<_>>>()?;
        out.extend(predict_depth(model, &imgs)?);
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// The constant-velocity baseline: every frame repeats the sequence's median forward step.
#[derive(Debug, Clone, PartialEq)]
pub struct ConstantVelocity {
    /// Median over frames of the GT forward (camera z) step, metres.
    pub forward_step_m: f64,
    /// The baseline trajectory: straight ahead, `G_k = [I | (0, 0, k·step)]`.
    pub t_world_cam: Vec<Se3>,
}

/// The constant-velocity baseline for a GT trajectory (`t_world_cam`, at least two poses).
pub fn constant_velocity_baseline(gt: &[Se3]) -> Result<ConstantVelocity> {
    if gt.len() < 2 {
        return Err(InferenceError::Input(format!(
            "the constant-velocity baseline needs at least 2 poses, got {}",
            gt.len()
        )));
    }
    let forward: Vec<f64> = gt
        .windows(2)
        .map(|p| p[0].inverse().compose(&p[1]).translation.z)
        .collect();
    let mut step = median(&forward);
    if step.abs() < 1e-9 {
        // A mostly static sequence: fall back to the median step length so the path is not a point.
        let lengths: Vec<f64> = gt
            .windows(2)
            .map(|p| (p[1].translation - p[0].translation).norm())
            .collect();
        step = median(&lengths).max(1e-3);
    }
    let t_world_cam = (0..gt.len())
        .map(|k| {
            let mut m = Se3::identity();
            m.translation.z = k as f64 * step;
            m
        })
        .collect();
    Ok(ConstantVelocity {
        forward_step_m: step,
        t_world_cam,
    })
}

/// Snippet ATE after one re-estimation step (`"per_step"` entries).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepAte {
    /// The step (1-based).
    pub step: usize,
    /// Mean snippet ATE over windows.
    pub snippet_ate_mean: Option<f64>,
    /// Population std over windows.
    pub snippet_ate_std: Option<f64>,
    /// Number of windows.
    pub count: usize,
}

/// The constant-velocity baseline scored like the model (`"baseline"`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BaselineReport {
    /// What the baseline is.
    pub method: String,
    /// Its per-frame forward step (m).
    pub forward_step_m: f64,
    /// Snippet ATE of its trajectory windows.
    pub snippet_ate: SnippetAteReport,
    /// Full-trajectory ATE with the report's alignment.
    pub ate: AteReport,
}

/// What `vo eval-pose --seq` reports: the file-mode keys plus the model's sections.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelPoseReport {
    /// Every protocol on the model (snippet ATE from network snippets, the rest on the chained
    /// trajectory), with the same keys as `vo eval-pose` on files.
    #[serde(flatten)]
    pub report: PoseReport,
    /// The sequence.
    pub sequence: String,
    /// The weights that were evaluated.
    pub checkpoint: String,
    /// Frames per snippet of the pose network.
    pub model_frames: usize,
    /// Re-estimation steps run.
    pub steps: usize,
    /// Snippet ATE after each step 1..=steps (the paper's ablation).
    pub per_step: Vec<StepAte>,
    /// The constant-velocity baseline.
    pub baseline: BaselineReport,
}

/// Scores a model's poses on a sequence with GT `gt` (`t_world_cam`, one per frame).
pub fn evaluate_model_poses(
    poses: &SequencePoses,
    gt: &[Se3],
    opts: &EvalOptions,
    sequence: &str,
    checkpoint: &str,
) -> Result<ModelPoseReport> {
    let mut per_step = Vec::with_capacity(poses.steps);
    let mut last = None;
    for step in 1..=poses.steps {
        let (s, _) = poses.snippet_ate(step, gt, opts.snippet_len)?;
        per_step.push(StepAte {
            step,
            snippet_ate_mean: s.mean,
            snippet_ate_std: s.std,
            count: s.count(),
        });
        last = Some(s);
    }
    let last = last.ok_or_else(|| InferenceError::Input("no re-estimation step was run".into()))?;
    let traj = poses.trajectory(poses.steps)?;
    let assoc = Associated::from_poses(gt.to_vec(), traj)?;
    let mut report = evaluate(&assoc, opts)?;
    report.snippet_ate = SnippetAteReport::new(&last, poses.snippet_source(opts.snippet_len));
    report.gt = Some(format!("sequence {sequence} ground-truth poses"));
    report.pred = Some(format!(
        "{checkpoint}, r = {} steps, trajectory chained from pairwise poses ({})",
        poses.steps,
        poses.pairs.describe()
    ));
    let cv = constant_velocity_baseline(gt)?;
    let b_assoc = Associated::from_poses(gt.to_vec(), cv.t_world_cam)?;
    let b = evaluate(&b_assoc, opts)?;
    Ok(ModelPoseReport {
        report,
        sequence: sequence.to_string(),
        checkpoint: checkpoint.to_string(),
        model_frames: poses.snippet_len,
        steps: poses.steps,
        per_step,
        baseline: BaselineReport {
            method: "constant velocity: every frame repeats the median GT forward step".into(),
            forward_step_m: cv.forward_step_m,
            snippet_ate: b.snippet_ate,
            ate: b.ate,
        },
    })
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "n/a".into())
}

impl ModelPoseReport {
    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        // Plain structs of numbers and strings always serialise.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Writes the JSON report to `path`.
    pub fn write_json(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_json() + "\n").map_err(|e| ck_err(path, e.to_string()))
    }

    /// The file-mode table, then the per-step ablation and the baseline beside the model.
    pub fn table(&self) -> String {
        let mut out = format!(
            "sequence {}, {}-frame pose model, r = {} re-estimation steps\n",
            self.sequence, self.model_frames, self.steps
        );
        out.push_str(&self.report.table());
        let s = &self.report.snippet_ate;
        let _ = writeln!(
            out,
            "\nsnippet ATE ({} frames, {}) after each re-estimation step:",
            s.len, s.source
        );
        let _ = writeln!(out, "  step  mean      std       windows");
        for p in &self.per_step {
            let _ = writeln!(
                out,
                "  {:>4}  {:<8}  {:<8}  {}",
                p.step,
                opt(p.snippet_ate_mean, 4),
                opt(p.snippet_ate_std, 4),
                p.count
            );
        }
        let b = &self.baseline;
        let a = &self.report.ate;
        let _ = writeln!(
            out,
            "\nmodel vs baseline ({}, {:.4} m per frame):",
            b.method, b.forward_step_m
        );
        let rows = [
            [
                "".to_string(),
                "model".to_string(),
                "constant velocity".to_string(),
            ],
            [
                format!("snippet ATE mean ± std ({} fr)", s.len),
                format!("{} ± {}", opt(s.mean, 4), opt(s.std, 4)),
                format!(
                    "{} ± {}",
                    opt(b.snippet_ate.mean, 4),
                    opt(b.snippet_ate.std, 4)
                ),
            ],
            [
                format!("ATE rmse, {} (m)", a.align),
                format!("{:.6}", a.rmse),
                format!("{:.6}", b.ate.rmse),
            ],
        ];
        for [name, model, baseline] in &rows {
            let _ = writeln!(out, "  {name:<34}  {model:<20}  {baseline}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trainer::Trainer;
    use vo_geometry::pose_vec::euler_to_rotation;

    /// A curving GT path: yaw and forward motion vary per frame.
    fn gt_path(n: usize) -> Vec<Se3> {
        let mut g = Se3::identity();
        let mut out = vec![g];
        for k in 1..n {
            let r = euler_to_rotation(0.01, 0.05 * (k as f64 * 0.7).sin(), 0.002);
            let step = Se3::new(
                r,
                nalgebra::Vector3::new(0.05, 0.0, 1.0 + 0.3 * (k as f64 * 0.4).cos()),
            );
            g = g * step;
            out.push(g);
        }
        out
    }

    /// Exact network outputs for `gt`: `T_{t→s} = inv(G_s)·G_t`, every step the same, except
    /// that steps before the last are perturbed by `noise` metres along x.
    fn exact_poses(gt: &[Se3], n_model: usize, steps: usize, noise: f64) -> SequencePoses {
        let half = n_model / 2;
        let snippets = (half..gt.len() - half)
            .map(|t| {
                let t_tgt_to_src = (1..=steps)
                    .map(|step| {
                        (t - half..=t + half)
                            .filter(|&s| s != t)
                            .map(|s| {
                                let mut m = gt[s].inverse() * gt[t];
                                if step < steps {
                                    m.translation.x += noise * (s as f64 - t as f64);
                                }
                                m
                            })
                            .collect()
                    })
                    .collect();
                SnippetPoses {
                    target: t,
                    t_tgt_to_src,
                }
            })
            .collect();
        SequencePoses {
            frames: gt.len(),
            snippet_len: n_model,
            steps,
            pairs: PairSource::Nearest,
            snippets,
        }
    }

    fn max_pose_diff(a: &[Se3], b: &[Se3]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| x.max_abs_diff(y))
            .fold(0.0, f64::max)
    }

    #[test]
    fn exact_poses_chain_back_to_the_ground_truth() {
        let gt = gt_path(12);
        let inv0 = gt[0].inverse();
        let rebased: Vec<_> = gt.iter().map(|g| inv0 * *g).collect();
        for (n_model, pairs) in [3, 5]
            .into_iter()
            .flat_map(|n| [(n, PairSource::Nearest), (n, PairSource::Mean)])
        {
            let mut poses = exact_poses(&gt, n_model, 2, 0.0);
            poses.pairs = pairs;
            let rel = poses.relative_t_k_to_next(2).unwrap();
            assert_eq!(rel.len(), 11);
            for (k, t) in rel.iter().enumerate() {
                let want = gt[k + 1].inverse() * gt[k];
                assert!(t.max_abs_diff(&want) < 1e-9, "n {n_model}, k {k}");
            }
            let traj = poses.trajectory(2).unwrap();
            assert!(max_pose_diff(&traj, &rebased) < 1e-9, "n {n_model}");
            for len in [3, 5] {
                let (s, method) = poses.snippet_ate(2, &gt, len).unwrap();
                assert_eq!(s.count(), 12 - len + 1);
                assert!(
                    s.mean.unwrap() < 1e-9,
                    "n {n_model} len {len}: {:?}",
                    s.mean
                );
                let want = if len == n_model {
                    SnippetMethod::Native
                } else {
                    SnippetMethod::Chained
                };
                assert_eq!(method, want);
            }
        }
    }

    #[test]
    fn chaining_composes_inverse_relative_poses() {
        let mut t = Se3::identity();
        t.translation.z = -2.0; // X_{k+1} = X_k − 2 z: the camera moved 2 m forward.
        let traj = chain_t_k_to_next(&[t, t]);
        assert_eq!(traj.len(), 3);
        assert!((traj[2].translation.z - 4.0).abs() < 1e-12);
    }

    #[test]
    fn mean_pairs_average_the_two_snippets_that_hold_a_pair() {
        // Snippet c's estimate of each of its pairs is off by +e (even c) or −e (odd c) along
        // x: the mean of the two snippets holding a pair cancels it, the nearest keeps it.
        let gt = gt_path(10);
        let e = 0.05;
        let mut poses = exact_poses(&gt, 3, 1, 0.0);
        for s in &mut poses.snippets {
            let sign = if s.target % 2 == 0 { 1.0 } else { -1.0 };
            // T_{c→c+1} picks up sign·e; T_{c→c−1} is set so that T_{c−1→c} does too.
            let [prev, next] = [0, 1].map(|i| s.t_tgt_to_src[0][i]);
            let mut shift = Se3::identity();
            shift.translation.x = sign * e;
            s.t_tgt_to_src[0][1] = shift * next;
            s.t_tgt_to_src[0][0] = prev * shift.inverse();
        }
        let want: Vec<Se3> = (0..9).map(|k| gt[k + 1].inverse() * gt[k]).collect();
        poses.pairs = PairSource::Nearest;
        let nearest = poses.relative_t_k_to_next(1).unwrap();
        assert!((max_pose_diff(&nearest, &want) - e).abs() < 1e-9);
        poses.pairs = PairSource::Mean;
        let mean = poses.relative_t_k_to_next(1).unwrap();
        // The first and last pairs are held by one snippet only.
        assert!(max_pose_diff(&mean[1..8], &want[1..8]) < 1e-9);
        assert!((max_pose_diff(&mean[..1], &want[..1]) - e).abs() < 1e-9);
        assert!(poses.snippet_source(5).contains("mean of every snippet"));
    }

    #[test]
    fn chordal_mean_is_a_rotation_between_its_inputs() {
        let mk = |yaw: f64, tx: f64| {
            Se3::new(
                euler_to_rotation(0.0, yaw, 0.0),
                nalgebra::Vector3::new(tx, 0.0, 0.0),
            )
        };
        let m = Se3::chordal_mean(&[mk(0.1, 1.0), mk(0.3, 3.0)]);
        assert!(m.max_abs_diff(&mk(0.2, 2.0)) < 1e-12);
        let id = Se3::chordal_mean(&[mk(0.2, -1.0), mk(-0.2, 1.0)]);
        assert!(id.max_abs_diff(&Se3::identity()) < 1e-12);
        assert_eq!(Se3::chordal_mean(&[mk(0.4, 5.0)]), mk(0.4, 5.0));
        assert_eq!(PairSource::parse("mean"), Ok(PairSource::Mean));
        assert_eq!(PairSource::parse("nearest"), Ok(PairSource::Nearest));
        assert!(PairSource::parse("both")
            .unwrap_err()
            .contains("expected nearest or mean"));
        assert_eq!(PairSource::default(), PairSource::Mean);
    }

    #[test]
    fn native_window_positions_follow_the_protocol() {
        // One 5-frame snippet; P_k = T_{t→first}·inv(T_{t→k}) must equal inv(G_first)·G_k.
        let gt = gt_path(5);
        let poses = exact_poses(&gt, 5, 1, 0.0);
        let w = poses.window_t_tgt_to_src(&poses.snippets[0], 1);
        assert_eq!(w[2], Se3::identity());
        let p = window_positions_from_pose_tgt_to_src(&w);
        let g = window_positions(&gt);
        for (a, b) in p.iter().zip(&g) {
            assert!((a - b).norm() < 1e-9);
        }
    }

    #[test]
    fn per_step_report_and_baseline() {
        let gt = gt_path(14);
        for n_model in [3, 5] {
            let poses = exact_poses(&gt, n_model, 3, 0.2);
            let opts = EvalOptions::default();
            let r = evaluate_model_poses(&poses, &gt, &opts, "09", "run/x").unwrap();
            assert_eq!(r.per_step.len(), 3);
            let m: Vec<f64> = r
                .per_step
                .iter()
                .map(|p| p.snippet_ate_mean.unwrap())
                .collect();
            assert!(m[0] > 1e-3 && m[1] > 1e-3 && m[2] < 1e-9, "{m:?}");
            assert_eq!(r.report.snippet_ate.mean, r.per_step[2].snippet_ate_mean);
            assert_eq!(r.report.snippet_ate.count, 10);
            assert!(r.report.ate.rmse < 1e-6, "{}", r.report.ate.rmse);
            // A curving path: straight-ahead motion is visibly worse than exact poses.
            assert!(r.baseline.ate.rmse > 1e-3 && r.baseline.snippet_ate.mean.unwrap() > 1e-4);
            assert_eq!(r.baseline.snippet_ate.count, 10);
            let json: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
            for key in ["snippet_ate", "ate", "kitti", "rpe", "per_step", "baseline"] {
                assert!(json.get(key).is_some(), "missing {key}");
            }
            assert_eq!(json["per_step"][0]["step"], 1);
            assert!(json["per_step"][2]["snippet_ate_mean"].as_f64().unwrap() < 1e-9);
            assert!(json["baseline"]["snippet_ate"]["mean"].is_number());
            assert!(json["baseline"]["ate"]["rmse"].is_number());
            let src = json["snippet_ate"]["source"].as_str().unwrap();
            assert!(
                src.contains(if n_model == 3 { "chained" } else { "native" }),
                "{src}"
            );
            let table = r.table();
            assert!(
                table.contains("after each re-estimation step")
                    && table.contains("constant velocity")
            );
        }
    }

    #[test]
    fn bad_steps_and_gt_lengths_are_errors() {
        let gt = gt_path(8);
        let poses = exact_poses(&gt, 3, 2, 0.0);
        let e = poses.trajectory(3).unwrap_err().to_string();
        assert!(e.contains("steps 1..=2"), "{e}");
        let e = poses.snippet_ate(1, &gt[..7], 5).unwrap_err().to_string();
        assert!(e.contains("7 ground-truth poses for a 8-frame"), "{e}");
    }

    #[test]
    fn constant_velocity_uses_the_median_forward_step() {
        let mut gt = Vec::new();
        for (k, z) in [0.0, 1.0, 2.0, 2.0, 4.0, 5.5].iter().enumerate() {
            let mut m = Se3::identity();
            m.translation.z = *z;
            m.translation.x = 0.01 * k as f64;
            gt.push(m);
        }
        // Forward steps 1, 1, 0, 2, 1.5 → median 1.
        let cv = constant_velocity_baseline(&gt).unwrap();
        assert!((cv.forward_step_m - 1.0).abs() < 1e-12);
        assert_eq!(cv.t_world_cam.len(), 6);
        assert!((cv.t_world_cam[5].translation.z - 5.0).abs() < 1e-12);
        let e = constant_velocity_baseline(&gt[..1])
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least 2 poses"), "{e}");
    }

    fn tiny_trainer() -> Trainer {
        let mut cfg = TrainConfig::preset("tiny").unwrap();
        cfg.loader.height = 16;
        cfg.loader.width = 32;
        Trainer::new(cfg, Device::Cpu).unwrap()
    }

    fn write_frames(dir: &Path, n: usize, w: usize, h: usize) -> Vec<PathBuf> {
        (0..n)
            .map(|i| {
                let mut data = Vec::with_capacity(3 * w * h);
                for c in 0..3 {
                    for y in 0..h {
                        for x in 0..w {
                            let v = 0.5
                                + 0.4
                                    * ((0.3 * (x + 2 * i) as f32 + c as f32).sin()
                                        * (0.2 * y as f32).cos());
                            data.push(v);
                        }
                    }
                }
                let p = dir.join(format!("{i:06}.png"));
                vo_data::image_io::save_rgb(
                    &p,
                    &RgbImage {
                        width: w,
                        height: h,
                        data,
                    },
                )
                .unwrap();
                p
            })
            .collect()
    }

    #[test]
    fn loads_run_dirs_and_files_and_runs_batched() {
        let dir = tempfile::tempdir().unwrap();
        let trainer = tiny_trainer();
        let run = dir.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        trainer.save_checkpoint(&run, 0).unwrap();
        let dev = Device::Cpu;
        let from_run = load_model(&run, &dev).unwrap();
        assert_eq!(from_run.step, Some(0));
        assert_eq!(from_run.input_size(), (16, 32));
        let file = run.join(CHECKPOINT_DIR).join(MODEL_FILE);
        let from_file = load_model(&file, &dev).unwrap();
        assert_eq!(from_file.weights, file);
        assert_eq!(latest_run(dir.path()).unwrap(), run);

        let frames = write_frames(dir.path(), 6, 40, 20);
        let k = Intrinsics::new(24.0, 24.0, 19.5, 9.5);
        let run_with = |batch| {
            let o = RunOptions {
                steps: 2,
                batch_size: batch,
                progress: false,
                pairs: PairSource::Nearest,
            };
            predict_sequence_poses(&from_run, &frames, &k, &o).unwrap()
        };
        let a = run_with(1);
        let b = run_with(3);
        assert_eq!(a.snippets.len(), 4);
        assert_eq!(a.snippets[0].target, 1);
        assert_eq!(a.snippets[0].t_tgt_to_src.len(), 2);
        assert_eq!(a.snippets[0].t_tgt_to_src[1].len(), 2);
        for (x, y) in a.snippets.iter().zip(&b.snippets) {
            for (sx, sy) in x.t_tgt_to_src.iter().zip(&y.t_tgt_to_src) {
                assert!(max_pose_diff(sx, sy) < 1e-5, "batching changed the poses");
            }
        }
        // Step 1 of a two-step run is what a one-step run predicts.
        let one = predict_sequence_poses(
            &from_file,
            &frames,
            &k,
            &RunOptions {
                steps: 1,
                batch_size: 2,
                progress: false,
                pairs: PairSource::Nearest,
            },
        )
        .unwrap();
        for (x, y) in a.snippets.iter().zip(&one.snippets) {
            assert!(max_pose_diff(&x.t_tgt_to_src[0], &y.t_tgt_to_src[0]) < 1e-5);
        }
        assert_eq!(a.trajectory(2).unwrap().len(), 6);

        let imgs: Vec<RgbImage> = frames[..2].iter().map(|p| load_rgb(p).unwrap()).collect();
        let d = predict_depth(&from_run, &imgs).unwrap();
        assert_eq!((d.len(), d[0].height, d[0].width), (2, 16, 32));
        let want = trainer
            .model()
            .depth
            .forward(&image_tensor(&imgs[1], 16, 32, &dev).unwrap(), false)
            .unwrap()
            .depth(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let diff = want
            .iter()
            .zip(&d[1].data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-4, "loaded weights differ: {diff}");
        let files = predict_depth_files(
            &from_run,
            &frames[..3],
            &RunOptions {
                steps: 1,
                batch_size: 2,
                progress: false,
                pairs: PairSource::Nearest,
            },
        )
        .unwrap();
        assert_eq!(files.len(), 3);
        assert_eq!(files[1].data, d[1].data);
    }

    #[test]
    fn latest_run_finds_runs_at_any_depth() {
        let dir = tempfile::tempdir().unwrap();
        let make = |rel: &str| {
            let run = dir.path().join(rel);
            std::fs::create_dir_all(run.join(CHECKPOINT_DIR)).unwrap();
            std::fs::write(run.join(CHECKPOINT_DIR).join(STATE_FILE), b"{}").unwrap();
            run
        };
        assert!(matches!(
            latest_run(dir.path()),
            Err(InferenceError::NoTrainedRun { .. })
        ));
        let top = make("2026-01-01_000000");
        assert_eq!(latest_run(dir.path()).unwrap(), top);
        // A nested run written later wins (the layout of `make demo`: runs/demo_*/train).
        std::thread::sleep(std::time::Duration::from_millis(20));
        let nested = make("demo_2026-01-02_000000/train");
        assert_eq!(latest_run(dir.path()).unwrap(), nested);
        std::thread::sleep(std::time::Duration::from_millis(20));
        let deep = make("sweep/a/b/run");
        assert_eq!(latest_run(dir.path()).unwrap(), deep);
        assert!(matches!(
            latest_run(&dir.path().join("absent")),
            Err(InferenceError::NoTrainedRun { .. })
        ));
    }

    #[test]
    fn bad_checkpoints_and_inputs_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let e = load_model(&dir.path().join("nope"), &dev)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("nope") && e.contains("no such checkpoint"),
            "{e}"
        );
        let e = load_model(dir.path(), &dev).unwrap_err().to_string();
        assert!(e.contains("holds no checkpoint"), "{e}");
        let e = latest_run(dir.path()).unwrap_err().to_string();
        assert!(e.contains("no trained run found"), "{e}");
        let lone = dir.path().join("w.safetensors");
        std::fs::write(&lone, b"x").unwrap();
        let e = load_model(&lone, &dev).unwrap_err().to_string();
        assert!(e.contains("no model configuration found"), "{e}");
        let txt = dir.path().join("w.txt");
        std::fs::write(&txt, b"x").unwrap();
        let e = load_model(&txt, &dev).unwrap_err().to_string();
        assert!(e.contains("not a .safetensors"), "{e}");
        // Weights of another model size do not load.
        let trainer = tiny_trainer();
        let run = dir.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        trainer.save_checkpoint(&run, 0).unwrap();
        let mut cfg = trainer.config().clone();
        cfg.model.depth.width_mult = 0.25;
        std::fs::write(dir.path().join(CONFIG_FILE), cfg.to_json()).unwrap();
        std::fs::copy(
            run.join(CHECKPOINT_DIR).join(MODEL_FILE),
            dir.path().join("m.safetensors"),
        )
        .unwrap();
        let e = load_model(&dir.path().join("m.safetensors"), &dev)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not fit the configured model"), "{e}");

        let model = load_model(&run, &dev).unwrap();
        let frames = write_frames(dir.path(), 3, 40, 20);
        let odd = write_frames(
            &{
                let d = dir.path().join("odd");
                std::fs::create_dir_all(&d).unwrap();
                d
            },
            1,
            30,
            20,
        );
        let k = Intrinsics::new(24.0, 24.0, 19.5, 9.5);
        let o = RunOptions {
            steps: 1,
            batch_size: 4,
            progress: false,
            pairs: PairSource::Nearest,
        };
        let mixed = vec![frames[0].clone(), frames[1].clone(), odd[0].clone()];
        let e = predict_sequence_poses(&model, &mixed, &k, &o)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("odd") && e.contains("30×20 but the first frame is 40×20"),
            "{e}"
        );
        let e = predict_sequence_poses(&model, &frames[..2], &k, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs at least 3"), "{e}");
        let e = check_input_size(8, 64).unwrap_err().to_string();
        assert!(e.contains("8×64") && e.contains("at least 16"), "{e}");
    }
}
