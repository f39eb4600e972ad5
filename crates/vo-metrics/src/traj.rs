//! Trajectory files (docs/protocols.md §8): KITTI (12 numbers a line), KITTI with a leading frame
//! index (13 numbers, as kitti-odom-eval writes) and TUM (`t tx ty tz qx qy qz qw`), their writers,
//! and the association of an estimate with its ground truth (by frame index or by timestamp).

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Quaternion, Vector3};
use vo_geometry::Se3;

use crate::error::{MetricsError, Result};

/// Largest tolerated `max |RᵀR − I|` entry of a rotation read from a KITTI file (the one
/// validator vo-data's `poses/XX.txt` reader shares).
pub use vo_geometry::validate::ORTHONORMAL_TOL;
/// Largest tolerated `| |q| − 1 |` of a TUM quaternion (published TUM ground truth has 4 decimals,
/// so its quaternions are off by up to ~1e-4; they are normalised after this check).
pub const QUATERNION_NORM_TOL: f64 = 1e-3;
/// Timestamp tolerance of the TUM association, in seconds (evo's default `max_diff`).
pub const TUM_MAX_DT: f64 = 0.01;

/// The on-disk layout of a trajectory file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrajFormat {
    /// 12 numbers a line: the 3×4 row-major `t_world_cam`, line i = frame i.
    Kitti,
    /// 13 numbers a line: a frame index, then the 3×4 row-major `t_world_cam`.
    KittiIndexed,
    /// 8 numbers a line: `t tx ty tz qx qy qz qw` (w last).
    Tum,
}

impl TrajFormat {
    /// Numbers on each line of this format.
    pub fn columns(self) -> usize {
        match self {
            TrajFormat::Kitti => 12,
            TrajFormat::KittiIndexed => 13,
            TrajFormat::Tum => 8,
        }
    }

    /// Human-readable name used in messages.
    pub fn name(self) -> &'static str {
        match self {
            TrajFormat::Kitti => "KITTI",
            TrajFormat::KittiIndexed => "KITTI with frame index",
            TrajFormat::Tum => "TUM",
        }
    }
}

/// What the reader may accept: a forced family or autodetection from the column count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FormatHint {
    /// 12 → KITTI, 13 → KITTI with frame index, 8 → TUM.
    #[default]
    Auto,
    /// KITTI only (12 or 13 columns).
    Kitti,
    /// TUM only (8 columns).
    Tum,
}

/// How the poses of a trajectory are keyed.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameKeys {
    /// Pose i belongs to frame i (plain KITTI).
    Sequential,
    /// Pose i belongs to the given frame index (strictly increasing).
    Indexed(Vec<usize>),
    /// Pose i was taken at the given time in seconds (non-decreasing).
    Stamped(Vec<f64>),
}

/// A camera trajectory: the pose of each camera in the world (first-camera) frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// `T_{world←cam}` of each pose; its translation is the camera position.
    pub t_world_cam: Vec<Se3>,
    /// Frame index or timestamp of each pose.
    pub keys: FrameKeys,
}

impl Trajectory {
    /// A plain (sequential) trajectory.
    pub fn sequential(t_world_cam: Vec<Se3>) -> Self {
        Trajectory {
            t_world_cam,
            keys: FrameKeys::Sequential,
        }
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.t_world_cam.len()
    }

    /// Whether there are no poses.
    pub fn is_empty(&self) -> bool {
        self.t_world_cam.is_empty()
    }

    /// Camera positions (the translations of the poses).
    pub fn positions(&self) -> Vec<Vector3<f64>> {
        self.t_world_cam.iter().map(|g| g.translation).collect()
    }
}

/// A whitespace-separated token with its 1-based character column.
struct Token<'a> {
    text: &'a str,
    column: usize,
}

