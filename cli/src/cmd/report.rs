//! `vo report`: one results table from the JSON that `vo eval-pose --json` and
//! `vo eval-depth --json` write and from training run directories (used by `make demo` and
//! `make ablation`, so the scripts need neither jq nor python). One label prints a detailed
//! table with the learning targets of the demo; several labels print one row per label.
//! Reading, the targets and the tables live in `vo_eval::summary`; this parses and prints.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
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
    /// Also write one self-contained HTML page about the (single) training run: configuration
    /// and its differences from the paper, loss and lr curves, validation ATE, image strips,
    /// trajectories and drift from RUN/eval/*/ (`vo eval-pose --plot RUN/eval/XX`), results,
    /// timing [default OUT: RUN/report.html]. Put it after the inputs, or use --html=OUT.
    #[arg(long, value_name = "OUT", num_args = 0..=1)]
    pub html: Option<Option<PathBuf>>,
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
    let mut all_inputs: Vec<String> = args.inputs.clone();
    let html = match &args.html {
        Some(out) => Some(html_target(&args.inputs, out.as_deref())?),
        None => None,
    };
    if let Some((run, _)) = &html {
        // The reports saved inside the run (`vo eval-pose --json RUN/eval/…`) join its label.
        let label = args
            .inputs
            .iter()
            .map(|s| split_input(s))
            .find(|(_, p)| p == run)
            .map(|(l, _)| l)
            .unwrap_or_else(|| "run".into());
        let given: Vec<PathBuf> = read.iter().filter_map(|p| p.canonicalize().ok()).collect();
        for p in vo_eval::html::data::eval_reports(run) {
            if !p.canonicalize().is_ok_and(|c| given.contains(&c)) {
                all_inputs.push(format!("{label}={}", p.display()));
            }
        }
    }
    let html_out = html.as_ref().map(|h| h.1.as_path());
    // The page reads the run's own files too: none of them may be its output.
    let run_files: Vec<PathBuf> = html
        .iter()
        .flat_map(|(run, _)| ["config.json", "metrics.csv", "validation.csv"].map(|f| run.join(f)))
        .collect();
    let mut inputs = inputs;
    inputs.extend(
        run_files
            .iter()
            .map(|p| ("run file being read", Some(p.as_path()))),
    );
    vo_geometry::io::refuse_overwriting_inputs(
        &[("--json", args.json.as_deref()), ("--html", html_out)],
        &inputs,
    )?;
    let runs = collect(&all_inputs)?;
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
    if let Some((run, out)) = &html {
        let report = runs
            .iter()
            .find(|r| r.train.is_some())
            .context("--html needs a training run directory among the inputs")?;
        let title = args
            .title
            .clone()
            .unwrap_or_else(|| format!("vo run report: {}", run.display()));
        let page = vo_eval::html::build_page(&vo_eval::html::PageInput {
            title,
            run_dir: run,
            paper: &paper_config()?,
            report,
        })?;
        vo_geometry::io::write_atomic(out, page.as_bytes())?;
        outln!(
            "wrote {} (self-contained HTML report of {})",
            out.display(),
            run.display()
        )?;
    }
    Ok(())
}

/// The run directory the page is about (the one input that is a directory) and the page's path.
fn html_target(inputs: &[String], out: Option<&Path>) -> Result<(PathBuf, PathBuf)> {
    let dirs: Vec<PathBuf> = inputs
        .iter()
        .map(|s| split_input(s).1)
        .filter(|p| p.is_dir())
        .collect();
    let run = match dirs.as_slice() {
        [one] => one.clone(),
        [] => bail!(
            "--html needs a training run directory among the inputs (config.json, metrics.csv)"
        ),
        _ => bail!(
            "--html describes one training run: {} run directories given",
            dirs.len()
        ),
    };
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| run.join("report.html"));
    Ok((run, out))
}

#[cfg(test)]
mod tests;
