//! The run directory: `config.json`, `metrics.csv`, `validation.csv` and the checkpoint folder.
//!
//! Metric rows are appended and flushed one per step, so a killed run keeps its log; on resume the
//! rows past the checkpoint's step are dropped (they belong to steps that will be redone).

use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use crate::checkpoint::write_atomic;
use crate::losses::LossValues;

/// The run configuration file (its name is vo-eval's, which reads it).
pub use vo_eval::CONFIG_FILE;
/// Per-step training metrics.
pub const METRICS_FILE: &str = "metrics.csv";
/// Periodic validation results.
pub const VALIDATION_FILE: &str = "validation.csv";

/// Header of `metrics.csv`.
pub const METRICS_HEADER: &str =
    "step,total,photometric,ssim,smoothness,mask,lr,step_time_s,data_wait_s,skipped";
/// Header of `validation.csv`.
pub const VALIDATION_HEADER: &str =
    "step,sequence,windows,frames,method,ate_mean,ate_std,photometric";

/// The lock file that makes one process the run directory's only writer; it holds the PID of
/// the process that holds the lock.
pub const LOCK_FILE: &str = ".lock";

/// Errors of run-directory files.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// A file-system operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A log file exists but is not one of ours.
    #[error("{path}, line {line}: {msg}")]
    Malformed {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A new run was asked for in a folder whose run already has a checkpoint.
    #[error(
        "{root} already holds a run with a checkpoint: continue it with `vo train --resume {root}`, \
         or choose another --out"
    )]
    HoldsRun {
        /// The run directory.
        root: PathBuf,
    },
    /// Another process holds the run directory's lock.
    #[error(
        "{root} is in use by another process ({holder}): one `vo train` at a time may write a run \
         directory; wait for it to finish, or stop it first"
    )]
    Locked {
        /// The run directory.
        root: PathBuf,
        /// "PID n" of the holder, as its lock file says.
        holder: String,
    },
    /// `--resume` found a checkpoint but no `metrics.csv`.
    #[error(
        "{path} is missing: the run's log of steps 1 to {step} is gone (restore it, or start a \
         new run); refusing to restart the log at step {}", step + 1
    )]
    MissingLog {
        /// The missing log.
        path: PathBuf,
        /// The checkpoint's step.
        step: u64,
    },
    /// Writing a checkpoint-style file failed.
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
}

/// Result alias for the run directory.
pub type Result<T> = std::result::Result<T, RunDirError>;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunDirError + '_ {
    move |source| RunDirError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricsRow {
    /// The step number (1-based: the row after the first update is step 1).
    pub step: u64,
    /// The loss terms of this step's batch.
    pub loss: LossValues,
    /// Learning rate used.
    pub lr: f64,
    /// Wall time of forward + backward + update, seconds.
    pub step_time_s: f64,
    /// Time spent waiting for the batch, seconds.
    pub data_wait_s: f64,
    /// True when the NaN/Inf guard skipped the update.
    pub skipped: bool,
}

impl MetricsRow {
    /// The CSV line (no newline); floats print in Rust's shortest exact form, so they round-trip.
    pub fn to_csv(&self) -> String {
        let l = &self.loss;
        format!(
            "{},{},{},{},{},{},{},{:.6},{:.6},{}",
            self.step,
            l.total,
            l.photometric,
            l.ssim,
            l.smoothness,
            l.mask,
            self.lr,
            self.step_time_s,
            self.data_wait_s,
            u8::from(self.skipped)
        )
    }

    /// Parses a line written by [`MetricsRow::to_csv`].
    pub fn from_csv(line: &str) -> std::result::Result<Self, String> {
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != 10 {
            return Err(format!("expected 10 fields, found {}", f.len()));
        }
        let num = |i: usize| -> std::result::Result<f64, String> {
            f[i].parse::<f64>()
                .map_err(|_| format!("field {} ({:?}) is not a number", i + 1, f[i]))
        };
        Ok(MetricsRow {
            step: f[0]
                .parse()
                .map_err(|_| format!("field 1 ({:?}) is not a step number", f[0]))?,
            loss: LossValues {
                total: num(1)?,
                photometric: num(2)?,
                ssim: num(3)?,
                smoothness: num(4)?,
                mask: num(5)?,
            },
            lr: num(6)?,
            step_time_s: num(7)?,
            data_wait_s: num(8)?,
            skipped: match f[9] {
                "0" => false,
                "1" => true,
                other => return Err(format!("field 10 ({other:?}) is not 0 or 1")),
            },
        })
    }
}