fn tokens(line: &str) -> Vec<Token<'_>> {
    let mut out = Vec::new();
    let mut start: Option<(usize, usize)> = None;
    for (n_chars, (byte, ch)) in line.char_indices().enumerate() {
        if ch.is_whitespace() {
            if let Some((b, c)) = start.take() {
                out.push(Token {
                    text: &line[b..byte],
                    column: c,
                });
            }
        } else if start.is_none() {
            start = Some((byte, n_chars + 1));
        }
    }
    if let Some((b, c)) = start {
        out.push(Token {
            text: &line[b..],
            column: c,
        });
    }
    out
}

struct LineCtx<'a> {
    path: &'a str,
    line: usize,
}

impl LineCtx<'_> {
    fn err(&self, column: usize, reason: impl Into<String>) -> MetricsError {
        MetricsError::Parse {
            path: self.path.to_string(),
            line: self.line,
            column,
            reason: reason.into(),
        }
    }

    fn number(&self, tok: &Token<'_>) -> Result<f64> {
        let v: f64 = tok
            .text
            .parse()
            .map_err(|_| self.err(tok.column, format!("`{}` is not a number", tok.text)))?;
        if !v.is_finite() {
            return Err(self.err(tok.column, format!("`{}` is not a finite number", tok.text)));
        }
        Ok(v)
    }

    /// Parses 12 tokens as a 3×4 row-major rigid pose and checks its rotation.
    fn kitti_pose(&self, toks: &[Token<'_>]) -> Result<Se3> {
        let mut row = [0.0; 12];
        for (k, tok) in toks.iter().enumerate() {
            row[k] = self.number(tok)?;
        }
        let pose = Se3::from_kitti_row(&row);
        vo_geometry::validate::check_rotation(&pose.rotation)
            .map_err(|e| self.err(toks[0].column, e.to_string()))?;
        Ok(pose)
    }

    /// Parses 7 tokens `tx ty tz qx qy qz qw` as a pose.
    fn tum_pose(&self, toks: &[Token<'_>]) -> Result<Se3> {
        let mut v = [0.0; 7];
        for (k, tok) in toks.iter().enumerate() {
            v[k] = self.number(tok)?;
        }
        let q = Quaternion::new(v[6], v[3], v[4], v[5]);
        let norm = q.norm();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOL {
            return Err(self.err(
                toks[3].column,
                format!(
                    "quaternion is not unit (|q| = {norm:.6}, tolerance {QUATERNION_NORM_TOL:e})"
                ),
            ));
        }
        Ok(Se3::from_tum_row(&v))
    }
}

/// Parses trajectory text; `path` only names the source in errors.
pub fn parse_trajectory(text: &str, path: &str, hint: FormatHint) -> Result<Trajectory> {
    // Editors on Windows save a UTF-8 byte-order mark; it is not part of the first number.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut format: Option<TrajFormat> = None;
    let mut first_line = 0;
    let mut poses = Vec::new();
    let mut indices: Vec<usize> = Vec::new();
    let mut stamps: Vec<f64> = Vec::new();
    let mut n_lines = 0;
    for (i, raw) in text.lines().enumerate() {
        n_lines = i + 1;
        let trimmed = raw.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        let ctx = LineCtx { path, line: i + 1 };
        let toks = tokens(raw);
        let fmt = match format {
            Some(f) => f,
            None => {
                let detected = match (hint, toks.len()) {
                    (FormatHint::Auto | FormatHint::Kitti, 12) => TrajFormat::Kitti,
                    (FormatHint::Auto | FormatHint::Kitti, 13) => TrajFormat::KittiIndexed,
                    (FormatHint::Auto | FormatHint::Tum, 8) => TrajFormat::Tum,
                    (FormatHint::Auto, n) => {
                        return Err(ctx.err(
                            1,
                            format!(
                                "expected 12 (KITTI), 13 (KITTI with frame index) or 8 (TUM) \
                                 numbers, found {n}"
                            ),
                        ))
                    }
                    (FormatHint::Kitti, n) => {
                        return Err(
                            ctx.err(1, format!("expected 12 or 13 numbers (KITTI), found {n}"))
                        )
                    }
                    (FormatHint::Tum, n) => {
                        return Err(ctx.err(1, format!("expected 8 numbers (TUM), found {n}")))
                    }
                };
                format = Some(detected);
                first_line = i + 1;
                detected
            }
        };
        let want = fmt.columns();
        if toks.len() != want {
            let column = if toks.len() > want {
                toks[want].column
            } else {
                raw.trim_end().chars().count() + 1
            };
            return Err(ctx.err(
                column,
                format!(
                    "expected {want} numbers ({}, as on line {first_line}), found {}",
                    fmt.name(),
                    toks.len()
                ),
            ));
        }
        match fmt {
            TrajFormat::Kitti => poses.push(ctx.kitti_pose(&toks)?),
            TrajFormat::KittiIndexed => {
                let v = ctx.number(&toks[0])?;
                if v < 0.0 || v.fract() != 0.0 || v > u32::MAX as f64 {
                    return Err(ctx.err(
                        toks[0].column,
                        format!(
                            "frame index `{}` is not a non-negative integer",
                            toks[0].text
                        ),
                    ));
                }
                let idx = v as usize;
                if let Some(&prev) = indices.last() {
                    if idx <= prev {
                        return Err(ctx.err(
                            toks[0].column,
                            format!("frame index {idx} does not increase (previous {prev})"),
                        ));
                    }
                }
                poses.push(ctx.kitti_pose(&toks[1..])?);
                indices.push(idx);
            }
            TrajFormat::Tum => {
                let t = ctx.number(&toks[0])?;
                // Equal stamps occur in real TUM ground truth (4-decimal rounding); only a
                // step back in time is an error.
                if let Some(&prev) = stamps.last() {
                    if t < prev {
                        return Err(ctx.err(
                            toks[0].column,
                            format!("timestamp {t} goes back in time (previous {prev})"),
                        ));
                    }
                }
                poses.push(ctx.tum_pose(&toks[1..])?);
                stamps.push(t);
            }
        }
    }
    let Some(fmt) = format else {
        return Err(MetricsError::Parse {
            path: path.to_string(),
            line: n_lines + 1,
            column: 1,
            reason: if n_lines == 0 {
                "empty file: no poses".to_string()
            } else {
                "no poses (only blank or comment lines)".to_string()
            },
        });
    };
    let keys = match fmt {
        TrajFormat::Kitti => FrameKeys::Sequential,
        TrajFormat::KittiIndexed => FrameKeys::Indexed(indices),
        TrajFormat::Tum => FrameKeys::Stamped(stamps),
    };
    Ok(Trajectory {
        t_world_cam: poses,
        keys,
    })
}

/// Reads a trajectory file (KITTI, KITTI with frame index or TUM; see [`FormatHint`]).
pub fn read_trajectory(path: &Path, hint: FormatHint) -> Result<Trajectory> {
    let text = std::fs::read_to_string(path).map_err(|source| MetricsError::Io {
        path: path.display().to_string(),
        source,
    })?;
    parse_trajectory(&text, &path.display().to_string(), hint)
}

fn push_kitti_numbers(out: &mut String, t_world_cam: &Se3) {
    // What vo writes, vo reads: the rotation leaves SO(3)'s tolerance only by drift (issue 21).
    for (k, v) in t_world_cam
        .orthonormalised()
        .to_kitti_row()
        .iter()
        .enumerate()
    {
        if k > 0 {
            out.push(' ');
        }
        // 17 significant digits: every f64 survives the round trip exactly.
        let _ = write!(out, "{v:.16e}");
    }
}

/// Formats a trajectory in the given layout (one line per pose, single spaces, 17 significant
/// digits).
///
/// `KittiIndexed` uses the trajectory's frame indices (0..n for a sequential one); `Tum` needs
/// timestamps.
pub fn format_trajectory(traj: &Trajectory, format: TrajFormat) -> Result<String> {
    let mut out = String::new();
    match format {
        TrajFormat::Kitti => {
            for m in &traj.t_world_cam {
                push_kitti_numbers(&mut out, m);
                out.push('\n');
            }
        }
        TrajFormat::KittiIndexed => {
            for (i, m) in traj.t_world_cam.iter().enumerate() {
                let idx = match &traj.keys {
                    FrameKeys::Indexed(ix) => ix[i],
                    FrameKeys::Sequential => i,
                    FrameKeys::Stamped(_) => {
                        return Err(MetricsError::input(
                            "a timestamped trajectory has no frame indices to write",
                        ))
                    }
                };
                let _ = write!(out, "{idx} ");
                push_kitti_numbers(&mut out, m);
                out.push('\n');
            }
        }
        TrajFormat::Tum => {
            let FrameKeys::Stamped(stamps) = &traj.keys else {
                return Err(MetricsError::input(
                    "the TUM format needs timestamps; this trajectory has none",
                ));
            };
            for (m, t) in traj.t_world_cam.iter().zip(stamps) {
                let _ = write!(out, "{t:.16e}");
                for v in m.orthonormalised().to_tum_row() {
                    let _ = write!(out, " {v:.16e}");
                }
                out.push('\n');
            }
        }
    }
    Ok(out)
}

/// Writes a trajectory file in the given layout (see [`format_trajectory`]).
pub fn write_trajectory(path: &Path, traj: &Trajectory, format: TrajFormat) -> Result<()> {
    let text = format_trajectory(traj, format)?;
    write_file(path, text.as_bytes())
}

/// Writes `bytes` to `path` atomically (temp file, fsync, rename); every file this crate writes
/// goes through here.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    vo_geometry::io::write_atomic(path, bytes).map_err(|e| MetricsError::Io {
        path: e.path.display().to_string(),
        source: e.source,
    })
}

