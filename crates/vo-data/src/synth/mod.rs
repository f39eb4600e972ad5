//! The synthetic driving world, written in KITTI's own odometry and raw layouts (docs/protocols.md
//! §1, §6), so that every reader, the trainer and every evaluation run on it unchanged.
//!
//! Each sequence is its own procedural scene (its own random stream, so the held-out sequences
//! 09 and 10 are never seen in training): a textured road plane with lane markings, sidewalks
//! and verges, building facades (bricks, plaster or panels, with windows) and walls at varying
//! set-backs, parked cars (boxes) and poles or posts (cylinders), and a sky at infinity. Every
//! pixel is a ray cast to the nearest surface; textures are functions of world coordinates
//! (multi-octave value noise, markings, windows, bricks), box-filtered over 1.5 pixel footprints
//! (analytic anti-aliasing; pixels on object edges also average 4 rays), Lambert-shaded by a
//! fixed sun. A car-like camera drives the lane at
//! 0–1.5 m per frame (with full stops), through turns of both signs, with small pitch, roll and
//! height changes, 1.65 m above the road, at 10 Hz.
//!
//! # Layout written under `DIR`
//!
//! ```text
//! DIR/synth.json                                summary: preset, seed, image size, intrinsics,
//!                                               sequences with frame counts, version
//! DIR/odometry/sequences/XX/calib.txt           P0: P1: P2: P3: Tr: (12 floats each)
//! DIR/odometry/sequences/XX/times.txt           seconds, one line per frame
//! DIR/odometry/sequences/XX/image_2/NNNNNN.png  colour images (8-bit RGB)
//! DIR/odometry/sequences/XX/depth_2/NNNNNN.png  dense GT depth (16-bit, depth·256, 0 = sky)
//! DIR/odometry/poses/XX.txt                     line i = 3×4 row-major T_{0←i} of cam0
//! DIR/raw/DATE/calib_cam_to_cam.txt             calib_time, corner_dist, S/K/D/R/T/S_rect/
//!                                               R_rect/P_rect_0{0..3}
//! DIR/raw/DATE/calib_velo_to_cam.txt            calib_time, R (9), T (3): velodyne → cam0
//! DIR/raw/DATE/DATE_drive_DDDD_sync/image_02/data/NNNNNNNNNN.png         = image_2 frames
//! DIR/raw/DATE/DATE_drive_DDDD_sync/image_02/timestamps.txt
//! DIR/raw/DATE/DATE_drive_DDDD_sync/velodyne_points/data/NNNNNNNNNN.bin  float32 N×4 (test-split frames only)
//!                                               (x forward, y left, z up, reflectance), 64 beams
//! DIR/raw/DATE/DATE_drive_DDDD_sync/velodyne_points/timestamps.txt
//! DIR/raw/DATE/DATE_drive_DDDD_sync/proj_depth/groundtruth/image_02/NNNNNNNNNN.png  = depth_2
//! DIR/splits/test_files_eigen.txt               Eigen-style test frames of the held-out drives
//! DIR/splits/test_scenes_eigen.txt              the held-out drives (DATE_drive_DDDD)
//! DIR/splits/static_frames.txt                  "DATE DATE_drive_DDDD_sync NNNNNNNNNN" for every
//!                                               frame that moved < 0.1 m from the previous one
//! ```
//!
//! Sequence XX is raw drive DDDD = 00XX: sequences 00–08 (training) on DATE `2000_01_01`, the
//! held-out 09 and 10 on DATE `2000_01_02`. The raw image and depth files are hard links to the
//! odometry ones (copies where the file system cannot link). Odometry `image_2` is the only
//! camera rendered; `P2` (= `P_rect_02`) is its projection, with a 6 cm offset from cam0 like
//! KITTI; `R_rect_00` is the identity. The velodyne sits 8 cm above the colour camera with its x
//! axis along the camera's z axis, so a point's velodyne x is exactly its colour-camera depth
//! (the Eigen ground-truth protocol of docs/protocols.md §7 is then exact up to its pixel
//! rounding). Poses are of cam0 as in KITTI. Everything is a pure function of (preset, seed): the
//! same seed gives the same bytes.

mod path;
mod render;
mod texture;
mod world;

#[cfg(test)]
mod tests;

use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use vo_geometry::rng::Pcg32;
use vo_geometry::Se3;

