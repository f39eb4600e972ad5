//! Dataset layouts besides KITTI's (issue 20, docs/protocols.md §6): SfMLearner's prepared scenes
//! and a plain folder of sequence folders, each a set of [`FrameSequence`]s with per-sequence
//! intrinsics (`cam.txt`) and, where the data has them, GT poses. The loader takes the sequences
//! as it takes KITTI's: it resizes and crops the frames and scales `K` to match.
//!
//! - `cam`: the intrinsics files (`cam.txt`: a 3×3 matrix, or one line `fx fy cx cy`).
//! - `sfmlearner`: scene folders listed by `train.txt` / `val.txt`.
//! - `folders`: every sub-folder holding frames and an intrinsics file is a sequence.

pub mod cam;
pub mod folders;
pub mod sfmlearner;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::image_io::is_frame_file;
use crate::loader::FrameSequence;

pub use cam::read_intrinsics_file;

/// How a `--data` folder is organised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// KITTI odometry (`sequences/XX/image_2`, `poses/XX.txt`) or a synthetic world.
    #[default]
    Kitti,
    /// SfMLearner's prepared data: scene folders with `cam.txt`, listed by `train.txt` / `val.txt`.
    Sfmlearner,
    /// A folder of sequence folders, each with frames and `cam.txt` (or `intrinsics.txt`).
    Folders,
}

impl Layout {
    /// The layout's name as `--layout` and `config.json` spell it.
    pub fn name(self) -> &'static str {
        match self {
            Layout::Kitti => "kitti",
            Layout::Sfmlearner => "sfmlearner",
            Layout::Folders => "folders",
        }
    }

    /// Parses `kitti`, `sfmlearner` or `folders`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "kitti" => Some(Layout::Kitti),
            "sfmlearner" => Some(Layout::Sfmlearner),
            "folders" => Some(Layout::Folders),
            _ => None,
        }
    }

    /// The layout of `root`: KITTI when it holds `sequences/` (or is a synthetic world),
    /// SfMLearner when it holds `train.txt`, folders when a sub-folder holds frames and an
    /// intrinsics file; otherwise an error saying what was looked for.
    pub fn detect(root: &Path) -> Result<Self> {
        if root.join("synth.json").is_file()
            || root.join("sequences").is_dir()
            || root.join("odometry").join("sequences").is_dir()
        {
            return Ok(Layout::Kitti);
        }
        if root.join("train.txt").is_file() {
            return Ok(Layout::Sfmlearner);
        }
        if !folders::sequence_dirs(root)?.is_empty() {
            return Ok(Layout::Folders);
        }
        Err(DataError::invalid(
            root,
            "no dataset layout recognised: expected KITTI odometry (sequences/), SfMLearner's \
             prepared data (train.txt and scene folders with cam.txt) or a folder of sequence \
             folders (frames and cam.txt in each)",
        ))
    }
}

/// A dataset's sequences split for training and validation.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSplit {
    /// Sequences snippets are drawn from.
    pub train: Vec<FrameSequence>,
    /// Held-out sequences validation reads.
    pub val: Vec<FrameSequence>,
}

/// Opens the train / validation sequences of `root` in a non-KITTI `layout`.
pub fn open_split(root: &Path, layout: Layout) -> Result<SceneSplit> {
    match layout {
        Layout::Sfmlearner => sfmlearner::open(root),
        Layout::Folders => folders::open(root),
        Layout::Kitti => Err(DataError::Config(
            "KITTI data is opened by sequence name (vo_data::odometry), not as a scene split"
                .into(),
        )),
    }
}

