//! The sections of the report page, in page order. Each returns its HTML; a section whose data
//! is absent says so (a run without validation, image strips or evaluations still renders).

use std::fmt::Write as _;
use std::path::Path;

use serde_json::Value;
use vo_metrics::Alignment;

use super::data::{eval_dirs, image_strips, MetricsTable};
use super::markup::{escape, para, png_img, section, table};
use super::{HtmlError, PageInput, STRIPS_EMBEDDED};
use crate::plot::pose_set::Figure;
use crate::plot::{colors, Format, LineChart, PoseSet, Series};
use crate::summary::{detailed_table, differences_from_paper, RunReport};

/// Size of the page's line charts (they scale down with the column).
const CHART: (u32, u32) = (760, 460);

/// A chart as inline SVG text (the plotters SVG is a complete `<svg>` element).
fn svg(chart: &LineChart) -> Result<String, HtmlError> {
    let bytes = chart.render(Format::Svg, CHART)?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

fn fmt(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.4}")
    } else {
        "n/a".into()
    }
}

fn mean(v: &[f64]) -> f64 {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    f.iter().sum::<f64>() / f.len().max(1) as f64
}

fn median(v: &[f64]) -> f64 {
    let mut f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        return f64::NAN;
    }
    f.sort_by(f64::total_cmp);
    let n = f.len();
    if n % 2 == 1 {
        f[n / 2]
    } else {
        (f[n / 2 - 1] + f[n / 2]) / 2.0
    }
}

/// Title, run directory, steps.
pub fn header(input: &PageInput, m: &MetricsTable) -> String {
    let last = m
        .column("step")
        .and_then(|s| s.last().copied())
        .unwrap_or(0.0);
    format!(
        "<h1>{}</h1>\n<p class=\"note\">run directory <code>{}</code> · {} steps in metrics.csv · \
         written by <code>vo report --html</code>; every figure is inline, the page needs no \
         network</p>\n",
        escape(&input.title),
        escape(&input.run_dir.display().to_string()),
        last
    )
}

/// The settings that differ from the paper preset, and the whole config.json.
pub fn config(cfg: &Value, paper: &Value) -> String {
    let diffs = differences_from_paper(cfg, paper);
    let mut body = para(&format!(
        "{} setting(s) differ from the paper preset (`vo train --preset paper`; bookkeeping \
         such as steps, seed and validation left out):",
        diffs.len()
    ));
    let rows: Vec<Vec<String>> = diffs
        .into_iter()
        .map(|d| {
            vec![
                d.key,
                d.run,
                d.paper.unwrap_or_else(|| "(not in paper)".into()),
            ]
        })
        .collect();
    body.push_str(&table(&["setting", "this run", "paper"], &rows));
    let pretty = serde_json::to_string_pretty(cfg).unwrap_or_default();
    let _ = writeln!(
        body,
        "<details><summary>config.json</summary><pre>{}</pre></details>",
        escape(&pretty)
    );
    section("config", "Configuration", &body)
}

/// Loss terms and learning rate against step, linear and log (a CSS toggle).
pub fn training(m: &MetricsTable) -> Result<String, HtmlError> {
    let terms = ["total", "photometric", "ssim", "smoothness", "mask"];
    let mut loss = LineChart::new("training loss per term (metrics.csv)", "step", "loss");
    for (i, t) in terms.iter().enumerate() {
        let pts = m.against_step(t);
        if !pts.is_empty() {
            loss.series.push(Series::line(
                *t,
                pts,
                colors::CYCLE[i % colors::CYCLE.len()],
            ));
        }
    }
    let mut lr = LineChart::new("learning rate (schedule applied)", "step", "lr");
    lr.series
        .push(Series::line("lr", m.against_step("lr"), colors::CYCLE[0]));
    let mut body = String::from(
        "<input type=\"checkbox\" id=\"log-toggle\"> <label for=\"log-toggle\">log-scale y \
         axis</label>\n<div class=\"curves figs\">\n",
    );
    // An older metrics.csv may lack a column: draw only the charts with data.
    let drawable = [&loss, &lr]
        .into_iter()
        .filter(|c| c.series.iter().any(|s| !s.points.is_empty()));
    for c in drawable {
        let _ = writeln!(
            body,
            "<div><div class=\"linear\">{}</div><div class=\"log\">{}</div></div>",
            svg(c)?,
            svg(&c.log_scale())?
        );
    }
    body.push_str("</div>\n");
    Ok(section("training", "Training curves", &body))
}

