//! Coloured point clouds from depth maps (issue 19, docs/protocols.md §9): back-projection of a
//! depth map through the intrinsics into its camera frame, fusion of many frames along a
//! trajectory into the first camera's frame on a voxel grid, and binary little-endian PLY output
//! (`x y z` float32, `red green blue` uchar: what MeshLab, CloudCompare, Open3D and Blender read).

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use vo_data::{DepthMap, RgbImage};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::io::{write_atomic_with, AtomicWriteError};
use vo_geometry::Se3;

/// Default edge of the fusion voxel, in the cloud's units (metres for a metric depth).
pub const DEFAULT_VOXEL: f64 = 0.1;
/// Default depth cap: points farther from their camera are dropped (the predicted depth of
/// far pixels and sky is the least reliable part of a monocular map).
pub const DEFAULT_MAX_DEPTH: f64 = 40.0;
/// What a monocular model's depth is measured in when no scale was applied to it.
pub const MODEL_UNITS: &str = "model units (monocular depth, no scale applied)";

/// Errors of building or writing a point cloud.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// The colour image and the depth map differ in size.
    #[error("the colour image is {image_w}×{image_h} but the depth map is {depth_w}×{depth_h}")]
    SizeMismatch {
        /// Image width.
        image_w: usize,
        /// Image height.
        image_h: usize,
        /// Depth width.
        depth_w: usize,
        /// Depth height.
        depth_h: usize,
    },
    /// The voxel edge is not a positive finite number.
    #[error("voxel size {0} must be a positive finite number")]
    BadVoxel(f64),
    /// The depth cap is not a positive number.
    #[error("maximum depth {0} must be a positive number")]
    BadMaxDepth(f64),
    /// A header comment would break the PLY header.
    #[error("PLY comment {0:?} contains a line break")]
    BadComment(String),
    /// The file could not be written.
    #[error(transparent)]
    Write(#[from] AtomicWriteError),
}

/// Result alias for point clouds.
pub type CloudResult<T> = std::result::Result<T, CloudError>;

/// Points with one colour each.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Positions.
    pub xyz: Vec<[f32; 3]>,
    /// Colours, one per position.
    pub rgb: Vec<[u8; 3]>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// Whether the cloud has no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// Checks a depth cap given by a user.
pub fn check_max_depth(max_depth: f64) -> CloudResult<()> {
    if max_depth > 0.0 && !max_depth.is_nan() {
        Ok(())
    } else {
        Err(CloudError::BadMaxDepth(max_depth))
    }
}

/// Checks a voxel edge given by a user.
pub fn check_voxel(voxel: f64) -> CloudResult<()> {
    if voxel > 0.0 && voxel.is_finite() {
        Ok(())
    } else {
        Err(CloudError::BadVoxel(voxel))
    }
}

