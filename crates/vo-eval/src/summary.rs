//! The typed records of the results table (`vo report`, docs/protocols.md §7): one summary per
//! training run, pose report and depth report, the demo's learning targets, grouped under a
//! label. `vo report --json` writes them; they read back with the same keys.
//!
//! - `input`: the reports' fields that the table shows, typed (`vo eval-pose` file and model
//!   mode, `vo eval-depth`, of today and before).
//! - `train`: a training run directory (config.json, metrics.csv) and its variant.
//! - `table`: the detailed table of one run, the comparison of several.
//!
//! `collect` reads labelled inputs into one `RunReport` per label, its targets checked.

pub mod input;
pub mod table;
pub mod train;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;

pub use input::{read_report, DepthReportIn, PoseReportIn, ReportIn};
pub use table::{comparison_table, detailed_table, target_lines};
pub use train::{differences_from_paper, differs_from_paper, train_summary, Difference};

/// The demo's pose target: the model's snippet ATE at most this fraction of the baseline's.
pub const TARGET_SNIPPET_RATIO: f64 = 0.5;
/// The demo's depth target: median-scaled abs_rel at most this.
pub const TARGET_ABS_REL: f64 = 0.20;

/// Why the inputs of the results table could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A report or config.json could not be read.
    #[error("cannot read report {}", path.display())]
    ReadReport {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file is not JSON.
    #[error("{}: not valid JSON", path.display())]
    NotJson {
        /// The file.
        path: PathBuf,
        /// Where the syntax breaks.
        source: serde_json::Error,
    },
    /// A field is missing or has the wrong type.
    #[error("{}{}", path.display(), at_field(field))]
    Field {
        /// The file.
        path: PathBuf,
        /// JSON path of the field (`ate.rmse`) or of the object lacking it; empty at the top.
        field: String,
        /// What is wrong with it.
        source: serde_json::Error,
    },
    /// A JSON file that is neither kind of report.
    #[error(
        "{}: neither a pose report (no `snippet_ate`) nor a depth report (no `abs_rel`)",
        path.display()
    )]
    NotAReport {
        /// The file.
        path: PathBuf,
    },
    /// An input that does not exist.
    #[error("{}: no such file or run directory", path.display())]
    NoSuchInput {
        /// The path given.
        path: PathBuf,
    },
    /// Two training run directories under one label.
    #[error("label '{label}' has two training run directories ({})", dir.display())]
    TwoRuns {
        /// The label.
        label: String,
        /// The second directory.
        dir: PathBuf,
    },
    /// Two depth reports under one label.
    #[error("label '{label}' has two depth reports ({})", path.display())]
    TwoDepthReports {
        /// The label.
        label: String,
        /// The second report.
        path: PathBuf,
    },
    /// metrics.csv could not be read.
    #[error("cannot read {}", path.display())]
    ReadMetrics {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// metrics.csv has no header.
    #[error("{}: empty file", path.display())]
    EmptyMetrics {
        /// The file.
        path: PathBuf,
    },
    /// metrics.csv lacks a column the table needs.
    #[error("{}: no `{name}` column", path.display())]
    NoColumn {
        /// The file.
        path: PathBuf,
        /// The column.
        name: &'static str,
    },
    /// A metrics.csv row is shorter than its header.
    #[error("{} line {line}: too few columns", path.display())]
    TooFewColumns {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
    },
    /// A metrics.csv cell is not a number.
    #[error("{} line {line}, column {column}: not a number: {text:?}", path.display())]
    NotANumber {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based column number.
        column: usize,
        /// The cell.
        text: String,
        /// The parse error.
        source: std::num::ParseFloatError,
    },
    /// metrics.csv has a header but no step.
    #[error("{}: no training steps recorded", path.display())]
    NoSteps {
        /// The file.
        path: PathBuf,
    },
}

/// What could not be read: the field `a.b`, or the report as a whole at the top level.
fn at_field(field: &str) -> String {
    if field.is_empty() {
        ": cannot read the report".into()
    } else {
        format!(": cannot read `{field}`")
    }
}

/// One training run directory, summarised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    /// The run directory.
    pub dir: String,
    /// Preset the configuration started from.
    pub preset: String,
    /// Steps in metrics.csv (the last row's step).
    pub steps_done: u64,
    /// Compositional re-estimation steps r.
    pub reest_steps: u64,
    /// Frames per snippet.
    pub frames: u64,
    /// Input height × width.
    pub size: [u64; 2],
    /// Snippets per batch.
    pub batch_size: u64,
    /// Learning rate.
    pub lr: f64,
    /// Seed.
    pub seed: u64,
    /// Mean seconds per training step over metrics.csv.
    pub mean_step_s: f64,
    /// Sum of the step times (s).
    pub train_time_s: f64,
    /// Mean total loss of the first min(10, n) steps.
    pub first_loss: f64,
    /// Mean total loss of the last min(10, n) steps.
    pub final_loss: f64,
    /// Settings that differ from the paper's (`--preset paper`), as `path=value`: the variant
    /// this run is (bookkeeping such as steps, seed or validation left out).
    pub differs_from_paper: Vec<String>,
}

