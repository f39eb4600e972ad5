//! `vo eval-pose`: evaluates a trajectory against ground truth with every pose protocol of
//! docs/protocols.md §7 (snippet ATE, full ATE, KITTI drift, RPE). File mode compares two
//! trajectory files (KITTI 12/13 columns or TUM); the report itself lives in `vo_metrics::report`.
//! Model mode (no --gt/--pred; `--seq`, default 09) runs a trained model: see `eval_model`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::ValueEnum;
use vo_eval::plot::pose_set::{DRIFT_JSON, FIGURE_SIZE};
use vo_eval::plot::{write_figure, Format, PoseSet};
use vo_eval::scale::{note, scale_free, scale_positions, trajectory_factor, ScaleInputs};
use vo_eval::ScaleMode;
use vo_metrics::traj::TUM_MAX_DT;
use vo_metrics::{
    associate, evaluate, read_trajectory, Alignment, EvalOptions, FormatHint, RpeUnit,
};

/// Trajectory file format (`--format`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// 12 numbers a line (3×4 row-major), or 13 with a leading frame index.
    Kitti,
    /// `t tx ty tz qx qy qz qw`.
    Tum,
}

/// Alignment of the estimate before ATE, KITTI drift and RPE (`--align`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum AlignArg {
    /// Umeyama rotation, translation and scale (monocular default).
    Sim3,
    /// Umeyama rotation and translation.
    Se3,
    /// First poses coincide, then the least-squares scale.
    Scale,
    /// First poses coincide.
    Origin,
    /// No alignment (the KITTI devkit itself).
    None,
}

impl From<AlignArg> for Alignment {
    fn from(a: AlignArg) -> Self {
        match a {
            AlignArg::Sim3 => Alignment::Sim3,
            AlignArg::Se3 => Alignment::Se3,
            AlignArg::Scale => Alignment::Scale,
            AlignArg::Origin => Alignment::Origin,
            AlignArg::None => Alignment::None,
        }
    }
}

/// Unit of the RPE delta (`--rpe-unit`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RpeUnitArg {
    /// Pairs `delta` frames apart.
    Frames,
    /// Pairs `delta` metres of ground-truth path apart.
    #[value(alias = "meters")]
    Metres,
}

impl From<RpeUnitArg> for RpeUnit {
    fn from(u: RpeUnitArg) -> Self {
        match u {
            RpeUnitArg::Frames => RpeUnit::Frames,
            RpeUnitArg::Metres => RpeUnit::Metres,
        }
    }
}

/// Arguments of `vo eval-pose`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Ground-truth trajectory file (KITTI or TUM).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Estimated trajectory file to evaluate (KITTI, KITTI with frame index, or TUM).
    #[arg(long)]
    pub pred: Option<PathBuf>,
    /// Force the file format of both files (default: detected from 12 / 13 / 8 columns).
    #[arg(long, value_enum)]
    pub format: Option<FormatArg>,
    /// Alignment of the estimate before the full ATE, the KITTI drift and the RPE.
    #[arg(long, value_enum, default_value_t = AlignArg::Sim3)]
    pub align: AlignArg,
    /// Window length of the snippet ATE, in frames.
    #[arg(long, default_value_t = 5)]
    pub snippet_len: usize,
    /// RPE delta between the two poses of a pair.
    #[arg(long, default_value_t = 1.0)]
    pub rpe_delta: f64,
    /// Unit of the RPE delta.
    #[arg(long, value_enum, default_value_t = RpeUnitArg::Frames)]
    pub rpe_unit: RpeUnitArg,
    /// Also write the report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// How the estimate is scaled: gt (each protocol fits its own scale to the GT: per-window
    /// least squares, the alignment's Sim(3)), median (one factor, the median GT/estimate step
    /// ratio), camera-height:H (model mode: from the ground plane in the model's depth, the
    /// camera H metres above it) or none; a fixed factor turns sim3 into se3 and scale into
    /// origin [default: gt].
    #[arg(long, value_name = "MODE", default_value = "gt", value_parser = ScaleMode::parse)]
    pub scale: ScaleMode,
    /// Draw the trajectory: a FILE.png|.svg gets the top-down view; any other path is a folder
    /// that gets every figure as PNG (top-down, side, per-frame ATE along the path, KITTI drift
    /// against segment length and speed), drift.json (their numbers) and the trajectories
    /// (gt.txt, model.txt, baseline.txt in model mode; read by `vo report --html`).
    #[arg(long, value_name = "DIR|FILE.png|FILE.svg")]
    pub plot: Option<PathBuf>,
    /// Seconds per frame behind the speeds of the drift figures (KITTI: 10 Hz).
    #[arg(long, value_name = "S", default_value_t = vo_metrics::kitti::KITTI_FRAME_DT_S)]
    pub frame_dt: f64,
    /// Model mode (used when neither --gt nor --pred is given).
    #[command(flatten)]
    pub model: super::eval_model::Args,
}

/// Runs `vo eval-pose`: file mode with --gt/--pred, else model mode (--seq, default 09).
pub fn run(args: Args) -> Result<()> {
    match (&args.gt, &args.pred) {
        (Some(gt), Some(pred)) => run_files(gt, pred, &args),
        (None, None) => {
            let opts = EvalOptions {
                alignment: args.align.into(),
                snippet_len: args.snippet_len,
                rpe_delta: args.rpe_delta,
                rpe_unit: args.rpe_unit.into(),
            };
            let plot = args.plot.as_deref().map(|p| (p, args.frame_dt));
            super::eval_model::run(args.model, &opts, args.scale, args.json.as_deref(), plot)
        }
        _ => bail!("give --gt and --pred (the ground-truth and estimated trajectory files)"),
    }
}

