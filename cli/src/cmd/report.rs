//! `vo report`: one results table from the JSON that `vo eval-pose --json` and
//! `vo eval-depth --json` write and from training run directories (used by `make demo` and
//! `make ablation`, so the scripts need neither jq nor python). One label prints a detailed
//! table with the learning targets of the demo; several labels print one row per label.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::Value;
pub use vo_eval::summary::{DepthSummary, PoseSummary, RunReport, TargetCheck, TrainSummary};

/// The demo's pose target: the model's snippet ATE at most this fraction of the baseline's.
pub const TARGET_SNIPPET_RATIO: f64 = 0.5;
/// The demo's depth target: median-scaled abs_rel at most this.
pub const TARGET_ABS_REL: f64 = 0.20;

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

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read report {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))
}

/// The value at a `/`-separated key path.
fn at<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    key.split('/').try_fold(v, |v, k| v.get(k))
}

/// A required number (null reads as `None` where the reports use null for "no value").
fn num_opt(v: &Value, key: &str, file: &Path) -> Result<Option<f64>> {
    match at(v, key) {
        Some(Value::Null) => Ok(None),
        Some(x) => x
            .as_f64()
            .map(Some)
            .with_context(|| format!("{}: `{key}` is not a number: {x}", file.display())),
        None => bail!("{}: missing key `{key}`", file.display()),
    }
}

fn num(v: &Value, key: &str, file: &Path) -> Result<f64> {
    num_opt(v, key, file)?.with_context(|| format!("{}: `{key}` is null", file.display()))
}

fn uint(v: &Value, key: &str, file: &Path) -> Result<u64> {
    let x = num(v, key, file)?;
    if x < 0.0 || x.fract() != 0.0 {
        bail!(
            "{}: `{key}` must be a non-negative integer, got {x}",
            file.display()
        );
    }
    Ok(x as u64)
}

fn text(v: &Value, key: &str) -> String {
    match at(v, key) {
        Some(Value::String(s)) => s.clone(),
        Some(Value::Null) | None => String::new(),
        Some(other) => other.to_string(),
    }
}

/// Summarises a `vo eval-pose --json` report.
pub fn pose_summary(v: &Value, file: &Path) -> Result<PoseSummary> {
    let snippet_mean = num_opt(v, "snippet_ate/mean", file)?;
    let per_step_mean = match v.get("per_step") {
        None | Some(Value::Null) => Vec::new(),
        Some(Value::Array(a)) => a
            .iter()
            .map(|s| num_opt(s, "snippet_ate_mean", file))
            .collect::<Result<_>>()?,
        Some(other) => bail!("{}: `per_step` is not a list: {other}", file.display()),
    };
    let has_baseline = v.get("baseline").is_some_and(|b| !b.is_null());
    let (b_mean, b_std, b_rmse) = if has_baseline {
        (
            num_opt(v, "baseline/snippet_ate/mean", file)?,
            num_opt(v, "baseline/snippet_ate/std", file)?,
            Some(num(v, "baseline/ate/rmse", file)?),
        )
    } else {
        (None, None, None)
    };
    let ratio = match (snippet_mean, b_mean) {
        (Some(m), Some(b)) if b > 0.0 => Some(m / b),
        _ => None,
    };
    let sequence = match v.get("sequence") {
        Some(Value::String(s)) => s.clone(),
        _ => text(v, "gt"),
    };
    Ok(PoseSummary {
        file: file.display().to_string(),
        sequence,
        snippet_len: uint(v, "snippet_ate/len", file)?,
        snippet_source: text(v, "snippet_ate/source"),
        windows: uint(v, "snippet_ate/count", file)?,
        snippet_mean,
        snippet_std: num_opt(v, "snippet_ate/std", file)?,
        per_step_mean,
        ate_align: text(v, "ate/align"),
        ate_rmse: num(v, "ate/rmse", file)?,
        kitti_align: text(v, "kitti/align"),
        t_err_pct: num_opt(v, "kitti/t_err_pct", file)?,
        r_err_deg_per_100m: num_opt(v, "kitti/r_err_deg_per_100m", file)?,
        baseline_snippet_mean: b_mean,
        baseline_snippet_std: b_std,
        baseline_ate_rmse: b_rmse,
        ratio_to_baseline: ratio,
    })
}

