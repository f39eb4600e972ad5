//! `vo synth`: renders the procedural driving world in KITTI odometry and raw layouts
//! (see `vo_data::synth` for the layout).

use anyhow::Context;
use std::path::PathBuf;
use vo_data::synth::{generate, Preset};

/// Arguments of `vo synth`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (created; files already there with the same names are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of every random choice: the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// World size: `demo` (11 sequences, 4160 frames at 416×128) or `tiny` (for tests).
    #[arg(long, default_value = "demo", value_parser = parse_preset)]
    pub preset: Preset,
    /// Do not draw the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

fn parse_preset(s: &str) -> Result<Preset, String> {
    s.parse::<Preset>().map_err(|e| e.to_string())
}

/// Runs `vo synth`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = args.preset.config(args.seed);
    let start = std::time::Instant::now();
    let summary = generate(&args.out, &config, !args.quiet).with_context(|| {
        format!(
            "generating the '{}' synthetic world in {}",
            args.preset.name(),
            args.out.display()
        )
    })?;
    let secs = start.elapsed().as_secs_f64();
    outln!(
        "wrote the '{}' world (seed {}) to {}: {} sequences, {} frames at {}x{}, {} test frames, in {:.1} s",
        summary.preset,
        summary.seed,
        args.out.display(),
        summary.sequences.len(),
        summary.total_frames,
        summary.image_width,
        summary.image_height,
        summary.test_frames,
        secs
    )?;
    outln!(
        "  odometry: {}  raw: {}  split: {}",
        args.out.join("odometry").display(),
        args.out.join("raw").display(),
        args.out.join(&summary.test_split).display()
    )?;
    Ok(())
}
