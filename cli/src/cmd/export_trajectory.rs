//! `vo export-trajectory`: a trained model's chained full trajectory (docs/protocols.md §7,
//! `G_{k+1} = G_k·inv(T_{k→k+1})`) in KITTI or TUM format (§8), and a top-down plot.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::ValueEnum;
use vo_eval::plot::{colors, topdown_view, write_figure};
use vo_eval::scale::{scale_positions, trajectory_factor, ScaleInputs};
use vo_eval::{LoadedModel, RunOptions, ScaleMode};
use vo_geometry::Se3;
use vo_metrics::traj::format_trajectory;
use vo_metrics::{ate, write_kitti, Alignment, Associated, FrameKeys, TrajFormat, Trajectory};

use super::eval_model::{self, ModelSource};

/// Pixel size of the top-down plot.
const PLOT_SIZE: (u32, u32) = (900, 800);

/// Output trajectory format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// 12 numbers a line: the 3×4 row-major pose of each camera in the first camera's frame.
    Kitti,
    /// `t tx ty tz qx qy qz qw`, timestamps from the sequence's times.txt.
    Tum,
}

/// Arguments of `vo export-trajectory`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Odometry sequence to run the model on.
    #[arg(long, value_name = "XX", default_value = "09")]
    pub seq: String,
    /// KITTI odometry root or synthetic world [default: the model's training data, else
    /// data/synth/demo].
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// The model.
    #[command(flatten)]
    pub model: ModelSource,
    /// Trajectory format.
    #[arg(long, value_enum, default_value_t = Format::Kitti)]
    pub format: Format,
    /// Output file [default: XX.txt for KITTI, XX.tum.txt for TUM].
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Scale of the written trajectory: none (the network's units), camera-height:H (metres,
    /// from the ground plane in the model's depth with the camera H metres above it, e.g.
    /// camera-height:1.65 on KITTI), gt (the Sim(3) scale fitted to the sequence's GT) or median
    /// (the median GT/estimate step ratio); gt and median need GT poses [default: none].
    #[arg(long, value_name = "MODE", default_value = "none", value_parser = ScaleMode::parse)]
    pub scale: ScaleMode,
    /// Also plot the top-down (x–z) path, with the ground truth and the sim3-aligned ATE when
    /// the sequence has poses (.png or .svg).
    #[arg(long, value_name = "FILE.png|.svg")]
    pub plot: Option<PathBuf>,
    /// Also run the depth network on every frame and write coloured point clouds (binary PLY)
    /// to DIR: one per frame in its camera's frame and fused.ply along the exported trajectory
    /// in the first camera's frame.
    #[arg(long, value_name = "DIR")]
    pub ply: Option<PathBuf>,
    /// Point-cloud settings.
    #[command(flatten)]
    pub ply_options: super::ply::PlyOptions,
}

