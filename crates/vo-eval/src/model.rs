//! Loading a trained model for inference without any trainer state (docs/protocols.md §2): the
//! latest run at any depth under the runs folder, a run directory, its checkpoint folder or a
//! bare `.safetensors` file with the configuration beside it; and how images become the
//! network's input tensors.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::Deserialize;
use vo_data::loader::LoaderConfig;
use vo_data::RgbImage;
use vo_models::{VoModel, VoModelConfig};

use crate::checkpoint::{
    has_checkpoint, load_checkpoint_weights, CHECKPOINT_DIR, MODEL_FILE, OLD_CHECKPOINT_DIR,
    STATE_FILE,
};
use crate::error::{ck_err, EvalError, Result};
use crate::poses::PairSource;
use crate::CONFIG_FILE;

/// The part of a run's configuration (`config.json`, or the `config` of its checkpoint state)
/// that inference needs; the trainer's other settings are read past, so loading needs no
/// trainer types.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RunConfig {
    /// The networks.
    pub model: VoModelConfig,
    /// Input size, snippet length and principal-point convention of training.
    pub loader: LoaderConfig,
    /// The training data (a KITTI odometry root; `None` = the synthetic world).
    #[serde(default)]
    pub data_root: Option<PathBuf>,
}

/// The fields of a checkpoint's `state` that inference reads.
#[derive(Debug, Clone, Deserialize)]
struct RunState {
    step: u64,
    config: RunConfig,
}

/// A trained model ready for inference.
#[derive(Debug)]
pub struct LoadedModel {
    /// The networks.
    pub model: VoModel,
    /// The training configuration it came with (input size, frames, steps).
    pub config: RunConfig,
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
    [CHECKPOINT_DIR, OLD_CHECKPOINT_DIR]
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
    best.map(|(_, p)| p).ok_or_else(|| EvalError::NoTrainedRun {
        runs_root: runs_root.to_path_buf(),
    })
}

/// The `state` object of a checkpoint's `state.json` (without verifying the digests).
fn state_of(state_json: &Path) -> Result<RunState> {
    let text =
        std::fs::read_to_string(state_json).map_err(|e| ck_err(state_json, e.to_string()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ck_err(state_json, format!("malformed: {e}")))?;
    let state = value
        .get("state")
        .cloned()
        .ok_or_else(|| ck_err(state_json, "malformed: no `state` object"))?;
    named_fields(state, "state.").map_err(|e| ck_err(state_json, format!("malformed: {e}")))
}

fn config_file(path: &Path) -> Result<RunConfig> {
    let text = std::fs::read_to_string(path).map_err(|e| ck_err(path, e.to_string()))?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| ck_err(path, format!("malformed configuration: {e}")))?;
    named_fields(value, "").map_err(|e| ck_err(path, format!("malformed configuration: {e}")))
}

/// Deserialises `value`, naming the JSON path of a field that does not fit (issue 21:
/// `config.json` fields are named when a value is invalid); `prefix` is where `value` sits.
fn named_fields<T: serde::de::DeserializeOwned>(
    value: serde_json::Value,
    prefix: &str,
) -> std::result::Result<T, String> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let field = e.path().to_string();
        if field == "." {
            e.inner().to_string()
        } else {
            format!("`{prefix}{field}`: {}", e.inner())
        }
    })
}

/// Finds the weights file and its configuration for a run directory, a checkpoint folder or a
/// `.safetensors` file (configuration from `state.json` or `config.json` beside it, or
/// `config.json` one folder up).
fn locate(path: &Path) -> Result<(PathBuf, RunConfig, Option<u64>)> {
    if !path.exists() {
        return Err(ck_err(
            path,
            "no such checkpoint (give a run directory of `vo train`, its checkpoint folder, or a \
             model .safetensors file)",
        ));
    }
    if path.is_dir() {
        if has_checkpoint(path) {
            let ck = load_checkpoint_weights::<RunState>(path)
                .map_err(|e| ck_err(path, e.to_string()))?;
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
    if config.loader.num_frames != config.model.pose.num_frames {
        // A hand-edited config.json: the snippet length must be the pose network's.
        return Err(ck_err(
            &weights,
            format!(
                "its configuration has `loader.num_frames` = {} but `model.pose.num_frames` = {}",
                config.loader.num_frames, config.model.pose.num_frames
            ),
        ));
    }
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

pub(crate) fn progress_bar(show: bool, len: usize, what: &str) -> ProgressBar {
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
        return Err(EvalError::Input(format!(
            "the networks cannot take a {height}×{width} input: both sides must be at least 16 pixels"
        )));
    }
    // Before anything is allocated: a huge size is an error naming the estimate, not an abort.
    vo_models::MemoryEstimate::inference(height, width, 1, 1.0)
        .check(height, width, vo_models::memory_limit_bytes())
        .map_err(|e| EvalError::Input(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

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
            Err(EvalError::NoTrainedRun { .. })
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
            Err(EvalError::NoTrainedRun { .. })
        ));
    }

    #[test]
    fn an_invalid_config_value_names_its_field_and_the_file() {
        let fixture = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../tests/fixtures/run_tiny_v0"
        );
        let text = std::fs::read_to_string(Path::new(fixture).join(CONFIG_FILE)).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["loader"]["height"] = serde_json::json!(-4);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(CONFIG_FILE);
        std::fs::write(&path, v.to_string()).unwrap();
        let e = config_file(&path).unwrap_err().to_string();
        assert!(e.contains(&path.display().to_string()), "{e}");
        assert!(
            e.contains("`loader.height`: invalid value: integer `-4`"),
            "{e}"
        );
    }
}
