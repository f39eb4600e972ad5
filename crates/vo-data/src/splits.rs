//! Split files (docs/protocols.md §6): the Eigen test list, scene lists, SfMLearner's static-frame
//! list, and a seeded per-scene train/val split (whole scenes go to one side).

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};

use vo_geometry::rng::Pcg32;

use crate::error::{DataError, Result};

/// One line of an Eigen-style test list: `DATE/DRIVE/image_0X/data/NNNNNNNNNN.png`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct TestFrame {
    /// Recording date, e.g. `2011_09_26`.
    pub date: String,
    /// Drive folder, e.g. `2011_09_26_drive_0002_sync`.
    pub drive: String,
    /// Camera index from `image_0X` (2 for the left colour camera).
    pub camera: usize,
    /// Frame number.
    pub frame: u32,
}

impl TestFrame {
    /// The scene name used by scene lists: the drive without `_sync`.
    pub fn scene(&self) -> &str {
        scene_of_drive(&self.drive)
    }

    /// The image path relative to the raw root.
    pub fn image_path(&self) -> PathBuf {
        PathBuf::from(&self.date)
            .join(&self.drive)
            .join(format!("image_{:02}", self.camera))
            .join("data")
            .join(format!("{:010}.png", self.frame))
    }

    /// The velodyne scan path relative to the raw root.
    pub fn velodyne_path(&self) -> PathBuf {
        PathBuf::from(&self.date)
            .join(&self.drive)
            .join("velodyne_points")
            .join("data")
            .join(format!("{:010}.bin", self.frame))
    }
}

/// A drive name without its `_sync` suffix (`2011_09_26_drive_0002_sync` →
/// `2011_09_26_drive_0002`).
pub fn scene_of_drive(drive: &str) -> &str {
    drive.strip_suffix("_sync").unwrap_or(drive)
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}

/// The non-blank lines of `text`, trimmed, with their 1-based numbers.
fn lines_of(text: &str) -> Vec<(usize, String)> {
    crate::odometry::strip_bom(text)
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim().to_string()))
        .filter(|(_, l)| !l.is_empty())
        .collect()
}

fn parse_test_line(path: &Path, line: usize, text: &str) -> Result<TestFrame> {
    let bad = |why: &str| {
        DataError::parse(
            path,
            line,
            format!("{why}: expected `DATE/DATE_drive_DDDD_sync/image_0X/data/NNNNNNNNNN.png`, found `{text}`"),
        )
    };
    let parts: Vec<&str> = text.split('/').collect();
    if parts.len() != 5 || parts[3] != "data" {
        return Err(bad("wrong number of path parts"));
    }
    let (date, drive, cam, file) = (parts[0], parts[1], parts[2], parts[4]);
    if !drive.starts_with(date) {
        return Err(bad("drive does not start with its date"));
    }
    let camera = cam
        .strip_prefix("image_")
        .and_then(|c| c.parse::<usize>().ok())
        .filter(|&c| c <= 3)
        .ok_or_else(|| bad("camera folder is not image_00..image_03"))?;
    let frame = file
        .strip_suffix(".png")
        .or_else(|| file.strip_suffix(".jpg"))
        .and_then(|f| f.parse::<u32>().ok())
        .ok_or_else(|| bad("file name is not a frame number"))?;
    Ok(TestFrame {
        date: date.to_string(),
        drive: drive.to_string(),
        camera,
        frame,
    })
}

/// Reads an Eigen-style test list (e.g. `test_files_eigen.txt`, 697 lines), in file order.
pub fn read_test_files(path: &Path) -> Result<Vec<TestFrame>> {
    parse_test_files(&read_text(path)?, path)
}

/// Parses test-list text; `path` only names the source in errors.
pub fn parse_test_files(text: &str, path: &Path) -> Result<Vec<TestFrame>> {
    lines_of(text)
        .iter()
        .map(|(n, l)| parse_test_line(path, *n, l))
        .collect()
}

/// Reads a scene list (one `DATE_drive_DDDD` per line, e.g. `test_scenes_eigen.txt`).
pub fn read_scenes(path: &Path) -> Result<Vec<String>> {
    parse_scenes(&read_text(path)?, path)
}

