//! Periodic validation's snippet ATE (docs/protocols.md §7) on a held-out sequence, and its typed
//! `validation.csv` row.
//!
//! A model whose snippet length equals the window is evaluated natively (one snippet centred in
//! each window). A 3-frame model covers an odd window by chaining its pairwise poses from the
//! snippets centred at the window's 2nd, 4th, … frames: with `T_{c→k}` the final re-estimated
//! pose, `T_{first←c} = T_{first←c−1}·T_{c→c−1}` and `T_{first←c+1} = T_{first←c}·T_{c→c+1}⁻¹`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::Se3;
use vo_metrics::{
    snippet_ate_window, window_positions, window_positions_from_pose_tgt_to_src, SnippetAte,
};

use crate::error::{EvalError, Result};
use crate::poses::{PosePredictor, SnippetPoses};

/// The header of `validation.csv`, the columns of [`ValidationRow::to_csv_line`]. `photometric`
/// (issue 20: the held-out scenes' photometric loss where there is no GT) came last and later;
/// files of older runs lack it and still read.
pub const VALIDATION_CSV_HEADER: &str =
    "step,sequence,windows,frames,method,ate_mean,ate_std,photometric";

/// The header of runs written before the `photometric` column.
pub const VALIDATION_CSV_HEADER_V0: &str = "step,sequence,windows,frames,method,ate_mean,ate_std";

/// Snippets per forward pass during validation.
pub const VALIDATION_BATCH: usize = 8;

/// How a validation window's poses were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ValidationMethod {
    /// One snippet as long as the window.
    #[serde(rename = "native")]
    Native,
    /// Chained pairwise poses of a 3-frame model.
    #[serde(rename = "chained-3frame")]
    Chained,
}

impl ValidationMethod {
    /// The name written to `validation.csv`.
    pub fn name(self) -> &'static str {
        match self {
            ValidationMethod::Native => "native",
            ValidationMethod::Chained => "chained-3frame",
        }
    }

    /// The method a `validation.csv` name stands for.
    pub fn parse(name: &str) -> Option<Self> {
        [ValidationMethod::Native, ValidationMethod::Chained]
            .into_iter()
            .find(|m| m.name() == name)
    }

    /// How windows of `window` frames are covered by an `n_model`-frame pose network.
    pub fn for_window(n_model: usize, window: usize) -> Result<Self> {
        if n_model == window {
            Ok(ValidationMethod::Native)
        } else if n_model == 3 && window % 2 == 1 && window >= 3 {
            Ok(ValidationMethod::Chained)
        } else {
            Err(EvalError::Input(format!(
                "a {n_model}-frame model cannot give {window}-frame windows (use window {n_model}, \
                 or an odd window with a 3-frame model)"
            )))
        }
    }
}

/// First frames of the windows to evaluate: all, or `max` evenly spaced (0 = all).
pub fn window_starts(n_frames: usize, window: usize, max: usize) -> Vec<usize> {
    if n_frames < window {
        return Vec::new();
    }
    let all = n_frames - window + 1;
    if max == 0 || all <= max {
        return (0..all).collect();
    }
    (0..max).map(|i| i * (all - 1) / (max - 1).max(1)).collect()
}

/// The validation windows of one sequence and how their poses are obtained.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValidationWindows {
    /// First frame of each window.
    pub starts: Vec<usize>,
    /// Frames per window.
    pub window: usize,
    /// Native snippets or chained 3-frame pairs.
    pub method: ValidationMethod,
}

impl ValidationWindows {
    /// The centre frames of every snippet the windows read, ascending, each once.
    pub fn snippet_centres(&self) -> Vec<usize> {
        let mut centres: Vec<usize> = Vec::new();
        for &a in &self.starts {
            match self.method {
                ValidationMethod::Native => centres.push(a + self.window / 2),
                ValidationMethod::Chained => {
                    centres.extend((a + 1..a + self.window - 1).step_by(2));
                }
            }
        }
        centres.sort_unstable();
        centres.dedup();
        centres
    }