/// The frame files of `dir` (PNG or JPEG), sorted by name.
pub fn frame_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let p = e.map_err(|e| DataError::io(dir, e))?.path();
        if p.is_file() && is_frame_file(&p) {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

/// One sequence folder: its sorted frames, the intrinsics from `cam_file`, and `poses.txt`
/// (KITTI format, one pose per frame) when present.
pub(crate) fn open_sequence(name: &str, dir: &Path, cam_file: &Path) -> Result<FrameSequence> {
    let image_paths = frame_files(dir)?;
    if image_paths.is_empty() {
        return Err(DataError::invalid(dir, "no .png or .jpg frames"));
    }
    let intrinsics = read_intrinsics_file(cam_file)?;
    let poses_path = dir.join("poses.txt");
    let t_world_cam = if poses_path.is_file() {
        let poses = crate::odometry::read_kitti_poses(&poses_path)?;
        if poses.len() != image_paths.len() {
            return Err(DataError::invalid(
                &poses_path,
                format!(
                    "{} poses but {} frames in {}",
                    poses.len(),
                    image_paths.len(),
                    dir.display()
                ),
            ));
        }
        Some(poses)
    } else {
        None
    };
    Ok(FrameSequence {
        name: name.to_string(),
        image_paths,
        intrinsics,
        t_world_cam,
        raw_frames: None,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Writes `n` `w`×`h` PNG frames (red = 10·i + x) into `dir` as `%06d.png`.
    pub(crate) fn write_frames(dir: &Path, n: usize, w: u32, h: u32) {
        std::fs::create_dir_all(dir).unwrap();
        for i in 0..n {
            image::RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([(10 * i as u32 + x).min(255) as u8, y as u8, 0])
            })
            .save(dir.join(format!("{i:06}.png")))
            .unwrap();
        }
    }

    #[test]
    fn layouts_are_detected_and_named() {
        let dir = tempfile::tempdir().unwrap();
        let msg = Layout::detect(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("no dataset layout recognised"), "{msg}");
        let seq = dir.path().join("walk");
        write_frames(&seq, 3, 8, 4);
        std::fs::write(seq.join("cam.txt"), "10 10 4 2\n").unwrap();
        assert_eq!(Layout::detect(dir.path()).unwrap(), Layout::Folders);
        std::fs::write(dir.path().join("train.txt"), "walk\n").unwrap();
        assert_eq!(Layout::detect(dir.path()).unwrap(), Layout::Sfmlearner);
        std::fs::create_dir_all(dir.path().join("sequences")).unwrap();
        assert_eq!(Layout::detect(dir.path()).unwrap(), Layout::Kitti);
        for l in [Layout::Kitti, Layout::Sfmlearner, Layout::Folders] {
            assert_eq!(Layout::parse(l.name()), Some(l));
            assert_eq!(
                serde_json::to_string(&l).unwrap(),
                format!("\"{}\"", l.name())
            );
        }
        assert_eq!(Layout::parse("tum"), None);
    }

    #[test]
    fn the_loader_scales_a_scenes_intrinsics_to_the_network_input() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dir.path().join("scene");
        write_frames(&scene, 3, 32, 16);
        crate::odometry::tests::pngs_to_jpegs(&scene);
        std::fs::write(scene.join("cam.txt"), "20 0 16\n0 22 8\n0 0 1\n").unwrap();
        std::fs::write(dir.path().join("train.txt"), "scene\n").unwrap();
        let split = open_split(dir.path(), Layout::detect(dir.path()).unwrap()).unwrap();
        let ds = crate::loader::SnippetDataset::from_sequences(
            split.train,
            3,
            &crate::loader::StaticRemoval::None,
        )
        .unwrap();
        let cfg = crate::loader::LoaderConfig {
            height: 8,
            width: 16,
            batch_size: 1,
            augment: false,
            flip: false,
            prefetch: 0,
            workers: 0,
            ..Default::default()
        };
        let b = crate::loader::batch_at(&ds, &cfg, 0, 0, &candle_core::Device::Cpu).unwrap();
        let k: Vec<Vec<f32>> = b.intrinsics.squeeze(0).unwrap().to_vec2().unwrap();
        // Half the size: fx, fy and (with the default `scaled` principal point) cx, cy halve.
        assert_eq!(
            k,
            vec![
                vec![10.0, 0.0, 8.0],
                vec![0.0, 11.0, 4.0],
                vec![0.0, 0.0, 1.0]
            ]
        );
        assert_eq!(b.target.dims(), &[1, 3, 8, 16]);
    }

    #[test]
    fn a_sequence_reads_its_poses_when_it_has_them() {
        let dir = tempfile::tempdir().unwrap();
        write_frames(dir.path(), 2, 8, 4);
        let cam = dir.path().join("cam.txt");
        std::fs::write(&cam, "10 10 4 2\n").unwrap();
        let s = open_sequence("s", dir.path(), &cam).unwrap();
        assert!(s.t_world_cam.is_none() && s.image_paths.len() == 2);
        std::fs::write(dir.path().join("poses.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        let msg = open_sequence("s", dir.path(), &cam)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("poses.txt") && msg.contains("1 poses but 2 frames"),
            "{msg}"
        );
        std::fs::write(
            dir.path().join("poses.txt"),
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n",
        )
        .unwrap();
        let s = open_sequence("s", dir.path(), &cam).unwrap();
        assert_eq!(s.t_world_cam.unwrap()[1].translation.z, 1.0);
    }
}
