//! The model-mode report of `vo eval-pose` (docs/protocols.md §7): the file-mode report of
//! vo-metrics plus per-step snippet ATE and the constant-velocity baseline, as JSON and a table.

use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};
use vo_geometry::Se3;
use vo_metrics::report::{AteReport, SnippetAteReport};
use vo_metrics::{evaluate, Associated, EvalOptions, PoseReport};

use crate::error::{ck_err, EvalError, Result};
use crate::poses::{constant_velocity_baseline, SequencePoses};

/// Snippet ATE after one re-estimation step (`"per_step"` entries).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepAte {
    /// The step (1-based).
    pub step: usize,
    /// Mean snippet ATE over windows.
    pub snippet_ate_mean: Option<f64>,
    /// Population std over windows.
    pub snippet_ate_std: Option<f64>,
    /// Number of windows.
    pub count: usize,
}

/// The constant-velocity baseline scored like the model (`"baseline"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineReport {
    /// What the baseline is.
    pub method: String,
    /// Its per-frame forward step (m).
    pub forward_step_m: f64,
    /// Snippet ATE of its trajectory windows.
    pub snippet_ate: SnippetAteReport,
    /// Full-trajectory ATE with the report's alignment.
    pub ate: AteReport,
}

/// What `vo eval-pose --seq` reports: the file-mode keys plus the model's sections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelPoseReport {
    /// Every protocol on the model (snippet ATE from network snippets, the rest on the chained
    /// trajectory), with the same keys as `vo eval-pose` on files.
    #[serde(flatten)]
    pub report: PoseReport,
    /// The sequence.
    pub sequence: String,
    /// The weights that were evaluated.
    pub checkpoint: String,
    /// Frames per snippet of the pose network.
    pub model_frames: usize,
    /// Re-estimation steps run.
    pub steps: usize,
    /// Snippet ATE after each step 1..=steps (the paper's ablation).
    pub per_step: Vec<StepAte>,
    /// The constant-velocity baseline.
    pub baseline: BaselineReport,
}

/// Scores a model's poses on a sequence with GT `gt` (`t_world_cam`, one per frame).
pub fn evaluate_model_poses(
    poses: &SequencePoses,
    gt: &[Se3],
    opts: &EvalOptions,
    sequence: &str,
    checkpoint: &str,
) -> Result<ModelPoseReport> {
    let mut per_step = Vec::with_capacity(poses.steps);
    let mut last = None;
    for step in 1..=poses.steps {
        let (s, _) = poses.snippet_ate(step, gt, opts.snippet_len)?;
        per_step.push(StepAte {
            step,
            snippet_ate_mean: s.mean,
            snippet_ate_std: s.std,
            count: s.count(),
        });
        last = Some(s);
    }
    let last = last.ok_or_else(|| EvalError::Input("no re-estimation step was run".into()))?;
    let traj = poses.trajectory(poses.steps)?;
    let assoc = Associated::from_poses(gt.to_vec(), traj)?;
    let mut report = evaluate(&assoc, opts)?;
    report.snippet_ate = SnippetAteReport::new(&last, poses.snippet_source(opts.snippet_len));
    report.gt = Some(format!("sequence {sequence} ground-truth poses"));
    report.pred = Some(format!(
        "{checkpoint}, r = {} steps, trajectory chained from pairwise poses ({})",
        poses.steps,
        poses.pairs.describe()
    ));
    let cv = constant_velocity_baseline(gt)?;
    let b_assoc = Associated::from_poses(gt.to_vec(), cv.t_world_cam)?;
    let b = evaluate(&b_assoc, opts)?;
    Ok(ModelPoseReport {
        report,
        sequence: sequence.to_string(),
        checkpoint: checkpoint.to_string(),
        model_frames: poses.snippet_len,
        steps: poses.steps,
        per_step,
        baseline: BaselineReport {
            method: "constant velocity: every frame repeats the median GT forward step".into(),
            forward_step_m: cv.forward_step_m,
            snippet_ate: b.snippet_ate,
            ate: b.ate,
        },
    })
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "n/a".into())
}

impl ModelPoseReport {
    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        // Plain structs of numbers and strings always serialise.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Writes the JSON report to `path`.
    pub fn write_json(&self, path: &Path) -> Result<()> {
        let text = self.to_json() + "\n";
        vo_geometry::io::write_atomic(path, text.as_bytes())
            .map_err(|e| ck_err(&e.path, e.source.to_string()))
    }

    /// The file-mode table, then the per-step ablation and the baseline beside the model.
    pub fn table(&self) -> String {
        let mut out = format!(
            "sequence {}, {}-frame pose model, r = {} re-estimation steps\n",
            self.sequence, self.model_frames, self.steps
        );
        out.push_str(&self.report.table());
        let s = &self.report.snippet_ate;
        let _ = writeln!(
            out,
            "\nsnippet ATE ({} frames, {}) after each re-estimation step:",
            s.len, s.source
        );
        let _ = writeln!(out, "  step  mean      std       windows");
        for p in &self.per_step {
            let _ = writeln!(
                out,
                "  {:>4}  {:<8}  {:<8}  {}",
                p.step,
                opt(p.snippet_ate_mean, 4),
                opt(p.snippet_ate_std, 4),
                p.count
            );
        }
        let b = &self.baseline;
        let a = &self.report.ate;
        let _ = writeln!(
            out,
            "\nmodel vs baseline ({}, {:.4} m per frame):",
            b.method, b.forward_step_m
        );
        let rows = [
            [
                "".to_string(),
                "model".to_string(),
                "constant velocity".to_string(),
            ],
            [
                format!("snippet ATE mean ± std ({} fr)", s.len),
                format!("{} ± {}", opt(s.mean, 4), opt(s.std, 4)),
                format!(
                    "{} ± {}",
                    opt(b.snippet_ate.mean, 4),
                    opt(b.snippet_ate.std, 4)
                ),
            ],
            [
                format!("ATE rmse, {} (m)", a.align),
                format!("{:.6}", a.rmse),
                format!("{:.6}", b.ate.rmse),
            ],
        ];
        for [name, model, baseline] in &rows {
            let _ = writeln!(out, "  {name:<34}  {model:<20}  {baseline}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::DepthReport;

    fn fixture(name: &str) -> serde_json::Value {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures")
            .join(name);
        let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        serde_json::from_str(&text).unwrap()
    }

    #[test]
    fn reports_written_by_todays_code_read_back_unchanged() {
        let pose = fixture("run_tiny_v0.eval_pose.json");
        let typed: ModelPoseReport = serde_json::from_value(pose.clone()).unwrap();
        assert_eq!(typed.sequence, "09");
        assert_eq!(serde_json::to_value(&typed).unwrap(), pose);
        let depth = fixture("run_tiny_v0.eval_depth.json");
        let typed: DepthReport = serde_json::from_value(depth.clone()).unwrap();
        assert_eq!(serde_json::to_value(&typed).unwrap(), depth);
    }
}
