//! vo-data: KITTI readers, velodyne ground truth, splits, the synthetic world and the loader
//! (docs/protocols.md §5–7).
//!
//! - `calib`: `key: values` calibration files (odometry `calib.txt`, raw cam-to-cam / velo-to-cam)
//!   — §6.
//! - `odometry`, `raw`: KITTI odometry sequences and raw drives — §6.
//! - `image_io`: PNG / JPEG → planar f32 RGB, frame sources, resizing, 16-bit depth PNGs — §6, §8.
//! - `video`: video frames and their times through ffmpeg — §6 (issue 20).
//! - `velodyne`: scans and the published Eigen GT-depth projection, cached on disk — §7.
//! - `splits`: Eigen test list, scene lists, static frames, seeded per-scene splits — §6.
//! - `layout`: SfMLearner-prepared scenes and plain sequence folders with `cam.txt` — §6
//!   (issue 20).
//! - `loader`: snippets, static-frame removal, augmentation and prefetched batches — §5, §6.

pub mod calib;
pub mod error;
pub mod image_io;
pub mod layout;
pub mod loader;
pub mod odometry;
pub mod raw;
pub mod splits;
pub mod synth;
pub mod velodyne;
pub mod video;

pub use error::{DataError, Result};
pub use image_io::{DepthMap, RgbImage};
pub use loader::{Batch, Loader, LoaderConfig, SnippetDataset, SnippetId, StaticRemoval};
