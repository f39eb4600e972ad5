//! Per-sequence intrinsics files (issue 20, docs/protocols.md §6): SfMLearner's `cam.txt` (the
//! 3×3 `K` at the frames' size, 9 numbers on 3 lines as `numpy.savetxt` writes them, or on one
//! line), or one line `fx fy cx cy`. Numbers are separated by spaces or commas.

use std::path::Path;

use vo_geometry::Intrinsics;

use crate::error::{DataError, Result};

/// How far `K`'s skew and bottom row may be from a pinhole camera's (0; 0 0 1).
const K_TOL: f64 = 1e-6;

/// Reads an intrinsics file (see the module docs); errors name the file and line.
pub fn read_intrinsics_file(path: &Path) -> Result<Intrinsics> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_intrinsics(&text, path)
}

/// Parses intrinsics text; `path` only names the source in errors.
pub fn parse_intrinsics(text: &str, path: &Path) -> Result<Intrinsics> {
    let mut rows: Vec<(usize, Vec<f64>)> = Vec::new();
    for (i, line) in crate::odometry::strip_bom(text).lines().enumerate() {
        let toks: Vec<&str> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .collect();
        if toks.is_empty() {
            continue;
        }
        let mut row = Vec::with_capacity(toks.len());
        for t in toks {
            let v = t
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    DataError::parse(path, i + 1, format!("`{t}` is not a finite number"))
                })?;
            row.push(v);
        }
        rows.push((i + 1, row));
    }
    let shape: Vec<usize> = rows.iter().map(|(_, r)| r.len()).collect();
    let (fx, fy, cx, cy, line) = match shape.as_slice() {
        [4] => {
            let r = &rows[0].1;
            (r[0], r[1], r[2], r[3], rows[0].0)
        }
        [9] => pinhole(path, rows[0].0, &rows[0].1)?,
        [3, 3, 3] => {
            let k: Vec<f64> = rows.iter().flat_map(|(_, r)| r.iter().copied()).collect();
            pinhole(path, rows[0].0, &k)?
        }
        _ => {
            let line = rows.last().map_or(1, |(l, _)| *l);
            return Err(DataError::parse(
                path,
                line,
                format!(
                    "expected a 3×3 intrinsics matrix (3 lines of 3 numbers) or one line \
                     `fx fy cx cy`, found lines of {shape:?} numbers"
                ),
            ));
        }
    };
    if fx <= 0.0 || fy <= 0.0 {
        return Err(DataError::parse(
            path,
            line,
            format!("focal lengths must be positive, found fx = {fx}, fy = {fy}"),
        ));
    }
    Ok(Intrinsics::new(fx, fy, cx, cy))
}

/// `(fx, fy, cx, cy, line)` of a row-major 3×3 `K`, which must be a pinhole camera's.
fn pinhole(path: &Path, line: usize, k: &[f64]) -> Result<(f64, f64, f64, f64, usize)> {
    let off = [k[1], k[3], k[6], k[7], k[8] - 1.0];
    if off.iter().any(|v| v.abs() > K_TOL) {
        return Err(DataError::parse(
            path,
            line,
            format!("not a pinhole intrinsics matrix [fx 0 cx; 0 fy cy; 0 0 1]: found {k:?}"),
        ));
    }
    Ok((k[0], k[4], k[2], k[5], line))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Intrinsics> {
        parse_intrinsics(text, Path::new("scene/cam.txt"))
    }

    #[test]
    fn reads_every_accepted_spelling() {
        let savetxt = "2.415e+02 0.000e+00 2.040e+02\n0.000e+00 2.464e+02 5.900e+01\n\
                       0.000e+00 0.000e+00 1.000e+00\n";
        let k = parse(savetxt).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (241.5, 246.4, 204.0, 59.0));
        let k = parse("241.5,0,204,0,246.4,59,0,0,1\n").unwrap();
        assert_eq!((k.fx, k.cy), (241.5, 59.0));
        let k = parse("\u{feff}\n718.9 718.9 607.2 185.2\n\n").unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (718.9, 718.9, 607.2, 185.2));
    }

    #[test]
    fn malformed_files_name_the_file_and_line() {
        for (text, line, why) in [
            ("1 0 2\n0 x 3\n0 0 1\n", 2, "`x` is not a finite number"),
            ("1 0 2\n0 1 3\n", 2, "found lines of [3, 3] numbers"),
            ("1 0 2\n0 1 3\n0 1 1\n", 1, "not a pinhole"),
            ("0 5 1 1\n", 1, "focal lengths must be positive"),
            ("1 2 nan 4\n", 1, "`nan` is not a finite number"),
            ("", 1, "found lines of [] numbers"),
        ] {
            let msg = parse(text).unwrap_err().to_string();
            assert!(
                msg.starts_with(&format!("scene/cam.txt:{line}:")) && msg.contains(why),
                "{text:?}: {msg}"
            );
        }
        let msg = read_intrinsics_file(Path::new("/nonexistent/cam.txt"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("/nonexistent/cam.txt"), "{msg}");
    }
}