/// Reads every row of a `metrics.csv`.
pub fn read_metrics(path: &Path) -> Result<Vec<MetricsRow>> {
    let f = File::open(path).map_err(io_err(path))?;
    let lines = BufReader::new(f)
        .lines()
        .collect::<std::io::Result<Vec<String>>>()
        .map_err(io_err(path))?;
    parse_metrics(path, lines.iter().map(String::as_str))
}

/// `text` without a last line that has no newline: a row torn by a stopped run (it belongs to
/// a step past the checkpoint, so it is dropped anyway); also says whether there was one.
fn without_torn_row(text: &str) -> (&str, bool) {
    if text.is_empty() || text.ends_with('\n') {
        return (text, false);
    }
    match text.rfind('\n') {
        Some(i) => (&text[..=i], true),
        None => ("", true),
    }
}

/// Parses the lines of a `metrics.csv` (`path` names it in errors).
fn parse_metrics<'a>(path: &Path, lines: impl Iterator<Item = &'a str>) -> Result<Vec<MetricsRow>> {
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        if i == 0 {
            if line.trim() != METRICS_HEADER {
                return Err(RunDirError::Malformed {
                    path: path.to_path_buf(),
                    line: 1,
                    msg: format!("header {line:?}, expected {METRICS_HEADER:?}"),
                });
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let row = MetricsRow::from_csv(line).map_err(|msg| RunDirError::Malformed {
            path: path.to_path_buf(),
            line: i + 1,
            msg,
        })?;
        rows.push(row);
    }
    Ok(rows)
}

/// An exclusive lock on a run directory, held until dropped (or the process ends: the OS
/// releases it then, also after `kill -9`, so a stale lock file never blocks a later run).
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

impl RunLock {
    /// Creates `root` if needed and takes its lock, or says which process holds it.
    pub fn acquire(root: &Path) -> Result<Self> {
        fs::create_dir_all(root).map_err(io_err(root))?;
        let path = root.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io_err(&path))?;
        if !fs4::fs_std::FileExt::try_lock_exclusive(&file).map_err(io_err(&path))? {
            let mut text = String::new();
            let holder = match file.read_to_string(&mut text).ok().map(|_| text.trim()) {
                Some(pid) if !pid.is_empty() => format!("PID {pid}"),
                _ => "PID unknown".to_string(),
            };
            return Err(RunDirError::Locked {
                root: root.to_path_buf(),
                holder,
            });
        }
        file.set_len(0).map_err(io_err(&path))?;
        writeln!(file, "{}", std::process::id()).map_err(io_err(&path))?;
        file.flush().map_err(io_err(&path))?;
        Ok(RunLock { _file: file })
    }
}

/// An open run directory.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    metrics: File,
    warnings: Vec<String>,
}

/// The warning for a torn last row of `path` dropped on resuming at `step`.
fn torn_warning(path: &Path, step: u64) -> String {
    format!(
        "warning: {}: dropped a partial last row (written as the run stopped; the run resumes \
         after step {step})",
        path.display()
    )
}

impl RunDir {
    /// Creates `root` (and parents) for a new run; refuses a folder whose run has a checkpoint.
    /// A run that stopped before its first checkpoint is started afresh (its logs replaced), so
    /// it is never a dead end.
    pub fn create(root: &Path, config_json: &str) -> Result<Self> {
        fs::create_dir_all(root).map_err(io_err(root))?;
        let metrics_path = root.join(METRICS_FILE);
        if crate::checkpoint::has_checkpoint(root) {
            return Err(RunDirError::HoldsRun {
                root: root.to_path_buf(),
            });
        }
        let val_path = root.join(VALIDATION_FILE);
        if val_path.exists() {
            fs::remove_file(&val_path).map_err(io_err(&val_path))?;
        }
        write_atomic(&root.join(CONFIG_FILE), config_json.as_bytes())?;
        let mut metrics = File::create(&metrics_path).map_err(io_err(&metrics_path))?;
        writeln!(metrics, "{METRICS_HEADER}").map_err(io_err(&metrics_path))?;
        metrics.flush().map_err(io_err(&metrics_path))?;
        Ok(RunDir {
            root: root.to_path_buf(),
            metrics,
            warnings: Vec::new(),
        })
    }

