//! The typed records of the results table (`vo report`, docs/protocols.md §7): one summary per
//! training run, pose report and depth report, the demo's learning targets, grouped under a
//! label. `vo report --json` writes them; they read back with the same keys.

use serde::{Deserialize, Serialize};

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_report_reads_back_unchanged() {
        let run = RunReport {
            label: "run".into(),
            train: None,
            poses: vec![PoseSummary {
                file: "p.json".into(),
                sequence: "09".into(),
                snippet_len: 5,
                snippet_source: "x".into(),
                windows: 3,
                snippet_mean: Some(0.1),
                snippet_std: None,
                per_step_mean: vec![Some(0.2), None],
                ate_align: "sim3".into(),
                ate_rmse: 1.0,
                kitti_align: "sim3".into(),
                t_err_pct: None,
                r_err_deg_per_100m: Some(2.0),
                baseline_snippet_mean: Some(0.3),
                baseline_snippet_std: Some(0.01),
                baseline_ate_rmse: Some(3.0),
                ratio_to_baseline: Some(0.33),
            }],
            depth: Some(DepthSummary {
                file: "d.json".into(),
                split: "eigen".into(),
                count: 7,
                median_scaling: true,
                abs_rel: 0.1,
                sq_rel: 0.5,
                rmse: 2.0,
                rmse_log: 0.2,
                a1: 0.8,
                a2: 0.9,
                a3: 0.95,
            }),
            targets: vec![TargetCheck {
                what: "t".into(),
                value: 0.1,
                bound: 0.2,
                met: true,
            }],
        };
        let text = serde_json::to_string(&run).unwrap();
        assert_eq!(serde_json::from_str::<RunReport>(&text).unwrap(), run);
    }
}