/// One `vo eval-pose` report, summarised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseSummary {
    /// The JSON file.
    pub file: String,
    /// Sequence (model mode) or the GT source (file mode).
    pub sequence: String,
    /// Snippet window length (frames).
    pub snippet_len: u64,
    /// How the snippet windows were formed (native 5-frame model, chained 3-frame poses…).
    pub snippet_source: String,
    /// Number of snippet windows.
    pub windows: u64,
    /// Snippet ATE mean.
    pub snippet_mean: Option<f64>,
    /// Snippet ATE population std.
    pub snippet_std: Option<f64>,
    /// Snippet ATE mean after each re-estimation step 1..=r (empty in file mode).
    pub per_step_mean: Vec<Option<f64>>,
    /// Alignment of the full ATE.
    pub ate_align: String,
    /// Full-trajectory ATE RMSE (m).
    pub ate_rmse: f64,
    /// KITTI drift pre-alignment.
    pub kitti_align: String,
    /// KITTI translation drift (%).
    pub t_err_pct: Option<f64>,
    /// KITTI rotation drift (deg/100 m).
    pub r_err_deg_per_100m: Option<f64>,
    /// Constant-velocity baseline snippet ATE mean (model mode only).
    pub baseline_snippet_mean: Option<f64>,
    /// Constant-velocity baseline snippet ATE std.
    pub baseline_snippet_std: Option<f64>,
    /// Constant-velocity baseline full ATE RMSE (m).
    pub baseline_ate_rmse: Option<f64>,
    /// Model snippet ATE / baseline snippet ATE.
    pub ratio_to_baseline: Option<f64>,
}

/// One `vo eval-depth` report, summarised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthSummary {
    /// The JSON file.
    pub file: String,
    /// Split name.
    pub split: String,
    /// Images scored.
    pub count: u64,
    /// Whether the prediction was median-scaled.
    pub median_scaling: bool,
    /// Mean absolute relative error.
    pub abs_rel: f64,
    /// Mean squared relative error.
    pub sq_rel: f64,
    /// RMSE (m).
    pub rmse: f64,
    /// RMSE of log depth.
    pub rmse_log: f64,
    /// Fraction with ratio < 1.25.
    pub a1: f64,
    /// Fraction with ratio < 1.25².
    pub a2: f64,
    /// Fraction with ratio < 1.25³.
    pub a3: f64,
}

/// Whether one target was met.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetCheck {
    /// What is checked.
    pub what: String,
    /// The measured value.
    pub value: f64,
    /// The bound it must not exceed.
    pub bound: f64,
    /// `value <= bound`.
    pub met: bool,
}

/// Everything reported under one label.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// The label.
    pub label: String,
    /// Training run, if given.
    pub train: Option<TrainSummary>,
    /// Pose reports in the order given.
    pub poses: Vec<PoseSummary>,
    /// Depth report, if given.
    pub depth: Option<DepthSummary>,
    /// The demo's learning targets (issue 7) that these reports allow to check.
    pub targets: Vec<TargetCheck>,
}

impl RunReport {
    /// An empty report under `label`.
    pub fn new(label: &str) -> Self {
        Self {
            label: label.to_string(),
            train: None,
            poses: Vec::new(),
            depth: None,
            targets: Vec::new(),
        }
    }

    /// The learning targets of issue 7 that the run's reports allow to check.
    pub fn check_targets(&self) -> Vec<TargetCheck> {
        let mut out = Vec::new();
        for p in &self.poses {
            if let Some(r) = p.ratio_to_baseline {
                out.push(TargetCheck {
                    what: format!(
                        "seq {}: snippet ATE / constant-velocity baseline",
                        p.sequence
                    ),
                    value: r,
                    bound: TARGET_SNIPPET_RATIO,
                    met: r <= TARGET_SNIPPET_RATIO,
                });
            }
        }
        if let Some(d) = &self.depth {
            if d.median_scaling {
                out.push(TargetCheck {
                    what: format!("depth ({} split): median-scaled abs_rel", d.split),
                    value: d.abs_rel,
                    bound: TARGET_ABS_REL,
                    met: d.abs_rel <= TARGET_ABS_REL,
                });
            }
        }
        out
    }

    /// Adds the report or run directory at `path`.
    fn add(&mut self, path: &Path, paper: &Value) -> Result<(), ReportError> {
        if path.is_dir() {
            if self.train.is_some() {
                return Err(ReportError::TwoRuns {
                    label: self.label.clone(),
                    dir: path.to_path_buf(),
                });
            }
            self.train = Some(train_summary(path, paper)?);
            return Ok(());
        }
        if !path.exists() {
            return Err(ReportError::NoSuchInput {
                path: path.to_path_buf(),
            });
        }
        match read_report(path)? {
            ReportIn::Pose(r) => self.poses.push(PoseSummary::from_report(&r, path)),
            ReportIn::Depth(r) => {
                if self.depth.is_some() {
                    return Err(ReportError::TwoDepthReports {
                        label: self.label.clone(),
                        path: path.to_path_buf(),
                    });
                }
                self.depth = Some(DepthSummary::from_report(&r, path));
            }
        }
        Ok(())
    }
}

/// Reads every `(label, path)` input (a pose report, a depth report or a training run
/// directory) and groups them by label in first-appearance order, each run's targets checked;
/// `paper` is the `paper` preset's configuration as JSON.
pub fn collect(inputs: &[(String, PathBuf)], paper: &Value) -> Result<Vec<RunReport>, ReportError> {
    let mut order: Vec<String> = Vec::new();
    let mut runs: BTreeMap<String, RunReport> = BTreeMap::new();
    for (label, path) in inputs {
        let run = runs.entry(label.clone()).or_insert_with(|| {
            order.push(label.clone());
            RunReport::new(label)
        });
        run.add(path, paper)?;
    }
    let mut out: Vec<RunReport> = order
        .iter()
        .map(|l| runs.remove(l).expect("every label was inserted"))
        .collect();
    for run in &mut out {
        run.targets = run.check_targets();
    }
    Ok(out)
}

#[cfg(test)]
mod tests;
