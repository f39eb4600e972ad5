//! What the report page reads from a run directory: every numeric column of `metrics.csv`, the
//! validation rows, the training image strips (`images/val_step{STEP:07}.png`, written by
//! `vo train`) and the trajectories `vo eval-pose --plot RUN/eval/NAME` saved.

use std::path::{Path, PathBuf};

use crate::summary::ReportError;

/// metrics.csv as columns of numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricsTable {
    /// Column names, in file order.
    pub columns: Vec<String>,
    /// One row per step, one value per column.
    pub rows: Vec<Vec<f64>>,
}

impl MetricsTable {
    /// The values of column `name` (None when the file has no such column).
    pub fn column(&self, name: &str) -> Option<Vec<f64>> {
        let c = self.columns.iter().position(|h| h == name)?;
        Some(self.rows.iter().map(|r| r[c]).collect())
    }

    /// `(step, value)` of column `name` (empty when either column is missing).
    pub fn against_step(&self, name: &str) -> Vec<(f64, f64)> {
        match (self.column("step"), self.column(name)) {
            (Some(s), Some(v)) => s.into_iter().zip(v).collect(),
            _ => Vec::new(),
        }
    }
}

/// Reads every column of `path` (a metrics.csv) as numbers; errors name the file, line and
/// column.
pub fn read_metrics_table(path: &Path) -> Result<MetricsTable, ReportError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::ReadMetrics {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = text.lines().enumerate();
    let columns: Vec<String> = match lines.next() {
        Some((_, h)) if !h.trim().is_empty() => h.split(',').map(|c| c.trim().into()).collect(),
        _ => {
            return Err(ReportError::EmptyMetrics {
                path: path.to_path_buf(),
            })
        }
    };
    if !columns.iter().any(|c| c == "step") {
        return Err(ReportError::NoColumn {
            path: path.to_path_buf(),
            name: "step",
        });
    }
    let mut rows = Vec::new();
    for (i, line) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() < columns.len() {
            return Err(ReportError::TooFewColumns {
                path: path.to_path_buf(),
                line: i + 1,
            });
        }
        let row = cells[..columns.len()]
            .iter()
            .enumerate()
            .map(|(c, s)| {
                s.trim()
                    .parse::<f64>()
                    .map_err(|source| ReportError::NotANumber {
                        path: path.to_path_buf(),
                        line: i + 1,
                        column: c + 1,
                        text: s.to_string(),
                        source,
                    })
            })
            .collect::<Result<Vec<f64>, _>>()?;
        rows.push(row);
    }
    if rows.is_empty() {
        return Err(ReportError::NoSteps {
            path: path.to_path_buf(),
        });
    }
    Ok(MetricsTable { columns, rows })
}

/// Where `vo train` writes the validation image strips.
pub const IMAGES_DIR: &str = "images";

/// The strip file name of a validation step (the H19b contract: `val_step{STEP:07}.png`).
pub fn strip_name(step: u64) -> String {
    format!("val_step{step:07}.png")
}

/// The step of a strip file name, if it is one.
pub fn strip_step(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("val_step")?.strip_suffix(".png")?;
    if digits.len() == 7 && digits.bytes().all(|b| b.is_ascii_digit()) {
        digits.parse().ok()
    } else {
        None
    }
}

/// The run's image strips `(step, path)`, in step order (none when the folder is absent).
pub fn image_strips(run: &Path) -> Vec<(u64, PathBuf)> {
    let mut v: Vec<(u64, PathBuf)> = std::fs::read_dir(run.join(IMAGES_DIR))
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    Some((strip_step(&name)?, e.path()))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Where `vo eval-pose --plot` folders inside a run are looked for.
pub const EVAL_DIR: &str = "eval";

/// The folders under `RUN/eval/` holding saved trajectories (`gt.txt` and `model.txt`), by
/// name.
pub fn eval_dirs(run: &Path) -> Vec<(String, PathBuf)> {
    use crate::plot::pose_set::{GT_FILE, MODEL_FILE};
    let mut v: Vec<(String, PathBuf)> = std::fs::read_dir(run.join(EVAL_DIR))
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.join(GT_FILE).is_file() && p.join(MODEL_FILE).is_file())
                .map(|p| {
                    (
                        p.file_name().unwrap_or_default().to_string_lossy().into(),
                        p,
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// The JSON reports under `RUN/eval/` (`vo eval-pose --json RUN/eval/pose_09.json`…).
pub fn eval_reports(run: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(run.join(EVAL_DIR))
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "json"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}