/// Parses scene-list text; `path` only names the source in errors.
pub fn parse_scenes(text: &str, path: &Path) -> Result<Vec<String>> {
    lines_of(text)
        .into_iter()
        .map(|(n, l)| {
            if l.contains(char::is_whitespace) || !l.contains("_drive_") {
                Err(DataError::parse(
                    path,
                    n,
                    format!("expected a scene name like `2011_09_26_drive_0001`, found `{l}`"),
                ))
            } else {
                Ok(scene_of_drive(&l).to_string())
            }
        })
        .collect()
}

/// SfMLearner's static-frame list: lines `DATE DRIVE FRAME` (e.g. `2011_09_26
/// 2011_09_26_drive_0009_sync 0000000386`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StaticFrames {
    frames: HashSet<(String, u32)>,
}

impl StaticFrames {
    /// Reads the list; a line without three fields or with a non-numeric frame is an error.
    pub fn read(path: &Path) -> Result<Self> {
        Self::parse(&read_text(path)?, path)
    }

    /// Parses static-frame text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut frames = HashSet::new();
        for (n, l) in lines_of(text) {
            let f: Vec<&str> = l.split_whitespace().collect();
            let frame = (f.len() == 3)
                .then(|| f[2].parse::<u32>().ok())
                .flatten()
                .ok_or_else(|| {
                    DataError::parse(path, n, format!("expected `DATE DRIVE FRAME`, found `{l}`"))
                })?;
            frames.insert((scene_of_drive(f[1]).to_string(), frame));
        }
        Ok(StaticFrames { frames })
    }

    /// Builds a list from (drive or scene, frame) pairs.
    pub fn from_pairs<'a>(pairs: impl IntoIterator<Item = (&'a str, u32)>) -> Self {
        StaticFrames {
            frames: pairs
                .into_iter()
                .map(|(d, f)| (scene_of_drive(d).to_string(), f))
                .collect(),
        }
    }

    /// Whether frame `frame` of `drive` (with or without `_sync`) is listed as static.
    pub fn contains(&self, drive: &str, frame: u32) -> bool {
        self.frames
            .contains(&(scene_of_drive(drive).to_string(), frame))
    }

    /// Number of listed frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the list is empty.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// Scenes assigned to training and validation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneSplit {
    /// Training scenes, sorted.
    pub train: Vec<String>,
    /// Validation scenes, sorted.
    pub val: Vec<String>,
}

