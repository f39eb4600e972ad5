//! `vo report`: one results table from the JSON that `vo eval-pose --json` and
//! `vo eval-depth --json` write and from training run directories (used by `make demo` and
//! `make ablation`, so the scripts need neither jq nor python). One label prints a detailed
//! table with the learning targets of the demo; several labels print one row per label.
//! Reading, the targets and the tables live in `vo_eval::summary`; this parses and prints.

use std::path::{Path, PathBuf};

use anyhow::Result;
use vo_eval::summary::{comparison_table, detailed_table, target_lines, RunReport};

/// Arguments of `vo report`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Each input is PATH or LABEL=PATH, where PATH is a pose report (`vo eval-pose --json`), a depth \
report (`vo eval-depth --json`) or a training run directory (config.json, metrics.csv). Inputs \
with the same label form one run.

Examples:
  vo report runs/demo/train runs/demo/pose_09.json runs/demo/pose_10.json runs/demo/depth.json
  vo report r1=abl/r1/pose_09.json r2=abl/r2/pose_09.json")]
pub struct Args {
    /// Reports and run directories to summarise: PATH or LABEL=PATH.
    #[arg(required = true, value_name = "[LABEL=]PATH")]
    pub inputs: Vec<String>,
    /// Heading printed above the table.
    #[arg(long)]
    pub title: Option<String>,
    /// Also write the summary as JSON to this file.
    #[arg(long, value_name = "OUT")]
    pub json: Option<PathBuf>,
}

/// Splits `LABEL=PATH`; a bare path (or one whose `=` belongs to an existing path) gets `run`.
fn split_input(s: &str) -> (String, PathBuf) {
    if !Path::new(s).exists() {
        if let Some((label, path)) = s.split_once('=') {
            if !label.is_empty() && !label.contains('/') {
                return (label.to_string(), PathBuf::from(path));
            }
        }
    }
    ("run".to_string(), PathBuf::from(s))
}

/// The `paper` preset's configuration as JSON, against which a run's variant is named.
fn paper_config() -> Result<serde_json::Value> {
    Ok(serde_json::to_value(vo_train::TrainConfig::preset(
        "paper",
    )?)?)
}

/// Reads every input (`[LABEL=]PATH`) and groups the summaries by label (in first-appearance
/// order).
pub fn collect(inputs: &[String]) -> Result<Vec<RunReport>> {
    let labelled: Vec<(String, PathBuf)> = inputs.iter().map(|s| split_input(s)).collect();
    Ok(vo_eval::summary::collect(&labelled, &paper_config()?)?)
}

/// Runs `vo report`.
pub fn run(args: Args) -> Result<()> {
    let read: Vec<PathBuf> = args.inputs.iter().map(|s| split_input(s).1).collect();
    let inputs: Vec<(&str, Option<&Path>)> = read
        .iter()
        .map(|p| ("report being read", Some(p.as_path())))
        .collect();
    vo_geometry::io::refuse_overwriting_inputs(&[("--json", args.json.as_deref())], &inputs)?;
    let runs = collect(&args.inputs)?;
    if let Some(t) = &args.title {
        outln!("{t}")?;
        outln!("{}", "=".repeat(t.chars().count()))?;
    }
    if runs.len() == 1 {
        out!("{}", detailed_table(&runs[0]))?;
    } else {
        out!("{}", comparison_table(&runs))?;
        out!("{}", target_lines(&runs))?;
    }
    if let Some(out) = &args.json {
        let text = serde_json::to_string_pretty(&runs)?;
        vo_geometry::io::write_atomic(out, (text + "\n").as_bytes())?;
        outln!("wrote {}", out.display())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
