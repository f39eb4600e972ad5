//! The model mode of `vo eval-pose` (`--seq`), and how every model command finds its weights,
//! its data and its sequence: the defaults make each command work with no flags after
//! `vo train` on the built-in world (latest run under `runs/`, the model's training data).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use vo_data::layout::Layout;
use vo_data::loader::FrameSequence;
use vo_data::odometry::OdometrySequence;
use vo_data::DepthMap;
use vo_eval::scale::{note, scale_free, scale_positions, trajectory_factor, ScaleInputs};
use vo_eval::ScaleMode;
use vo_eval::{
    evaluate_model_poses, latest_run, load_model, predict_sequence_poses, LoadedModel, PairSource,
    RunOptions, SequencePoses,
};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::Se3;
use vo_kernels::device::{describe, DeviceSpec};
use vo_metrics::{Associated, EvalOptions};

/// Where `vo train` puts its runs.
pub const RUNS_DIR: &str = "runs";
/// The built-in synthetic world `vo train` uses without `--data`.
pub const BUILTIN_WORLD: &str = "data/synth/demo";

/// Which trained model to run, and how.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelSource {
    /// Run directory, checkpoint folder or model .safetensors file [default: the latest run
    /// under runs/].
    #[arg(long, value_name = "RUN_DIR|FILE")]
    pub checkpoint: Option<PathBuf>,
    /// Re-estimation steps r [default: the number the model was trained with].
    #[arg(long, value_name = "R")]
    pub steps: Option<usize>,
    /// Snippets (or images) per forward pass.
    #[arg(long, value_name = "B", default_value_t = 8)]
    pub batch_size: usize,
    /// How a 3-frame model's consecutive pairs are chained: mean (every snippet holding the
    /// pair, averaged) or nearest (the snippet centred on the pair's first frame).
    #[arg(long, value_name = "SOURCE", default_value = "mean", value_parser = PairSource::parse)]
    pub pairs: PairSource,
    /// The device the networks run on.
    #[arg(long, value_name = "DEVICE", default_value = "cpu", help = DEVICE_HELP)]
    pub device: DeviceSpec,
}

/// `--help` of every model command's `--device`.
pub const DEVICE_HELP: &str = "The device the networks run on: cpu, cuda (= cuda:0) or cuda:N, \
the N-th NVIDIA GPU. A GPU needs a vo built with `--features cuda` (scripts/cuda-env.sh); \
nothing picks one unless asked.";

/// The model-mode flags of `vo eval-pose` (flattened into its `Args`).
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Evaluate a trained model on this odometry sequence (e.g. 09) [default: 09 when no
    /// --gt/--pred is given].
    #[arg(long, value_name = "XX")]
    pub seq: Option<String>,
    /// KITTI odometry root or synthetic world [default: the model's training data, else
    /// data/synth/demo].
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// The model.
    #[command(flatten)]
    pub model: ModelSource,
}

/// Opens `--device` (once per process: candle keeps the tensors of two opens of one GPU apart),
/// before anything is read, so a device this build or machine lacks costs nothing.
pub fn open_device(spec: DeviceSpec) -> Result<Device> {
    spec.open().map_err(|e| anyhow::anyhow!("--device {e}"))
}

/// Loads the model named by `--checkpoint`, or the latest run at any depth under `runs/`, onto
/// `device` (from [`open_device`]).
pub fn load(src: &ModelSource, device: &Device) -> Result<LoadedModel> {
    let path = match &src.checkpoint {
        Some(p) => p.clone(),
        None => {
            let run = latest_run(Path::new(RUNS_DIR))?;
            eprintln!(
                "no --checkpoint: using the latest run under {RUNS_DIR}/: {}",
                run.display()
            );
            run
        }
    };
    let model = load_model(&path, device).context("cannot load the model")?;
    let step = model
        .step
        .map(|s| format!(", training step {s}"))
        .unwrap_or_default();
    eprintln!(
        "model: {} ({}-frame pose network, {}×{} input, trained with r = {}{step}) on {}",
        model.weights.display(),
        model.num_frames(),
        model.input_size().0,
        model.input_size().1,
        model.trained_steps(),
        describe(device)
    );
    Ok(model)
}

