//! KITTI calibration files (docs/protocols.md §6): a generic `key: values` parser, the odometry
//! `calib.txt`, and the raw `calib_cam_to_cam.txt` / `calib_velo_to_cam.txt`.

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// The value part of one `key: values` line.
#[derive(Debug, Clone, PartialEq)]
pub enum CalibValue {
    /// Every whitespace-separated token parsed as a float.
    Floats(Vec<f64>),
    /// At least one token is not a number: the text after the colon, trimmed.
    Text(String),
}

/// One parsed line: its key, value and 1-based line number.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibEntry {
    /// The text before the first colon, trimmed.
    pub key: String,
    /// The parsed values.
    pub value: CalibValue,
    /// 1-based line number in the file.
    pub line: usize,
}

/// A parsed `key: values` file, remembering where it came from for error messages.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibFile {
    /// The file it was read from.
    pub path: PathBuf,
    /// Its entries in file order.
    pub entries: Vec<CalibEntry>,
}

impl CalibFile {
    /// Reads and parses a calibration file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Parses calibration text; `path` is used only in error messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut entries = Vec::new();
        for (i, raw) in crate::odometry::strip_bom(text).lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, rest)) = line.split_once(':') else {
                return Err(DataError::parse(
                    path,
                    i + 1,
                    format!("expected `key: values`, found `{line}`"),
                ));
            };
            let key = key.trim();
            if key.is_empty() {
                return Err(DataError::parse(path, i + 1, "empty key before `:`"));
            }
            let rest = rest.trim();
            let floats: std::result::Result<Vec<f64>, _> =
                rest.split_whitespace().map(str::parse::<f64>).collect();
            let value = match floats {
                Ok(v) if !v.is_empty() => CalibValue::Floats(v),
                _ => CalibValue::Text(rest.to_string()),
            };
            entries.push(CalibEntry {
                key: key.to_string(),
                value,
                line: i + 1,
            });
        }
        Ok(CalibFile {
            path: path.to_path_buf(),
            entries,
        })
    }

    /// The first entry with this key.
    pub fn get(&self, key: &str) -> Option<&CalibEntry> {
        self.entries.iter().find(|e| e.key == key)
    }

    /// Exactly `N` floats under `key`; a missing key, text or a wrong count is an error.
    pub fn floats<const N: usize>(&self, key: &str) -> Result<[f64; N]> {
        let entry = self.get(key).ok_or_else(|| DataError::MissingKey {
            path: self.path.clone(),
            key: key.to_string(),
        })?;
        match &entry.value {
            CalibValue::Floats(v) if v.len() == N => {
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(DataError::NonFiniteCalib {
                        path: self.path.clone(),
                        line: entry.line,
                        key: key.to_string(),
                    });
                }
                let mut out = [0.0; N];
                out.copy_from_slice(v);
                Ok(out)
            }
            CalibValue::Floats(v) => Err(DataError::parse(
                &self.path,
                entry.line,
                format!("`{key}` has {} values, expected {N}", v.len()),
            )),
            CalibValue::Text(t) => Err(DataError::parse(
                &self.path,
                entry.line,
                format!("`{key}` should be {N} numbers, found `{t}`"),
            )),
        }
    }

    /// A matrix under `key` whose entries at `fx_at` and `fy_at` (row-major) are focal lengths:
    /// a zero or negative one is an error naming the file, line and key.
    pub fn matrix_with_focal<const N: usize>(
        &self,
        key: &str,
        fx_at: usize,
        fy_at: usize,
    ) -> Result<[f64; N]> {
        let m = self.floats::<N>(key)?;
        for (which, at) in [("fx", fx_at), ("fy", fy_at)] {
            let value = m.get(at).copied().unwrap_or(0.0);
            // `floats` has already rejected NaN, so `<=` catches every non-positive focal length.
            if value <= 0.0 {
                return Err(DataError::BadFocal {
                    path: self.path.clone(),
                    line: self.get(key).map_or(0, |e| e.line),
                    key: key.to_string(),
                    which,
                    value,
                });
            }
        }
        Ok(m)
    }

    /// The raw text under `key` (numbers are rendered back as written by `{}`).
    pub fn text(&self, key: &str) -> Result<String> {
        let entry = self.get(key).ok_or_else(|| DataError::MissingKey {
            path: self.path.clone(),
            key: key.to_string(),
        })?;
        Ok(match &entry.value {
            CalibValue::Text(t) => t.clone(),
            CalibValue::Floats(v) => v
                .iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(" "),
        })
    }
}