/// File mode: associate two trajectory files and print (and optionally save) the report.
fn run_files(gt_path: &Path, pred_path: &Path, args: &Args) -> Result<()> {
    let hint = match args.format {
        None => FormatHint::Auto,
        Some(FormatArg::Kitti) => FormatHint::Kitti,
        Some(FormatArg::Tum) => FormatHint::Tum,
    };
    // Metric errors already name the file (and line, column): no extra context, so the
    // message stays on one line.
    vo_geometry::io::refuse_overwriting_inputs(
        &[
            ("--json", args.json.as_deref()),
            ("--plot", args.plot.as_deref()),
        ],
        &[
            ("ground truth (--gt)", Some(gt_path)),
            ("estimate (--pred)", Some(pred_path)),
        ],
    )?;
    let gt = read_trajectory(gt_path, hint)?;
    let pred = read_trajectory(pred_path, hint)?;
    let mut assoc = associate(&gt, &pred, TUM_MAX_DT)?;
    let mut opts = EvalOptions {
        alignment: args.align.into(),
        snippet_len: args.snippet_len,
        rpe_delta: args.rpe_delta,
        rpe_unit: args.rpe_unit.into(),
    };
    let scale_note = apply_file_scale(args.scale, &mut assoc, &mut opts)?;
    let mut report = evaluate(&assoc, &opts).map_err(|e| match e {
        // Which input is out of range is not knowable from the numbers alone: name both.
        vo_metrics::MetricsError::NonFinite(msg) => anyhow::anyhow!(
            "{} against {}: {msg}",
            pred_path.display(),
            gt_path.display()
        ),
        e => e.into(),
    })?;
    report.gt = Some(gt_path.display().to_string());
    report.pred = Some(pred_path.display().to_string());
    report.scale = Some(scale_note);
    out!("{}", report.table())?;
    if let Some(out) = &args.json {
        create_parent(out)?;
        report.write_json(out)?;
        outln!("wrote {}", out.display())?;
    }
    if let Some(plot) = &args.plot {
        let set = PoseSet {
            what: pred_path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "estimate".into()),
            gt: assoc.t_world_cam_gt.clone(),
            model: assoc.t_world_cam_pred.clone(),
            baseline: None,
            // As the report scored it: scale-free after a fixed --scale factor.
            alignment: opts.alignment,
            frame_dt_s: args.frame_dt,
        };
        write_plots(plot, &set)?;
    }
    Ok(())
}

/// Creates the folder a `--json` file goes into (e.g. `RUN/eval/`).
pub fn create_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("cannot create folder {}: {e}", dir.display()))?;
    }
    Ok(())
}

/// `--plot`: the top-down view for a .png/.svg file, else every figure into the folder.
pub fn write_plots(plot: &Path, set: &PoseSet) -> Result<()> {
    if !(set.frame_dt_s.is_finite() && set.frame_dt_s > 0.0) {
        bail!("--frame-dt must be a positive number of seconds");
    }
    let figs = set.figures()?;
    if Format::of_path(plot).is_ok() {
        write_figure(plot, |f| figs.topdown.render(f, FIGURE_SIZE))?;
        outln!("wrote {}", plot.display())?;
        return Ok(());
    }
    set.save(plot)?;
    let (wrote, skipped) = figs.write_dir(plot, set.alignment, set.frame_dt_s)?;
    outln!(
        "wrote {} figures and {} into {} (drift: {}; rotation in deg/100 m, speeds at {} s \
         per frame)",
        wrote.len() - 1,
        DRIFT_JSON,
        plot.display(),
        if figs.drift.devkit_lengths {
            "devkit 100..800 m segments".to_string()
        } else {
            "sequence under 100 m: segments of 0.1..0.8 × its path".to_string()
        },
        set.frame_dt_s
    )?;
    for s in skipped {
        outln!("  not drawn: {s}")?;
    }
    Ok(())
}

/// File mode's `--scale`: `gt` leaves the protocols their own scale fits; another mode scales
/// the estimated positions by one factor and drops the alignment's scale fit.
fn apply_file_scale(
    mode: ScaleMode,
    assoc: &mut vo_metrics::Associated,
    opts: &mut EvalOptions,
) -> Result<vo_metrics::ScaleNote> {
    if mode == ScaleMode::Gt {
        return Ok(note(
            mode,
            None,
            "each protocol fits its own scale to the ground truth (snippet ATE: per-window least squares; ATE, drift, RPE: the alignment)",
        ));
    }
    if let ScaleMode::CameraHeight(_) = mode {
        bail!(
            "--scale {mode} needs the model's depth maps, which trajectory files do not have (evaluate the model with --seq, or use gt, median or none)"
        );
    }
    let inputs = ScaleInputs {
        t_world_cam_gt: Some(&assoc.t_world_cam_gt),
        ..ScaleInputs::default()
    };
    let (factor, how) = trajectory_factor(mode, &assoc.t_world_cam_pred, &inputs, "eval-pose")?;
    assoc.t_world_cam_pred = scale_positions(&assoc.t_world_cam_pred, factor);
    opts.alignment = scale_free(opts.alignment);
    Ok(note(
        mode,
        Some(factor),
        &format!(
            "{how}, applied to the estimate; alignment {} (the snippet ATE still fits its per-window scale)",
            opts.alignment
        ),
    ))
}