/// Writes poses as a plain 12-column KITTI file.
pub fn write_kitti(path: &Path, t_world_cam: &[Se3]) -> Result<()> {
    write_trajectory(
        path,
        &Trajectory::sequential(t_world_cam.to_vec()),
        TrajFormat::Kitti,
    )
}

/// Writes timestamped poses as a TUM file.
pub fn write_tum(path: &Path, stamps: &[f64], t_world_cam: &[Se3]) -> Result<()> {
    if stamps.len() != t_world_cam.len() {
        return Err(MetricsError::input(format!(
            "{} timestamps for {} poses",
            stamps.len(),
            t_world_cam.len()
        )));
    }
    let traj = Trajectory {
        t_world_cam: t_world_cam.to_vec(),
        keys: FrameKeys::Stamped(stamps.to_vec()),
    };
    write_trajectory(path, &traj, TrajFormat::Tum)
}

/// Ground-truth and estimated poses paired one to one, in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct Associated {
    /// Ground-truth `T_{world←cam}` of each pair.
    pub t_world_cam_gt: Vec<Se3>,
    /// Estimated `T_{world←cam}` of each pair (its own world frame).
    pub t_world_cam_pred: Vec<Se3>,
    /// Ground-truth frame index of each pair when matched by index (None when matched by time).
    pub frame_index: Option<Vec<usize>>,
    /// Ground-truth timestamp of each pair when matched by time.
    pub stamps: Option<Vec<f64>>,
    /// The whole ground-truth sequence (frame i at position i) when a plain KITTI ground truth
    /// was matched by index, so the KITTI drift can follow kitti-odom-eval's segment rule for a
    /// partial estimate (docs/protocols.md §7); None when the pairs are the whole sequence.
    pub gt_sequence: Option<Vec<Se3>>,
}