/// The odometry `sequences/XX/calib.txt`: four 3×4 projection matrices and `Tr` (velodyne → cam0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryCalib {
    /// Left grey camera projection, 3×4 row-major.
    pub p0: [f64; 12],
    /// Right grey camera projection.
    pub p1: [f64; 12],
    /// Left colour camera projection (training images: `image_2`).
    pub p2: [f64; 12],
    /// Right colour camera projection.
    pub p3: [f64; 12],
    /// Velodyne → cam0 rigid transform, 3×4 row-major.
    pub tr: [f64; 12],
}

impl OdometryCalib {
    /// Reads `calib.txt`; missing or truncated matrices are errors naming the file and line.
    pub fn read(path: &Path) -> Result<Self> {
        Self::from_calib(&CalibFile::read(path)?)
    }

    /// Parses `calib.txt` text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        Self::from_calib(&CalibFile::parse(text, path)?)
    }

    /// The matrices of an already parsed `calib.txt`.
    pub fn from_calib(f: &CalibFile) -> Result<Self> {
        Ok(OdometryCalib {
            p0: f.matrix_with_focal("P0", 0, 5)?,
            p1: f.matrix_with_focal("P1", 0, 5)?,
            p2: f.matrix_with_focal("P2", 0, 5)?,
            p3: f.matrix_with_focal("P3", 0, 5)?,
            tr: f.floats("Tr")?,
        })
    }

    /// The projection matrix of camera `cam` (0..=3).
    pub fn projection(&self, cam: usize) -> Option<&[f64; 12]> {
        [&self.p0, &self.p1, &self.p2, &self.p3].get(cam).copied()
    }
}

/// The calibration of one camera in `calib_cam_to_cam.txt` (suffix `_0X`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraCalib {
    /// Image size before rectification (width, height).
    pub s: [f64; 2],
    /// Intrinsics before rectification, 3×3 row-major.
    pub k: [f64; 9],
    /// Distortion coefficients.
    pub d: [f64; 5],
    /// Rotation from cam0 to this camera, 3×3 row-major.
    pub r: [f64; 9],
    /// Translation from cam0 to this camera.
    pub t: [f64; 3],
    /// Image size after rectification (width, height).
    pub s_rect: [f64; 2],
    /// Rectifying rotation, 3×3 row-major.
    pub r_rect: [f64; 9],
    /// Projection after rectification, 3×4 row-major.
    pub p_rect: [f64; 12],
}

/// Every field of a raw-data `calib_cam_to_cam.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct CamToCam {
    /// When the calibration was made (text as in the file).
    pub calib_time: String,
    /// Checkerboard corner distance in metres.
    pub corner_dist: f64,
    /// Cameras 00..03.
    pub cams: [CameraCalib; 4],
}

impl CamToCam {
    /// Reads `calib_cam_to_cam.txt`.
    pub fn read(path: &Path) -> Result<Self> {
        Self::from_calib(&CalibFile::read(path)?)
    }

    /// Parses `calib_cam_to_cam.txt` text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        Self::from_calib(&CalibFile::parse(text, path)?)
    }

    /// The fields of an already parsed `calib_cam_to_cam.txt`.
    pub fn from_calib(f: &CalibFile) -> Result<Self> {
        let cam = |i: usize| -> Result<CameraCalib> {
            let k = |name: &str| format!("{name}_{i:02}");
            Ok(CameraCalib {
                s: f.floats(&k("S"))?,
                k: f.matrix_with_focal(&k("K"), 0, 4)?,
                d: f.floats(&k("D"))?,
                r: f.floats(&k("R"))?,
                t: f.floats(&k("T"))?,
                s_rect: f.floats(&k("S_rect"))?,
                r_rect: f.floats(&k("R_rect"))?,
                p_rect: f.matrix_with_focal(&k("P_rect"), 0, 5)?,
            })
        };
        let [corner_dist] = f.floats::<1>("corner_dist")?;
        Ok(CamToCam {
            calib_time: f.text("calib_time")?,
            corner_dist,
            cams: [cam(0)?, cam(1)?, cam(2)?, cam(3)?],
        })
    }
}