/// `--ply DIR`: the depth network on every frame of `seq` (scaled by `factor`, the trajectory's
/// `--scale` factor), fused along `traj`.
fn write_trajectory_clouds(
    args: &Args,
    model: &vo_eval::LoadedModel,
    seq: &vo_data::odometry::OdometrySequence,
    traj: &[vo_geometry::Se3],
    opts: &vo_eval::RunOptions,
    factor: f64,
) -> Result<()> {
    let Some(dir) = &args.ply else {
        return Ok(());
    };
    let frames: Vec<PathBuf> = (0..seq.len()).map(|i| seq.image_path(i)).collect();
    let stems: Vec<String> = frames
        .iter()
        .map(|p| {
            p.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    let job = super::ply::CloudJob {
        dir,
        frames: &frames,
        stems: &stems,
        depths: None,
        // The trajectory was brought to --scale: the depth follows it by the same factor.
        depth_factor: factor,
        units: super::ply::units(args.scale, factor),
        k_full: &seq.intrinsics(),
        t_world_cam: Some(traj),
        frames_source: format!("sequence {}", args.seq),
    };
    super::ply::write_clouds(&job, model, opts, &args.ply_options)?;
    Ok(())
}

/// The trajectory brought to `--scale`, with the factor applied and how it was found.
fn scaled_trajectory(
    args: &Args,
    model: &LoadedModel,
    seq: &vo_data::odometry::OdometrySequence,
    opts: &RunOptions,
    traj: Vec<Se3>,
) -> Result<(Vec<Se3>, f64, String)> {
    let gt = eval_model::gt_poses(seq);
    let depth = match args.scale {
        ScaleMode::CameraHeight(_) => Some(eval_model::depth_for_scale(
            model,
            &eval_model::frame_paths(seq),
            &seq.intrinsics(),
            opts,
        )?),
        _ => None,
    };
    let inputs = ScaleInputs {
        t_world_cam_gt: gt.as_deref(),
        depths: depth.as_ref().map(|d| d.0.as_slice()),
        k_depth: depth.as_ref().map(|d| d.1),
    };
    let command = format!("sequence {} (no poses file)", seq.name());
    let (factor, how) = trajectory_factor(args.scale, &traj, &inputs, &command)?;
    Ok((scale_positions(&traj, factor), factor, how))
}

/// A TUM file (the sequence's times.txt stamps) opened by a `#` line naming scale and units;
/// TUM readers (evo's, vo's) skip `#` lines.
fn write_tum_with_header(
    path: &std::path::Path,
    header: &str,
    stamps: &[f64],
    t_world_cam: &[Se3],
) -> Result<()> {
    if stamps.len() != t_world_cam.len() {
        anyhow::bail!(
            "{} timestamps for {} poses",
            stamps.len(),
            t_world_cam.len()
        );
    }
    let traj = Trajectory {
        t_world_cam: t_world_cam.to_vec(),
        keys: FrameKeys::Stamped(stamps.to_vec()),
    };
    let body = format_trajectory(&traj, TrajFormat::Tum)?;
    vo_geometry::io::write_atomic(path, format!("{header}\n{body}").as_bytes())?;
    Ok(())
}

/// Runs `vo export-trajectory`.
pub fn run(args: Args) -> Result<()> {
    let device = eval_model::open_device(args.model.device)?;
    if let Some(p) = &args.plot {
        let ext = p
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("png") | Some("svg")) {
            anyhow::bail!("{}: --plot file must end in .png or .svg", p.display());
        }
    }
    if args.ply.is_some() {
        args.ply_options.check()?;
    }
    let model = eval_model::load(&args.model, &device)?;
    let opts = eval_model::run_options(&args.model, &model)?;
    let root = eval_model::odometry_root(args.data.as_deref(), &model)?;
    let seq = eval_model::open_sequence(&root, &args.seq)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from(match args.format {
            Format::Kitti => format!("{}.txt", args.seq),
            Format::Tum => format!("{}.tum.txt", args.seq),
        })
    });
    // Checked before the (slow) prediction, so a refused run costs nothing.
    vo_geometry::io::refuse_overwriting_inputs(
        &[
            ("--out", Some(&out)),
            ("--plot", args.plot.as_deref()),
            ("--ply", args.ply.as_deref()),
        ],
        &[
            ("checkpoint weights", Some(&model.weights)),
            ("ground truth", Some(seq.poses_path())),
        ],
    )?;
    let poses = eval_model::predict(&model, &seq, &opts)?;
    let traj = poses.trajectory(poses.steps)?;
    let (traj, factor, how) = scaled_trajectory(&args, &model, &seq, &opts, traj)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let header = format!(
        "# vo export-trajectory: sequence {}, scale {} (factor {factor:.6}), {}; {how}",
        args.seq,
        args.scale,
        args.scale.units()
    );
    match args.format {
        Format::Kitti => write_kitti(&out, &traj)?,
        Format::Tum => write_tum_with_header(&out, &header, seq.times(), &traj)?,
    }
    outln!(
        "wrote {} ({} poses, {}, r = {} steps)",
        out.display(),
        traj.len(),
        match args.format {
            Format::Kitti => "KITTI format",
            Format::Tum => "TUM format, stamps from the sequence's times.txt",
        },
        poses.steps
    )?;
    outln!("{}", &header[2..])?;
    write_trajectory_clouds(&args, &model, &seq, &traj, &opts, factor)?;
    if let Some(plot) = &args.plot {
        let est: Vec<[f64; 3]>;
        let gt_pts: Vec<[f64; 3]>;
        let pos = |m: &vo_geometry::Se3| m.translation.into();
        match eval_model::gt_poses(&seq) {
            Some(gt) => {
                let assoc = Associated::from_poses(gt.clone(), traj.clone())?;
                let a = ate(&assoc, Alignment::Sim3)?;
                est = a.sim3.apply_poses(&traj).iter().map(pos).collect();
                gt_pts = gt.iter().map(pos).collect();
                let title = format!(
                    "sequence {}: ATE {:.4} m (sim3-aligned, scale {:.3})",
                    args.seq, a.stats.rmse, a.sim3.scale
                );
                let chart = topdown_view(
                    title,
                    &[
                        ("ground truth", &gt_pts, colors::GT),
                        ("estimate (sim3-aligned)", &est, colors::MODEL),
                    ],
                );
                write_figure(plot, |f| chart.render(f, PLOT_SIZE))?;
                outln!("ATE (sim3) {:.6} m", a.stats.rmse)?;
            }
            None => {
                est = traj.iter().map(pos).collect();
                let title = format!("sequence {}: estimate (no ground truth)", args.seq);
                let chart = topdown_view(title, &[("estimate", &est, colors::MODEL)]);
                write_figure(plot, |f| chart.render(f, PLOT_SIZE))?;
            }
        }
        outln!("wrote {}", plot.display())?;
    }
    Ok(())
}