impl Associated {
    /// Pairs two equally long pose lists frame by frame (frame i with frame i).
    pub fn from_poses(gt: Vec<Se3>, pred: Vec<Se3>) -> Result<Self> {
        if gt.len() != pred.len() {
            return Err(MetricsError::input(format!(
                "ground truth has {} poses but the estimate has {}",
                gt.len(),
                pred.len()
            )));
        }
        let n = gt.len();
        Ok(Associated {
            t_world_cam_gt: gt,
            t_world_cam_pred: pred,
            frame_index: Some((0..n).collect()),
            stamps: None,
            gt_sequence: None,
        })
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.t_world_cam_gt.len()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.t_world_cam_gt.is_empty()
    }

    /// Whether pairs `i..i+len` exist and are consecutive frames (any existing run counts as
    /// consecutive when matched by time).
    pub fn is_contiguous(&self, i: usize, len: usize) -> bool {
        if len == 0 || i + len > self.len() {
            return false;
        }
        match &self.frame_index {
            Some(ix) => ix[i + len - 1] - ix[i] == len - 1,
            None => true,
        }
    }
}

fn indices_of(traj: &Trajectory) -> Option<Vec<usize>> {
    match &traj.keys {
        FrameKeys::Sequential => Some((0..traj.len()).collect()),
        FrameKeys::Indexed(ix) => Some(ix.clone()),
        FrameKeys::Stamped(_) => None,
    }
}

