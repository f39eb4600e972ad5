//! A training run directory summarised from its `config.json` and `metrics.csv` (docs/protocols.md
//! §7's results table), and the settings in which it differs from the paper's.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;
use serde_json::Value;

use super::input::{read_json, typed};
use super::{ReportError, TrainSummary};

/// The fields of a run's `config.json` that the table shows.
#[derive(Debug, Clone, Deserialize)]
struct ConfigIn {
    #[serde(default)]
    preset: Option<String>,
    seed: u64,
    model: ModelIn,
    loader: LoaderIn,
    optimizer: OptimizerIn,
}

#[derive(Debug, Clone, Deserialize)]
struct ModelIn {
    steps: u64,
}

#[derive(Debug, Clone, Deserialize)]
struct LoaderIn {
    num_frames: u64,
    height: u64,
    width: u64,
    batch_size: u64,
}

#[derive(Debug, Clone, Deserialize)]
struct OptimizerIn {
    lr: f64,
}

/// One row of metrics.csv: step, total loss, step time (s).
type MetricsRow = (u64, f64, f64);

/// The step, total loss and step time of every row of metrics.csv.
fn read_metrics(path: &Path) -> Result<Vec<MetricsRow>, ReportError> {
    let metrics = std::fs::read_to_string(path).map_err(|source| ReportError::ReadMetrics {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = metrics.lines().enumerate();
    let header: Vec<&str> = lines
        .next()
        .map(|(_, h)| h.split(',').collect())
        .ok_or_else(|| ReportError::EmptyMetrics {
            path: path.to_path_buf(),
        })?;
    let col = |name: &'static str| {
        header
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| ReportError::NoColumn {
                path: path.to_path_buf(),
                name,
            })
    };
    let (c_step, c_total, c_time) = (col("step")?, col("total")?, col("step_time_s")?);
    let mut rows = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let field = |c: usize| -> Result<f64, ReportError> {
            let s = f.get(c).ok_or_else(|| ReportError::TooFewColumns {
                path: path.to_path_buf(),
                line: i + 1,
            })?;
            s.trim()
                .parse::<f64>()
                .map_err(|source| ReportError::NotANumber {
                    path: path.to_path_buf(),
                    line: i + 1,
                    column: c + 1,
                    text: s.to_string(),
                    source,
                })
        };
        rows.push((field(c_step)? as u64, field(c_total)?, field(c_time)?));
    }
    if rows.is_empty() {
        return Err(ReportError::NoSteps {
            path: path.to_path_buf(),
        });
    }
    Ok(rows)
}

/// Mean of the first ten finite values (NaN when there is none).
fn mean_finite(it: &mut dyn Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = it.filter(|x| x.is_finite()).take(10).collect();
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Summarises the training run directory `dir`; `paper` is the `paper` preset's configuration
/// as JSON, against which the run's variant is named.
pub fn train_summary(dir: &Path, paper: &Value) -> Result<TrainSummary, ReportError> {
    let cfg_path = dir.join(crate::CONFIG_FILE);
    let cfg_json = read_json(&cfg_path)?;
    let cfg: ConfigIn = typed(&cfg_json, &cfg_path)?;
    let rows = read_metrics(&dir.join("metrics.csv"))?;
    let train_time_s: f64 = rows.iter().map(|r| r.2).sum();
    Ok(TrainSummary {
        dir: dir.display().to_string(),
        preset: cfg.preset.unwrap_or_default(),
        steps_done: rows.last().map(|r| r.0).unwrap_or(0),
        reest_steps: cfg.model.steps,
        frames: cfg.loader.num_frames,
        size: [cfg.loader.height, cfg.loader.width],
        batch_size: cfg.loader.batch_size,
        lr: cfg.optimizer.lr,
        seed: cfg.seed,
        mean_step_s: train_time_s / rows.len() as f64,
        train_time_s,
        first_loss: mean_finite(&mut rows.iter().map(|r| r.1)),
        final_loss: mean_finite(&mut rows.iter().rev().map(|r| r.1)),
        differs_from_paper: differs_from_paper(&cfg_json, paper),
    })
}

/// Keys of a run's config.json that say how it is run, not what is trained.
const BOOKKEEPING: [&str; 12] = [
    "preset",
    "steps",
    "seed",
    "checkpoint_every",
    "checkpoint_every_minutes",
    "validate_every",
    "validation",
    "nan_patience",
    "data_root",
    "train_sequences",
    "loader.prefetch",
    "loader.workers",
];

/// One setting in which a run differs from the paper's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Difference {
    /// Dotted path of the setting (`loss.smooth_weight`).
    pub key: String,
    /// The run's value (compact JSON).
    pub run: String,
    /// The paper preset's value (compact JSON); None for a setting the paper does not have.
    pub paper: Option<String>,
}

/// Every leaf of `cfg` that differs from `paper` (the `paper` preset's configuration; fields
/// missing from an older config.json take the paper's value), bookkeeping left out.
pub fn differences_from_paper(cfg: &Value, paper: &Value) -> Vec<Difference> {
    let mut want = BTreeMap::new();
    flatten("", paper, &mut want);
    let mut got = BTreeMap::new();
    flatten("", cfg, &mut got);
    let skip = |k: &str| {
        BOOKKEEPING
            .iter()
            .any(|b| k == *b || k.starts_with(&format!("{b}.")))
    };
    got.into_iter()
        .filter(|(k, v)| !skip(k) && want.get(k) != Some(v))
        .map(|(k, v)| Difference {
            paper: want.get(&k).cloned(),
            key: k,
            run: v,
        })
        .collect()
}

/// `path=value` for every setting in which `cfg` differs from `paper` (see
/// `differences_from_paper`).
pub fn differs_from_paper(cfg: &Value, paper: &Value) -> Vec<String> {
    differences_from_paper(cfg, paper)
        .into_iter()
        .map(|d| format!("{}={}", d.key, d.run))
        .collect()
}

/// Leaves of a JSON tree as `a.b.c` → compact JSON text.
fn flatten(prefix: &str, v: &Value, out: &mut BTreeMap<String, String>) {
    match v {
        Value::Object(m) if !m.is_empty() => {
            for (k, x) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, x, out);
            }
        }
        _ => {
            out.insert(prefix.to_string(), v.to_string());
        }
    }
}