    /// Reopens an existing run to continue after `step`: rows with a larger step are dropped,
    /// and so is a torn last row (with a warning, see [`RunDir::warnings`]). A missing
    /// `metrics.csv` is an error: a log restarted at `step` would silently lose its rows.
    pub fn reopen(root: &Path, step: u64) -> Result<Self> {
        let metrics_path = root.join(METRICS_FILE);
        if !metrics_path.exists() {
            return Err(RunDirError::MissingLog {
                path: metrics_path,
                step,
            });
        }
        let mut warnings = Vec::new();
        let text = fs::read_to_string(&metrics_path).map_err(io_err(&metrics_path))?;
        let (whole, torn) = without_torn_row(&text);
        if torn {
            warnings.push(torn_warning(&metrics_path, step));
        }
        let rows = parse_metrics(&metrics_path, whole.lines())?;
        let mut text = String::from(METRICS_HEADER);
        text.push('\n');
        for r in rows.iter().filter(|r| r.step <= step) {
            text.push_str(&r.to_csv());
            text.push('\n');
        }
        write_atomic(&metrics_path, text.as_bytes())?;
        let val_path = root.join(VALIDATION_FILE);
        if val_path.exists() {
            let content = fs::read_to_string(&val_path).map_err(io_err(&val_path))?;
            let (whole, torn) = without_torn_row(&content);
            if torn {
                warnings.push(torn_warning(&val_path, step));
            }
            let mut kept = String::new();
            for (i, line) in whole.lines().enumerate() {
                let keep = i == 0
                    || line
                        .split(',')
                        .next()
                        .and_then(|s| s.parse::<u64>().ok())
                        .is_some_and(|s| s <= step);
                if keep {
                    kept.push_str(line);
                    kept.push('\n');
                }
            }
            write_atomic(&val_path, kept.as_bytes())?;
        }
        let metrics = OpenOptions::new()
            .append(true)
            .open(&metrics_path)
            .map_err(io_err(&metrics_path))?;
        Ok(RunDir {
            root: root.to_path_buf(),
            metrics,
            warnings,
        })
    }

    /// What reopening the run repaired (torn rows dropped), one line each, for the user.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// The run directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Appends one metrics row and flushes it.
    pub fn log_metrics(&mut self, row: &MetricsRow) -> Result<()> {
        let path = self.root.join(METRICS_FILE);
        writeln!(self.metrics, "{}", row.to_csv()).map_err(io_err(&path))?;
        self.metrics.flush().map_err(io_err(&path))
    }

    /// Appends one line (fields already formatted) to `validation.csv`, creating it with its header.
    pub fn log_validation(&mut self, line: &str) -> Result<()> {
        let path = self.root.join(VALIDATION_FILE);
        let new = !path.exists();
        let mut f = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io_err(&path))?;
        if new {
            writeln!(f, "{VALIDATION_HEADER}").map_err(io_err(&path))?;
        }
        writeln!(f, "{line}").map_err(io_err(&path))?;
        f.flush().map_err(io_err(&path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(step: u64, total: f64) -> MetricsRow {
        MetricsRow {
            step,
            loss: LossValues {
                total,
                photometric: total / 3.0,
                ssim: 0.1 + total,
                smoothness: 1e-9,
                mask: 0.0,
            },
            lr: 2e-4,
            step_time_s: 0.25,
            data_wait_s: 0.001,
            skipped: step == 2,
        }
    }

    #[test]
    fn rows_round_trip_exactly() {
        let r = row(7, 0.123_456_789_012_345_68);
        let back = MetricsRow::from_csv(&r.to_csv()).unwrap();
        assert_eq!(back.loss, r.loss);
        assert_eq!(back.step, 7);
    }

    #[test]
    fn reopen_drops_rows_past_the_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::create(dir.path(), "{}").unwrap();
        for s in 1..=5 {
            run.log_metrics(&row(s, s as f64)).unwrap();
        }
        run.log_validation("2,09,10,5,chained,0.1,0.01").unwrap();
        run.log_validation("4,09,10,5,chained,0.1,0.01").unwrap();
        drop(run);
        let mut run = RunDir::reopen(dir.path(), 3).unwrap();
        run.log_metrics(&row(4, 40.0)).unwrap();
        let rows = read_metrics(&dir.path().join(METRICS_FILE)).unwrap();
        let steps: Vec<u64> = rows.iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![1, 2, 3, 4]);
        assert_eq!(rows[3].loss.total, 40.0);
        let val = fs::read_to_string(dir.path().join(VALIDATION_FILE)).unwrap();
        assert_eq!(val.lines().count(), 2, "{val}");
    }