/// Pairs an estimate with its ground truth.
///
/// KITTI files are matched by frame index (two plain files must have the same length; an indexed
/// estimate may cover only some frames, each of which must exist in the ground truth). TUM files
/// are matched like evo: each stamp of the shorter trajectory takes the nearest stamp of the
/// longer one if it lies within `max_dt` seconds.
pub fn associate(gt: &Trajectory, pred: &Trajectory, max_dt: f64) -> Result<Associated> {
    if gt.is_empty() || pred.is_empty() {
        return Err(MetricsError::input("cannot associate an empty trajectory"));
    }
    match (&gt.keys, &pred.keys) {
        (FrameKeys::Stamped(sg), FrameKeys::Stamped(sp)) => {
            associate_by_time(gt, sg, pred, sp, max_dt)
        }
        (FrameKeys::Stamped(_), _) | (_, FrameKeys::Stamped(_)) => Err(MetricsError::input(
            "cannot associate a TUM (timestamped) trajectory with a KITTI (frame-indexed) one",
        )),
        (FrameKeys::Sequential, FrameKeys::Sequential) if gt.len() != pred.len() => {
            Err(MetricsError::input(format!(
                "ground truth has {} poses but the estimate has {} (give a 13-column file with \
                 frame indices to evaluate part of a sequence)",
                gt.len(),
                pred.len()
            )))
        }
        _ => {
            let gi = indices_of(gt).unwrap_or_default();
            let pi = indices_of(pred).unwrap_or_default();
            let mut out_gt = Vec::with_capacity(pi.len());
            let mut out_pred = Vec::with_capacity(pi.len());
            let mut out_ix = Vec::with_capacity(pi.len());
            for (k, idx) in pi.iter().enumerate() {
                let Ok(g) = gi.binary_search(idx) else {
                    return Err(MetricsError::input(format!(
                        "estimated frame {idx} has no ground truth (ground truth frames {}..={})",
                        gi[0],
                        gi[gi.len() - 1]
                    )));
                };
                out_gt.push(gt.t_world_cam[g]);
                out_pred.push(pred.t_world_cam[k]);
                out_ix.push(*idx);
            }
            Ok(Associated {
                t_world_cam_gt: out_gt,
                t_world_cam_pred: out_pred,
                frame_index: Some(out_ix),
                stamps: None,
                gt_sequence: matches!(gt.keys, FrameKeys::Sequential)
                    .then(|| gt.t_world_cam.clone()),
            })
        }
    }
}

fn nearest(sorted: &[f64], t: f64) -> usize {
    let p = sorted.partition_point(|&s| s < t);
    if p == 0 {
        0
    } else if p == sorted.len() || (t - sorted[p - 1]) <= (sorted[p] - t) {
        p - 1
    } else {
        p
    }
}