/// A raw-data `calib_velo_to_cam.txt`: velodyne → unrectified cam0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VeloToCam {
    /// Rotation, 3×3 row-major.
    pub r: [f64; 9],
    /// Translation in metres.
    pub t: [f64; 3],
}

impl VeloToCam {
    /// Reads `calib_velo_to_cam.txt`.
    pub fn read(path: &Path) -> Result<Self> {
        Self::from_calib(&CalibFile::read(path)?)
    }

    /// Parses `calib_velo_to_cam.txt` text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        Self::from_calib(&CalibFile::parse(text, path)?)
    }

    /// The fields of an already parsed `calib_velo_to_cam.txt`.
    pub fn from_calib(f: &CalibFile) -> Result<Self> {
        Ok(VeloToCam {
            r: f.floats("R")?,
            t: f.floats("T")?,
        })
    }
}

/// The calibration of one raw-data date folder.
#[derive(Debug, Clone, PartialEq)]
pub struct RawCalib {
    /// `calib_cam_to_cam.txt`.
    pub cam_to_cam: CamToCam,
    /// `calib_velo_to_cam.txt`.
    pub velo_to_cam: VeloToCam,
}

impl RawCalib {
    /// Reads both calibration files of `root/DATE/`.
    pub fn read(date_dir: &Path) -> Result<Self> {
        Ok(RawCalib {
            cam_to_cam: CamToCam::read(&date_dir.join("calib_cam_to_cam.txt"))?,
            velo_to_cam: VeloToCam::read(&date_dir.join("calib_velo_to_cam.txt"))?,
        })
    }