/// The run options for `src` on `model` (steps default to the training value).
pub fn run_options(src: &ModelSource, model: &LoadedModel) -> Result<RunOptions> {
    let steps = src.steps.unwrap_or(model.trained_steps());
    if steps == 0 {
        bail!("--steps must be at least 1 (the number of re-estimation steps r)");
    }
    if src.batch_size == 0 {
        bail!("--batch-size must be at least 1");
    }
    Ok(RunOptions {
        steps,
        batch_size: src.batch_size,
        progress: true,
        pairs: src.pairs,
    })
}

/// The odometry root: `--data` (a KITTI root or a synthetic world), else the model's training
/// data, else the built-in world.
pub fn odometry_root(data: Option<&Path>, model: &LoadedModel) -> Result<PathBuf> {
    let dir = match data {
        Some(d) => d.to_path_buf(),
        None => match &model.config.data_root {
            Some(r) if r.is_dir() => r.clone(),
            _ => PathBuf::from(BUILTIN_WORLD),
        },
    };
    if !dir.exists() {
        bail!(
            "data folder {} does not exist (pass --data with a KITTI odometry root or a world \
             from `vo synth`)",
            dir.display()
        );
    }
    vo_train::resolve_data_root(&dir).map_err(anyhow::Error::msg)
}