fn associate_by_time(
    gt: &Trajectory,
    sg: &[f64],
    pred: &Trajectory,
    sp: &[f64],
    max_dt: f64,
) -> Result<Associated> {
    let gt_is_short = sg.len() <= sp.len();
    let (short, long) = if gt_is_short { (sg, sp) } else { (sp, sg) };
    let mut out = Associated {
        t_world_cam_gt: Vec::new(),
        t_world_cam_pred: Vec::new(),
        frame_index: None,
        stamps: Some(Vec::new()),
        gt_sequence: None,
    };
    for (i, &t) in short.iter().enumerate() {
        let j = nearest(long, t);
        if (long[j] - t).abs() <= max_dt {
            let (ig, ip) = if gt_is_short { (i, j) } else { (j, i) };
            out.t_world_cam_gt.push(gt.t_world_cam[ig]);
            out.t_world_cam_pred.push(pred.t_world_cam[ip]);
            if let Some(s) = out.stamps.as_mut() {
                s.push(sg[ig]);
            }
        }
    }
    if out.is_empty() {
        return Err(MetricsError::input(format!(
            "no estimated timestamp lies within {max_dt} s of a ground-truth one \
             (ground truth {:.3}..{:.3} s, estimate {:.3}..{:.3} s)",
            sg[0],
            sg[sg.len() - 1],
            sp[0],
            sp[sp.len() - 1]
        )));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn pose(axis: Vector3<f64>, angle: f64, t: Vector3<f64>) -> Se3 {
        let r = Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle).into_inner();
        Se3::new(r, t)
    }

    fn sample(n: usize) -> Vec<Se3> {
        (0..n)
            .map(|k| {
                let k = k as f64;
                pose(
                    Vector3::new(0.3, 1.0, -0.2 * k),
                    0.37 * k + 0.1,
                    Vector3::new(123.456789 * k, -0.000123 * k, 987.654321 * k.sqrt()),
                )
            })
            .collect()
    }

    fn parse_err(text: &str) -> String {
        parse_trajectory(text, "f.txt", FormatHint::Auto)
            .unwrap_err()
            .to_string()
    }

    const ID12: &str = "1 0 0 0 0 1 0 0 0 0 1 0";

    #[test]
    fn kitti_and_tum_round_trip_to_1e9() {
        let poses = sample(6);
        let stamps: Vec<f64> = (0..6)
            .map(|k| 1311868164.363181 + 0.033 * k as f64)
            .collect();
        let kitti = Trajectory::sequential(poses.clone());
        let text = format_trajectory(&kitti, TrajFormat::Kitti).unwrap();
        let back = parse_trajectory(&text, "k", FormatHint::Auto).unwrap();
        assert_eq!(back.keys, FrameKeys::Sequential);
        for (a, b) in poses.iter().zip(&back.t_world_cam) {
            assert!(a.max_abs_diff(b) < 1e-9);
        }
        let tum = Trajectory {
            t_world_cam: poses.clone(),
            keys: FrameKeys::Stamped(stamps.clone()),
        };
        let text = format_trajectory(&tum, TrajFormat::Tum).unwrap();
        let back = parse_trajectory(&text, "t", FormatHint::Auto).unwrap();
        let FrameKeys::Stamped(s) = &back.keys else {
            panic!("TUM file read back without stamps")
        };
        for (a, b) in stamps.iter().zip(s) {
            assert!((a - b).abs() < 1e-9);
        }
        for (a, b) in poses.iter().zip(&back.t_world_cam) {
            assert!(a.max_abs_diff(b) < 1e-9);
        }
        let indexed = Trajectory {
            t_world_cam: poses.clone(),
            keys: FrameKeys::Indexed(vec![3, 4, 5, 9, 10, 11]),
        };
        let text = format_trajectory(&indexed, TrajFormat::KittiIndexed).unwrap();
        let back = parse_trajectory(&text, "i", FormatHint::Kitti).unwrap();
        assert_eq!(back.keys, indexed.keys);
        // Every number carries at least 9 significant digits.
        let first = text.split_whitespace().nth(1).unwrap();
        let mantissa = first.split('e').next().unwrap();
        assert!(
            mantissa.chars().filter(|c| c.is_ascii_digit()).count() >= 9,
            "{first}"
        );
    }

    #[test]
    fn writers_reject_missing_keys() {
        let t = Trajectory::sequential(sample(2));
        let e = format_trajectory(&t, TrajFormat::Tum)
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs timestamps"), "{e}");
        let dir = std::env::temp_dir().join("vo-metrics-writers-reject");
        let e = write_tum(&dir, &[0.0], &sample(2)).unwrap_err().to_string();
        assert!(e.contains("1 timestamps for 2 poses"), "{e}");
    }

    #[test]
    fn autodetects_and_forces_formats() {
        let k = parse_trajectory(&format!("{ID12}\n{ID12}\n"), "k", FormatHint::Auto).unwrap();
        assert_eq!((k.len(), k.keys.clone()), (2, FrameKeys::Sequential));
        let i = parse_trajectory(&format!("7 {ID12}\n"), "i", FormatHint::Auto).unwrap();
        assert_eq!(i.keys, FrameKeys::Indexed(vec![7]));
        let t = parse_trajectory("# c\n\n0.5 1 2 3 0 0 0 1\n", "t", FormatHint::Auto).unwrap();
        assert_eq!(t.keys, FrameKeys::Stamped(vec![0.5]));
        assert_eq!(t.t_world_cam[0].translation, Vector3::new(1.0, 2.0, 3.0));
        let e = parse_trajectory("0.5 1 2 3 0 0 0 1\n", "t.txt", FormatHint::Kitti)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "t.txt:1:1: expected 12 or 13 numbers (KITTI), found 8");
        let e = parse_trajectory(&format!("{ID12}\n"), "k.txt", FormatHint::Tum)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "k.txt:1:1: expected 8 numbers (TUM), found 12");
    }

    #[test]
    fn malformed_inputs_name_file_line_and_column() {
        // Wrong column count on the first line, a short line, a long line.
        assert_eq!(
            parse_err("1 2 3\n"),
            "f.txt:1:1: expected 12 (KITTI), 13 (KITTI with frame index) or 8 (TUM) numbers, found 3"
        );
        assert_eq!(
            parse_err(&format!("{ID12}\n1 0 0 0 0 1 0 0 0 0 1\n")),
            "f.txt:2:22: expected 12 numbers (KITTI, as on line 1), found 11"
        );
        assert_eq!(
            parse_err(&format!("{ID12}\n{ID12} 5\n")),
            "f.txt:2:25: expected 12 numbers (KITTI, as on line 1), found 13"
        );
        // A non-number and non-finite values, with their columns.
        assert_eq!(
            parse_err(&format!("{ID12}\n1 0 0 x 0 1 0 0 0 0 1 0\n")),
            "f.txt:2:7: `x` is not a number"
        );
        assert_eq!(
            parse_err("1 0 0 0 0 1 0 NaN 0 0 1 0\n"),
            "f.txt:1:15: `NaN` is not a finite number"
        );
        assert_eq!(
            parse_err("0 1 2 inf 0 0 0 1\n"),
            "f.txt:1:7: `inf` is not a finite number"
        );
        // Empty files.
        assert_eq!(parse_err(""), "f.txt:1:1: empty file: no poses");
        assert_eq!(
            parse_err("# nothing\n\n"),
            "f.txt:3:1: no poses (only blank or comment lines)"
        );
        // Rotations: scaled (not orthonormal), a reflection; leading whitespace shifts the column.
        let e = parse_err(&format!("{ID12}\n  1.00001 0 0 0 0 1 0 0 0 0 1 0\n"));
        assert!(
            e.starts_with("f.txt:2:3: rotation is not orthonormal (max |RᵀR − I| = 2.000e-5"),
            "{e}"
        );
        assert!(!parse_err("1 0 0 0 0 1 0 0 0 0 1.0000009 0\n").is_empty());
        parse_trajectory("1 0 0 0 0 1 0 0 0 0 1.0000004 0\n", "f", FormatHint::Auto).unwrap();
        assert_eq!(
            parse_err("-1 0 0 0 0 1 0 0 0 0 1 0\n"),
            "f.txt:1:1: rotation has determinant −1 (a reflection, not a rotation)"
        );
        // Frame indices and timestamps.
        assert_eq!(
            parse_err(&format!("2.5 {ID12}\n")),
            "f.txt:1:1: frame index `2.5` is not a non-negative integer"
        );
        assert_eq!(
            parse_err(&format!("3 {ID12}\n3 {ID12}\n")),
            "f.txt:2:1: frame index 3 does not increase (previous 3)"
        );
        assert_eq!(
            parse_err("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n"),
            "f.txt:2:1: timestamp 1 goes back in time (previous 2)"
        );
        assert_eq!(
            parse_err("1 0 0 0 0 0 0 2\n"),
            "f.txt:1:9: quaternion is not unit (|q| = 2.000000, tolerance 1e-3)"
        );
    }

    #[test]
    fn missing_file_is_an_io_error_naming_it() {
        let p = Path::new("/nonexistent/vo-metrics/traj.txt");
        let e = read_trajectory(p, FormatHint::Auto)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("/nonexistent/vo-metrics/traj.txt: "), "{e}");
    }

    #[test]
    fn association_by_index() {
        let gt = Trajectory::sequential(sample(6));
        let part = Trajectory {
            t_world_cam: sample(3),
            keys: FrameKeys::Indexed(vec![1, 2, 4]),
        };
        let a = associate(&gt, &part, TUM_MAX_DT).unwrap();
        assert_eq!(a.frame_index, Some(vec![1, 2, 4]));
        assert_eq!(a.t_world_cam_gt[2], gt.t_world_cam[4]);
        assert!(a.is_contiguous(0, 2) && !a.is_contiguous(1, 2));
        assert!(!a.is_contiguous(2, 2) && !a.is_contiguous(0, 0));
        let beyond = Trajectory {
            t_world_cam: sample(1),
            keys: FrameKeys::Indexed(vec![6]),
        };
        let e = associate(&gt, &beyond, TUM_MAX_DT).unwrap_err().to_string();
        assert!(
            e.contains("estimated frame 6 has no ground truth (ground truth frames 0..=5)"),
            "{e}"
        );
        let short = Trajectory::sequential(sample(5));
        let e = associate(&gt, &short, TUM_MAX_DT).unwrap_err().to_string();
        assert!(
            e.starts_with("ground truth has 6 poses but the estimate has 5"),
            "{e}"
        );
    }

    #[test]
    fn association_by_time_takes_nearest_within_tolerance() {
        let gt = Trajectory {
            t_world_cam: sample(5),
            keys: FrameKeys::Stamped(vec![0.0, 0.1, 0.2, 0.3, 0.4]),
        };
        // 0.104 → 0.1; 0.25 has no GT within 0.01; 0.395 → 0.4.
        let pred = Trajectory {
            t_world_cam: sample(3),
            keys: FrameKeys::Stamped(vec![0.104, 0.25, 0.395]),
        };
        let a = associate(&gt, &pred, TUM_MAX_DT).unwrap();
        assert_eq!(a.stamps, Some(vec![0.1, 0.4]));
        assert_eq!(a.t_world_cam_gt[1], gt.t_world_cam[4]);
        assert_eq!(a.t_world_cam_pred[1], pred.t_world_cam[2]);
        let far = Trajectory {
            t_world_cam: sample(1),
            keys: FrameKeys::Stamped(vec![9.0]),
        };
        let e = associate(&gt, &far, TUM_MAX_DT).unwrap_err().to_string();
        assert!(
            e.starts_with("no estimated timestamp lies within 0.01 s"),
            "{e}"
        );
        let e = associate(&gt, &Trajectory::sequential(sample(5)), TUM_MAX_DT)
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot associate a TUM"), "{e}");
    }
}
