//! Models in and out (issue 20, docs/protocols.md §4 "SfmLearner-Pytorch checkpoints"):
//! `vo import --from sfmlearner-pytorch` turns a `DispNetS` + `PoseExpNet` checkpoint pair into
//! a vo run directory (the configuration read off the shapes, the input size, the weights as a
//! step-0 checkpoint that every evaluation command and `vo train --init` load), and
//! `vo export-weights --to sfmlearner-pytorch` writes a run's weights back as the two
//! `.pth.tar` files that SfmLearner-Pytorch's classes load with `strict=True`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::Serialize;
use vo_data::loader::LoaderConfig;
use vo_models::layers::Activation;
use vo_models::torch::sfmlearner::{from_vo_tensors, infer_config, to_vo_tensors};
use vo_models::torch::{read_pth, write_pth, PthFormat, TorchError};
use vo_models::{DepthArch, VoModelConfig};

use crate::checkpoint::{has_checkpoint, save_checkpoint};
use crate::error::{ck_err, EvalError, Result};
use crate::model::{check_input_size, load_model};
use crate::CONFIG_FILE;

/// The file names SfmLearner-Pytorch's training script writes and its scripts read.
pub const SFM_DISP_FILE: &str = "dispnet_model_best.pth.tar";
/// The pose checkpoint's file name.
pub const SFM_POSE_FILE: &str = "exp_pose_model_best.pth.tar";
/// How `config.json` names an imported model's origin.
pub const SFM_FORMAT: &str = "sfmlearner-pytorch";

/// What `vo import` needs.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// The `DispNetS` checkpoint.
    pub disp: PathBuf,
    /// The `PoseExpNet` checkpoint.
    pub pose: PathBuf,
    /// The run directory to create.
    pub out: PathBuf,
    /// Network input height (the checkpoints do not record it; SfMLearner trains at 128).
    pub height: usize,
    /// Network input width (416 for SfMLearner).
    pub width: usize,
    /// Re-estimation steps r of the run (1 = exactly SfMLearner's single pose pass).
    pub steps: usize,
}

/// Where one imported file came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImportedFile {
    /// The file as given.
    pub path: PathBuf,
    /// Its container (zip or legacy).
    pub container: PthFormat,
    /// The `epoch` stored beside the state dict.
    pub epoch: Option<i64>,
    /// Tensors it held.
    pub tensors: usize,
}

/// What `vo import` did (printed, and recorded as `imported_from` in `config.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImportSummary {
    /// The format imported from (`sfmlearner-pytorch`).
    pub format: String,
    /// The run directory written.
    pub run_dir: PathBuf,
    /// The architecture read off the shapes.
    pub model: VoModelConfig,
    /// Input size `[height, width]` of the run.
    pub input_size: [usize; 2],
    /// The depth checkpoint.
    pub disp: ImportedFile,
    /// The pose checkpoint.
    pub pose: ImportedFile,
}

fn torch_err(e: TorchError) -> EvalError {
    match e {
        TorchError::Io { path, source } => ck_err(&path, source.to_string()),
        TorchError::Pickle { path, source } => ck_err(&path, source.to_string()),
        TorchError::Format { path, msg } | TorchError::Mapping { path, msg } => ck_err(&path, msg),
    }
}

/// Reads both checkpoints, maps and checks every tensor and writes the run directory.
pub fn import_sfmlearner(opts: &ImportOptions) -> Result<ImportSummary> {
    check_input_size(opts.height, opts.width)?;
    if opts.steps == 0 {
        return Err(EvalError::Input("--steps must be at least 1".into()));
    }
    if has_checkpoint(&opts.out) || opts.out.join(CONFIG_FILE).exists() {
        return Err(ck_err(
            &opts.out,
            "already holds a run; give a new --out directory",
        ));
    }
    let disp = read_pth(&opts.disp).map_err(torch_err)?;
    let pose = read_pth(&opts.pose).map_err(torch_err)?;
    let model = infer_config(&disp, &pose, opts.steps);
    let tensors =
        to_vo_tensors(&model, (&opts.disp, &disp), (&opts.pose, &pose)).map_err(torch_err)?;
    let file = |path: &Path, ck: &vo_models::torch::PthCheckpoint| ImportedFile {
        path: path.to_path_buf(),
        container: ck.format,
        epoch: ck.epoch,
        tensors: ck.tensors.len(),
    };
    let summary = ImportSummary {
        format: SFM_FORMAT.into(),
        run_dir: opts.out.clone(),
        model,
        input_size: [opts.height, opts.width],
        disp: file(&opts.disp, &disp),
        pose: file(&opts.pose, &pose),
    };
    write_run(&opts.out, &summary, &tensors)?;
    Ok(summary)
}