/// Summarises a `vo eval-depth --json` report.
pub fn depth_summary(v: &Value, file: &Path) -> Result<DepthSummary> {
    Ok(DepthSummary {
        file: file.display().to_string(),
        split: text(v, "split"),
        count: uint(v, "count", file)?,
        median_scaling: v
            .get("median_scaling")
            .and_then(Value::as_bool)
            .unwrap_or(true),
        abs_rel: num(v, "abs_rel", file)?,
        sq_rel: num(v, "sq_rel", file)?,
        rmse: num(v, "rmse", file)?,
        rmse_log: num(v, "rmse_log", file)?,
        a1: num(v, "a1", file)?,
        a2: num(v, "a2", file)?,
        a3: num(v, "a3", file)?,
    })
}

/// Summarises a training run directory from its `config.json` and `metrics.csv`.
pub fn train_summary(dir: &Path) -> Result<TrainSummary> {
    let cfg_path = dir.join("config.json");
    let cfg = read_json(&cfg_path)?;
    let metrics_path = dir.join("metrics.csv");
    let metrics = std::fs::read_to_string(&metrics_path)
        .with_context(|| format!("cannot read {}", metrics_path.display()))?;
    let mut lines = metrics.lines().enumerate();
    let header: Vec<&str> = lines
        .next()
        .map(|(_, h)| h.split(',').collect())
        .with_context(|| format!("{}: empty file", metrics_path.display()))?;
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h.trim() == name)
            .with_context(|| format!("{}: no `{name}` column", metrics_path.display()))
    };
    let (c_step, c_total, c_time) = (col("step")?, col("total")?, col("step_time_s")?);
    let mut rows: Vec<(u64, f64, f64)> = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let field = |c: usize| -> Result<f64> {
            let s = f.get(c).with_context(|| {
                format!("{} line {}: too few columns", metrics_path.display(), i + 1)
            })?;
            s.trim().parse::<f64>().with_context(|| {
                format!(
                    "{} line {}, column {}: not a number: {s:?}",
                    metrics_path.display(),
                    i + 1,
                    c + 1
                )
            })
        };
        rows.push((field(c_step)? as u64, field(c_total)?, field(c_time)?));
    }
    if rows.is_empty() {
        bail!("{}: no training steps recorded", metrics_path.display());
    }
    let mean_finite = |it: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = it.filter(|x| x.is_finite()).take(10).collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let train_time_s: f64 = rows.iter().map(|r| r.2).sum();
    Ok(TrainSummary {
        dir: dir.display().to_string(),
        preset: text(&cfg, "preset"),
        steps_done: rows.last().map(|r| r.0).unwrap_or(0),
        reest_steps: uint(&cfg, "model/steps", &cfg_path)?,
        frames: uint(&cfg, "loader/num_frames", &cfg_path)?,
        size: [
            uint(&cfg, "loader/height", &cfg_path)?,
            uint(&cfg, "loader/width", &cfg_path)?,
        ],
        batch_size: uint(&cfg, "loader/batch_size", &cfg_path)?,
        lr: num(&cfg, "optimizer/lr", &cfg_path)?,
        seed: uint(&cfg, "seed", &cfg_path)?,
        mean_step_s: train_time_s / rows.len() as f64,
        train_time_s,
        first_loss: mean_finite(&mut rows.iter().map(|r| r.1)),
        final_loss: mean_finite(&mut rows.iter().rev().map(|r| r.1)),
        differs_from_paper: differs_from_paper(&cfg)?,
    })
}