/// Splits whole scenes into train/val: `round(val_fraction · n)` scenes (at least one when the
/// fraction is positive and there are two or more scenes) go to validation, chosen by a
/// Pcg32 shuffle of the sorted, de-duplicated names, so the result depends only on the set and the
/// seed.
pub fn split_scenes(scenes: &[String], val_fraction: f64, seed: u64) -> Result<SceneSplit> {
    if !(0.0..1.0).contains(&val_fraction) {
        return Err(DataError::Config(format!(
            "validation fraction must be in [0, 1), got {val_fraction}"
        )));
    }
    let mut names: Vec<String> = scenes
        .iter()
        .map(|s| scene_of_drive(s).to_string())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let n = names.len();
    let mut n_val = (val_fraction * n as f64).round() as usize;
    if val_fraction > 0.0 && n >= 2 {
        n_val = n_val.clamp(1, n - 1);
    }
    Pcg32::new(seed, 0x5ce7e).shuffle(&mut names);
    let mut val: Vec<String> = names[..n_val].to_vec();
    let mut train: Vec<String> = names[n_val..].to_vec();
    val.sort();
    train.sort();
    Ok(SceneSplit { train, val })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared(rel: &str) -> Option<PathBuf> {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data")
            .join(rel);
        if p.exists() {
            Some(p)
        } else {
            println!("SKIPPED: {} not found", p.display());
            None
        }
    }

    #[test]
    fn eigen_test_split_has_697_frames_from_the_28_test_scenes() {
        let (Some(files), Some(scenes)) = (
            shared("splits/test_files_eigen.txt"),
            shared("splits/test_scenes_eigen.txt"),
        ) else {
            return;
        };
        let frames = read_test_files(&files).unwrap();
        assert_eq!(frames.len(), 697);
        let from_files: BTreeSet<&str> = frames.iter().map(|f| f.scene()).collect();
        let listed = read_scenes(&scenes).unwrap();
        let listed: BTreeSet<&str> = listed.iter().map(|s| s.as_str()).collect();
        assert_eq!(from_files.len(), 28);
        assert_eq!(from_files, listed);
        assert!(frames.iter().all(|f| f.camera == 2));
        let first = &frames[0];
        assert_eq!(
            first.image_path(),
            PathBuf::from("2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png")
        );
        assert_eq!(
            first.velodyne_path(),
            PathBuf::from(
                "2011_09_26/2011_09_26_drive_0002_sync/velodyne_points/data/0000000069.bin"
            )
        );
    }

    #[test]
    fn static_frame_list_parses() {
        let Some(p) = shared("splits/static_frames.txt") else {
            return;
        };
        let s = StaticFrames::read(&p).unwrap();
        assert_eq!(s.len(), 8044);
        assert!(s.contains("2011_09_26_drive_0009_sync", 386));
        assert!(s.contains("2011_09_26_drive_0009", 387));
        assert!(!s.contains("2011_09_26_drive_0009_sync", 388));
        assert!(s.contains("2011_10_03_drive_0058_sync", 27));
    }

    #[test]
    fn bad_split_lines_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("test_files.txt");
        std::fs::write(
            &p,
            "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png\n2011_09_26/x.png\n",
        )
        .unwrap();
        let msg = read_test_files(&p).unwrap_err().to_string();
        assert!(msg.contains("test_files.txt:2:"), "{msg}");
        std::fs::write(
            &p,
            "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/00000000ab.png\n",
        )
        .unwrap();
        let msg = read_test_files(&p).unwrap_err().to_string();
        assert!(
            msg.contains("test_files.txt:1:") && msg.contains("frame number"),
            "{msg}"
        );

        let s = dir.path().join("static.txt");
        std::fs::write(
            &s,
            "2011_09_26 2011_09_26_drive_0009_sync 12\n2011_09_26 drive x\n",
        )
        .unwrap();
        let msg = StaticFrames::read(&s).unwrap_err().to_string();
        assert!(
            msg.contains("static.txt:2:") && msg.contains("DATE DRIVE FRAME"),
            "{msg}"
        );

        let sc = dir.path().join("scenes.txt");
        std::fs::write(&sc, "2011_09_26_drive_0001\nhello world\n").unwrap();
        let msg = read_scenes(&sc).unwrap_err().to_string();
        assert!(msg.contains("scenes.txt:2:"), "{msg}");
        let msg = read_scenes(&dir.path().join("none.txt"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("none.txt"), "{msg}");
    }

    #[test]
    fn scene_split_is_whole_scenes_and_deterministic() {
        let scenes: Vec<String> = (0..20)
            .map(|i| format!("2011_09_26_drive_{i:04}_sync"))
            .collect();
        let a = split_scenes(&scenes, 0.2, 7).unwrap();
        let b = split_scenes(&scenes, 0.2, 7).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.val.len(), 4);
        assert_eq!(a.train.len(), 16);
        let all: BTreeSet<&String> = a.train.iter().chain(&a.val).collect();
        assert_eq!(all.len(), 20);
        // Order of the input does not matter; the seed does.
        let mut rev = scenes.clone();
        rev.reverse();
        assert_eq!(split_scenes(&rev, 0.2, 7).unwrap(), a);
        let others: Vec<SceneSplit> = (8..12)
            .map(|s| split_scenes(&scenes, 0.2, s).unwrap())
            .collect();
        assert!(others.iter().any(|o| o.val != a.val));
        let tiny = split_scenes(&scenes[..2], 0.01, 1).unwrap();
        assert_eq!((tiny.train.len(), tiny.val.len()), (1, 1));
        let msg = split_scenes(&scenes, 1.5, 0).unwrap_err().to_string();
        assert!(msg.contains("validation fraction"), "{msg}");
    }
}
