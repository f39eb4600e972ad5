//! A plain folder of sequence folders (issue 20, docs/protocols.md §6): every sub-folder holding
//! frames (PNG or JPEG, taken in name order) and an intrinsics file (`cam.txt`, or
//! `intrinsics.txt`; see `layout::cam`) is one sequence. Sequences are taken in name order; with
//! two or more the last one is held out for validation.

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::image_io::is_frame_file;
use crate::layout::{open_sequence, SceneSplit};

/// Names the intrinsics file of a sequence folder may have, in the order they are looked for.
pub const INTRINSICS_FILES: [&str; 2] = ["cam.txt", "intrinsics.txt"];

/// The intrinsics file of `dir`, if it has one.
pub fn intrinsics_file(dir: &Path) -> Option<PathBuf> {
    INTRINSICS_FILES
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
}

fn has_frames(dir: &Path) -> bool {
    std::fs::read_dir(dir).ok().is_some_and(|rd| {
        rd.flatten()
            .any(|e| e.path().is_file() && is_frame_file(&e.path()))
    })
}

/// The sub-folders of `root` holding frames and an intrinsics file, sorted by name.
pub fn sequence_dirs(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(root).map_err(|e| DataError::io(root, e))? {
        let p = e.map_err(|e| DataError::io(root, e))?.path();
        if p.is_dir() && intrinsics_file(&p).is_some() && has_frames(&p) {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

/// Opens every sequence folder of `root`; the last (by name) is the validation sequence when
/// there are two or more.
pub fn open(root: &Path) -> Result<SceneSplit> {
    let mut seqs = Vec::new();
    let mut entries: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| DataError::io(root, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    entries.sort();
    for dir in entries {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        match intrinsics_file(&dir) {
            Some(cam) => seqs.push(open_sequence(&name, &dir, &cam)?),
            // A folder of frames without intrinsics is a mistake, anything else is not ours.
            None if has_frames(&dir) => {
                return Err(DataError::invalid(
                    &dir,
                    "frames but no cam.txt or intrinsics.txt (3×3 K, or one line fx fy cx cy)",
                ))
            }
            None => {}
        }
    }
    if seqs.is_empty() {
        return Err(DataError::invalid(
            root,
            "no sequence folder (frames and cam.txt or intrinsics.txt)",
        ));
    }
    // The last sequence by name is held out, when there is another to train on.
    let val = seqs.split_off(seqs.len() - usize::from(seqs.len() >= 2));
    Ok(SceneSplit { train: seqs, val })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::tests::write_frames;

    #[test]
    fn every_sequence_folder_is_a_sequence_and_the_last_validates() {
        let dir = tempfile::tempdir().unwrap();
        for s in ["drive_b", "drive_a", "drive_c"] {
            write_frames(&dir.path().join(s), 3, 12, 6);
        }
        std::fs::write(dir.path().join("drive_a/cam.txt"), "10 11 6 3\n").unwrap();
        std::fs::write(dir.path().join("drive_b/intrinsics.txt"), "10 11 6 3\n").unwrap();
        std::fs::write(
            dir.path().join("drive_c/cam.txt"),
            "10 0 6\n0 11 3\n0 0 1\n",
        )
        .unwrap();
        std::fs::create_dir_all(dir.path().join("notes")).unwrap();
        let split = open(dir.path()).unwrap();
        let names: Vec<&str> = split.train.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["drive_a", "drive_b"]);
        assert_eq!(split.val[0].name, "drive_c");
        assert_eq!(split.val[0].intrinsics.fy, 11.0);
        write_frames(&dir.path().join("drive_d"), 3, 12, 6);
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(
            msg.contains("drive_d") && msg.contains("no cam.txt"),
            "{msg}"
        );
    }

    #[test]
    fn one_sequence_trains_without_validation() {
        let dir = tempfile::tempdir().unwrap();
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("no sequence folder"), "{msg}");
        write_frames(&dir.path().join("only"), 3, 12, 6);
        std::fs::write(dir.path().join("only/cam.txt"), "10 11 6 x\n").unwrap();
        let msg = open(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("only/cam.txt:1:"), "{msg}");
        std::fs::write(dir.path().join("only/cam.txt"), "10 11 6 3\n").unwrap();
        let split = open(dir.path()).unwrap();
        assert_eq!((split.train.len(), split.val.len()), (1, 0));
    }
}
