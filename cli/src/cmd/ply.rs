//! `--ply` of `vo infer` and `vo export-trajectory` (issue 19): the depth network's maps
//! back-projected into coloured binary PLY point clouds, one per frame and one fused along the
//! chained trajectory (docs/protocols.md §9); the computation lives in `vo_eval::pointcloud`.

use std::path::Path;

use anyhow::{Context, Result};
use vo_data::image_io::FrameSource;
use vo_data::{DepthMap, RgbImage};
use vo_eval::pointcloud::{
    check_max_depth, check_voxel, CloudFrame, CloudOutputs, CloudSettings, SequenceClouds,
    DEFAULT_MAX_DEPTH, DEFAULT_VOXEL, MODEL_UNITS,
};
use vo_eval::{predict_depth_frames, LoadedModel, RunOptions};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::Se3;

/// Frames whose depth is predicted per pass when the caller has none yet (bounds memory on
/// long sequences).
const CHUNK: usize = 64;

/// The point-cloud flags both commands share.
#[derive(clap::Args, Debug, Clone)]
pub struct PlyOptions {
    /// Voxel edge of the fused cloud (each voxel's points become their mean), in the depth's
    /// units: model units for a monocular model.
    #[arg(long, value_name = "SIZE", default_value_t = DEFAULT_VOXEL)]
    pub ply_voxel: f64,
    /// Leave points farther than this from their camera out of every cloud (far and sky depth
    /// is the least reliable).
    #[arg(long, value_name = "DEPTH", default_value_t = DEFAULT_MAX_DEPTH)]
    pub ply_max_depth: f64,
}

impl PlyOptions {
    /// Checks the flags before any slow work.
    pub fn check(&self) -> Result<()> {
        check_voxel(self.ply_voxel).map_err(|e| anyhow::anyhow!("--ply-voxel: {e}"))?;
        check_max_depth(self.ply_max_depth).map_err(|e| anyhow::anyhow!("--ply-max-depth: {e}"))?;
        Ok(())
    }
}

/// The header's units line for depth brought to `mode` by `factor`: vo-eval's
/// [`MODEL_UNITS`] when nothing was applied.
pub fn units(mode: vo_eval::ScaleMode, factor: f64) -> String {
    match mode {
        vo_eval::ScaleMode::None => MODEL_UNITS.to_string(),
        m => format!("{} (--scale {m}, factor {factor:.6})", m.units()),
    }
}

/// Frames `start..start + len` of a source: one depth pass's worth.
struct Chunk<'a> {
    src: &'a dyn FrameSource,
    start: usize,
    len: usize,
}

impl FrameSource for Chunk<'_> {
    fn frame_count(&self) -> usize {
        self.len
    }
    fn frame_name(&self, i: usize) -> String {
        self.src.frame_name(self.start + i)
    }
    fn frame_size(&self, i: usize) -> vo_data::Result<(usize, usize)> {
        self.src.frame_size(self.start + i)
    }
    fn frame(&self, i: usize) -> vo_data::Result<RgbImage> {
        self.src.frame(self.start + i)
    }
}

/// What to back-project.
pub struct CloudJob<'a> {
    /// Folder of the PLY files (created).
    pub dir: &'a Path,
    /// The frames, in order (files or a video's decoded frames).
    pub frames: &'a dyn FrameSource,
    /// Each frame's output file stem.
    pub stems: &'a [String],
    /// Their depth at the network's size when already predicted (else predicted here).
    pub depths: Option<&'a [DepthMap]>,
    /// Multiplies the depth before back-projection (the `--scale` factor when `depths` are
    /// predicted here unscaled; 1 when they already carry it).
    pub depth_factor: f64,
    /// The units of the depth and the trajectory, for the header (see [`units`]).
    pub units: String,
    /// Intrinsics at the frames' size.
    pub k_full: &'a Intrinsics,
    /// Camera-to-first-camera pose of each frame, to fuse along.
    pub t_world_cam: Option<&'a [Se3]>,
    /// Where the frames came from (for the header).
    pub frames_source: String,
}

