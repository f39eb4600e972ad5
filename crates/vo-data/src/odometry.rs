//! KITTI odometry sequences (docs/protocols.md §6): `sequences/XX/{image_2/%06d.png, calib.txt,
//! times.txt}` and the optional ground truth `poses/XX.txt` (sequences 00–10 only).

use std::path::{Path, PathBuf};

use vo_geometry::{Intrinsics, Se3};

use crate::calib::OdometryCalib;
use crate::error::{DataError, Result};
use crate::image_io::{load_rgb, RgbImage};

/// The text without a leading UTF-8 byte-order mark (as Windows editors save).
pub(crate) fn strip_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

/// Whitespace-separated tokens of `line` with their 1-based character columns.
fn tokens_with_columns(line: &str) -> impl Iterator<Item = (usize, &str)> {
    let mut rest = line;
    let mut column = 1;
    std::iter::from_fn(move || {
        let lead = rest.len() - rest.trim_start().len();
        column += rest[..lead].chars().count();
        rest = &rest[lead..];
        if rest.is_empty() {
            return None;
        }
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        let (tok, tail) = rest.split_at(end);
        let at = column;
        column += tok.chars().count();
        rest = tail;
        Some((at, tok))
    })
}

/// Reads a KITTI trajectory: one 3×4 row-major matrix (12 numbers) per line, as `T_{0←i}`.
pub fn read_kitti_poses(path: &Path) -> Result<Vec<Se3>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_kitti_poses(&text, path)
}

/// Parses KITTI trajectory text; `path` only names the source in errors. Every number must be
/// finite and every rotation orthonormal within `vo_geometry::validate::ORTHONORMAL_TOL`, the
/// checks of vo-metrics' file-mode reader.
pub fn parse_kitti_poses(text: &str, path: &Path) -> Result<Vec<Se3>> {
    let mut out = Vec::new();
    for (i, line) in strip_bom(text).lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let mut row = [0.0; 12];
        let mut n = 0;
        for (column, tok) in tokens_with_columns(line) {
            let at = |msg: String| DataError::ParseAt {
                path: path.to_path_buf(),
                line: i + 1,
                column,
                msg,
            };
            let v: f64 = tok
                .parse()
                .map_err(|_| at(format!("`{tok}` is not a number")))?;
            if !v.is_finite() {
                return Err(at(format!("`{tok}` is not a finite number")));
            }
            if n < 12 {
                row[n] = v;
            }
            n += 1;
        }
        if n != 12 {
            return Err(DataError::parse(
                path,
                i + 1,
                format!("expected 12 numbers (3×4 row-major), found {n}"),
            ));
        }
        let t_world_cam = vo_geometry::validate::checked_kitti_row(&row).map_err(|source| {
            DataError::BadPose {
                path: path.to_path_buf(),
                line: i + 1,
                source,
            }
        })?;
        out.push(t_world_cam);
    }
    Ok(out)
}

/// Reads `times.txt`: one timestamp in seconds per line.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_times(&text, path)
}

/// Parses `times.txt` text; `path` only names the source in errors. Times must be finite and
/// strictly increasing (a repeated or backward stamp breaks TUM export and association).
pub fn parse_times(text: &str, path: &Path) -> Result<Vec<f64>> {
    let mut out: Vec<f64> = Vec::new();
    for (i, l) in strip_bom(text).lines().enumerate() {
        let tok = l.trim();
        if tok.is_empty() {
            continue;
        }
        let t: f64 = tok.parse().map_err(|_| {
            DataError::parse(path, i + 1, format!("`{tok}` is not a time in seconds"))
        })?;
        if !t.is_finite() {
            return Err(DataError::parse(
                path,
                i + 1,
                format!("`{tok}` is not a finite time in seconds"),
            ));
        }
        if let Some(&previous) = out.last() {
            if t <= previous {
                return Err(DataError::TimeNotIncreasing {
                    path: path.to_path_buf(),
                    line: i + 1,
                    time: t,
                    previous,
                });
            }
        }
        out.push(t);
    }
    Ok(out)
}