    /// The snippet ATE of every window against `gt` (`t_world_cam`, one per frame) from the
    /// snippets' poses after `step` (1-based); `snippets` must hold every
    /// [`snippet_centres`](Self::snippet_centres) target.
    pub fn score(&self, gt: &[Se3], snippets: &[SnippetPoses], step: usize) -> Result<SnippetAte> {
        let by_target: BTreeMap<usize, &SnippetPoses> =
            snippets.iter().map(|s| (s.target, s)).collect();
        let snippet = |c: usize| {
            by_target
                .get(&c)
                .map(|s| s.window_t_tgt_to_src(step))
                .ok_or_else(|| EvalError::Input(format!("no snippet centred at frame {c}")))
        };
        let mut errors = Vec::with_capacity(self.starts.len());
        for &a in &self.starts {
            let gt_w = gt.get(a..a + self.window).ok_or_else(|| {
                EvalError::Input(format!(
                    "{} ground-truth poses end before window {a}..{}",
                    gt.len(),
                    a + self.window
                ))
            })?;
            let p: Vec<Vector3<f64>> = match self.method {
                ValidationMethod::Native => {
                    window_positions_from_pose_tgt_to_src(&snippet(a + self.window / 2)?)
                }
                ValidationMethod::Chained => {
                    let mut t_first_k = vec![Se3::identity()];
                    for c in (a + 1..a + self.window - 1).step_by(2) {
                        // The 3-frame window [T_{c→c−1}, I, T_{c→c+1}].
                        let w = snippet(c)?;
                        let prev = *t_first_k.last().expect("starts with the identity");
                        let t_first_c = prev * w[0];
                        t_first_k.push(t_first_c);
                        t_first_k.push(t_first_c * w[2].inverse());
                    }
                    t_first_k.iter().map(|m| m.translation).collect()
                }
            };
            errors.push(snippet_ate_window(&window_positions(gt_w), &p)?);
        }
        Ok(SnippetAte::from_window_errors(self.window, errors))
    }
}

/// Predicts the final re-estimated poses of the snippets `windows` reads from the frames in
/// `paths` and scores every window against `gt`.
pub fn validate_windows(
    predictor: &PosePredictor<'_>,
    paths: &[PathBuf],
    k_full: &Intrinsics,
    gt: &[Se3],
    windows: &ValidationWindows,
) -> Result<SnippetAte> {
    let steps = predictor.model.config.steps;
    let snippets = predictor.predict_snippets(
        paths,
        k_full,
        &windows.snippet_centres(),
        steps,
        VALIDATION_BATCH,
        false,
    )?;
    windows.score(gt, &snippets, steps)
}

/// One row of a run's `validation.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationRow {
    /// Training step the model had reached.
    pub step: u64,
    /// The validation sequence.
    pub sequence: String,
    /// Windows evaluated.
    pub windows: usize,
    /// Frames per window.
    pub frames: usize,
    /// How the windows' poses were obtained.
    pub method: ValidationMethod,
    /// Snippet ATE mean over the windows (`NaN` in the CSV when there are none).
    pub ate_mean: Option<f64>,
    /// Snippet ATE population std over the windows.
    pub ate_std: Option<f64>,
    /// Mean photometric loss over held-out snippets (scene layouts; `NaN` in the CSV otherwise).
    #[serde(default)]
    pub photometric: Option<f64>,
}

/// Why a `validation.csv` line could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ValidationRowError {
    /// The file does not start with [`VALIDATION_CSV_HEADER`].
    #[error("validation.csv header is '{0}', expected '{VALIDATION_CSV_HEADER}'")]
    Header(String),
    /// The line does not have the header's eight columns (or the seven of older runs).
    #[error("validation.csv line has {0} columns, expected 8 ({VALIDATION_CSV_HEADER}) or 7")]
    Columns(usize),
    /// A column does not hold a value of its type.
    #[error("validation.csv column {column}: cannot read '{value}'")]
    Value {
        /// The column's header name.
        column: &'static str,
        /// What it held.
        value: String,
    },
}

impl ValidationRow {
    /// The row of a validation at `step` that scored `ate`.
    pub fn new(step: u64, sequence: &str, method: ValidationMethod, ate: &SnippetAte) -> Self {
        ValidationRow {
            step,
            sequence: sequence.to_string(),
            windows: ate.count(),
            frames: ate.len,
            method,
            ate_mean: ate.mean,
            ate_std: ate.std,
            photometric: None,
        }
    }