    #[test]
    fn reopen_drops_torn_rows_with_a_warning() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::create(dir.path(), "{}").unwrap();
        for s in 1..=3 {
            run.log_metrics(&row(s, s as f64)).unwrap();
        }
        run.log_validation("2,09,10,5,chained,0.1,0.01").unwrap();
        drop(run);
        let mpath = dir.path().join(METRICS_FILE);
        let mut f = OpenOptions::new().append(true).open(&mpath).unwrap();
        write!(f, "4,0.12,0.0").unwrap();
        let vpath = dir.path().join(VALIDATION_FILE);
        let mut f = OpenOptions::new().append(true).open(&vpath).unwrap();
        write!(f, "4,09,1").unwrap();
        let mut run = RunDir::reopen(dir.path(), 3).unwrap();
        let w = run.warnings().join("\n");
        assert_eq!(run.warnings().len(), 2, "{w}");
        assert!(
            w.contains("metrics.csv: dropped a partial last row")
                && w.contains("validation.csv: dropped a partial last row")
                && w.contains("resumes after step 3"),
            "{w}"
        );
        run.log_metrics(&row(4, 40.0)).unwrap();
        let rows = read_metrics(&mpath).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.step).collect::<Vec<_>>(),
            [1, 2, 3, 4]
        );
        let val = fs::read_to_string(&vpath).unwrap();
        assert_eq!(
            val,
            format!("{VALIDATION_HEADER}\n2,09,10,5,chained,0.1,0.01\n")
        );
        // A malformed row that is not torn (it ends in a newline) stays an error.
        fs::write(&mpath, format!("{METRICS_HEADER}\n1,2,3\n")).unwrap();
        let err = RunDir::reopen(dir.path(), 3).unwrap_err().to_string();
        assert!(err.contains("line 2: expected 10 fields"), "{err}");
    }

    #[test]
    fn reopen_refuses_a_missing_metrics_log() {
        let dir = tempfile::tempdir().unwrap();
        let err = RunDir::reopen(dir.path(), 7).unwrap_err();
        assert!(
            matches!(err, RunDirError::MissingLog { step: 7, .. }),
            "{err}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains("metrics.csv is missing: the run's log of steps 1 to 7 is gone")
                && msg.contains("refusing to restart the log at step 8"),
            "{msg}"
        );
    }

    #[test]
    fn a_locked_run_directory_names_its_holder() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let held = RunLock::acquire(&root).unwrap();
        let err = RunLock::acquire(&root).unwrap_err();
        assert!(matches!(err, RunDirError::Locked { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains(&format!(
                "is in use by another process (PID {})",
                std::process::id()
            )) && msg.contains("one `vo train` at a time"),
            "{msg}"
        );
        drop(held);
        let _again = RunLock::acquire(&root).unwrap();
    }

    #[test]
    fn create_refuses_an_existing_run() {
        let dir = tempfile::tempdir().unwrap();
        RunDir::create(dir.path(), "{}").unwrap();
        fs::create_dir(dir.path().join(crate::checkpoint::CHECKPOINT_DIR)).unwrap();
        let err = RunDir::create(dir.path(), "{}").unwrap_err().to_string();
        assert!(err.contains("already holds a run"), "{err}");
        assert!(
            err.contains(&format!("vo train --resume {}", dir.path().display())),
            "{err}"
        );
    }

    #[test]
    fn create_restarts_a_run_that_never_checkpointed() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::create(dir.path(), "{}").unwrap();
        run.log_metrics(&row(1, 1.0)).unwrap();
        run.log_validation("1,09,10,5,chained,0.1,0.01").unwrap();
        drop(run);
        let mut run = RunDir::create(dir.path(), "{\"steps\": 2}").unwrap();
        run.log_metrics(&row(1, 7.0)).unwrap();
        let rows = read_metrics(&dir.path().join(METRICS_FILE)).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(rows[0].loss.total, 7.0);
        assert!(!dir.path().join(VALIDATION_FILE).exists());
        let cfg = fs::read_to_string(dir.path().join(CONFIG_FILE)).unwrap();
        assert_eq!(cfg, "{\"steps\": 2}");
    }

    #[test]
    fn malformed_metrics_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(METRICS_FILE);
        fs::write(&p, format!("{METRICS_HEADER}\n1,2,3\n")).unwrap();
        let err = read_metrics(&p).unwrap_err().to_string();
        assert!(
            err.contains("metrics.csv, line 2: expected 10 fields"),
            "{err}"
        );
        fs::write(&p, "step,loss\n").unwrap();
        let err = read_metrics(&p).unwrap_err().to_string();
        assert!(err.contains("line 1: header"), "{err}");
        let err = read_metrics(&dir.path().join("nope.csv"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope.csv"), "{err}");
    }
}