    /// `P_rect_0cam · R_rect_00 (4×4) · [R|T]_velo→cam` as a 3×4 row-major matrix (§7).
    pub fn velo_to_image(&self, cam: usize) -> Option<[f64; 12]> {
        let p = self.cam_to_cam.cams.get(cam)?.p_rect;
        let rr = self.cam_to_cam.cams[0].r_rect;
        let (r, t) = (self.velo_to_cam.r, self.velo_to_cam.t);
        // 4×4 [R|T] with homogeneous row.
        let mut vc = [[0.0f64; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                vc[i][j] = r[3 * i + j];
            }
            vc[i][3] = t[i];
        }
        vc[3][3] = 1.0;
        let mut rect = [[0.0f64; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                rect[i][j] = rr[3 * i + j];
            }
        }
        rect[3][3] = 1.0;
        let mut rect_vc = [[0.0f64; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                rect_vc[i][j] = (0..4).map(|k| rect[i][k] * vc[k][j]).sum();
            }
        }
        let mut out = [0.0f64; 12];
        for i in 0..3 {
            for j in 0..4 {
                out[4 * i + j] = (0..4).map(|k| p[4 * i + k] * rect_vc[k][j]).sum();
            }
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ODO: &str = "P0: 7.18856e+02 0 6.071928e+02 0 0 7.18856e+02 1.852157e+02 0 0 0 1 0\n\
P1: 7.18856e+02 0 6.071928e+02 -3.861448e+02 0 7.18856e+02 1.852157e+02 0 0 0 1 0\n\
P2: 7.18856e+02 0 6.071928e+02 4.538225e+01 0 7.18856e+02 1.852157e+02 -1.130887e-01 0 0 1 3.779761e-03\n\
P3: 7.18856e+02 0 6.071928e+02 -3.372877e+02 0 7.18856e+02 1.852157e+02 2.369057e+00 0 0 1 4.915215e-03\n\
Tr: 4.27e-04 -9.99e-01 -8.08e-03 -1.19e-02 -7.21e-03 8.08e-03 -9.99e-01 -5.40e-02 9.99e-01 4.85e-04 -7.21e-03 -2.92e-01\n";

    #[test]
    fn generic_parser_floats_and_text() {
        let f = CalibFile::parse(
            "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n\nS_00: 1.392e+03 5.12e+02\n",
            Path::new("x.txt"),
        )
        .unwrap();
        assert_eq!(f.entries.len(), 3);
        assert_eq!(
            f.get("calib_time").unwrap().value,
            CalibValue::Text("09-Jan-2012 13:57:47".into())
        );
        assert_eq!(f.floats::<1>("corner_dist").unwrap(), [0.0995]);
        assert_eq!(f.floats::<2>("S_00").unwrap(), [1392.0, 512.0]);
        assert_eq!(f.get("S_00").unwrap().line, 4);
    }

    #[test]
    fn odometry_calib_reads_p2() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        std::fs::write(&p, ODO).unwrap();
        let c = OdometryCalib::read(&p).unwrap();
        assert_eq!(c.p2[0], 718.856);
        assert_eq!(c.p2[2], 607.1928);
        assert_eq!(c.p2[6], 185.2157);
        assert_eq!(c.tr[11], -0.292);
        assert_eq!(c.projection(2), Some(&c.p2));
        assert!(c.projection(4).is_none());
    }

    #[test]
    fn missing_and_truncated_calib_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        let no_tr: String = ODO.lines().take(4).map(|l| format!("{l}\n")).collect();
        std::fs::write(&p, no_tr).unwrap();
        let msg = OdometryCalib::read(&p).unwrap_err().to_string();
        assert!(
            msg.contains("calib.txt") && msg.contains("missing key `Tr`"),
            "{msg}"
        );

        let truncated = ODO.replace("4.538225e+01 0 7.18856e+02", "4.538225e+01");
        std::fs::write(&p, truncated).unwrap();
        let msg = OdometryCalib::read(&p).unwrap_err().to_string();
        assert!(
            msg.contains("calib.txt:3:") && msg.contains("10 values, expected 12"),
            "{msg}"
        );

        let text = ODO.replace("P1: 7.18856e+02", "P1: abc");
        std::fs::write(&p, text).unwrap();
        let msg = OdometryCalib::read(&p).unwrap_err().to_string();
        assert!(
            msg.contains("calib.txt:2:") && msg.contains("should be 12 numbers"),
            "{msg}"
        );

        std::fs::write(&p, "P0 1 2 3\n").unwrap();
        let msg = OdometryCalib::read(&p).unwrap_err().to_string();
        assert!(
            msg.contains("calib.txt:1:") && msg.contains("key: values"),
            "{msg}"
        );

        let missing = dir.path().join("nope.txt");
        let msg = OdometryCalib::read(&missing).unwrap_err().to_string();
        assert!(msg.contains("nope.txt"), "{msg}");
    }

    #[test]
    fn velo_to_image_composes_in_order() {
        let ident9 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let cam = CameraCalib {
            s: [100.0, 50.0],
            k: ident9,
            d: [0.0; 5],
            r: ident9,
            t: [0.0; 3],
            s_rect: [100.0, 50.0],
            // 90° about z, to make the order observable.
            r_rect: [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            p_rect: [10.0, 0.0, 5.0, 1.0, 0.0, 20.0, 6.0, 2.0, 0.0, 0.0, 1.0, 3.0],
        };
        let calib = RawCalib {
            cam_to_cam: CamToCam {
                calib_time: String::new(),
                corner_dist: 0.1,
                cams: [cam; 4],
            },
            velo_to_cam: VeloToCam {
                r: ident9,
                t: [1.0, 2.0, 3.0],
            },
        };
        let m = calib.velo_to_image(2).unwrap();
        // Hand computation of P · Rrect · [I|t] applied to X = (1, 1, 1, 1):
        // [I|t]X = (2, 3, 4); Rrect · (2,3,4) = (-3, 2, 4); P · (-3,2,4,1) = (-30+20+1, 40+24+2,
        // 4+3).
        let x = [1.0, 1.0, 1.0, 1.0];
        let y: Vec<f64> = (0..3)
            .map(|i| (0..4).map(|j| m[4 * i + j] * x[j]).sum())
            .collect();
        assert_eq!(y, vec![-9.0, 66.0, 7.0]);
        assert!(calib.velo_to_image(4).is_none());
    }
}