/// Version of the world generator, bumped whenever the output bytes change.
pub const SYNTH_VERSION: u32 = 1;
/// Sequences held out for evaluation (KITTI's 09 and 10).
pub const HELD_OUT: [u32; 2] = [9, 10];
/// Frame rate of the synthetic camera (Hz).
pub const FRAME_RATE_HZ: f64 = 10.0;
/// A frame that moved less than this from the previous one is listed as static (m).
pub const STATIC_THRESHOLD_M: f64 = 0.1;
/// Offset of the colour camera in cam0 (`X_cam2 = X_cam0 + B2`), as in `P2 = K [I | B2]`.
const B2: [f64; 3] = [0.06, 0.0, 0.0];
/// x offsets of cameras 0..3 (grey left, grey right, colour left, colour right).
const BASELINES: [f64; 4] = [0.0, -0.54, 0.06, -0.48];
/// Velodyne origin in colour-camera coordinates (8 cm above it).
const VELO_IN_CAM2: [f64; 3] = [0.0, -0.08, 0.0];

/// Errors of the synthetic-world generator.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// The configuration cannot be generated.
    #[error("invalid synthetic-world configuration: {0}")]
    Config(String),
    /// An unknown preset name.
    #[error("unknown preset '{0}' (expected one of: demo, tiny)")]
    UnknownPreset(String),
    /// A file or folder could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An image could not be encoded.
    #[error("cannot encode {path}: {message}")]
    Encode {
        /// The file being written.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// A summary file could not be read or parsed.
    #[error("cannot read synthetic-world summary {path}: {message}")]
    Summary {
        /// The summary file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Named world sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// 11 sequences, 4160 frames at 416×128: the demo's training and evaluation world.
    Demo,
    /// 11 short sequences at 208×64 (about a second to generate): for tests.
    Tiny,
}

impl Preset {
    /// The preset's name as given on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Demo => "demo",
            Preset::Tiny => "tiny",
        }
    }

    /// The full configuration of this preset for `seed`.
    pub fn config(self, seed: u64) -> SynthConfig {
        match self {
            Preset::Demo => SynthConfig {
                preset: "demo".into(),
                seed,
                width: 416,
                height: 128,
                sequences: [400, 380, 360, 420, 340, 380, 360, 400, 380, 420, 320]
                    .iter()
                    .enumerate()
                    .map(|(id, &frames)| SequenceSpec {
                        id: id as u32,
                        frames,
                    })
                    .collect(),
                lidar_azimuth_steps: 512,
                stop_spacing: 250.0,
                stop_ramp: 12,
                stop_hold: (6, 20),
                test_stride: 10,
            },
            Preset::Tiny => SynthConfig {
                preset: "tiny".into(),
                seed,
                width: 208,
                height: 64,
                sequences: (0..=10u32)
                    .map(|id| SequenceSpec {
                        id,
                        frames: if HELD_OUT.contains(&id) { 14 } else { 10 },
                    })
                    .collect(),
                lidar_azimuth_steps: 256,
                stop_spacing: 25.0,
                stop_ramp: 2,
                stop_hold: (2, 3),
                test_stride: 3,
            },
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = SynthError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "demo" => Ok(Preset::Demo),
            "tiny" => Ok(Preset::Tiny),
            other => Err(SynthError::UnknownPreset(other.to_string())),
        }
    }
}

/// One sequence to generate: its KITTI id (0..=99) and frame count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SequenceSpec {
    /// Sequence number (`XX`), also the raw drive number.
    pub id: u32,
    /// Number of frames.
    pub frames: usize,
}

/// Everything that determines a synthetic world.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Name recorded in `synth.json`.
    pub preset: String,
    /// Seed of every random choice.
    pub seed: u64,
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// Sequences to write.
    pub sequences: Vec<SequenceSpec>,
    /// Velodyne firings per revolution (per beam).
    pub lidar_azimuth_steps: usize,
    /// Expected frames between stops.
    pub stop_spacing: f64,
    /// Frames to slow down to a stop (and to speed up again).
    pub stop_ramp: usize,
    /// Frames standing still, inclusive range.
    pub stop_hold: (usize, usize),
    /// Every `test_stride`-th frame of a held-out drive goes to the Eigen-style test split.
    pub test_stride: usize,
}

