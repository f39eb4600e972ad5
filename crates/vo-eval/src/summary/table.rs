//! The results table of `vo report` (docs/protocols.md §7): the detailed table of one run and the
//! comparison of several, rendered from the typed records.

use std::fmt::Write as _;

use super::{DepthSummary, PoseSummary, RunReport, TargetCheck, TrainSummary};

/// `x` with `digits` decimals, `n/a` when missing or not finite.
fn f(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "n/a".into(),
    }
}

/// `mean ± std`.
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

/// One line per target of every run, under the comparison table.
pub fn target_lines(runs: &[RunReport]) -> String {
    let mut out = String::new();
    for r in runs {
        for t in &r.targets {
            let _ = writeln!(
                out,
                "  {}: {} {:.3} ≤ {:.2}: {}",
                r.label,
                t.what,
                t.value,
                t.bound,
                if t.met { "met" } else { "MISSED" }
            );
        }
    }
    out
}
