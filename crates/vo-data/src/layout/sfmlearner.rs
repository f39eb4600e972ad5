//! SfMLearner's prepared layout (issue 20, docs/protocols.md §6), as the PyTorch port's
//! `prepare_train_data.py` writes it: one folder per scene holding its consecutive frames
//! (`000000.jpg`, …), `cam.txt` (the 3×3 `K` at the frames' size) and optionally `poses.txt`;
//! `train.txt` and `val.txt` at the root list the scene folders, one per line.
//!
//! The original TensorFlow script's format (each sample one image of the snippet's frames side by
//! side, with a `*_cam.txt` per sample) is recognised and refused with that explanation: its
//! frames are not a sequence vo can re-window.

use std::path::Path;

use crate::error::{DataError, Result};
use crate::layout::{open_sequence, SceneSplit};
use crate::loader::FrameSequence;

/// The scene names of a list file, with their 1-based lines.
fn read_list(path: &Path) -> Result<Vec<(usize, String)>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    Ok(crate::odometry::strip_bom(&text)
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim().to_string()))
        .filter(|(_, l)| !l.is_empty())
        .collect())
}

/// Opens the scenes `list` names under `root`.
fn open_listed(root: &Path, list: &Path) -> Result<Vec<FrameSequence>> {
    let mut out = Vec::new();
    for (line, name) in read_list(list)? {
        let dir = root.join(&name);
        if !dir.is_dir() {
            return Err(DataError::parse(
                list,
                line,
                format!("scene folder `{name}` not found in {}", root.display()),
            ));
        }
        let cam = dir.join("cam.txt");
        if !cam.is_file() {
            return Err(missing_cam(&dir));
        }
        out.push(open_sequence(&name, &dir, &cam)?);
    }
    Ok(out)
}

/// The error for a scene without `cam.txt`, explaining the TensorFlow format when it is that.
fn missing_cam(dir: &Path) -> DataError {
    let per_sample = std::fs::read_dir(dir).ok().is_some_and(|rd| {
        rd.flatten()
            .any(|e| e.file_name().to_string_lossy().ends_with("_cam.txt"))
    });
    if per_sample {
        DataError::invalid(
            dir,
            "per-sample *_cam.txt files: this is the TensorFlow SfMLearner format (each sample \
             one image of the snippet's frames side by side), which vo does not read; prepare the \
             data with the PyTorch port's prepare_train_data.py (plain frames and one cam.txt \
             per scene)",
        )
    } else {
        DataError::invalid(dir, "no cam.txt (the scene's 3×3 intrinsics)")
    }
}

/// Opens `root/train.txt`'s scenes for training and `root/val.txt`'s (when present) for
/// validation.
pub fn open(root: &Path) -> Result<SceneSplit> {
    let train_list = root.join("train.txt");
    let train = open_listed(root, &train_list)?;
    if train.is_empty() {
        return Err(DataError::invalid(&train_list, "lists no scene"));
    }
    let val_list = root.join("val.txt");
    let val = if val_list.is_file() {
        open_listed(root, &val_list)?
    } else {
        Vec::new()
    };
    Ok(SceneSplit { train, val })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::tests::write_frames;

    const CAM: &str = "2.0e+01 0 8\n0 2.0e+01 4\n0 0 1\n";

    #[test]
    fn opens_listed_scenes_with_their_intrinsics() {
        let dir = tempfile::tempdir().unwrap();
        for (s, n) in [("a_02", 4), ("b_02", 3), ("c_03", 3)] {
            write_frames(&dir.path().join(s), n, 16, 8);
            std::fs::write(dir.path().join(s).join("cam.txt"), CAM).unwrap();
        }
        std::fs::write(dir.path().join("train.txt"), "a_02\n\nb_02\n").unwrap();
        std::fs::write(dir.path().join("val.txt"), "c_03\n").unwrap();
        let split = open(dir.path()).unwrap();
        let names: Vec<&str> = split.train.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["a_02", "b_02"]);
        assert_eq!(split.train[0].image_paths.len(), 4);
        assert_eq!(split.train[0].intrinsics.cx, 8.0);
        assert_eq!(split.val[0].name, "c_03");
        assert!(split.val[0].t_world_cam.is_none());
    }

    #[test]
    fn missing_scenes_and_tensorflow_samples_are_explained() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("train.txt"), "x\nmissing\n").unwrap();
        write_frames(&dir.path().join("x"), 3, 16, 8);
        std::fs::write(dir.path().join("x").join("cam.txt"), CAM).unwrap();
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(
            msg.contains("train.txt:2:") && msg.contains("`missing` not found"),
            "{msg}"
        );
        std::fs::write(dir.path().join("train.txt"), "x\n").unwrap();
        std::fs::remove_file(dir.path().join("x").join("cam.txt")).unwrap();
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("no cam.txt"), "{msg}");
        std::fs::write(
            dir.path().join("x").join("000000_cam.txt"),
            "1,0,1,0,1,1,0,0,1",
        )
        .unwrap();
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("TensorFlow SfMLearner format"), "{msg}");
        std::fs::write(dir.path().join("x").join("cam.txt"), "1 0 2\n0 1\n0 0 1\n").unwrap();
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("x/cam.txt:3:"), "{msg}");
    }
}