/// Keys of a run's config.json that say how it is run, not what is trained.
const BOOKKEEPING: [&str; 11] = [
    "preset",
    "steps",
    "seed",
    "checkpoint_every",
    "validate_every",
    "validation",
    "nan_patience",
    "data_root",
    "train_sequences",
    "loader.prefetch",
    "loader.workers",
];

/// `path=value` for every leaf of `cfg` that differs from the `paper` preset's configuration
/// (fields missing from an older config.json take the paper's value).
fn differs_from_paper(cfg: &Value) -> Result<Vec<String>> {
    let paper = serde_json::to_value(vo_train::TrainConfig::preset("paper")?)?;
    let mut want = BTreeMap::new();
    flatten("", &paper, &mut want);
    let mut got = BTreeMap::new();
    flatten("", cfg, &mut got);
    let skip = |k: &str| {
        BOOKKEEPING
            .iter()
            .any(|b| k == *b || k.starts_with(&format!("{b}.")))
    };
    let mut out = Vec::new();
    for (k, v) in &got {
        if !skip(k) && want.get(k) != Some(v) {
            out.push(format!("{k}={v}"));
        }
    }
    Ok(out)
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

/// Reads every input and groups the summaries by label (in first-appearance order).
pub fn collect(inputs: &[String]) -> Result<Vec<RunReport>> {
    let mut order: Vec<String> = Vec::new();
    let mut runs: BTreeMap<String, RunReport> = BTreeMap::new();
    for input in inputs {
        let (label, path) = split_input(input);
        if !runs.contains_key(&label) {
            order.push(label.clone());
            runs.insert(
                label.clone(),
                RunReport {
                    label: label.clone(),
                    train: None,
                    poses: Vec::new(),
                    depth: None,
                    targets: Vec::new(),
                },
            );
        }
        let run = runs.get_mut(&label).expect("inserted above");
        if path.is_dir() {
            if run.train.is_some() {
                bail!(
                    "label '{label}' has two training run directories ({})",
                    path.display()
                );
            }
            run.train = Some(train_summary(&path)?);
            continue;
        }
        if !path.exists() {
            bail!("{}: no such file or run directory", path.display());
        }
        let v = read_json(&path)?;
        if v.get("snippet_ate").is_some() {
            run.poses.push(pose_summary(&v, &path)?);
        } else if v.get("abs_rel").is_some() {
            if run.depth.is_some() {
                bail!("label '{label}' has two depth reports ({})", path.display());
            }
            run.depth = Some(depth_summary(&v, &path)?);
        } else {
            bail!(
                "{}: neither a pose report (no `snippet_ate`) nor a depth report (no `abs_rel`)",
                path.display()
            );
        }
    }
    let mut out: Vec<RunReport> = order
        .iter()
        .map(|l| runs.remove(l).expect("every label was inserted"))
        .collect();
    for run in &mut out {
        run.targets = targets(run);
    }
    Ok(out)
}

/// The learning targets of issue 7 that the run's reports allow to check.
fn targets(run: &RunReport) -> Vec<TargetCheck> {
    let mut out = Vec::new();
    for p in &run.poses {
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
    if let Some(d) = &run.depth {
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

fn f(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "n/a".into(),
    }
}

fn pm(m: Option<f64>, s: Option<f64>) -> String {
    format!("{} ± {}", f(m, 4), f(s, 4))
}

/// The training section of the detailed table.
fn train_section(out: &mut String, t: &TrainSummary) {
    let _ = writeln!(
        out,
        "training: {} (preset {}, {} steps, {}x{}, batch {}, {} frames, r = {}, lr {}, seed {})",
        t.dir,
        t.preset,
        t.steps_done,
        t.size[0],
        t.size[1],
        t.batch_size,
        t.frames,
        t.reest_steps,
        t.lr,
        t.seed
    );
    let _ = writeln!(
        out,
        "  {:.3} s/step, {:.1} min of steps; loss {:.4} (first 10 steps) → {:.4} (last 10)",
        t.mean_step_s,
        t.train_time_s / 60.0,
        t.first_loss,
        t.final_loss
    );
    if !t.differs_from_paper.is_empty() {
        let _ = writeln!(
            out,
            "  differs from the paper's setup: {}",
            t.differs_from_paper.join(", ")
        );
    }
}

/// The poses section: one column per sequence, per-step rows when r > 1, the baseline.
fn poses_section(out: &mut String, poses: &[PoseSummary]) {
    let w = 22;
    let row = |out: &mut String, name: &str, cells: Vec<String>| {
        let _ = write!(out, "  {name:<36}");
        for c in cells {
            let _ = write!(out, "{c:<w$}");
        }
        out.push('\n');
    };
    let _ = writeln!(out, "\nposes");
    row(
        out,
        "",
        poses
            .iter()
            .map(|p| format!("seq {}", p.sequence))
            .collect(),
    );
    let len = poses[0].snippet_len;
    row(
        out,
        &format!("snippet ATE ({len} frames) mean ± std"),
        poses
            .iter()
            .map(|p| pm(p.snippet_mean, p.snippet_std))
            .collect(),
    );
    let steps = poses
        .iter()
        .map(|p| p.per_step_mean.len())
        .max()
        .unwrap_or(0);
    if steps > 1 {
        for k in 0..steps {
            row(
                out,
                &format!("  after re-estimation step {}", k + 1),
                poses
                    .iter()
                    .map(|p| f(p.per_step_mean.get(k).copied().flatten(), 4))
                    .collect(),
            );
        }
    }
    row(
        out,
        "constant-velocity baseline",
        poses
            .iter()
            .map(|p| pm(p.baseline_snippet_mean, p.baseline_snippet_std))
            .collect(),
    );
    row(
        out,
        "  model / baseline",
        poses.iter().map(|p| f(p.ratio_to_baseline, 3)).collect(),
    );
    row(
        out,
        &format!("full ATE rmse, {} (m)", poses[0].ate_align),
        poses.iter().map(|p| f(Some(p.ate_rmse), 4)).collect(),
    );
    row(
        out,
        "  constant-velocity baseline",
        poses.iter().map(|p| f(p.baseline_ate_rmse, 4)).collect(),
    );
    row(
        out,
        &format!("KITTI drift t_err % ({})", poses[0].kitti_align),
        poses.iter().map(|p| f(p.t_err_pct, 2)).collect(),
    );
    row(
        out,
        "KITTI drift r_err deg/100 m",
        poses.iter().map(|p| f(p.r_err_deg_per_100m, 2)).collect(),
    );
    let _ = writeln!(out, "  (snippet windows: {})", poses[0].snippet_source);
}

/// The depth section of the detailed table.
fn depth_section(out: &mut String, d: &DepthSummary) {
    let _ = writeln!(
        out,
        "\ndepth ({} split, {} images, {})",
        d.split,
        d.count,
        if d.median_scaling {
            "median-scaled"
        } else {
            "no median scaling"
        }
    );
    let _ = writeln!(
        out,
        "  abs_rel  sq_rel   rmse     rmse_log  a1      a2      a3"
    );
    let _ = writeln!(
        out,
        "  {:<7.4}  {:<7.4}  {:<7.4}  {:<8.4}  {:<6.4}  {:<6.4}  {:.4}",
        d.abs_rel, d.sq_rel, d.rmse, d.rmse_log, d.a1, d.a2, d.a3
    );
}

/// The learning targets section of the detailed table.
fn targets_section(out: &mut String, targets: &[TargetCheck]) {
    let _ = writeln!(out, "\ntargets (issue 7)");
    for t in targets {
        let _ = writeln!(
            out,
            "  {:<52} {:.3} ≤ {:.2}: {}",
            t.what,
            t.value,
            t.bound,
            if t.met { "met" } else { "MISSED" }
        );
    }
}

/// The detailed table of one run: training, one column per sequence, depth, targets.
pub fn detailed_table(run: &RunReport) -> String {
    let mut out = String::new();
    if let Some(t) = &run.train {
        train_section(&mut out, t);
    }
    if !run.poses.is_empty() {
        poses_section(&mut out, &run.poses);
    }
    if let Some(d) = &run.depth {
        depth_section(&mut out, d);
    }
    if !run.targets.is_empty() {
        targets_section(&mut out, &run.targets);
    }
    out
}

/// One row per run: the ablation's comparison.
pub fn comparison_table(runs: &[RunReport]) -> String {
    let mut seqs: Vec<String> = Vec::new();
    for r in runs {
        for p in &r.poses {
            if !seqs.contains(&p.sequence) {
                seqs.push(p.sequence.clone());
            }
        }
    }
    let mut out = String::new();
    let _ = write!(out, "  {:<10}{:>7}{:>9}", "run", "steps", "s/step");
    for s in &seqs {
        let _ = write!(
            out,
            "  {:>22}{:>10}{:>9}",
            format!("snippet ATE {s}"),
            "ATE rmse",
            "t_err%"
        );
    }
    let _ = writeln!(out, "  {:>8}{:>7}", "abs_rel", "a1");
    for r in runs {
        let (steps, sps) = match &r.train {
            Some(t) => (t.steps_done.to_string(), format!("{:.3}", t.mean_step_s)),
            None => ("n/a".into(), "n/a".into()),
        };
        let _ = write!(out, "  {:<10}{steps:>7}{sps:>9}", r.label);
        for s in &seqs {
            match r.poses.iter().find(|p| &p.sequence == s) {
                Some(p) => {
                    let _ = write!(
                        out,
                        "  {:>22}{:>10}{:>9}",
                        pm(p.snippet_mean, p.snippet_std),
                        f(Some(p.ate_rmse), 4),
                        f(p.t_err_pct, 2)
                    );
                }
                None => {
                    let _ = write!(out, "  {:>22}{:>10}{:>9}", "n/a", "n/a", "n/a");
                }
            }
        }
        match &r.depth {
            Some(d) => {
                let _ = writeln!(out, "  {:>8.4}{:>7.3}", d.abs_rel, d.a1);
            }
            None => {
                let _ = writeln!(out, "  {:>8}{:>7}", "n/a", "n/a");
            }
        }
    }
    // The baseline does not depend on the run: one row from the first run that has it.
    if let Some(r) = runs
        .iter()
        .find(|r| r.poses.iter().any(|p| p.baseline_snippet_mean.is_some()))
    {
        let _ = write!(out, "  {:<10}{:>7}{:>9}", "const-vel", "", "");
        for s in &seqs {
            let p = r.poses.iter().find(|p| &p.sequence == s);
            let _ = write!(
                out,
                "  {:>22}{:>10}{:>9}",
                pm(
                    p.and_then(|p| p.baseline_snippet_mean),
                    p.and_then(|p| p.baseline_snippet_std)
                ),
                f(p.and_then(|p| p.baseline_ate_rmse), 4),
                ""
            );
        }
        out.push('\n');
    }
    out
}

/// Runs `vo report`.
pub fn run(args: Args) -> Result<()> {
    let runs = collect(&args.inputs)?;
    if let Some(t) = &args.title {
        println!("{t}");
        println!("{}", "=".repeat(t.chars().count()));
    }
    if runs.len() == 1 {
        print!("{}", detailed_table(&runs[0]));
    } else {
        print!("{}", comparison_table(&runs));
        for r in &runs {
            for t in &r.targets {
                println!(
                    "  {}: {} {:.3} ≤ {:.2}: {}",
                    r.label,
                    t.what,
                    t.value,
                    t.bound,
                    if t.met { "met" } else { "MISSED" }
                );
            }
        }
    }
    if let Some(out) = &args.json {
        let text = serde_json::to_string_pretty(&runs)?;
        std::fs::write(out, text + "\n")
            .with_context(|| format!("cannot write {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests;
