//! `vo import --from sfmlearner-pytorch`: a `DispNetS` + `PoseExpNet` checkpoint pair as a vo run
//! directory (docs/protocols.md §4, issue 20); the work is `vo_eval::import`.

use std::path::PathBuf;

use anyhow::Result;
use clap::ValueEnum;
use vo_eval::import::{import_sfmlearner, ImportOptions};

/// Where the checkpoints come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum From {
    /// ClementPinard/SfmLearner-Pytorch: `dispnet_model_best.pth.tar`, `exp_pose_model_best.pth.tar`.
    SfmlearnerPytorch,
}

/// Arguments of `vo import`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The project the checkpoints come from.
    #[arg(long, value_enum)]
    pub from: From,
    /// The depth checkpoint (`torch.save`d dict with a `state_dict` of DispNetS; zip or legacy
    /// format). Read as data: no pickle code is ever run.
    #[arg(long, value_name = "FILE")]
    pub disp: PathBuf,
    /// The pose checkpoint (PoseExpNet, with or without the explainability decoder).
    #[arg(long, value_name = "FILE")]
    pub pose: PathBuf,
    /// The run directory to create (must not hold a run yet).
    #[arg(long, value_name = "RUN", default_value = "runs/imported")]
    pub out: PathBuf,
    /// Network input height the run uses (checkpoints do not record it; SfMLearner: 128).
    #[arg(long, default_value_t = 128)]
    pub height: usize,
    /// Network input width (SfMLearner: 416).
    #[arg(long, default_value_t = 416)]
    pub width: usize,
    /// Re-estimation steps of the run (1 = SfMLearner's single pose pass; evaluations can
    /// override with their own --steps).
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    /// Print the summary as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `vo import`.
pub fn run(args: Args) -> Result<()> {
    let From::SfmlearnerPytorch = args.from;
    let summary = import_sfmlearner(&ImportOptions {
        disp: args.disp,
        pose: args.pose,
        out: args.out,
        height: args.height,
        width: args.width,
        steps: args.steps,
    })?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&summary)?)?;
        return Ok(());
    }
    let m = &summary.model;
    outln!(
        "imported {} → {}",
        summary.format,
        summary.run_dir.display()
    )?;
    for (what, f) in [("DispNetS", &summary.disp), ("PoseExpNet", &summary.pose)] {
        outln!(
            "  {what}: {} ({:?} format, epoch {}, {} tensors)",
            f.path.display(),
            f.container,
            f.epoch.map_or("-".into(), |e| e.to_string()),
            f.tensors
        )?;
    }
    outln!(
        "  model: DispNet width {} · pose net width {}, {} frames, mask decoder {}, {} re-estimation step(s), input {}x{}",
        m.depth.width_mult,
        m.pose.width_mult,
        m.pose.num_frames,
        if m.pose.mask { "yes" } else { "no" },
        m.steps,
        summary.input_size[0],
        summary.input_size[1]
    )?;
    Ok(())
}