/// Counts the contiguous frames `0..n` named by `name_of(i)` in `dir`; a gap is an error naming
/// the first missing file.
pub(crate) fn count_contiguous_frames(
    dir: &Path,
    parse_name: impl Fn(&str) -> Option<usize>,
    name_of: impl Fn(usize) -> String,
) -> Result<usize> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut idx = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        if let Some(i) = entry.file_name().to_str().and_then(&parse_name) {
            idx.push(i);
        }
    }
    idx.sort_unstable();
    for (expect, &got) in idx.iter().enumerate() {
        if got != expect {
            return Err(DataError::invalid(
                dir.join(name_of(expect)),
                "missing frame (frames must be numbered 0, 1, 2, … without gaps)",
            ));
        }
    }
    Ok(idx.len())
}

/// One odometry sequence with its calibration, timestamps and (when present) GT poses.
#[derive(Debug, Clone)]
pub struct OdometrySequence {
    name: String,
    dir: PathBuf,
    calib: OdometryCalib,
    times: Vec<f64>,
    len: usize,
    /// The frames' extension (`png`, or `jpg`/`jpeg` for KITTI stored as JPEG).
    ext: &'static str,
    poses: Option<Vec<Se3>>,
    poses_path: PathBuf,
}

impl OdometrySequence {
    /// Opens `root/sequences/<seq>` and `root/poses/<seq>.txt` (if it exists), checking that the
    /// number of images, timestamps and poses agree.
    pub fn open(root: &Path, seq: &str) -> Result<Self> {
        let dir = root.join("sequences").join(seq);
        let calib = OdometryCalib::read(&dir.join("calib.txt"))?;
        let times_path = dir.join("times.txt");
        let times = read_times(&times_path)?;
        let image_dir = dir.join("image_2");
        let ext = crate::image_io::frame_extension(&image_dir, "000000");
        let len = count_contiguous_frames(
            &image_dir,
            |n| {
                let stem = n.strip_suffix(ext)?.strip_suffix('.')?;
                (stem.len() == 6).then(|| stem.parse().ok()).flatten()
            },
            |i| format!("{i:06}.{ext}"),
        )?;
        if len == 0 {
            return Err(DataError::invalid(
                &image_dir,
                "no %06d.png (or .jpg) images",
            ));
        }
        if times.len() != len {
            return Err(DataError::invalid(
                &times_path,
                format!(
                    "{} timestamps but {len} images in {}",
                    times.len(),
                    image_dir.display()
                ),
            ));
        }
        let poses_path = root.join("poses").join(format!("{seq}.txt"));
        let poses = if poses_path.exists() {
            let p = read_kitti_poses(&poses_path)?;
            if p.len() != len {
                let which = if len < p.len() {
                    "fewer images than poses"
                } else {
                    "fewer poses than images"
                };
                return Err(DataError::invalid(
                    &poses_path,
                    format!(
                        "{which}: {} poses but {len} images in {}",
                        p.len(),
                        image_dir.display()
                    ),
                ));
            }
            Some(p)
        } else {
            None
        };
        Ok(OdometrySequence {
            name: seq.to_string(),
            dir,
            calib,
            times,
            len,
            ext,
            poses,
            poses_path,
        })
    }

    /// The sequence name, e.g. `09`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the sequence has no frames (never true for an opened sequence).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Path of colour image `i` (`image_2/%06d.png`, or `.jpg` where the sequence is JPEG).
    pub fn image_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("image_2")
            .join(format!("{i:06}.{}", self.ext))
    }

    /// Decodes colour image `i`.
    pub fn load_image(&self, i: usize) -> Result<RgbImage> {
        load_rgb(&self.image_path(i))
    }

    /// Timestamps in seconds, one per frame.
    pub fn times(&self) -> &[f64] {
        &self.times
    }

    /// The whole `calib.txt`.
    pub fn calib(&self) -> &OdometryCalib {
        &self.calib
    }

    /// Intrinsics of the colour camera `image_2` (`P2[:3,:3]`) at full resolution.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::from_projection(&self.calib.p2)
    }

    /// GT poses `t_world_cam = T_{0←i}`, when `poses/XX.txt` exists.
    pub fn gt_poses(&self) -> Option<Vec<Se3>> {
        self.poses.clone()
    }

    /// Where the GT poses are (or would be) read from.
    pub fn poses_path(&self) -> &Path {
        &self.poses_path
    }
}