/// Validation snippet ATE over steps, from validation.csv.
pub fn validation(path: &Path) -> Result<String, HtmlError> {
    if !path.exists() {
        return Ok(section(
            "validation",
            "Validation",
            &para("no validation.csv: the run was trained without periodic validation"),
        ));
    }
    let text = std::fs::read_to_string(path).map_err(|source| HtmlError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let rows =
        crate::validation::parse_validation_csv(&text).map_err(|source| HtmlError::Validation {
            path: path.to_path_buf(),
            source,
        })?;
    let mut body = String::new();
    if let Some(first) = rows.first() {
        // The method's CSV name (`chained-3frame`), not its Rust name.
        let method = serde_json::to_value(first.method)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default();
        let mut c = LineChart::new(
            format!(
                "validation snippet ATE, sequence {} ({} windows of {} frames, {method})",
                first.sequence, first.windows, first.frames
            ),
            "step",
            "snippet ATE [m]",
        );
        let pts = rows
            .iter()
            .filter_map(|r| Some((r.step as f64, r.ate_mean?)))
            .collect();
        c.series.push(Series::marked("mean", pts, colors::MODEL));
        if c.series[0].points.iter().any(|p| p.1.is_finite()) {
            body.push_str(&svg(&c)?);
        }
    }
    let t: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.step.to_string(),
                r.sequence.clone(),
                r.windows.to_string(),
                r.ate_mean.map(fmt).unwrap_or_else(|| "n/a".into()),
                r.ate_std.map(fmt).unwrap_or_else(|| "n/a".into()),
            ]
        })
        .collect();
    body.push_str(&table(
        &["step", "sequence", "windows", "ATE mean [m]", "ATE std [m]"],
        &t,
    ));
    Ok(section("validation", "Validation", &body))
}

/// The latest image strips embedded, the earlier ones listed.
pub fn images(run: &Path) -> Result<String, HtmlError> {
    let strips = image_strips(run);
    if strips.is_empty() {
        return Ok(section(
            "images",
            "Training images",
            &para(
                "no image strips in images/ (vo train writes one per validation unless turned off)",
            ),
        ));
    }
    let split = strips.len().saturating_sub(STRIPS_EMBEDDED);
    let mut body = para(&format!(
        "{} strip(s) in {}; the latest {} shown, newest first",
        strips.len(),
        run.join(super::data::IMAGES_DIR).display(),
        strips.len() - split
    ));
    for (step, p) in strips[split..].iter().rev() {
        let png = std::fs::read(p).map_err(|source| HtmlError::Read {
            path: p.clone(),
            source,
        })?;
        let alt = format!("validation strip at step {step}");
        let _ = writeln!(body, "<h3>step {step}</h3>{}", png_img(&png, &alt));
    }
    if split > 0 {
        let names: Vec<String> = strips[..split]
            .iter()
            .map(|(_, p)| p.file_name().unwrap_or_default().to_string_lossy().into())
            .collect();
        body.push_str(&para(&format!("earlier strips: {}", names.join(", "))));
    }
    Ok(section("images", "Training images", &body))
}

/// Each saved evaluation's trajectories and drift figures.
pub fn trajectories(run: &Path) -> Result<String, HtmlError> {
    let dirs = eval_dirs(run);
    if dirs.is_empty() {
        return Ok(section(
            "trajectories",
            "Trajectories",
            &para(&format!(
                "no saved trajectories in {}/*/ (run `vo eval-pose --seq XX --plot {}/XX`)",
                run.join(super::data::EVAL_DIR).display(),
                run.join(super::data::EVAL_DIR).display()
            )),
        ));
    }
    let mut body = para(
        "ground truth (black), the model (red) and the constant-velocity baseline (blue), \
         sim3-aligned to the ground truth; drift as the KITTI devkit computes it (rotation in \
         deg/100 m, speeds at 10 Hz)",
    );
    for (name, dir) in dirs {
        let wrap = |e: crate::EvalError| HtmlError::Trajectories {
            path: dir.clone(),
            source: Box::new(e),
        };
        let set =
            PoseSet::load(&dir, &format!("sequence {name}"), Alignment::Sim3, 0.1).map_err(wrap)?;
        let figs = set.figures().map_err(wrap)?;
        let _ = writeln!(
            body,
            "<h3>sequence {}</h3><div class=\"figs\">",
            escape(&name)
        );
        for (_, fig) in figs.named() {
            body.push_str(&figure_html(fig)?);
        }
        body.push_str("</div>\n");
    }
    Ok(section("trajectories", "Trajectories", &body))
}

