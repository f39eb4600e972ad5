//! `vo export-weights RUN --to sfmlearner-pytorch --out DIR`: a run's weights as the two
//! `.pth.tar` files SfmLearner-Pytorch's classes load with `strict=True` (issue 20); the work is
//! `vo_eval::import::export_sfmlearner`.

use std::path::PathBuf;

use anyhow::Result;
use clap::ValueEnum;
use vo_eval::import::export_sfmlearner;

/// The format to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum To {
    /// `dispnet_model_best.pth.tar` + `exp_pose_model_best.pth.tar` (torch's zip format).
    SfmlearnerPytorch,
}

/// Arguments of `vo export-weights`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The run directory (or checkpoint folder, or model .safetensors) to export.
    #[arg(value_name = "RUN")]
    pub run: PathBuf,
    /// The format to write.
    #[arg(long, value_enum)]
    pub to: To,
    /// The folder to write the two files into (created if needed).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Print the summary as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `vo export-weights`.
pub fn run(args: Args) -> Result<()> {
    let To::SfmlearnerPytorch = args.to;
    let summary = export_sfmlearner(&args.run, &args.out)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&summary)?)?;
        return Ok(());
    }
    outln!(
        "exported {} → {}",
        summary.weights.display(),
        summary.format
    )?;
    outln!("  DispNetS:   {}", summary.disp.display())?;
    outln!("  PoseExpNet: {}", summary.pose.display())?;
    for note in &summary.notes {
        outln!("  note: {note}")?;
    }
    Ok(())
}