/// Writes every frame's cloud and the fused one; prints what it wrote.
pub fn write_clouds(
    job: &CloudJob,
    model: &LoadedModel,
    opts: &RunOptions,
    ply: &PlyOptions,
) -> Result<CloudOutputs> {
    std::fs::create_dir_all(job.dir).with_context(|| format!("creating {}", job.dir.display()))?;
    let (h, w) = model.input_size();
    let n = job.frames.frame_count();
    if n == 0 || job.stems.len() != n {
        anyhow::bail!(
            "no frames to back-project ({n} frames, {} names)",
            job.stems.len()
        );
    }
    let (iw, ih) = job.frames.frame_size(0)?;
    // The clouds are at the network's resolution: that is the depth the model predicts.
    let k = job.k_full.resized(
        w as f64 / iw as f64,
        h as f64 / ih as f64,
        model.config.loader.principal_point,
    );
    let settings = CloudSettings {
        source: format!(
            "depth network of {} (step {}), frames {}, at {w}×{h}",
            model.weights.display(),
            model
                .step
                .map_or_else(|| "unknown".into(), |s| s.to_string()),
            job.frames_source
        ),
        scale: job.units.clone(),
        voxel: ply.ply_voxel,
        max_depth: ply.ply_max_depth,
    };
    let mut clouds = SequenceClouds::new(job.dir, &settings)?;
    let quiet = RunOptions {
        progress: false,
        ..*opts
    };
    for start in (0..n).step_by(CHUNK) {
        let chunk = Chunk {
            src: job.frames,
            start,
            len: CHUNK.min(n - start),
        };
        let predicted;
        let depths = match job.depths {
            Some(d) => &d[start..start + chunk.len],
            None => {
                predicted = predict_depth_frames(model, &chunk, &quiet)?;
                &predicted[..]
            }
        };
        for (j, depth) in depths.iter().enumerate() {
            let i = start + j;
            let scaled;
            let depth = if job.depth_factor == 1.0 {
                depth
            } else {
                scaled = DepthMap {
                    data: depth
                        .data
                        .iter()
                        .map(|&v| v * job.depth_factor as f32)
                        .collect(),
                    ..depth.clone()
                };
                &scaled
            };
            let frame = CloudFrame {
                name: job.stems[i].clone(),
                depth,
                image: job.frames.frame(i)?.resized(h, w),
                k,
            };
            clouds
                .add(&frame, job.t_world_cam.and_then(|t| t.get(i)))
                .with_context(|| format!("point cloud of {}", job.frames.frame_name(i)))?;
        }
    }
    let out = clouds.finish()?;
    outln!(
        "wrote {} point clouds (binary PLY, camera frame, {}, depth ≤ {}) to {}",
        out.frames.len(),
        job.units,
        ply.ply_max_depth,
        job.dir.display()
    )?;
    if let Some(f) = &out.fused {
        outln!(
            "wrote {} ({} points fused along the trajectory in the first camera's frame, voxel {})",
            f.display(),
            out.fused_points,
            ply.ply_voxel
        )?;
    }
    Ok(out)
}

/// What `--ply` wrote, for the commands' JSON summaries.
#[derive(Debug, serde::Serialize)]
pub struct CloudSummary {
    /// The folder.
    pub dir: String,
    /// Per-frame clouds written.
    pub frames: usize,
    /// The fused cloud, when there was a trajectory.
    pub fused: Option<String>,
    /// Points in it.
    pub fused_points: usize,
    /// Its voxel edge.
    pub voxel: f64,
    /// The depth cap of every cloud.
    pub max_depth: f64,
    /// The clouds' scale.
    pub scale: &'static str,
    /// The coordinate frames.
    pub frames_in: &'static str,
}

impl CloudSummary {
    /// The summary of `out`, written to `dir` with `ply`.
    pub fn new(dir: &Path, out: &CloudOutputs, ply: &PlyOptions) -> Self {
        CloudSummary {
            dir: dir.display().to_string(),
            frames: out.frames.len(),
            fused: out.fused.as_ref().map(|p| p.display().to_string()),
            fused_points: out.fused_points,
            voxel: ply.ply_voxel,
            max_depth: ply.ply_max_depth,
            scale: MODEL_UNITS,
            frames_in:
                "per frame: its camera (x right, y down, z forward); fused: the first camera",
        }
    }
}