/// A line chart inline as SVG, an error path as a PNG (thousands of segments draw smaller);
/// a chart with nothing to draw becomes a note.
fn figure_html(fig: Figure) -> Result<String, HtmlError> {
    let out = match fig {
        Figure::Lines(c) => c
            .render(Format::Svg, CHART)
            .map(|b| format!("<div>{}</div>\n", String::from_utf8_lossy(&b))),
        Figure::Path(p) => p
            .render(Format::Png, CHART)
            .map(|b| format!("<div>{}</div>\n", png_img(&b, &p.title))),
    };
    match out {
        Ok(s) => Ok(s),
        Err(crate::plot::PlotError::Empty { title }) => Ok(format!(
            "<div class=\"note\">{}: no data (too few segments)</div>\n",
            escape(&title)
        )),
        Err(e) => Err(e.into()),
    }
}

/// The results table of `vo report`, and each report's numbers.
pub fn results(report: &RunReport) -> String {
    let mut body = String::new();
    if report.poses.is_empty() && report.depth.is_none() {
        body.push_str(&para(
            "no pose or depth reports: pass them to `vo report` or write them into RUN/eval/ \
             (`vo eval-pose --json RUN/eval/pose_09.json`)",
        ));
    }
    for p in &report.poses {
        let rows = vec![
            vec![
                "snippet ATE (mean ± std)".into(),
                format!("{} ± {}", opt(p.snippet_mean), opt(p.snippet_std)),
            ],
            vec![
                "snippet windows".into(),
                format!("{} ({})", p.windows, p.snippet_source),
            ],
            vec![format!("full ATE rmse ({})", p.ate_align), fmt(p.ate_rmse)],
            vec![
                format!("KITTI t_err % ({})", p.kitti_align),
                opt(p.t_err_pct),
            ],
            vec!["baseline snippet ATE".into(), opt(p.baseline_snippet_mean)],
            vec!["model / baseline".into(), opt(p.ratio_to_baseline)],
        ];
        let _ = write!(body, "<h3>pose: {}</h3>", escape(&p.sequence));
        body.push_str(&para(&p.file));
        body.push_str(&table(&["metric", "value"], &rows));
    }
    if let Some(d) = &report.depth {
        let rows = vec![
            vec!["abs_rel".into(), fmt(d.abs_rel)],
            vec!["sq_rel".into(), fmt(d.sq_rel)],
            vec!["rmse".into(), fmt(d.rmse)],
            vec!["rmse_log".into(), fmt(d.rmse_log)],
            vec!["images".into(), d.count.to_string()],
            vec!["median scaling".into(), d.median_scaling.to_string()],
        ];
        let _ = write!(body, "<h3>depth: {}</h3>", escape(&d.split));
        body.push_str(&para(&d.file));
        body.push_str(&table(&["metric", "value"], &rows));
    }
    let _ = writeln!(
        body,
        "<details><summary>the `vo report` table</summary><pre>{}</pre></details>",
        escape(&detailed_table(report))
    );
    section("results", "Results", &body)
}

fn opt(v: Option<f64>) -> String {
    v.map(fmt).unwrap_or_else(|| "n/a".into())
}

/// Seconds per step and data wait, from metrics.csv.
pub fn timing(m: &MetricsTable) -> Result<String, HtmlError> {
    let step = m.column("step_time_s").unwrap_or_default();
    let wait = m.column("data_wait_s").unwrap_or_default();
    let total: f64 = step.iter().filter(|x| x.is_finite()).sum();
    let rows = vec![
        vec!["steps".into(), m.rows.len().to_string()],
        vec!["mean s/step".into(), fmt(mean(&step))],
        vec!["median s/step".into(), fmt(median(&step))],
        vec!["mean data wait s/step".into(), fmt(mean(&wait))],
        vec![
            "data wait share of step time".into(),
            format!(
                "{:.1} %",
                100.0 * wait.iter().sum::<f64>() / total.max(1e-12)
            ),
        ],
        vec!["total step time s".into(), fmt(total)],
    ];
    let mut body = table(&["measure (metrics.csv)", "value"], &rows);
    let mut c = LineChart::new("time per step", "step", "seconds");
    c.series.push(Series::line(
        "step_time_s",
        m.against_step("step_time_s"),
        colors::MODEL,
    ));
    c.series.push(Series::line(
        "data_wait_s",
        m.against_step("data_wait_s"),
        colors::BASELINE,
    ));
    if c.series.iter().any(|s| !s.points.is_empty()) {
        body.push_str(&svg(&c)?);
    }
    Ok(section("timing", "Timing", &body))
}