fn to_byte(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Back-projects every pixel with a depth in (0, `max_depth`] into the camera frame:
/// `X = d·K⁻¹·(u, v, 1)` with `u, v` the pixel's column and row (the projection convention of
/// docs/protocols.md §3), coloured by `image` (same size as `depth`, intrinsics at that size).
pub fn back_project(
    depth: &DepthMap,
    image: &RgbImage,
    k: &Intrinsics,
    max_depth: f64,
) -> CloudResult<PointCloud> {
    check_max_depth(max_depth)?;
    if (image.width, image.height) != (depth.width, depth.height) {
        return Err(CloudError::SizeMismatch {
            image_w: image.width,
            image_h: image.height,
            depth_w: depth.width,
            depth_h: depth.height,
        });
    }
    let mut cloud = PointCloud::default();
    for y in 0..depth.height {
        for x in 0..depth.width {
            let d = depth.get(y, x) as f64;
            // NaN, ∞, 0 (no value) and negative depths are all skipped by this one test.
            if !(d > 0.0 && d <= max_depth) {
                continue;
            }
            let px = (x as f64 - k.cx) / k.fx * d;
            let py = (y as f64 - k.cy) / k.fy * d;
            cloud.xyz.push([px as f32, py as f32, d as f32]);
            cloud
                .rgb
                .push([0, 1, 2].map(|c| to_byte(image.get(c, y, x))));
        }
    }
    Ok(cloud)
}

#[derive(Debug, Clone, Copy, Default)]
struct VoxelSum {
    xyz: [f64; 3],
    rgb: [f64; 3],
    count: u32,
}

/// Fuses clouds of many cameras into one frame on a voxel grid: each occupied voxel of edge
/// `voxel` becomes one point, the mean position and colour of the points that fell in it.
/// Memory grows with the occupied voxels, not with the frames.
#[derive(Debug, Clone)]
pub struct VoxelFuser {
    voxel: f64,
    cells: HashMap<[i64; 3], VoxelSum>,
}

impl VoxelFuser {
    /// An empty grid of edge `voxel`.
    pub fn new(voxel: f64) -> CloudResult<Self> {
        check_voxel(voxel)?;
        Ok(VoxelFuser {
            voxel,
            cells: HashMap::new(),
        })
    }

    /// The voxel edge.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    /// Adds `cloud_cam` (in its camera's frame) moved into the fused frame by `t_world_cam`.
    pub fn add(&mut self, cloud_cam: &PointCloud, t_world_cam: &Se3) {
        for (p, c) in cloud_cam.xyz.iter().zip(&cloud_cam.rgb) {
            let w =
                t_world_cam.transform_point(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            let key = [0, 1, 2].map(|i| (w[i] / self.voxel).floor() as i64);
            let cell = self.cells.entry(key).or_default();
            for i in 0..3 {
                cell.xyz[i] += w[i];
                cell.rgb[i] += c[i] as f64;
            }
            cell.count += 1;
        }
    }

    /// The fused cloud, one point per occupied voxel, in voxel order (the same input gives the
    /// same bytes).
    pub fn finish(self) -> PointCloud {
        let mut cells: Vec<([i64; 3], VoxelSum)> = self.cells.into_iter().collect();
        cells.sort_unstable_by_key(|(k, _)| *k);
        let mut out = PointCloud::default();
        for (_, s) in cells {
            let n = s.count as f64;
            out.xyz.push(s.xyz.map(|v| (v / n) as f32));
            out.rgb
                .push(s.rgb.map(|v| (v / n).round().clamp(0.0, 255.0) as u8));
        }
        out
    }
}

/// The header comments that say how a cloud was made (one `comment` line each).
#[derive(Debug, Clone, PartialEq)]
pub struct CloudProvenance {
    /// What produced the depth (checkpoint, GT files, ...).
    pub source: String,
    /// The coordinate frame of the points.
    pub frame: String,
    /// The scale the depth is in (e.g. [`MODEL_UNITS`]).
    pub scale: String,
    /// The fusion voxel edge, for a fused cloud.
    pub voxel: Option<f64>,
    /// The depth cap.
    pub max_depth: f64,
}

impl CloudProvenance {
    /// The `comment` lines, vo's version first.
    pub fn comments(&self) -> Vec<String> {
        let mut c = vec![
            format!("vo {}", env!("CARGO_PKG_VERSION")),
            format!("source: {}", self.source),
            format!("frame: {}", self.frame),
            format!("scale: {}", self.scale),
        ];
        match self.voxel {
            Some(v) => c.push(format!(
                "voxel size: {v} (mean of the points in each voxel)"
            )),
            None => c.push("voxel size: none (one point per pixel)".into()),
        }
        c.push(format!(
            "max depth: {} (points farther from their camera dropped)",
            self.max_depth
        ));
        c
    }
}

/// Streams `cloud` as a binary little-endian PLY with `comments` in the header.
pub fn write_ply_to(
    w: &mut dyn Write,
    cloud: &PointCloud,
    comments: &[String],
) -> std::io::Result<()> {
    let mut header = String::from("ply\nformat binary_little_endian 1.0\n");
    for c in comments {
        header.push_str(&format!("comment {c}\n"));
    }
    header.push_str(&format!(
        "element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        cloud.len()
    ));
    w.write_all(header.as_bytes())?;
    let mut buf = Vec::with_capacity(15 * 4096);
    for (p, c) in cloud.xyz.iter().zip(&cloud.rgb) {
        for v in p {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        buf.extend_from_slice(c);
        if buf.len() >= 15 * 4096 {
            w.write_all(&buf)?;
            buf.clear();
        }
    }
    w.write_all(&buf)
}

/// Writes `cloud` to `path` as binary little-endian PLY, atomically (temp file, fsync, rename).
pub fn write_ply(path: &Path, cloud: &PointCloud, provenance: &CloudProvenance) -> CloudResult<()> {
    let comments = provenance.comments();
    if let Some(bad) = comments.iter().find(|c| c.contains(['\n', '\r'])) {
        return Err(CloudError::BadComment(bad.clone()));
    }
    write_atomic_with(path, |w| {
        let mut bw = std::io::BufWriter::new(w);
        write_ply_to(&mut bw, cloud, &comments)?;
        bw.flush()
    })?;
    Ok(())
}

/// Per-frame and fused clouds of a sequence, written under one folder.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudOutputs {
    /// One file per frame, camera frame.
    pub frames: Vec<PathBuf>,
    /// The fused cloud, if a trajectory was given.
    pub fused: Option<PathBuf>,
    /// Points in the fused cloud.
    pub fused_points: usize,
}

/// One frame to back-project: its name (the PLY's stem), depth, colours and intrinsics.
#[derive(Debug, Clone)]
pub struct CloudFrame<'a> {
    /// File stem of the frame's PLY.
    pub name: String,
    /// Depth at the image's size.
    pub depth: &'a DepthMap,
    /// Colours at the depth's size.
    pub image: RgbImage,
    /// Intrinsics at that size.
    pub k: Intrinsics,
}

/// How to write a sequence's clouds.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudSettings {
    /// What produced the depth.
    pub source: String,
    /// The depth's scale.
    pub scale: String,
    /// Fusion voxel edge.
    pub voxel: f64,
    /// Depth cap.
    pub max_depth: f64,
}