impl SynthConfig {
    /// Checks that the configuration can be generated.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: String| Err(SynthError::Config(m));
        if self.width < 16 || self.height < 16 || self.width > 4096 || self.height > 4096 {
            return bad(format!(
                "image size {}x{} outside 16..=4096",
                self.width, self.height
            ));
        }
        if self.sequences.is_empty() {
            return bad("no sequences".into());
        }
        let mut seen = std::collections::BTreeSet::new();
        for s in &self.sequences {
            if s.id > 99 || !seen.insert(s.id) {
                return bad(format!("sequence id {} repeated or above 99", s.id));
            }
            if s.frames < 2 || s.frames > 100_000 {
                return bad(format!(
                    "sequence {:02} has {} frames (2..=100000)",
                    s.id, s.frames
                ));
            }
        }
        if self.lidar_azimuth_steps < 8 {
            return bad(format!(
                "lidar_azimuth_steps {} < 8",
                self.lidar_azimuth_steps
            ));
        }
        if self.stop_spacing.is_nan()
            || self.stop_spacing <= 0.0
            || self.stop_hold.0 > self.stop_hold.1
        {
            return bad("stop settings must have stop_spacing > 0 and hold min <= max".into());
        }
        if self.test_stride == 0 {
            return bad("test_stride must be > 0".into());
        }
        Ok(())
    }

    /// Pinhole intrinsics of the colour camera: `(fx, fy, cx, cy)` in pixels, KITTI's field of
    /// view (fx ≈ 0.5855·W), square pixels, principal point at the image centre.
    pub fn intrinsics(&self) -> (f64, f64, f64, f64) {
        let f = (0.5855 * self.width as f64 * 1000.0).round() / 1000.0;
        (
            f,
            f,
            (self.width as f64 - 1.0) / 2.0,
            (self.height as f64 - 1.0) / 2.0,
        )
    }
}

/// The raw-layout date folder of sequence `id`.
pub fn raw_date(id: u32) -> &'static str {
    if HELD_OUT.contains(&id) {
        "2000_01_02"
    } else {
        "2000_01_01"
    }
}

/// The raw-layout drive folder of sequence `id`, e.g. `2000_01_01_drive_0003_sync`.
pub fn raw_drive(id: u32) -> String {
    format!("{}_drive_{:04}_sync", raw_date(id), id)
}

/// Per-sequence entry of `synth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceSummary {
    /// Two-digit sequence id.
    pub id: String,
    /// Number of frames.
    pub frames: usize,
    /// `train` or `test` (held out).
    pub split: String,
    /// Raw drive, `DATE/DATE_drive_DDDD_sync`.
    pub raw_drive: String,
    /// Frames listed in `splits/static_frames.txt`.
    pub static_frames: usize,
    /// Distance driven (m).
    pub path_length_m: f64,
    /// Net heading change over the sequence (degrees, left positive).
    pub heading_change_deg: f64,
    /// Scene objects (buildings, walls, cars, poles).
    pub objects: usize,
}

/// The content of `DIR/synth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthSummary {
    /// Always `vo synth`.
    pub generator: String,
    /// [`SYNTH_VERSION`] of the generator that wrote it.
    pub version: u32,
    /// Preset name.
    pub preset: String,
    /// Seed.
    pub seed: u64,
    /// Image width (px).
    pub image_width: usize,
    /// Image height (px).
    pub image_height: usize,
    /// `[fx, fy, cx, cy]` of the colour camera (px), as in `P2`.
    pub intrinsics: [f64; 4],
    /// Frame rate (Hz).
    pub frame_rate_hz: f64,
    /// Total frames over all sequences.
    pub total_frames: usize,
    /// Eigen-style test split, relative to DIR.
    pub test_split: String,
    /// Lines in the test split.
    pub test_frames: usize,
    /// Every sequence.
    pub sequences: Vec<SequenceSummary>,
}