/// Which KITTI raw drive and frame range each odometry sequence 00–10 was cut from
/// (from the odometry development kit's readme): `(sequence, drive, first frame, last frame)`.
pub const ODOMETRY_TO_RAW: [(&str, &str, u32, u32); 11] = [
    ("00", "2011_10_03_drive_0027", 0, 4540),
    ("01", "2011_10_03_drive_0042", 0, 1100),
    ("02", "2011_10_03_drive_0034", 0, 4660),
    ("03", "2011_09_26_drive_0067", 0, 800),
    ("04", "2011_09_30_drive_0016", 0, 270),
    ("05", "2011_09_30_drive_0018", 0, 2760),
    ("06", "2011_09_30_drive_0020", 0, 1100),
    ("07", "2011_09_30_drive_0027", 0, 1100),
    ("08", "2011_09_30_drive_0028", 1100, 5170),
    ("09", "2011_09_30_drive_0033", 0, 1590),
    ("10", "2011_09_30_drive_0034", 0, 1200),
];

/// The raw drive (without `_sync`) and frame number of odometry frame `i` of `seq`, for 00–10.
pub fn odometry_frame_to_raw(seq: &str, i: usize) -> Option<(&'static str, u32)> {
    ODOMETRY_TO_RAW
        .iter()
        .find(|(s, ..)| *s == seq)
        .and_then(|&(_, drive, first, last)| {
            let f = first + i as u32;
            (f <= last).then_some((drive, f))
        })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) const CALIB: &str = "P0: 7.18856e+02 0 6.071928e+02 0 0 7.18856e+02 1.852157e+02 0 0 0 1 0\n\
P1: 7.18856e+02 0 6.071928e+02 -3.861448e+02 0 7.18856e+02 1.852157e+02 0 0 0 1 0\n\
P2: 7.18856e+02 0 6.071928e+02 4.538225e+01 0 7.18856e+02 1.852157e+02 -1.130887e-01 0 0 1 3.779761e-03\n\
P3: 7.18856e+02 0 6.071928e+02 -3.372877e+02 0 7.18856e+02 1.852157e+02 2.369057e+00 0 0 1 4.915215e-03\n\
Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n";

    /// Writes a tiny odometry sequence: `n` images of `w`×`h` whose pixel values encode the frame
    /// index (red = 10·i + x, green = y, blue = 0), and poses moving `step(i)` metres along z.
    pub(crate) fn write_sequence(
        root: &Path,
        seq: &str,
        n: usize,
        w: u32,
        h: u32,
        step: Option<&dyn Fn(usize) -> f64>,
    ) {
        let dir = root.join("sequences").join(seq);
        std::fs::create_dir_all(dir.join("image_2")).unwrap();
        std::fs::write(dir.join("calib.txt"), CALIB).unwrap();
        let times: String = (0..n).map(|i| format!("{:e}\n", i as f64 / 10.0)).collect();
        std::fs::write(dir.join("times.txt"), times).unwrap();
        for i in 0..n {
            let img = image::RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([(10 * i as u32 + x).min(255) as u8, y as u8, 0])
            });
            img.save(dir.join("image_2").join(format!("{i:06}.png")))
                .unwrap();
        }
        if let Some(step) = step {
            std::fs::create_dir_all(root.join("poses")).unwrap();
            let mut z = 0.0;
            let mut text = String::new();
            for i in 0..n {
                if i > 0 {
                    z += step(i);
                }
                text += &format!("1 0 0 0 0 1 0 0 0 0 1 {z:e}\n");
            }
            std::fs::write(root.join("poses").join(format!("{seq}.txt")), text).unwrap();
        }
    }

    /// Re-encodes every PNG of `dir` as a JPEG (quality 95) and deletes the PNG.
    pub(crate) fn pngs_to_jpegs(dir: &Path) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "png") {
                let img = image::open(&p).unwrap().to_rgb8();
                let out = std::fs::File::create(p.with_extension("jpg")).unwrap();
                image::codecs::jpeg::JpegEncoder::new_with_quality(out, 95)
                    .encode_image(&img)
                    .unwrap();
                std::fs::remove_file(&p).unwrap();
            }
        }
    }

    #[test]
    fn opens_a_jpeg_sequence() {
        let dir = tempfile::tempdir().unwrap();
        write_sequence(dir.path(), "03", 3, 16, 8, None);
        let image_dir = dir.path().join("sequences/03/image_2");
        pngs_to_jpegs(&image_dir);
        let s = OdometrySequence::open(dir.path(), "03").unwrap();
        assert_eq!(s.len(), 3);
        assert!(s.image_path(1).ends_with("image_2/000001.jpg"));
        assert_eq!(s.load_image(2).unwrap().width, 16);
        std::fs::remove_file(image_dir.join("000001.jpg")).unwrap();
        let msg = OdometrySequence::open(dir.path(), "03")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("000001.jpg") && msg.contains("missing frame"),
            "{msg}"
        );
    }

    #[test]
    fn opens_a_sequence() {
        let dir = tempfile::tempdir().unwrap();
        write_sequence(dir.path(), "09", 4, 8, 4, Some(&|_| 1.0));
        let s = OdometrySequence::open(dir.path(), "09").unwrap();
        assert_eq!(s.len(), 4);
        assert_eq!(s.name(), "09");
        assert_eq!(s.times()[3], 0.3);
        let k = s.intrinsics();
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy),
            (718.856, 718.856, 607.1928, 185.2157)
        );
        assert!(s.image_path(2).ends_with("sequences/09/image_2/000002.png"));
        let img = s.load_image(2).unwrap();
        assert_eq!((img.width, img.height), (8, 4));
        assert!((img.get(0, 0, 1) - 21.0 / 255.0).abs() < 1e-6);
        let poses = s.gt_poses().unwrap();
        assert_eq!(poses.len(), 4);
        assert_eq!(poses[3].translation.z, 3.0);
        // No poses file: still opens.
        write_sequence(dir.path(), "11", 2, 8, 4, None);
        assert!(OdometrySequence::open(dir.path(), "11")
            .unwrap()
            .gt_poses()
            .is_none());
    }

    #[test]
    fn inconsistent_sequences_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        write_sequence(dir.path(), "00", 3, 4, 2, Some(&|_| 1.0));
        let poses = dir.path().join("poses/00.txt");
        let mut text = std::fs::read_to_string(&poses).unwrap();
        text += "1 0 0 0 0 1 0 0 0 0 1 9\n";
        std::fs::write(&poses, &text).unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("poses/00.txt") && msg.contains("fewer images than poses"),
            "{msg}"
        );

        std::fs::write(&poses, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 x 0 0 1 0\n").unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("poses/00.txt:2:") && msg.contains("`x` is not a number"),
            "{msg}"
        );
        std::fs::write(&poses, "1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("poses/00.txt:1:") && msg.contains("found 11"),
            "{msg}"
        );
        std::fs::remove_file(&poses).unwrap();

        let times = dir.path().join("sequences/00/times.txt");
        std::fs::write(&times, "0.0\nabc\n0.2\n").unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("times.txt:2:"), "{msg}");
        std::fs::write(&times, "0.0\n0.1\n").unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("times.txt") && msg.contains("2 timestamps but 3 images"),
            "{msg}"
        );
        std::fs::write(&times, "0.0\n0.1\n0.2\n").unwrap();

        std::fs::remove_file(dir.path().join("sequences/00/image_2/000001.png")).unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("000001.png") && msg.contains("missing frame"),
            "{msg}"
        );

        std::fs::remove_file(dir.path().join("sequences/00/calib.txt")).unwrap();
        let msg = OdometrySequence::open(dir.path(), "00")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("calib.txt"), "{msg}");
        let msg = OdometrySequence::open(dir.path(), "05")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("sequences/05"), "{msg}");
    }

    #[test]
    fn real_kitti_poses_parse() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/kitti_odometry_poses/09.txt");
        if !p.exists() {
            println!("SKIPPED: {} not found", p.display());
            return;
        }
        let poses = read_kitti_poses(&p).unwrap();
        assert_eq!(poses.len(), 1591);
        assert_eq!(
            (poses[0].rotation[(0, 0)], poses[0].translation.z),
            (1.0, 2.220446e-16)
        );
        assert_eq!(poses[1].translation.x, 2.138869e-02);
    }

    #[test]
    fn odometry_to_raw_mapping() {
        assert_eq!(
            odometry_frame_to_raw("08", 0),
            Some(("2011_09_30_drive_0028", 1100))
        );
        assert_eq!(
            odometry_frame_to_raw("09", 1590),
            Some(("2011_09_30_drive_0033", 1590))
        );
        assert_eq!(odometry_frame_to_raw("09", 1591), None);
        assert_eq!(odometry_frame_to_raw("11", 0), None);
    }
}