/// Writes a sequence's clouds frame by frame (so a long sequence never holds more than one
/// frame's depth): `dir/<name>.ply` per frame in its camera frame, and on [`Self::finish`]
/// `dir/fused.ply` in the first camera's frame, voxel-subsampled, of the frames given a pose.
#[derive(Debug)]
pub struct SequenceClouds {
    dir: PathBuf,
    per_frame: CloudProvenance,
    fuser: VoxelFuser,
    frames: Vec<PathBuf>,
    fused_frames: usize,
}

impl SequenceClouds {
    /// Starts writing into the existing folder `dir`.
    pub fn new(dir: &Path, settings: &CloudSettings) -> CloudResult<Self> {
        check_max_depth(settings.max_depth)?;
        Ok(SequenceClouds {
            dir: dir.to_path_buf(),
            per_frame: CloudProvenance {
                source: settings.source.clone(),
                frame: "camera (x right, y down, z forward)".into(),
                scale: settings.scale.clone(),
                voxel: None,
                max_depth: settings.max_depth,
            },
            fuser: VoxelFuser::new(settings.voxel)?,
            frames: Vec::new(),
            fused_frames: 0,
        })
    }

    /// Back-projects `frame`, writes its PLY and, with its pose `t_world_cam` (camera to the
    /// first camera), adds it to the fused cloud.
    pub fn add(&mut self, frame: &CloudFrame<'_>, t_world_cam: Option<&Se3>) -> CloudResult<()> {
        let cloud = back_project(
            frame.depth,
            &frame.image,
            &frame.k,
            self.per_frame.max_depth,
        )?;
        let path = self.dir.join(format!("{}.ply", frame.name));
        write_ply(&path, &cloud, &self.per_frame)?;
        self.frames.push(path);
        if let Some(t) = t_world_cam {
            self.fuser.add(&cloud, t);
            self.fused_frames += 1;
        }
        Ok(())
    }

    /// Writes `fused.ply` when any frame had a pose; returns every file written.
    pub fn finish(self) -> CloudResult<CloudOutputs> {
        let mut out = CloudOutputs {
            frames: self.frames,
            fused: None,
            fused_points: 0,
        };
        if self.fused_frames == 0 {
            return Ok(out);
        }
        let prov = CloudProvenance {
            frame: format!(
                "first camera of the chained trajectory ({} of {} frames fused)",
                self.fused_frames,
                out.frames.len()
            ),
            voxel: Some(self.fuser.voxel()),
            ..self.per_frame
        };
        let fused = self.fuser.finish();
        let path = self.dir.join("fused.ply");
        write_ply(&path, &fused, &prov)?;
        out.fused_points = fused.len();
        out.fused = Some(path);
        Ok(out)
    }
}

/// [`SequenceClouds`] over frames in memory, `t_world_cam` (one per frame) fusing them.
pub fn write_sequence_clouds(
    dir: &Path,
    frames: &[CloudFrame<'_>],
    t_world_cam: Option<&[Se3]>,
    settings: &CloudSettings,
) -> CloudResult<CloudOutputs> {
    let mut w = SequenceClouds::new(dir, settings)?;
    for (i, f) in frames.iter().enumerate() {
        w.add(f, t_world_cam.and_then(|t| t.get(i)))?;
    }
    w.finish()
}

#[cfg(test)]
#[path = "pointcloud/tests.rs"]
mod tests;