    /// The `validation.csv` line (columns of [`VALIDATION_CSV_HEADER`], no newline).
    pub fn to_csv_line(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{}",
            self.step,
            self.sequence,
            self.windows,
            self.frames,
            self.method.name(),
            self.ate_mean.unwrap_or(f64::NAN),
            self.ate_std.unwrap_or(f64::NAN),
            self.photometric.unwrap_or(f64::NAN)
        )
    }

    /// Reads a line written by [`to_csv_line`](Self::to_csv_line).
    pub fn parse_csv_line(line: &str) -> std::result::Result<Self, ValidationRowError> {
        let cols: Vec<&str> = line.trim_end().split(',').collect();
        let (step, sequence, windows, frames, method, mean, std, photometric) = match cols[..] {
            [a, b, c, d, e, f, g] => (a, b, c, d, e, f, g, "nan"),
            [a, b, c, d, e, f, g, h] => (a, b, c, d, e, f, g, h),
            _ => return Err(ValidationRowError::Columns(cols.len())),
        };
        fn num<T: std::str::FromStr>(
            column: &'static str,
            value: &str,
        ) -> std::result::Result<T, ValidationRowError> {
            value.parse().map_err(|_| ValidationRowError::Value {
                column,
                value: value.to_string(),
            })
        }
        let opt = |column, value| -> std::result::Result<Option<f64>, ValidationRowError> {
            let v: f64 = num(column, value)?;
            Ok((!v.is_nan()).then_some(v))
        };
        Ok(ValidationRow {
            step: num("step", step)?,
            sequence: sequence.to_string(),
            windows: num("windows", windows)?,
            frames: num("frames", frames)?,
            method: ValidationMethod::parse(method).ok_or_else(|| ValidationRowError::Value {
                column: "method",
                value: method.to_string(),
            })?,
            ate_mean: opt("ate_mean", mean)?,
            ate_std: opt("ate_std", std)?,
            photometric: opt("photometric", photometric)?,
        })
    }
}