/// `config.json` and a step-0 checkpoint (weights, an empty optimiser state) in `run_dir`.
fn write_run(run_dir: &Path, s: &ImportSummary, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let loader = LoaderConfig {
        height: s.input_size[0],
        width: s.input_size[1],
        num_frames: s.model.pose.num_frames,
        ..LoaderConfig::default()
    };
    let config = serde_json::json!({
        "model": s.model,
        "loader": loader,
        "data_root": null,
        "imported_from": s,
    });
    std::fs::create_dir_all(run_dir).map_err(|e| ck_err(run_dir, e.to_string()))?;
    let text = serde_json::to_vec_pretty(&config).map_err(|e| ck_err(run_dir, e.to_string()))?;
    vo_geometry::io::write_atomic(&run_dir.join(CONFIG_FILE), &text)
        .map_err(|e| ck_err(&e.path, e.source.to_string()))?;
    let state = serde_json::json!({ "step": 0, "config": config });
    let empty: HashMap<String, Tensor> = HashMap::new();
    save_checkpoint(
        run_dir,
        &state,
        |p| candle_core::safetensors::save(tensors, p).map_err(|e| e.to_string()),
        |p| candle_core::safetensors::save(&empty, p).map_err(|e| e.to_string()),
    )
    .map_err(|e| ck_err(run_dir, e.to_string()))?;
    Ok(())
}

/// What `vo export-weights` wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExportSummary {
    /// The format written (`sfmlearner-pytorch`).
    pub format: String,
    /// The weights that were read.
    pub weights: PathBuf,
    /// The `DispNetS` file.
    pub disp: PathBuf,
    /// The `PoseExpNet` file.
    pub pose: PathBuf,
    /// The model (its width multipliers decide which class build loads the files).
    pub model: VoModelConfig,
    /// What a PyTorch user must know: reduced widths, several re-estimation steps.
    pub notes: Vec<String>,
}

/// Why a model cannot become `DispNetS` + `PoseExpNet`, if it cannot.
fn export_blocker(m: &VoModelConfig) -> Option<String> {
    if m.depth.arch != DepthArch::DispNet {
        return Some("its depth network is ResNet50, SfmLearner-Pytorch has DispNetS only".into());
    }
    if m.depth.activation != Activation::Relu || m.pose.activation != Activation::Relu {
        return Some(
            "it uses ELU activations; DispNetS and PoseExpNet are ReLU networks, the same \
             weights would compute something else"
                .into(),
        );
    }
    None
}

/// Writes `RUN`'s weights as `dispnet_model_best.pth.tar` and `exp_pose_model_best.pth.tar`
/// (torch's zip format) into `out_dir`.
pub fn export_sfmlearner(run: &Path, out_dir: &Path) -> Result<ExportSummary> {
    let loaded = load_model(run, &Device::Cpu)?;
    let m = loaded.config.model;
    if let Some(why) = export_blocker(&m) {
        return Err(ck_err(run, format!("cannot export to {SFM_FORMAT}: {why}")));
    }
    let tensors = candle_core::safetensors::load(&loaded.weights, &Device::Cpu)
        .map_err(|e| ck_err(&loaded.weights, format!("cannot read weights: {e}")))?;
    let (disp, pose) =
        from_vo_tensors(&tensors, m.pose.mask).map_err(|msg| ck_err(&loaded.weights, msg))?;
    let epoch = loaded.step.unwrap_or(0) as i64;
    let disp_path = out_dir.join(SFM_DISP_FILE);
    let pose_path = out_dir.join(SFM_POSE_FILE);
    vo_geometry::io::refuse_overwriting_inputs(
        &[
            (SFM_DISP_FILE, Some(disp_path.as_path())),
            (SFM_POSE_FILE, Some(pose_path.as_path())),
        ],
        &[("the run's weights", Some(loaded.weights.as_path()))],
    )
    .map_err(|e| EvalError::Input(e.to_string()))?;
    std::fs::create_dir_all(out_dir).map_err(|e| ck_err(out_dir, e.to_string()))?;
    for (path, state) in [(&disp_path, &disp), (&pose_path, &pose)] {
        let bytes = write_pth(state, epoch).map_err(|e| ck_err(path, e.to_string()))?;
        vo_geometry::io::write_atomic(path, &bytes)
            .map_err(|e| ck_err(&e.path, e.source.to_string()))?;
    }
    let mut notes = Vec::new();
    if m.depth.width_mult != 1.0 || m.pose.width_mult != 1.0 {
        notes.push(format!(
            "width_mult {} / {}: the files fit a reduced-width build of the classes \
             (tools/sfmlearner_parity.py), not the stock full-width ones",
            m.depth.width_mult, m.pose.width_mult
        ));
    }
    if m.steps > 1 {
        notes.push(format!(
            "trained with {} re-estimation steps: PoseExpNet runs one step; apply it again on \
             the warped sources for the rest (docs/protocols.md §2)",
            m.steps
        ));
    }
    if m.pose.num_frames != 3 {
        notes.push(format!(
            "PoseExpNet(nb_ref_imgs={}, output_exp={})",
            m.pose.num_frames - 1,
            if m.pose.mask { "True" } else { "False" }
        ));
    }
    Ok(ExportSummary {
        format: SFM_FORMAT.into(),
        weights: loaded.weights.clone(),
        disp: disp_path,
        pose: pose_path,
        model: m,
        notes,
    })
}

#[cfg(test)]
mod tests;