/// Opens `root/sequences/<seq>`, listing the available sequences when it is not there.
pub fn open_sequence(root: &Path, seq: &str) -> Result<OdometrySequence> {
    let seq_dir = root.join("sequences").join(seq);
    if !seq_dir.is_dir() {
        let mut names: Vec<String> = std::fs::read_dir(root.join("sequences"))
            .map(|rd| {
                rd.flatten()
                    .filter(|e| e.path().is_dir())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        names.sort();
        bail!(
            "unknown sequence '{seq}': {} does not exist (available: {})",
            seq_dir.display(),
            if names.is_empty() {
                "none".to_string()
            } else {
                names.join(", ")
            }
        );
    }
    OdometrySequence::open(root, seq).with_context(|| format!("cannot open sequence {seq}"))
}

/// The colour images of a sequence, in frame order.
pub fn frame_paths(seq: &OdometrySequence) -> Vec<PathBuf> {
    (0..seq.len()).map(|i| seq.image_path(i)).collect()
}

/// GT `t_world_cam` of a sequence, if it has a poses file.
pub fn gt_poses(seq: &OdometrySequence) -> Option<Vec<Se3>> {
    seq.gt_poses()
}

/// Runs the model over every snippet of `seq`.
pub fn predict(
    model: &LoadedModel,
    seq: &OdometrySequence,
    opts: &RunOptions,
) -> Result<SequencePoses> {
    eprintln!(
        "sequence {}: {} frames, r = {} re-estimation steps",
        seq.name(),
        seq.len(),
        opts.steps
    );
    predict_sequence_poses(model, &frame_paths(seq), &seq.intrinsics(), opts)
        .with_context(|| format!("running the model on sequence {}", seq.name()))
}

/// At most this many frames, evenly spread, give the sequence's camera-height scale.
pub const MAX_SCALE_FRAMES: usize = 100;

/// The model's depth maps of up to [`MAX_SCALE_FRAMES`] of `frames`, with the intrinsics at the
/// depth maps' size (`k_full` is at the frames' size): what `--scale camera-height:H` fits.
pub fn depth_for_scale(
    model: &LoadedModel,
    frames: &[PathBuf],
    k_full: &Intrinsics,
    opts: &RunOptions,
) -> Result<(Vec<DepthMap>, Intrinsics)> {
    let n = frames.len();
    let take = n.clamp(1, MAX_SCALE_FRAMES);
    let picked: Vec<PathBuf> = (0..take).map(|i| frames[i * n / take].clone()).collect();
    let (iw, ih) = vo_data::image_io::image_size(&picked[0])?;
    let depths = vo_eval::predict_depth_files(model, &picked, opts)?;
    let (h, w) = model.input_size();
    Ok((
        depths,
        k_full.scaled(w as f64 / iw as f64, h as f64 / ih as f64),
    ))
}

/// `vo eval-pose --seq --scale MODE` for a mode other than `gt`: the chained trajectory,
/// brought to the mode's scale, scored like a trajectory file (docs/protocols.md §7).
fn run_scaled(
    model: &LoadedModel,
    seq: &OdometrySequence,
    (poses, gt): (&SequencePoses, &[Se3]),
    (opts, run_opts): (&EvalOptions, &RunOptions),
    mode: ScaleMode,
) -> Result<vo_metrics::PoseReport> {
    let traj = poses.trajectory(poses.steps)?;
    let depth = match mode {
        ScaleMode::CameraHeight(_) => Some(depth_for_scale(
            model,
            &frame_paths(seq),
            &seq.intrinsics(),
            run_opts,
        )?),
        _ => None,
    };
    let inputs = ScaleInputs {
        t_world_cam_gt: Some(gt),
        depths: depth.as_ref().map(|d| d.0.as_slice()),
        k_depth: depth.as_ref().map(|d| d.1),
    };
    let (factor, how) = trajectory_factor(mode, &traj, &inputs, "eval-pose")?;
    let assoc = Associated::from_poses(gt.to_vec(), scale_positions(&traj, factor))?;
    let opts = EvalOptions {
        alignment: scale_free(opts.alignment),
        ..*opts
    };
    let mut report = vo_metrics::evaluate(&assoc, &opts)?;
    report.device = Some(describe(&model.device));
    report.gt = Some(seq.poses_path().display().to_string());
    report.pred = Some(format!(
        "{} on sequence {} (chained, r = {})",
        model.weights.display(),
        seq.name(),
        poses.steps
    ));
    report.scale = Some(note(
        mode,
        Some(factor),
        &format!(
 "{how}, applied to the chained trajectory; alignment {} (the snippet ATE uses trajectory windows with their per-window scale)",
            opts.alignment
        ),
    ));
    Ok(report)
}

/// `--plot`: every figure of the model's trajectory `t_world_cam` (and the constant-velocity
/// baseline) against `gt`; `plot` is the folder or file with the seconds per frame.
fn write_model_plots(
    plot: Option<(&Path, f64)>,
    what: String,
    t_world_cam: Vec<Se3>,
    gt: &[Se3],
    alignment: vo_metrics::Alignment,
) -> Result<()> {
    let Some((dir, frame_dt_s)) = plot else {
        return Ok(());
    };
    let set = vo_eval::plot::PoseSet {
        what,
        model: t_world_cam,
        baseline: Some(vo_eval::constant_velocity_baseline(gt)?.t_world_cam),
        gt: gt.to_vec(),
        alignment,
        frame_dt_s,
    };
    super::eval_pose::write_plots(dir, &set)?;
    Ok(())
}

/// `vo eval-pose --seq`: every pose protocol on the model, per step, beside the baseline, with
/// the trajectory brought to `mode`'s scale; `plot` is `--plot` with the seconds per frame.
pub fn run(
    args: Args,
    opts: &EvalOptions,
    mode: ScaleMode,
    json: Option<&Path>,
    plot: Option<(&Path, f64)>,
) -> Result<()> {
    let device = open_device(args.model.device)?;
    let model = load(&args.model, &device)?;
    let run_opts = run_options(&args.model, &model)?;
    if let Some((dir, layout)) = scene_layout(args.data.as_deref(), &model)? {
        return run_scene(&args, &model, &run_opts, (&dir, layout), opts, (json, plot));
    }
    let root = odometry_root(args.data.as_deref(), &model)?;
    let seq_name = args.seq.as_deref().unwrap_or("09");
    let seq = open_sequence(&root, seq_name)?;
    vo_geometry::io::refuse_overwriting_inputs(
        &[("--json", json), ("--plot", plot.map(|p| p.0))],
        &[
            ("checkpoint weights", Some(&model.weights)),
            ("ground truth", Some(seq.poses_path())),
        ],
    )?;
    let gt = gt_poses(&seq).with_context(|| {
        format!(
            "sequence {seq_name} has no ground-truth poses ({} is missing): use \
             `vo export-trajectory --seq {seq_name}` to write its trajectory",
            seq.poses_path().display()
        )
    })?;
    let poses = predict(&model, &seq, &run_opts)?;
    if mode != ScaleMode::Gt {
        let report = run_scaled(
            &model,
            &seq,
            (&poses, gt.as_slice()),
            (opts, &run_opts),
            mode,
        )?;
        out!("{}", report.table())?;
        if let Some(path) = json {
            super::eval_pose::create_parent(path)?;
            report.write_json(path)?;
            outln!("wrote {}", path.display())?;
        }
        // The figures show the trajectory as the report scored it: scaled, aligned scale-free.
        let factor = report.scale.as_ref().and_then(|n| n.factor).unwrap_or(1.0);
        let traj = scale_positions(&poses.trajectory(poses.steps)?, factor);
        let alignment = scale_free(opts.alignment);
        return write_model_plots(plot, format!("sequence {seq_name}"), traj, &gt, alignment);
    }
    let mut report = evaluate_model_poses(
        &poses,
        &gt,
        opts,
        seq_name,
        &model.weights.display().to_string(),
    )
    .context("scoring the model's poses")?;
    report.report.device = Some(describe(&model.device));
    report.report.scale = Some(note(
        mode,
        None,
        "each protocol fits its own scale to the ground truth (snippet ATE: per-window least \
         squares; ATE, drift, RPE: the alignment)",
    ));
    out!("{}", report.table())?;
    if let Some(path) = json {
        // The error already names the path.
        super::eval_pose::create_parent(path)?;
        report.write_json(path)?;
        outln!("wrote {}", path.display())?;
    }
    write_model_plots(
        plot,
        format!("sequence {seq_name}"),
        poses.trajectory(poses.steps)?,
        &gt,
        opts.alignment,
    )
}

/// The data folder and its layout when it is an SfMLearner or folders dataset (issue 20), None
/// for KITTI roots and synthetic worlds.
fn scene_layout(data: Option<&Path>, model: &LoadedModel) -> Result<Option<(PathBuf, Layout)>> {
    let dir = match data {
        Some(d) => d.to_path_buf(),
        None => match &model.config.data_root {
            Some(r) if r.is_dir() => r.clone(),
            _ => return Ok(None),
        },
    };
    if !dir.is_dir() {
        return Ok(None);
    }
    Ok(match Layout::detect(&dir) {
        Ok(Layout::Kitti) | Err(_) => None,
        Ok(layout) => Some((dir, layout)),
    })
}

/// `vo eval-pose` on a scene of an SfMLearner / folders dataset: `--seq` names the scene
/// [default: the first held-out one]; scoring needs the scene's `poses.txt`.
fn run_scene(
    args: &Args,
    model: &LoadedModel,
    run_opts: &RunOptions,
    (dir, layout): (&Path, Layout),
    opts: &EvalOptions,
    (json, plot): (Option<&Path>, Option<(&Path, f64)>),
) -> Result<()> {
    let split = vo_data::layout::open_split(dir, layout)
        .with_context(|| format!("--data {} ({} layout)", dir.display(), layout.name()))?;
    let all: Vec<&FrameSequence> = split.val.iter().chain(&split.train).collect();
    let scene = match args.seq.as_deref() {
        Some(name) => all
            .iter()
            .find(|s| s.name == name)
            .copied()
            .with_context(|| {
                let names: Vec<&str> = all.iter().map(|s| s.name.as_str()).collect();
                format!(
                    "unknown scene '{name}' in {} (available: {})",
                    dir.display(),
                    names.join(", ")
                )
            })?,
        None => all[0],
    };
    let poses_file = dir.join(&scene.name).join("poses.txt");
    vo_geometry::io::refuse_overwriting_inputs(
        &[("--json", json), ("--plot", plot.map(|p| p.0))],
        &[
            ("checkpoint weights", Some(&model.weights)),
            ("ground truth", Some(&poses_file)),
        ],
    )?;
    let gt = scene.t_world_cam.as_ref().with_context(|| {
        format!(
            "scene {} has no ground-truth poses ({} is missing): ATE, RPE and KITTI drift \
             need them; `vo infer --images {}` writes the scene's depth and trajectory without them",
            scene.name,
            poses_file.display(),
            dir.join(&scene.name).display()
        )
    })?;
    eprintln!(
        "scene {} ({} layout): {} frames, r = {} re-estimation steps",
        scene.name,
        layout.name(),
        scene.image_paths.len(),
        run_opts.steps
    );
    let poses = predict_sequence_poses(model, &scene.image_paths, &scene.intrinsics, run_opts)
        .with_context(|| format!("running the model on scene {}", scene.name))?;
    let mut report = evaluate_model_poses(
        &poses,
        gt,
        opts,
        &scene.name,
        &model.weights.display().to_string(),
    )
    .context("scoring the model's poses")?;
    report.report.device = Some(describe(&model.device));
    out!("{}", report.table())?;
    if let Some(path) = json {
        report.write_json(path)?;
        outln!("wrote {}", path.display())?;
    }
    write_model_plots(
        plot,
        format!("scene {}", scene.name),
        poses.trajectory(poses.steps)?,
        gt,
        opts.alignment,
    )?;
    Ok(())
}