/// Every row of a `validation.csv` file's text (its header line first).
pub fn parse_validation_csv(
    text: &str,
) -> std::result::Result<Vec<ValidationRow>, ValidationRowError> {
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    if ![VALIDATION_CSV_HEADER, VALIDATION_CSV_HEADER_V0].contains(&header.trim_end()) {
        return Err(ValidationRowError::Header(header.to_string()));
    }
    lines
        .filter(|l| !l.trim().is_empty())
        .map(ValidationRow::parse_csv_line)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use vo_geometry::pose_vec::euler_to_rotation;

    #[test]
    fn window_starts_cover_or_subsample() {
        assert_eq!(window_starts(7, 5, 0), vec![0, 1, 2]);
        assert_eq!(window_starts(4, 5, 0), Vec::<usize>::new());
        assert_eq!(window_starts(105, 5, 3), vec![0, 50, 100]);
        assert_eq!(window_starts(6, 5, 10), vec![0, 1]);
    }

    #[test]
    fn methods_fit_the_model() {
        assert_eq!(
            ValidationMethod::for_window(5, 5).unwrap(),
            ValidationMethod::Native
        );
        assert_eq!(
            ValidationMethod::for_window(3, 7).unwrap(),
            ValidationMethod::Chained
        );
        let e = ValidationMethod::for_window(5, 3).unwrap_err().to_string();
        assert!(
            e.contains("5-frame model cannot give 3-frame windows"),
            "{e}"
        );
        assert!(ValidationMethod::for_window(3, 4).is_err());
        for m in [ValidationMethod::Native, ValidationMethod::Chained] {
            assert_eq!(ValidationMethod::parse(m.name()), Some(m));
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
        }
    }

    /// A curving GT path.
    fn gt_path(n: usize) -> Vec<Se3> {
        let mut g = Se3::identity();
        let mut out = vec![g];
        for k in 1..n {
            let r = euler_to_rotation(0.01, 0.05 * (k as f64 * 0.7).sin(), 0.002);
            g = g * Se3::new(r, Vector3::new(0.05, 0.0, 1.0 + 0.2 * k as f64));
            out.push(g);
        }
        out
    }

    /// Exact 3- or 5-frame snippets `T_{c→s} = inv(G_s)·G_c` centred at `centres`.
    fn exact(gt: &[Se3], n_model: usize, centres: &[usize]) -> Vec<SnippetPoses> {
        let half = n_model / 2;
        centres
            .iter()
            .map(|&c| SnippetPoses {
                target: c,
                t_tgt_to_src: vec![(c - half..=c + half)
                    .filter(|&s| s != c)
                    .map(|s| gt[s].inverse() * gt[c])
                    .collect()],
            })
            .collect()
    }

    #[test]
    fn exact_snippets_score_zero_natively_and_chained() {
        let gt = gt_path(12);
        let starts = window_starts(12, 5, 4);
        for (n_model, method) in [
            (5, ValidationMethod::Native),
            (3, ValidationMethod::Chained),
        ] {
            let w = ValidationWindows {
                starts: starts.clone(),
                window: 5,
                method,
            };
            let centres = w.snippet_centres();
            if n_model == 3 {
                // Windows 0, 2, 4, 7: centres 1,3 / 3,5 / 5,7 / 8,10, each predicted once.
                assert_eq!(w.starts, vec![0, 2, 4, 7]);
                assert_eq!(centres, vec![1, 3, 5, 7, 8, 10]);
            }
            let ate = w.score(&gt, &exact(&gt, n_model, &centres), 1).unwrap();
            assert_eq!((ate.count(), ate.len), (4, 5));
            assert!(ate.mean.unwrap() < 1e-9, "{n_model}: {:?}", ate.mean);
            let e = w.score(&gt, &[], 1).unwrap_err().to_string();
            assert!(e.contains("no snippet centred"), "{e}");
        }
    }

    #[test]
    fn csv_rows_round_trip() {
        let ate = SnippetAte::from_window_errors(5, vec![0.25, 0.125, 1.0 / 3.0]);
        let row = ValidationRow::new(40, "09", ValidationMethod::Chained, &ate);
        let line = row.to_csv_line();
        assert!(line.starts_with("40,09,3,5,chained-3frame,"), "{line}");
        assert_eq!(ValidationRow::parse_csv_line(&line).unwrap(), row);
        let empty = ValidationRow::new(
            7,
            "00",
            ValidationMethod::Native,
            &SnippetAte::from_window_errors(3, vec![]),
        );
        let line = empty.to_csv_line();
        assert_eq!(line, "7,00,0,3,native,NaN,NaN,NaN");
        assert_eq!(ValidationRow::parse_csv_line(&line).unwrap(), empty);
        // A scene layout's row without GT: photometric loss only.
        let photo = ValidationRow {
            photometric: Some(0.375),
            ..empty.clone()
        };
        assert_eq!(photo.to_csv_line(), "7,00,0,3,native,NaN,NaN,0.375");
        assert_eq!(
            ValidationRow::parse_csv_line(&photo.to_csv_line()).unwrap(),
            photo
        );
        // Rows of runs from before the photometric column still read.
        assert_eq!(
            ValidationRow::parse_csv_line("7,00,0,3,native,NaN,NaN").unwrap(),
            empty
        );
        let json = serde_json::to_string(&row).unwrap();
        assert_eq!(serde_json::from_str::<ValidationRow>(&json).unwrap(), row);
        assert_eq!(
            ValidationRow::parse_csv_line("1,09,3"),
            Err(ValidationRowError::Columns(3))
        );
        assert!(matches!(
            ValidationRow::parse_csv_line("1,09,3,5,both,0.1,0.2"),
            Err(ValidationRowError::Value {
                column: "method",
                ..
            })
        ));
        assert_eq!(VALIDATION_CSV_HEADER.split(',').count(), 8);
        let old = format!("{VALIDATION_CSV_HEADER_V0}\n7,00,0,3,native,NaN,NaN\n");
        assert_eq!(
            parse_validation_csv(&old).unwrap(),
            std::slice::from_ref(&empty)
        );
        let file = format!(
            "{VALIDATION_CSV_HEADER}\n{}\n{}\n",
            row.to_csv_line(),
            empty.to_csv_line()
        );
        assert_eq!(parse_validation_csv(&file).unwrap(), [row.clone(), empty]);
        assert!(matches!(
            parse_validation_csv("step,ate\n1,2\n"),
            Err(ValidationRowError::Header(_))
        ));
    }
}