impl SynthSummary {
    /// Reads `synth.json`.
    pub fn read(path: &Path) -> Result<SynthSummary, SynthError> {
        let text = std::fs::read_to_string(path).map_err(|e| SynthError::Summary {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        serde_json::from_str(&text).map_err(|e| SynthError::Summary {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }
}

/// One sequence's scene and camera path.
struct Scene {
    spec: SequenceSpec,
    world: world::World,
    trajectory: path::Trajectory,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn mkdir(path: &Path) -> Result<(), SynthError> {
    std::fs::create_dir_all(path).map_err(io_err(path))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    vo_geometry::io::write_atomic(path, bytes).map_err(|e| io_err(path)(e.source))
}

/// Makes `dst` the same file as `src` (a hard link, else a copy of `bytes`).
fn link_or_write(src: &Path, dst: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    if dst.symlink_metadata().is_ok() {
        std::fs::remove_file(dst).map_err(io_err(dst))?;
    }
    if std::fs::hard_link(src, dst).is_err() {
        write_file(dst, bytes)?;
    }
    Ok(())
}

/// C's `%.{digits}e`: mantissa, `e`, sign and at least two exponent digits (KITTI's style).
fn sci(x: f64, digits: usize) -> String {
    let s = format!("{:.*e}", digits, x);
    let (mant, exp) = s.split_once('e').unwrap_or((&s, "0"));
    let e: i32 = exp.parse().unwrap_or(0);
    format!("{mant}e{}{:02}", if e < 0 { '-' } else { '+' }, e.abs())
}

fn sci_line(values: &[f64], digits: usize) -> String {
    values
        .iter()
        .map(|&v| sci(v, digits))
        .collect::<Vec<_>>()
        .join(" ")
}

fn rigid(rot: &Matrix3<f64>, t: [f64; 3]) -> Se3 {
    Se3::new(*rot, Vector3::from(t))
}

/// Velodyne (x forward, y left, z up) → camera (x right, y down, z forward) rotation.
fn r_cam_velo() -> Matrix3<f64> {
    Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0)
}

/// `T_{cam0←velo}`, the `Tr` / `calib_velo_to_cam.txt` transform.
fn t_cam0_velo() -> Se3 {
    rigid(
        &r_cam_velo(),
        [
            VELO_IN_CAM2[0] - B2[0],
            VELO_IN_CAM2[1] - B2[1],
            VELO_IN_CAM2[2] - B2[2],
        ],
    )
}

/// `T_{cam2←cam0}`.
fn t_cam2_cam0() -> Se3 {
    rigid(&Matrix3::identity(), B2)
}

/// 3×4 row-major `P_rect_0i = K [I | b_i]`.
fn projection(config: &SynthConfig, cam: usize) -> [f64; 12] {
    let (fx, fy, cx, cy) = config.intrinsics();
    [
        fx,
        0.0,
        cx,
        fx * BASELINES[cam],
        0.0,
        fy,
        cy,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
    ]
}

fn odometry_calib(config: &SynthConfig) -> String {
    let mut s = String::new();
    for cam in 0..4 {
        let _ = writeln!(s, "P{cam}: {}", sci_line(&projection(config, cam), 12));
    }
    let _ = writeln!(s, "Tr: {}", sci_line(&t_cam0_velo().to_kitti_row(), 12));
    s
}

fn cam_to_cam_calib(config: &SynthConfig) -> String {
    let (fx, fy, cx, cy) = config.intrinsics();
    let size = [config.width as f64, config.height as f64];
    let eye = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
    let mut s = String::from("calib_time: 01-Jan-2000 12:00:00\ncorner_dist: 9.950000e-02\n");
    for (cam, &baseline) in BASELINES.iter().enumerate() {
        let _ = writeln!(s, "S_0{cam}: {}", sci_line(&size, 6));
        let _ = writeln!(s, "K_0{cam}: {}", sci_line(&k, 6));
        let _ = writeln!(s, "D_0{cam}: {}", sci_line(&[0.0; 5], 6));
        let _ = writeln!(s, "R_0{cam}: {}", sci_line(&eye, 6));
        let _ = writeln!(s, "T_0{cam}: {}", sci_line(&[baseline, 0.0, 0.0], 6));
        let _ = writeln!(s, "S_rect_0{cam}: {}", sci_line(&size, 6));
        let _ = writeln!(s, "R_rect_0{cam}: {}", sci_line(&eye, 6));
        let _ = writeln!(
            s,
            "P_rect_0{cam}: {}",
            sci_line(&projection(config, cam), 12)
        );
    }
    s
}

fn velo_to_cam_calib() -> String {
    let m = t_cam0_velo().to_kitti_row();
    let r = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
    format!(
        "calib_time: 01-Jan-2000 12:00:00\nR: {}\nT: {}\ndelta_f: {}\ndelta_c: {}\n",
        sci_line(&r, 12),
        sci_line(&[m[3], m[7], m[11]], 12),
        sci_line(&[0.0, 0.0], 6),
        sci_line(&[0.0, 0.0], 6)
    )
}

/// KITTI raw timestamp of frame `k` (10 Hz from noon).
fn raw_timestamp(date: &str, k: usize) -> String {
    let ns_total = k as u64 * 100_000_000;
    let secs = ns_total / 1_000_000_000;
    let ns = ns_total % 1_000_000_000;
    let (h, m, s) = (12 + secs / 3600, (secs / 60) % 60, secs % 60);
    format!(
        "{} {:02}:{:02}:{:02}.{:09}",
        date.replace('_', "-"),
        h,
        m,
        s,
        ns
    )
}

fn build_scene(config: &SynthConfig, spec: SequenceSpec) -> Scene {
    let mut rng = Pcg32::new(config.seed, 1000 + spec.id as u64);
    let speeds = path::speed_profile(
        &mut rng,
        spec.frames,
        &path::SpeedSettings {
            stop_spacing: config.stop_spacing,
            stop_ramp: config.stop_ramp,
            stop_hold: config.stop_hold,
        },
    );
    let s = path::arc_lengths(&speeds);
    let s_last = *s.last().unwrap_or(&0.0);
    let (s_from, s_to) = (-60.0, s_last + 170.0);
    let centre = path::Path::generate(&mut rng, s_from - 10.0, s_to + 10.0);
    let world = world::World::generate(&mut rng, &centre, s_from, s_to);
    let trajectory = path::trajectory(&mut rng, &centre, s);
    Scene {
        spec,
        world,
        trajectory,
    }
}

/// Camera-0 poses of a scene relative to its first frame (`T_{0←i}`).
fn cam0_poses(scene: &Scene) -> Vec<Se3> {
    let c2c0 = t_cam2_cam0();
    let g: Vec<Se3> = scene
        .trajectory
        .t_world_cam
        .iter()
        .map(|t| t.compose(&c2c0))
        .collect();
    // The general 4×4 inverse, as the world files were always written with: their digits stay.
    let inv0 = g[0]
        .to_matrix4()
        .try_inverse()
        .map(|m| Se3::from_matrix4(&m))
        .unwrap_or_else(Se3::identity);
    // Frame 0 is exactly the identity rather than inv(G0)·G0 with rounding residue.
    g.iter()
        .enumerate()
        .map(|(i, gi)| {
            if i == 0 {
                Se3::identity()
            } else {
                inv0.compose(gi)
            }
        })
        .collect()
}

/// Frames that moved less than [`STATIC_THRESHOLD_M`] since the previous frame (frame 0: until
/// the next one).
fn static_frames(scene: &Scene) -> Vec<usize> {
    let pos: Vec<Vector3<f64>> = scene
        .trajectory
        .t_world_cam
        .iter()
        .map(|t| t.translation)
        .collect();
    (0..pos.len())
        .filter(|&k| {
            let (a, b) = if k == 0 {
                (0, 1.min(pos.len() - 1))
            } else {
                (k - 1, k)
            };
            (pos[b] - pos[a]).norm() < STATIC_THRESHOLD_M
        })
        .collect()
}

fn encode_png(
    path: &Path,
    bytes: &[u8],
    w: usize,
    h: usize,
    color: image::ExtendedColorType,
) -> Result<Vec<u8>, SynthError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(bytes, w as u32, h as u32, color)
        .map_err(|e| SynthError::Encode {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(out)
}

/// Whether frame `k` of sequence `id` is in the Eigen-style test split: every `test_stride`-th
/// frame of a held-out drive, away from both ends so that every test frame has neighbours.
fn is_test_frame(config: &SynthConfig, id: u32, k: usize, frames: usize) -> bool {
    let start = (config.test_stride / 2).max(1);
    HELD_OUT.contains(&id)
        && k >= start
        && k + 1 < frames
        && (k - start).is_multiple_of(config.test_stride)
}

/// Renders and writes one frame in both layouts.
fn write_frame(
    out: &Path,
    config: &SynthConfig,
    scene: &Scene,
    k: usize,
    scanner: &render::Scanner,
) -> Result<(), SynthError> {
    let (fx, fy, cx, cy) = config.intrinsics();
    let cam = render::Camera {
        fx,
        fy,
        cx,
        cy,
        width: config.width,
        height: config.height,
    };
    let t_world_cam = &scene.trajectory.t_world_cam[k];
    let frame = render::render(&scene.world, &cam, t_world_cam);
    let id = scene.spec.id;
    let seq_dir = out.join("odometry/sequences").join(format!("{id:02}"));
    let drive_dir = out.join("raw").join(raw_date(id)).join(raw_drive(id));

    let img_path = seq_dir.join("image_2").join(format!("{k:06}.png"));
    let png = encode_png(
        &img_path,
        &frame.rgb,
        config.width,
        config.height,
        image::ExtendedColorType::Rgb8,
    )?;
    write_file(&img_path, &png)?;
    link_or_write(
        &img_path,
        &drive_dir.join("image_02/data").join(format!("{k:010}.png")),
        &png,
    )?;

    let depth_path = seq_dir.join("depth_2").join(format!("{k:06}.png"));
    let depth_bytes: Vec<u8> = frame.depth.iter().flat_map(|d| d.to_ne_bytes()).collect();
    let dpng = encode_png(
        &depth_path,
        &depth_bytes,
        config.width,
        config.height,
        image::ExtendedColorType::L16,
    )?;
    write_file(&depth_path, &dpng)?;
    link_or_write(
        &depth_path,
        &drive_dir
            .join("proj_depth/groundtruth/image_02")
            .join(format!("{k:010}.png")),
        &dpng,
    )?;

    // Scans are only read by depth evaluation; writing one for every frame would make the demo
    // world ~2 GB, so only the test-split frames get one.
    if !is_test_frame(config, id, k, scene.spec.frames) {
        return Ok(());
    }
    let t_cam2_velo = rigid(&r_cam_velo(), VELO_IN_CAM2);
    let points = scanner.scan(&scene.world, &t_world_cam.compose(&t_cam2_velo));
    let bin: Vec<u8> = points.iter().flat_map(|v| v.to_le_bytes()).collect();
    write_file(
        &drive_dir
            .join("velodyne_points/data")
            .join(format!("{k:010}.bin")),
        &bin,
    )
}

/// Writes the per-sequence text files and returns the sequence's summary entry.
fn write_sequence_text(
    out: &Path,
    config: &SynthConfig,
    scene: &Scene,
) -> Result<(SequenceSummary, Vec<usize>), SynthError> {
    let id = scene.spec.id;
    let seq_dir = out.join("odometry/sequences").join(format!("{id:02}"));
    let drive_dir = out.join("raw").join(raw_date(id)).join(raw_drive(id));
    for d in [
        seq_dir.join("image_2"),
        seq_dir.join("depth_2"),
        drive_dir.join("image_02/data"),
        drive_dir.join("velodyne_points/data"),
        drive_dir.join("proj_depth/groundtruth/image_02"),
    ] {
        mkdir(&d)?;
    }
    write_file(
        &seq_dir.join("calib.txt"),
        odometry_calib(config).as_bytes(),
    )?;
    let n = scene.spec.frames;
    let times: String = (0..n)
        .map(|k| sci(k as f64 / FRAME_RATE_HZ, 6) + "\n")
        .collect();
    write_file(&seq_dir.join("times.txt"), times.as_bytes())?;
    let poses: String = cam0_poses(scene)
        .iter()
        .map(|p| sci_line(&p.to_kitti_row(), 9) + "\n")
        .collect();
    write_file(
        &out.join("odometry/poses").join(format!("{id:02}.txt")),
        poses.as_bytes(),
    )?;
    let stamps: String = (0..n)
        .map(|k| raw_timestamp(raw_date(id), k) + "\n")
        .collect();
    write_file(
        &drive_dir.join("image_02/timestamps.txt"),
        stamps.as_bytes(),
    )?;
    write_file(
        &drive_dir.join("velodyne_points/timestamps.txt"),
        stamps.as_bytes(),
    )?;

    let statics = static_frames(scene);
    let t = &scene.trajectory.t_world_cam;
    let length: f64 = t
        .windows(2)
        .map(|w| {
            let d = w[1].translation - w[0].translation;
            d.norm()
        })
        .sum();
    let heading = |m: &Se3| m.rotation[(1, 2)].atan2(m.rotation[(0, 2)]);
    let mut turn = 0.0;
    for w in t.windows(2) {
        let mut d = heading(&w[1]) - heading(&w[0]);
        d = (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        turn += d;
    }
    Ok((
        SequenceSummary {
            id: format!("{id:02}"),
            frames: n,
            split: if HELD_OUT.contains(&id) {
                "test"
            } else {
                "train"
            }
            .into(),
            raw_drive: format!("{}/{}", raw_date(id), raw_drive(id)),
            static_frames: statics.len(),
            path_length_m: (length * 1000.0).round() / 1000.0,
            heading_change_deg: (turn.to_degrees() * 100.0).round() / 100.0,
            objects: scene.world.prims.len(),
        },
        statics,
    ))
}

/// Generates the world of `config` under `out` (created if needed; existing files of the same
/// names are replaced). With `show_progress`, draws a progress bar on stderr.
pub fn generate(
    out: &Path,
    config: &SynthConfig,
    show_progress: bool,
) -> Result<SynthSummary, SynthError> {
    config.validate()?;
    mkdir(out)?;
    mkdir(&out.join("odometry/poses"))?;
    mkdir(&out.join("splits"))?;
    let scenes: Vec<Scene> = config
        .sequences
        .par_iter()
        .map(|&spec| build_scene(config, spec))
        .collect();

    let mut dates: Vec<&str> = config.sequences.iter().map(|s| raw_date(s.id)).collect();
    dates.sort_unstable();
    dates.dedup();
    for date in dates {
        let dir = out.join("raw").join(date);
        mkdir(&dir)?;
        write_file(
            &dir.join("calib_cam_to_cam.txt"),
            cam_to_cam_calib(config).as_bytes(),
        )?;
        write_file(
            &dir.join("calib_velo_to_cam.txt"),
            velo_to_cam_calib().as_bytes(),
        )?;
    }
    let mut summaries = Vec::new();
    let mut static_lines = String::new();
    let mut test_lines = String::new();
    let mut scene_lines = String::new();
    let mut test_frames = 0;
    for scene in &scenes {
        let (summary, statics) = write_sequence_text(out, config, scene)?;
        let id = scene.spec.id;
        for k in statics {
            let _ = writeln!(static_lines, "{} {} {:010}", raw_date(id), raw_drive(id), k);
        }
        if HELD_OUT.contains(&id) {
            let _ = writeln!(scene_lines, "{}", raw_drive(id).trim_end_matches("_sync"));
            for k in
                (0..scene.spec.frames).filter(|&k| is_test_frame(config, id, k, scene.spec.frames))
            {
                let _ = writeln!(
                    test_lines,
                    "{}/{}/image_02/data/{:010}.png",
                    raw_date(id),
                    raw_drive(id),
                    k
                );
                test_frames += 1;
            }
        }
        summaries.push(summary);
    }
    write_file(
        &out.join("splits/static_frames.txt"),
        static_lines.as_bytes(),
    )?;
    write_file(
        &out.join("splits/test_files_eigen.txt"),
        test_lines.as_bytes(),
    )?;
    write_file(
        &out.join("splits/test_scenes_eigen.txt"),
        scene_lines.as_bytes(),
    )?;

    let jobs: Vec<(usize, usize)> = scenes
        .iter()
        .enumerate()
        .flat_map(|(i, s)| (0..s.spec.frames).map(move |k| (i, k)))
        .collect();
    let bar = if show_progress {
        ProgressBar::new(jobs.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) = ProgressStyle::with_template(
        "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} frames (eta {eta})",
    ) {
        bar.set_style(style);
    }
    bar.set_message("rendering");
    let scanner = render::Scanner::hdl64(config.lidar_azimuth_steps);
    jobs.par_iter().try_for_each(|&(i, k)| {
        let r = write_frame(out, config, &scenes[i], k, &scanner);
        bar.inc(1);
        r
    })?;
    bar.finish_and_clear();

    let (fx, fy, cx, cy) = config.intrinsics();
    let summary = SynthSummary {
        generator: "vo synth".into(),
        version: SYNTH_VERSION,
        preset: config.preset.clone(),
        seed: config.seed,
        image_width: config.width,
        image_height: config.height,
        intrinsics: [fx, fy, cx, cy],
        frame_rate_hz: FRAME_RATE_HZ,
        total_frames: jobs.len(),
        test_split: "splits/test_files_eigen.txt".into(),
        test_frames,
        sequences: summaries,
    };
    let json = serde_json::to_string_pretty(&summary).map_err(|e| SynthError::Summary {
        path: out.join("synth.json"),
        message: e.to_string(),
    })?;
    write_file(&out.join("synth.json"), (json + "\n").as_bytes())?;
    Ok(summary)
}
