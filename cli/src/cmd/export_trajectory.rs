//! `vo export-trajectory`: a trained model's chained full trajectory (docs/protocols.md §7,
//! `G_{k+1} = G_k·inv(T_{k→k+1})`) in KITTI or TUM format (§8), and a top-down plot.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::ValueEnum;
use vo_eval::plot::{colors, topdown_view, write_figure};
use vo_metrics::{ate, write_kitti, write_tum, Alignment, Associated};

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
    /// Also plot the top-down (x–z) path, with the ground truth and the sim3-aligned ATE when
    /// the sequence has poses (.png or .svg).
    #[arg(long, value_name = "FILE.png|.svg")]
    pub plot: Option<PathBuf>,
}

/// Runs `vo export-trajectory`.
pub fn run(args: Args) -> Result<()> {
    if let Some(p) = &args.plot {
        let ext = p
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("png") | Some("svg")) {
            anyhow::bail!("{}: --plot file must end in .png or .svg", p.display());
        }
    }
    let model = eval_model::load(&args.model)?;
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
        &[("--out", Some(&out)), ("--plot", args.plot.as_deref())],
        &[
            ("checkpoint weights", Some(&model.weights)),
            ("ground truth", Some(seq.poses_path())),
        ],
    )?;
    let poses = eval_model::predict(&model, &seq, &opts)?;
    let traj = poses.trajectory(poses.steps)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    match args.format {
        Format::Kitti => write_kitti(&out, &traj)?,
        Format::Tum => write_tum(&out, seq.times(), &traj)?,
    }
    println!(
        "wrote {} ({} poses, {} format, r = {} steps)",
        out.display(),
        traj.len(),
        match args.format {
            Format::Kitti => "KITTI",
            Format::Tum => "TUM",
        },
        poses.steps
    );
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
                println!("ATE (sim3) {:.6} m", a.stats.rmse);
            }
            None => {
                est = traj.iter().map(pos).collect();
                let title = format!("sequence {}: estimate (no ground truth)", args.seq);
                let chart = topdown_view(title, &[("estimate", &est, colors::MODEL)]);
                write_figure(plot, |f| chart.render(f, PLOT_SIZE))?;
            }
        }
        println!("wrote {}", plot.display());
    }
    Ok(())
}
